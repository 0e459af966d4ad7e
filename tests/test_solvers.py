"""Adaptive integration: the pairs' order, the PI controller against an independent adaptive
reference, saves on the save grid, per-member steps in ensembles, the stopping statuses,
barrier location inside a step, the stiffness hint, and bad solver options."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import closing_pair
from hypothesis import given, settings
from hypothesis import strategies as st

import regionreach_jax as rr
from regionreach_jax import controller, ensemble, integrate, solvers
from regionreach_jax import sweeps as sw

ADAPTIVE = {"options.integrator": "tsit5", "options.rtol": 1e-8}


def _pendulum(t, y, args):
    """A forced pendulum: nonlinear, so no error constant vanishes by symmetry."""
    return {"q": y["p"], "p": -jnp.sin(y["q"]) + 0.1 * jnp.cos(t)}, None


@pytest.mark.parametrize("tableau", [solvers.TSIT5, solvers.DOPRI5], ids=lambda t: t.name)
def test_pairs_are_fifth_order_with_a_fifth_order_local_error_estimate(tableau):
    """Fixed steps h: global error ~ h^5 against scipy's DOP853 at 1e-14; the estimate of one
    step's error ~ h^5 (Tsitouras' small error constants approach the asymptote from above)."""
    from scipy.integrate import solve_ivp

    exact = solve_ivp(
        lambda t, y: [y[1], -np.sin(y[0]) + 0.1 * np.cos(t)],
        (0, 2),
        [1.0, 0.0],
        "DOP853",
        rtol=1e-13,
        atol=1e-14,
    ).y[:, -1]
    step = solvers.embedded_step(tableau, _pendulum)
    y0 = {"q": jnp.array(1.0), "p": jnp.array(0.0)}
    sizes = (0.2, 0.1, 0.05, 0.025)

    def run(h):
        def body(k, y):
            k1, _ = _pendulum(k * h, y, None)
            return step(k * h, y, jnp.asarray(h), None, k1)[0]

        y = jax.lax.fori_loop(0, int(round(2.0 / h)), body, y0)
        return np.hypot(float(y["q"]) - exact[0], float(y["p"]) - exact[1])

    def estimate(h):
        k1, _ = _pendulum(0.0, y0, None)
        error = step(0.0, y0, jnp.asarray(h), None, k1)[1]
        return np.hypot(float(error["q"]), float(error["p"]))

    errors = np.array([run(h) for h in sizes])
    orders = np.log2(errors[:-1] / errors[1:])
    assert np.all((orders > 4.8) & (orders < 5.8)) and abs(orders[-1] - 5.0) < 0.25, orders
    estimates = np.array([estimate(h) for h in sizes])
    np.testing.assert_allclose(np.log2(estimates[:-1] / estimates[1:]), 5.0, atol=0.1)


def test_pi_controller_rejects_and_shrinks_grows_on_small_errors():
    control = solvers.StepControl()
    h = jnp.asarray(0.01)
    shrunk, prev = solvers.next_step_size(
        control, 5, h, jnp.asarray(4.0), jnp.asarray(1e-4), jnp.asarray(False)
    )
    assert 0.2 * 0.01 <= float(shrunk) < 0.01 and float(prev) == 1e-4  # memory kept on reject
    grown, prev = solvers.next_step_size(
        control, 5, h, jnp.asarray(1e-6), jnp.asarray(0.5), jnp.asarray(True)
    )
    assert 0.01 < float(grown) <= 0.1 and float(prev) == 1e-4
    nan_step, _ = solvers.next_step_size(
        control, 5, h, jnp.asarray(jnp.inf), jnp.asarray(0.5), jnp.asarray(False)
    )
    assert float(nan_step) == pytest.approx(0.2 * 0.01)


def test_error_ratio_is_the_max_norm_per_member():
    control = solvers.StepControl(rtol=1e-3, atol=1e-6)
    y = {"a": jnp.ones((4, 2)), "b": jnp.zeros((4, 2))}
    err = {"a": jnp.zeros((4, 2)).at[1, 0].set(2e-3), "b": jnp.zeros((4, 2)).at[3, 1].set(1e-6)}
    ratio = solvers.error_ratio(err, y, y, control, num_batch=1)  # the last axis is the member's
    np.testing.assert_allclose(ratio, [2e-3 / (1e-6 + 1e-3), 1e-6 / 1e-6])
    bad = {"a": err["a"].at[0, 1].set(jnp.nan), "b": err["b"]}
    assert float(solvers.error_ratio(bad, y, y, control, num_batch=1)[1]) == np.inf


def test_adaptive_run_matches_an_independent_adaptive_reference(paper):
    """tsit5 at rtol = atol = 1e-12 vs scipy's DOP853 at 1e-13 on the NumPy model (shared
    nothing). The global error is about 1000 times the local tolerance here (measured:
    1.3e-9 relative in v at 1e-12, 1.3e-7 at 1e-10: it shrinks in proportion). Errors are
    compared with each field's scale, not entry by entry: the error test bounds every entry
    by atol + rtol |y|, so a near-zero entry carries an error the size of its larger
    neighbours' (an x entry of 0.034 was 1.7e-9 off with jax 0.6.1 and scipy 1.12)."""
    from numpy_reference import NumpyClosedLoop
    from scipy.integrate import solve_ivp

    tight = {"options.integrator": "tsit5", "options.rtol": 1e-12, "options.atol": 1e-12}
    scenario = paper.replace(t_final=0.5, save_every=100, **tight)
    result = rr.simulate(scenario)
    model = NumpyClosedLoop(scenario.data)
    y0 = model.initial_state(scenario.data)
    names = list(y0)
    shapes = [y0[k].shape for k in names]
    sizes = np.cumsum([0] + [y0[k].size for k in names])

    def unflat(flat):
        return {k: flat[a:b].reshape(s) for k, a, b, s in zip(names, sizes[:-1], sizes[1:], shapes)}

    def rate(t, flat):
        r = model.rate(t, unflat(flat))
        return np.concatenate([r[k].ravel() for k in names])

    flat0 = np.concatenate([y0[k].ravel() for k in names])
    ref = solve_ivp(rate, (0.0, 0.5), flat0, method="DOP853", rtol=1e-13, atol=1e-13, t_eval=[0.1, 0.5])
    assert result.metrics["completed"] and result.metrics["rejected_steps"] >= 0
    for row, t in ((1, 0.1), (5, 0.5)):
        assert result.trajectory["t"][row] == t
        expected = unflat(ref.y[:, [0.1, 0.5].index(t)])
        for name in controller.STATE_FIELDS:
            scale = max(1.0, np.max(np.abs(expected[name])))
            gap = np.max(np.abs(result.trajectory[name][row] - expected[name])) / scale
            assert gap < 1e-8, (name, t, gap)


@pytest.fixture(scope="module")
def paper_adaptive(paper):
    """The literal model under tsit5 (rtol 1e-8) for 2 s: it stalls in its finite-time escape."""
    return rr.simulate(paper.replace(t_final=2.0, **ADAPTIVE))


def test_literal_model_stalls_near_its_finite_time_escape(paper_adaptive):
    m = paper_adaptive.metrics
    assert m["status"] == "stalled" and m["stalled"] and not m["completed"] and not m["diverged"]
    assert 1.10 <= m["event_time"] <= 1.25  # DOP853 at rtol 1e-10 stalls at 1.166 s
    assert m["event_step_size"] < 1e-10 and m["event_robots"]
    assert m["final_time"] == pytest.approx(m["event_time"])
    assert "stalled at t = 1.1" in paper_adaptive.event
    for name in controller.STATE_FIELDS:  # frozen at the last accepted state: all finite
        assert np.all(np.isfinite(paper_adaptive.trajectory[name]))


def test_adaptive_saves_land_on_the_save_grid(paper_adaptive):
    t = paper_adaptive.trajectory["t"]
    grid = np.arange(len(t)) * 10 * 1e-3  # save_every * dt, the same floats the core forms
    np.testing.assert_array_equal(t[: len(t) - 1], grid[: len(t) - 1])
    assert t[-1] == pytest.approx(paper_adaptive.metrics["final_time"])  # the frozen last state
    assert paper_adaptive.metrics["steps"] > len(t)  # the steps are the controller's, not the grid's


def test_max_steps_stops_and_says_where(paper_short):
    result = rr.simulate(paper_short.replace(**ADAPTIVE, **{"options.max_steps": 7}))
    m = result.metrics
    assert m["status"] == "max_steps" and not m["completed"]
    assert m["steps"] + m["rejected_steps"] == 7 and 0 < m["final_time"] < 0.1
    assert m["event_time"] == pytest.approx(m["final_time"])
    assert "max_steps = 7" in result.event and f"t = {m['final_time']:.4f} s" in result.event


def test_ensemble_member_equals_its_single_run():
    """Per-member steps: each member of a member-minor ensemble takes the steps of its own
    single run, whatever its block-mates do (member 1 is stiff: large K and Gamma).

    Equal to round-off, not bitwise: XLA vectorises the member axis, and lane placement can
    change the last bit; an accept/reject decision at an error ratio within round-off of 1
    can then flip (measured: 631 vs 640 steps for member 2 on one device, final metrics
    5e-11 apart at rtol 1e-8). So step counts agree to 2 %, results to the tolerance.
    (On the literal model near its escape such differences grow until the escape time
    moves, as they do between float32 and float64: not compared here.)
    """
    base = rr.preset("paper-stabilized").replace(t_final=1.0, **ADAPTIVE)
    members = [
        base,
        base.replace(**{"gains.K": [42.3, 52.7], "gains.Gamma": [24.0, 0.17, 4.1, 1.8]}),
        base.replace(**{"gains.K": [3.0, 3.0], "modifications.estimator_kappa": 20.0}),
    ]
    params = ensemble.stack_members([m.params() for m in members])
    batched = ensemble.run_members(base.config(), params, block_size=2)  # padded to 2 x 2
    rows = ensemble.metric_rows(batched, None)
    for member, row in zip(members, rows):
        single = rr.simulate(member).metrics
        assert row["status"] == single["status"] == "completed"
        assert row["steps"] == pytest.approx(single["steps"], rel=0.02)
        for key in ("min_distance", "final_max_velocity_error", "final_max_violation", "max_abs_tau"):
            assert row[key] == pytest.approx(single[key], rel=1e-8, abs=1e-12), key
    assert rows[1]["steps"] < 0.95 * min(rows[0]["steps"], rows[2]["steps"])  # each took its own steps


def test_barrier_time_is_located_inside_the_step():
    """Two force-free robots (beyond R until the step) closing at 2 v: the crossing of d = r
    on the step's Hermite interpolant is exact for straight lines."""
    scenario = closing_pair(100.0, 0.01)
    cfg, params = scenario.config(), scenario.params()
    old = controller.initial_state(params)
    h = jnp.asarray(0.004)
    new = controller.State(**{**old.__dict__, "x": old.x + h * old.v})
    fraction = integrate._locate_crossing(cfg, params, None, old, new, h, jnp.asarray(True))
    assert float(fraction * h) == pytest.approx((0.6 - 0.1) / 200, rel=1e-8)


def test_stiffness_hint_estimates_the_jacobians_spectral_radius(paper_short):
    cfg, params = paper_short.config(), paper_short.params()
    carry = integrate.init_carry(cfg, params)
    hint = float(integrate.stiffness_hint(cfg, params, carry, iterations=60))
    flat, unravel = jax.flatten_util.ravel_pytree(carry.state)
    field = controller.closed_loop(cfg)
    jac = jax.jacfwd(lambda f: jax.flatten_util.ravel_pytree(field(0.0, unravel(f), params)[0])[0])(flat)
    radius = np.max(np.abs(np.linalg.eigvals(np.asarray(jac))))
    assert hint == pytest.approx(cfg.dt * radius, rel=0.2)


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"options.integrator": "rk5"}, "options.integrator"),
        ({"options.rtol": 0.0}, "options.rtol"),
        ({"options.atol": -1e-9}, "options.atol"),
        ({"options.dt_min": 0.1, "options.dt_max": 0.01}, "options.dt_min"),
        ({"options.max_steps": 0}, "options.max_steps"),
        ({"options.integrator": "tsit5", "options.interactions": "neighbor-list"}, "options.integrator"),
    ],
)
def test_bad_solver_options_name_the_key(paper, overrides, match):
    with pytest.raises(ValueError, match=match):
        paper.replace(**overrides)


class _Stop(Exception):
    pass


def _stop(*args, **kwargs):
    raise _Stop


def test_an_adaptive_tolerance_near_the_dtypes_round_off_is_warned_about(paper, monkeypatch):
    """An rtol within 1000 ulps of the state's dtype is warned about (float32 at rtol 1e-6 took
    33x the attempts of float64 on paper-stabilized), before anything runs; float64 at the
    same tolerances and fixed-step runs are not. The runs themselves are stopped at their
    start here (no compile): only the warning is under test."""
    sim = rr.simulation
    assert "options.rtol = 1e-06" in sim.roundoff_warning(1e-6, jnp.float32)
    assert sim.roundoff_warning(1e-4, jnp.float32) is not None  # 840 ulps
    assert sim.roundoff_warning(2e-4, jnp.float32) is None
    assert sim.roundoff_warning(1e-8, jnp.float64) is None
    assert sim.roundoff_warning(1e-13, jnp.float64) is not None
    monkeypatch.setattr(sim.integrate, "start", _stop)
    with pytest.warns(RuntimeWarning, match=r"options\.rtol = 1e-06 is within 1000 ulps of float32"):
        with pytest.raises(_Stop):
            tight = paper.replace(**{"options.integrator": "tsit5", "options.rtol": 1e-6})
            rr.simulate(tight, dtype=jnp.float32)
    with pytest.warns(RuntimeWarning, match=r"recheck\.rtol = 1e-08 is within 1000 ulps of float32"):
        with pytest.raises(_Stop):
            rr.simulate(paper, dtype=jnp.float32, recheck=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for scenario, dtype in ((paper, jnp.float32), (paper.replace(**ADAPTIVE), jnp.float64)):
            with pytest.raises(_Stop):
                rr.simulate(scenario, dtype=dtype)
    # A sweep: its base, and a recheck asked for in float32 (rtol 1e-8).
    monkeypatch.setattr(sw, "run_chunk_rows", lambda *args: [])
    asked = sw.parse_sweep({"base": "paper", "recheck": True, "axes": {"gains.eta": {"values": [1.0]}}})
    with pytest.warns(RuntimeWarning, match=r"recheck\.rtol = 1e-08 is within 1000 ulps of float32"):
        sw.sweep(asked, dtype=jnp.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sw.sweep(asked, dtype=jnp.float64)
    # The tuner, over an adaptive base.
    monkeypatch.setattr(rr.population, "tune_population", _stop)
    adaptive = {"options.integrator": "tsit5", "options.rtol": 1e-6, "t_final": 0.1}
    tune = rr.tuning.parse_tune({"base": "paper", "overrides": adaptive, "parameters": {"gains.eta": {}}})
    with pytest.warns(RuntimeWarning, match=r"options\.rtol = 1e-06 is within 1000 ulps of float32"):
        with pytest.raises(_Stop):
            rr.population.tune(tune, dtype=jnp.float32)


def test_sweeps_recheck_by_default_where_the_recheck_can_run():
    """No ``recheck`` key: RK4 stops are rechecked with the default options, except over an
    adaptive or neighbour-list base (as ``simulate`` does) and in float32, where only a
    recheck the file asked for stays."""
    axes = {"gains.eta": {"values": [1.0, 2.0]}}
    default = sw.parse_sweep({"base": "paper", "axes": axes})
    assert default.recheck == sw.RECHECK_DEFAULTS and default.recheck_by_default
    assert default.for_dtype(jnp.float64) is default
    assert default.for_dtype(jnp.float32).recheck is None
    asked = sw.parse_sweep({"base": "paper", "recheck": True, "axes": axes})
    assert asked.recheck == default.recheck and not asked.recheck_by_default
    assert asked.for_dtype(jnp.float32).recheck == asked.recheck
    assert sw.parse_sweep({"base": "paper", "recheck": False, "axes": axes}).recheck is None
    assert sw.with_recheck(default, False).recheck is None
    for overrides in ({"options.integrator": "tsit5"}, {"options.interactions": "neighbor-list"}):
        assert sw.parse_sweep({"base": "paper", "overrides": overrides, "axes": axes}).recheck is None


def test_recheck_on_an_adaptive_base_is_refused():
    with pytest.raises(ValueError, match="recheck"):
        sw.parse_sweep(
            {
                "base": "paper",
                "overrides": {"options.integrator": "tsit5"},
                "recheck": True,
                "axes": {"gains.eta": {"values": [1.0, 2.0]}},
            }
        )
    with pytest.raises(ValueError, match="recheck.rtl"):
        sw.parse_sweep({"base": "paper", "recheck": {"rtl": 1e-6}, "axes": {"gains.eta": {"values": [1.0]}}})
    with pytest.raises(ValueError, match="recheck.integrator"):
        sw.parse_sweep(
            {"base": "paper", "recheck": {"integrator": "rk4"}, "axes": {"gains.eta": {"values": [1.0]}}}
        )


@settings(max_examples=25, deadline=None)
@given(
    shapes=st.lists(st.lists(st.integers(1, 3), max_size=2), min_size=1, max_size=4),
    batch=st.lists(st.integers(1, 3), max_size=2),
)
def test_packing_round_trips_any_pytree_with_trailing_member_axes(shapes, batch):
    """``_packing``: one ``[D, *B]`` array and back, exactly, with or without a stage axis."""
    batch = tuple(batch)
    rng = np.random.default_rng(0)
    tree = {f"leaf{i}": jnp.asarray(rng.normal(size=tuple(s) + batch)) for i, s in enumerate(shapes)}
    pack, unpack = solvers._packing(tree, batch)
    flat = pack(tree)
    assert flat.shape == (sum(int(np.prod(s)) for s in shapes),) + batch
    jax.tree.map(np.testing.assert_array_equal, unpack(flat), tree)
    stacked = jax.tree.map(lambda leaf: jnp.stack([leaf, 2 * leaf]), tree)
    jax.tree.map(np.testing.assert_array_equal, unpack(pack(stacked, (2,)), (2,)), stacked)
    mixed = dict(tree, other=jnp.zeros(batch, jnp.float32))
    assert solvers._packing(mixed, batch) is None  # two dtypes: the per-leaf path


def test_packed_stages_equal_the_per_leaf_stages(monkeypatch):
    """The pairs' stages held as one packed array give the per-leaf path's step, error and
    stages bit for bit: the same arithmetic on the same numbers (two leaves, 3 members)."""
    step = solvers.embedded_step(solvers.TSIT5, _pendulum)
    y0 = {"q": jnp.array([1.0, 0.5, -2.0]), "p": jnp.array([0.0, 0.3, 1.1])}
    h = jnp.array([0.1, 0.05, 0.2])
    k1, _ = _pendulum(0.0, y0, None)
    packed = jax.jit(lambda y: step(0.0, y, h, None, k1))(y0)
    monkeypatch.setattr(solvers, "_packing", lambda tree, batch: None)
    per_leaf = jax.jit(lambda y: step(0.0, y, h, None, k1))(y0)
    jax.tree.map(np.testing.assert_array_equal, packed, per_leaf)
