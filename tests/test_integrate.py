"""RK4 order, rollout structure, events, and agreement with the independent NumPy model."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SHORT, closing_pair, in_escape_band

import regionreach_jax as rr
from regionreach_jax import controller, integrate


def test_rk4_is_fourth_order():
    """y'' = -y on a pytree (dict of arrays): error ~ dt^4."""

    def field(t, y, args):
        return {"q": y["p"], "p": -y["q"] + 0.0 * t}, None

    def final_error(dt):
        step = integrate.rk4(field, dt)
        n = int(round(2.0 / dt))
        y = {"q": jnp.array(1.0), "p": jnp.array(0.0)}
        y, _ = jax.lax.fori_loop(0, n, lambda k, c: step(k * dt, c[0], None), (y, None))
        return abs(float(y["q"]) - np.cos(2.0))

    errors = [final_error(dt) for dt in (0.1, 0.05, 0.025)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    np.testing.assert_allclose(orders, 4.0, atol=0.1)


def test_matches_independent_numpy_model_over_half_a_second(paper):
    """The JAX rollout equals a NumPy implementation (shared nothing) to round-off."""
    from numpy_reference import NumpyClosedLoop

    scenario = paper.replace(t_final=0.5, save_every=50)
    result = rr.simulate(scenario)
    states = NumpyClosedLoop(scenario.data).run(scenario.data, 500, 1e-3)[::50]
    for name in controller.STATE_FIELDS:
        ref = np.stack([s[name] for s in states])
        np.testing.assert_allclose(result.trajectory[name], ref, rtol=1e-11, atol=1e-12, err_msg=name)


@pytest.mark.parametrize(
    "overrides",
    [
        {
            "robots.model": "double_integrator",
            "robots.theta": [1.5],
            "robots.theta_hat0": [0.0],
            "gains.Gamma": [2.0],
            "region.shape": "ellipse",
            "region.axes": [2.0, 1.0],
            "options.rho_mode": "with_region",
            "graph.kind": "complete",
            "region.reference.kind": "static",
            "region.reference.offset": [0.5, 0.2],
        },
    ],
)
def test_matches_numpy_model_on_other_options(paper, overrides):
    from numpy_reference import NumpyClosedLoop

    data = rr.preset("paper").data
    data["region"] = {
        "shape": "ellipse",
        "axes": [2.0, 1.0],
        "offset": [0.1, 0.0],
        "reference": data["region"]["reference"],
    }
    scenario = rr.Scenario.from_dict(data).replace(
        t_final=0.2,
        save_every=20,
        **{k: v for k, v in overrides.items() if not k.startswith("region.shape") and k != "region.axes"},
    )
    result = rr.simulate(scenario)
    states = NumpyClosedLoop(scenario.data).run(scenario.data, 200, 1e-3)[::20]
    for name in controller.STATE_FIELDS:
        ref = np.stack([s[name] for s in states])
        np.testing.assert_allclose(result.trajectory[name], ref, rtol=1e-10, atol=1e-11, err_msg=name)


def test_scan_rollout_equals_python_loop_of_steps(paper_short):
    cfg, params = paper_short.config(), paper_short.params()
    carry, rows = jax.jit(lambda p: integrate.rollout(cfg, p))(params)
    step = jax.jit(integrate.make_attempt(cfg))
    loop = integrate.init_carry(cfg, params)
    for _ in range(cfg.num_steps):
        loop = step(params, loop)
    for name in controller.STATE_FIELDS:
        np.testing.assert_allclose(
            getattr(carry.state, name), getattr(loop.state, name), rtol=1e-13, atol=1e-14
        )
        np.testing.assert_allclose(rows[name][-1], getattr(loop.state, name), rtol=1e-13, atol=1e-14)
    assert int(carry.monitors.steps_done) == cfg.num_steps


@pytest.mark.parametrize("integrator", ["rk4", "tsit5"])
def test_segmented_simulate_equals_single_scan(paper_short, integrator, monkeypatch):
    """simulate's segments (short runs take one; here forced to many) change no saved row: an
    adaptive step passing a segment's end spills its saves into the next segment's rows."""
    from regionreach_jax import simulation

    monkeypatch.setattr(simulation, "_MIN_SEGMENT_STEPS", 1)
    monkeypatch.setattr(simulation, "_ADAPTIVE_ROW_BYTES", 1)
    adaptive = {"options.integrator": "tsit5", "options.rtol": 1e-7} if integrator == "tsit5" else {}
    scenario = paper_short.replace(**adaptive)
    cfg, params = scenario.config(), scenario.params()
    assert simulation.segment_blocks(cfg, row_bytes=1000) == 2  # 100 saves in 50 segments
    result = rr.simulate(scenario)
    _, rows = jax.jit(lambda p: integrate.rollout(cfg, p))(params)
    for name in ("t",) + controller.STATE_FIELDS:
        np.testing.assert_allclose(result.trajectory[name], rows[name], rtol=1e-13, atol=1e-14)


def test_a_short_simulate_is_one_segment(paper_short):
    from regionreach_jax import simulation

    cfg = paper_short.config()
    assert simulation.segment_blocks(cfg) == integrate.num_blocks(cfg) == 100
    long = paper_short.replace(t_final=300.0, save_every=10)  # 300,000 steps of dt
    assert simulation.segment_blocks(long.config()) == 600  # 50 segments of 6,000 steps
    # Adaptive: as many rows as fit the buffer's bytes (the calls end by attempts instead).
    adaptive = long.replace(**{"options.integrator": "tsit5"}).config()
    assert simulation.segment_blocks(adaptive, row_bytes=1024) == simulation._ADAPTIVE_ROW_BYTES // 1024
    assert simulation.segment_blocks(adaptive, row_bytes=10**9) == 600  # never below RK4's


@pytest.mark.parametrize("cap", [3, 10**6])
def test_adaptive_segments_ended_by_attempts_change_no_row(paper_short, cap, monkeypatch):
    """A segment that ends after ``attempt_cap`` attempts, between save times, leaves the
    run and its rows as one uncapped call has them (3 attempts: dozens of calls)."""
    from regionreach_jax import simulation

    scenario = paper_short.replace(**{"options.integrator": "tsit5", "options.rtol": 1e-7})
    monkeypatch.setattr(simulation, "_SEGMENT_ATTEMPTS", cap)
    result = rr.simulate(scenario)
    cfg, params = scenario.config(), scenario.params()
    carry, rows = jax.jit(lambda p: integrate.rollout(cfg, p))(params)
    for name in ("t",) + controller.STATE_FIELDS:
        np.testing.assert_array_equal(result.trajectory[name], rows[name])
    assert result.metrics["steps"] == int(carry.monitors.steps_done)


def test_reference_acceleration_is_time_derivative_of_reference_velocity(paper):
    """a_r (eq. 11) equals d v_r / dt along the flow (forward-mode derivative)."""
    scenario = paper.replace(t_final=0.3, save_every=100)
    result = rr.simulate(scenario)
    cfg, params = scenario.config(), scenario.params()
    field = controller.closed_loop(cfg)
    for row in range(1, len(result.trajectory["t"])):
        state = controller.State(
            **{k: jnp.asarray(result.trajectory[k][row]) for k in controller.STATE_FIELDS}
        )
        t = jnp.asarray(result.trajectory["t"][row])
        rate, aux = field(t, state, params)
        _, dv_r = jax.jvp(lambda tt, ss: field(tt, ss, params)[1].v_r, (t, state), (jnp.ones_like(t), rate))
        np.testing.assert_allclose(aux.a_r, dv_r, rtol=1e-9, atol=1e-9)


def _permuted(scenario, perm):
    data = scenario.data
    inv = np.argsort(perm)
    n = len(perm)
    edges = [[float(inv[i]), float(inv[(i + 1) % n]), 1.0] for i in range(n)]
    return (
        scenario.replace(
            **{
                "robots.x0": np.asarray(data["robots"]["x0"])[perm].tolist(),
                "robots.v0": np.asarray(data["robots"]["v0"])[perm].tolist(),
                "graph.kind": "edges",
                "graph.edges": edges,
                "graph.pinned": [int(inv[0])],
            }
        )
        if "edges" in scenario.data["graph"]
        else _with_edges(scenario, perm, edges, inv)
    )


def _with_edges(scenario, perm, edges, inv):
    data = scenario.data
    new = dict(data)
    new["graph"] = {"kind": "edges", "edges": edges, "pinned": [int(inv[0])], "pin_weight": 1.0}
    new["robots"] = dict(
        data["robots"],
        x0=np.asarray(data["robots"]["x0"])[perm].tolist(),
        v0=np.asarray(data["robots"]["v0"])[perm].tolist(),
    )
    return rr.Scenario.from_dict(new)


def test_relabelling_robots_permutes_the_result(paper_short):
    perm = np.array([3, 7, 0, 5, 1, 6, 2, 4])
    base = rr.simulate(paper_short)
    permuted = rr.simulate(_permuted(paper_short, perm))
    for name in controller.STATE_FIELDS:
        np.testing.assert_allclose(
            permuted.trajectory[name], base.trajectory[name][:, perm], rtol=1e-10, atol=1e-12
        )


@pytest.mark.parametrize("model, shift", [("two_link", [0.7, 0.0]), ("double_integrator", [0.7, -1.3])])
def test_translating_robots_estimates_and_region_translates_the_result(paper_short, model, shift):
    """Two-link dynamics depend on x_y (the joint angle), so only x-shifts are symmetries there."""
    over = (
        {}
        if model == "two_link"
        else {"robots.model": model, "robots.theta": [2.0], "robots.theta_hat0": [0.0], "gains.Gamma": [1.0]}
    )
    base_s = paper_short.replace(**over)
    data = base_s.data
    shifted_s = base_s.replace(
        **{
            "robots.x0": (np.asarray(data["robots"]["x0"]) + shift).tolist(),
            "estimator.z0": (np.asarray(data["estimator"]["z0"]) + shift).tolist(),
            "region.reference.offset": (np.asarray(data["region"]["reference"]["offset"]) + shift).tolist(),
        }
    )
    base, shifted = rr.simulate(base_s), rr.simulate(shifted_s)
    for name in controller.STATE_FIELDS:
        expected = base.trajectory[name] + (np.asarray(shift) if name in ("x", "z") else 0.0)
        np.testing.assert_allclose(shifted.trajectory[name], expected, rtol=1e-9, atol=1e-10, err_msg=name)


def test_no_retrace_when_gain_values_change(paper_short):
    cfg = paper_short.config()
    carry = integrate.init_carry(cfg, paper_short.params())
    integrate.run_segment(paper_short.params(), carry, cfg=cfg, blocks=2)
    before = integrate.TRACE_COUNTS["run_segment"]
    for over in (
        {"gains.eta": 3.0},
        {"gains.gamma": 2.0, "gains.K": [1.0, 5.0]},
        {"collision.R": 0.7, "gains.l": [0.4]},
    ):
        params = paper_short.replace(**over).params()
        jax.block_until_ready(integrate.run_segment(params, carry, cfg=cfg, blocks=2))
    assert integrate.TRACE_COUNTS["run_segment"] == before


def test_paper_preset_diverges_near_one_second_and_freezes(paper):
    result = rr.simulate(paper.replace(t_final=2.0))
    m = result.metrics
    assert m["diverged"] and not m["completed"] and not m["barrier_crossed"]
    assert in_escape_band(m["event_time"]), m["event_time"]
    assert m["event_robots"] and "alpha" in m["event_fields"]
    assert m["final_time"] == pytest.approx(m["event_time"] - 1e-3)
    for name in controller.STATE_FIELDS:  # frozen at the last good state: all finite
        assert np.all(np.isfinite(result.trajectory[name]))
    assert result.trajectory["t"][-1] == pytest.approx(m["final_time"])
    assert "diverged at t = 1.0" in result.event
    with pytest.raises(RuntimeError, match="diverged"):
        result.raise_if_failed()


def test_divergence_threshold_flag(paper_short):
    result = rr.simulate(paper_short.replace(**{"options.divergence_threshold": 2.0005}))
    m = result.metrics
    assert m["diverged"] and m["event_time"] is not None and m["event_time"] < SHORT
    assert set(m["event_fields"]) <= set(controller.STATE_FIELDS) and m["event_fields"]


def test_barrier_crossing_flag():
    """Two robots driven at each other so fast that one RK4 step jumps inside r.

    (Slower approaches make the barrier force, and with it the state, blow up first: that is
    reported as a divergence, see test_divergence_threshold_flag.)"""
    scenario = closing_pair(275.0, 0.5, save_every=1)
    m = rr.simulate(scenario).metrics
    assert m["barrier_crossed"] and not m["diverged"] and not m["completed"]
    assert m["event_robots"] == [0, 1]
    assert m["min_distance"] <= 0.1
    # Located inside the first step: after the straight-line time (0.6 - 0.1) / 550 (the
    # barrier force only brakes), before the step's end.
    assert 0.5 / 550 < m["event_time"] < 1e-3
    assert m["final_time"] == 0.0  # frozen at the last good state


def test_completed_run_metrics_static_region():
    """Robots already inside a static region: time_all_inside = 0 and the run completes."""
    scenario = rr.Scenario.from_dict(
        {
            "t_final": 0.1,
            "save_every": 10,
            "robots": {"x0": [[-0.3, 0.0], [0.3, 0.0], [0.0, 0.4]], "v0": [[0.0, 0.0]] * 3},
            "region": {"radius": 2.0, "reference": {"kind": "static"}},
        }
    )
    m = rr.simulate(scenario).metrics
    assert m["completed"] and m["status"] == "completed"
    assert m["time_all_inside"] == 0.0 and m["fraction_inside_final"] == 1.0
    assert m["event_time"] is None and m["final_time"] == pytest.approx(0.1)


def test_a_float32_run_follows_the_float64_run(paper_short):
    """float32 on request: the whole state is float32, the run completes, and it stays within
    float32's round-off grown over 100 steps of the float64 run (measured: at most 1.2e-6 of
    each field's scale, in alpha; the bound leaves a factor 8)."""
    r64 = rr.simulate(paper_short)
    r32 = rr.simulate(paper_short, dtype=jnp.float32)
    assert r32.metrics["completed"] and r32.metrics["final_time"] == pytest.approx(SHORT)
    for name in controller.STATE_FIELDS:
        assert r32.trajectory[name].dtype == np.float32, name
        scale = np.max(np.abs(r64.trajectory[name])) + 1e-30
        gap = np.max(np.abs(r32.trajectory[name] - r64.trajectory[name])) / scale
        assert gap < 1e-5, (name, gap)


@pytest.mark.parametrize("integrator", ["rk4", "tsit5"])
def test_the_saved_controls_are_the_vector_fields_at_the_saved_states(paper_short, integrator):
    """``tau`` carried in the rows (no recompute for the figures) equals the control that the
    vector field gives at each saved state, recomputed afterwards in one batched pass (an
    adaptive run's rows get theirs after its loop, from the interpolated states)."""
    import dataclasses

    from regionreach_jax.simulation import control_inputs

    scenario = paper_short.replace(**{"options.integrator": integrator})
    result = rr.simulate(scenario)
    without = dataclasses.replace(
        result, trajectory={k: v for k, v in result.trajectory.items() if k != "tau"}
    )
    assert result.trajectory["tau"].shape == result.trajectory["x"].shape
    np.testing.assert_allclose(control_inputs(without), result.trajectory["tau"], rtol=1e-12, atol=1e-12)
    assert np.max(np.abs(result.trajectory["tau"])) > 1.0  # a real signal, not zeros
    # Both of the above may come from integrate.controls_along: a few rows, one state at a time.
    traj, params = result.trajectory, scenario.params(jnp.float64)
    field = jax.jit(lambda t, state: controller.closed_loop(result.config)(t, state, params)[1].tau)
    for k in (0, len(traj["t"]) // 2, len(traj["t"]) - 1):
        state = controller.State(**{name: jnp.asarray(traj[name][k]) for name in controller.STATE_FIELDS})
        np.testing.assert_allclose(field(traj["t"][k], state), traj["tau"][k], rtol=1e-12, atol=1e-12)


def test_rk4_stages_written_out_equal_the_stage_loop_to_round_off(paper):
    """``options.rk4_stages = "unrolled"`` (the four stages written out) and the default loop
    over them are the same method: equal to round-off (fusions round differently)."""
    scenario = paper.replace(t_final=0.2)
    loop = rr.simulate(scenario)
    unrolled = rr.simulate(scenario.replace(**{"options.rk4_stages": "unrolled"}))
    assert unrolled.metrics["status"] == loop.metrics["status"] == "completed"
    for name in controller.STATE_FIELDS:
        np.testing.assert_allclose(unrolled.trajectory[name], loop.trajectory[name], rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="options.rk4_stages: 'unroll' is not one of"):
        scenario.replace(**{"options.rk4_stages": "unroll"})
