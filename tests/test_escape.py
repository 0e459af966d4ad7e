"""Finite-time escapes recognised early (``options.escape_windows``): the doubling-window test
on synthetic step sequences with known horizons, and on the literal model, whose escapes crawl
toward ``dt_min`` for hundreds of thousands of steps without it."""

import functools

import jax
import jax.numpy as jnp
import pytest
from conftest import ROOT, STIFF
from hypothesis import given, settings
from hypothesis import strategies as st

import regionreach_jax as rr
from regionreach_jax import integrate

STEPS = 1 << 16  # accepted steps fed to the watch


@functools.partial(jax.jit, static_argnames=("kind", "windows"))
def _watch(a, b, t_final, *, kind: str, windows: int = 2):
    """Feed the watch ``STEPS`` accepted steps of a known step-size law; return
    ``(step count at the stop or -1, time there, projection)``."""

    def step_size(t, n):
        if kind == "escape":  # h = a (b - t)^p for p = 1 + a's companion: finite horizon b
            return 0.05 * (b - t) ** a
        if kind == "constant":  # stiff but healthy: a fixed, jittered step
            return b * (1.0 + 0.5 * jnp.sin(n * 1.7))
        return b * jnp.exp(-t / a)  # shrinking, but an infinite horizon: t = a log(1 + n b / a)

    def body(carry, n):
        watch, t, stop, t_stop = carry
        t_new = t + step_size(t, n)
        watch, escaping = integrate.watch_escape(watch, n + 1, t_new, stop < 0, windows, t_final)
        first = escaping & (stop < 0)
        return (watch, t_new, jnp.where(first, n + 1, stop), jnp.where(first, t_new, t_stop)), None

    nan = jnp.array(jnp.nan)
    watch = integrate.EscapeWatch(jnp.array(0.0), nan, jnp.array(0), nan)
    carry = (watch, jnp.array(0.0), jnp.array(-1), nan)
    (watch, _, stop, t_stop), _ = jax.lax.scan(body, carry, jnp.arange(STEPS))
    return stop, t_stop, watch.projected


@settings(max_examples=12, deadline=None)
@given(p=st.floats(1.0, 2.6), horizon=st.floats(0.5, 5.0))
def test_an_escape_is_recognised_before_its_horizon_and_projected_toward_it(p, horizon):
    stop, t_stop, projected = map(float, _watch(p, horizon, 100.0, kind="escape"))
    assert stop > 0, "a finite horizon went unrecognised"
    assert t_stop <= horizon
    # The projection lands closer to the horizon than the time reached does (p = 1 collapses
    # geometrically: by the first counted window both are at the horizon to round-off).
    assert abs(projected - horizon) <= max(horizon - t_stop, 1e-12 * horizon)


@settings(max_examples=8, deadline=None)
@given(scale=st.floats(1e-4, 1e-2), horizon=st.floats(0.1, 10.0))
def test_runs_with_an_infinite_horizon_are_never_stopped(scale, horizon):
    for kind, a in (("constant", 1.0), ("log", horizon)):
        stop, _, _ = _watch(a, scale, 1e9, kind=kind)
        assert int(stop) == -1, kind


def test_an_escape_past_t_final_is_left_to_reach_t_final():
    stop, _, _ = _watch(2.0, 3.0, 2.0, kind="escape")
    assert int(stop) == -1
    stop, _, _ = _watch(2.0, 3.0, 2.0, kind="escape", windows=3)
    assert int(stop) == -1


@pytest.mark.parametrize("step, stops", [(1e-7, True), (1e-3, False), (2e-5, False)])
def test_a_crawl_too_slow_for_the_budget_stops_as_max_steps(step, stops):
    """Constant steps of ``step`` toward t_final = 10 with 500,000 attempts: 1e-7 would need
    1e8 steps (200x the budget) and stops after its second counted window; 2e-5 needs
    500,000, inside the margin; 1e-3 needs 10,000."""
    budget, t_final, windows = 500_000, 10.0, 2

    def body(carry, n):
        watch, t, stop = carry
        t_new = t + step
        watch, _ = integrate.watch_escape(watch, n + 1, t_new, jnp.array(True), windows, t_final)
        watch, hopeless = integrate.out_of_pace(
            watch, n + 1, t_new, jnp.array(True), budget - (n + 1), windows, t_final
        )
        return (watch, t_new, jnp.where(hopeless & (stop < 0), n + 1, stop)), None

    nan = jnp.array(jnp.nan)
    watch = integrate.EscapeWatch(jnp.array(0.0), nan, jnp.array(0), nan, jnp.array(0))
    (_, _, stop), _ = jax.lax.scan(body, (watch, jnp.array(0.0), jnp.array(-1)), jnp.arange(4096))
    assert int(stop) == (1024 if stops else -1)


def test_more_windows_wait_longer():
    two, _, _ = _watch(2.0, 1.0, 100.0, kind="escape", windows=2)
    three, _, _ = _watch(2.0, 1.0, 100.0, kind="escape", windows=3)
    assert 0 < int(two) < int(three)


ESCAPING = {  # a literal-model member of the η × γ map whose steps shrink like (t* - t)^2.4
    "gains.eta": 0.1,
    "gains.gamma": 1.0,
    "options.integrator": "tsit5",
    "options.rtol": 1e-8,
    "options.atol": 1e-10,
    "options.dt_min": 1e-10,
}


@pytest.mark.slow
def test_the_literal_models_slow_escape_stops_early_near_the_time_it_approaches(paper):
    """Without the watch this run takes 184,140 steps to reach dt_min at t = 0.96569 s
    (measured); with two windows it stops after 2,048 near that time."""
    result = rr.simulate(paper.replace(t_final=2.0, **ESCAPING, **{"options.escape_windows": 2}))
    m = result.metrics
    assert m["status"] == "stalled" and m["steps"] <= 4096
    assert m["event_step_size"] > 1e-8  # stopped long before dt_min
    assert m["event_time"] < m["escape_time"] < m["event_time"] + 0.01
    assert "shrinking toward a finite time" in result.event
    assert abs(m["escape_time"] - 0.96569) < abs(m["event_time"] - 0.96569)


def test_escape_windows_must_be_a_non_negative_integer(paper):
    for bad in (-1, 1.5):
        with pytest.raises(ValueError, match="options.escape_windows"):
            paper.replace(**{"options.escape_windows": bad})
    assert paper.replace(**{"options.escape_windows": 3}).config().control.escape_windows == 0  # RK4
    adaptive = paper.replace(**ESCAPING, **{"options.escape_windows": 3})
    assert adaptive.config().control.escape_windows == 3
    assert rr.simulate(paper.replace(t_final=0.01)).metrics["escape_time"] is None  # no stall
    with pytest.raises(ValueError, match="options.force_dt_min: expected true or false"):
        paper.replace(**{"options.force_dt_min": 1})


def test_a_stopped_rk4_run_rechecked_by_simulate_says_both_verdicts(paper_short):
    stiff = rr.preset("paper-stabilized").replace(t_final=0.3, **STIFF)
    result = rr.simulate(stiff, recheck=True)
    m = result.metrics
    assert m["rechecked"] and m["rk4_status"] == "diverged" and m["rk4_event_time"] < 0.05
    assert m["status"] == m["recheck_status"] == "completed" and m["completed"]
    assert result.config.integrator == "tsit5" and result.trajectory["t"][-1] == pytest.approx(0.3)
    assert m["stiffness_hint"] > 2.8
    assert m["verdict"].startswith("RK4 diverged at 0.00")
    assert (
        "tsit5 completes: the stop is the step size's" in m["verdict"] and "stability limit" in m["verdict"]
    )
    assert any(line.startswith("recheck: RK4 diverged") for line in rr.simulation.summary_lines(result))
    # A run that completes is not rerun, and the default is no recheck.
    calm = rr.simulate(paper_short, recheck=True).metrics
    assert calm["completed"] and "rechecked" not in calm
    assert "rechecked" not in rr.simulate(stiff).metrics
    with pytest.raises(ValueError, match="recheck.integrator"):
        rr.simulate(stiff, recheck={"integrator": "rk4"})


@pytest.mark.slow
def test_the_paper_escape_stays_an_escape_under_the_recheck(paper):
    result = rr.simulate(paper.replace(t_final=1.3), recheck=True)
    m = result.metrics
    assert m["status"] == m["rk4_status"] == "diverged" and result.config.integrator == "rk4"
    # Forced through dt_min step after step, the escape stalls (measured: 1.1651 s).
    assert m["recheck_status"] in ("diverged", "stalled") and 1.1 <= m["recheck_event_time"] <= 1.25
    assert "tsit5 also stops (" in m["verdict"] and "the stop is the controller's" in m["verdict"]
    assert m["stiffness_hint"] is None and "dt·ρ(J)" not in m["verdict"]  # nothing to explain


def test_forced_steps_pass_a_jump_of_the_torque():
    """A healthy stabilised member (no. 267 of ``sweeps/stabilized_random.toml``) whose torque
    jumps (at t = 8.1127 s robot 6's, by about 108: the vector field evaluated on either side,
    measured; a first point near t = 3.6242 s stops the steps too). With dt_min = 1e-8, tsit5's
    step halves toward the point at 3.62 s until it falls below dt_min and the run stalls;
    forced through at dt_min, the run completes. (At the recheck's dt_min = 1e-10 whether a
    step at the floor passes its error test is round-off: measured, it did with the stages
    as a loop and did not with them unrolled. At 1e-8 both take 3 forced steps.)"""
    from regionreach_jax import sweeps as sw

    spec = sw.load_sweep(ROOT / "sweeps" / "stabilized_random.toml")
    options = dict(sw.RECHECK_DEFAULTS, dt_min=1e-8)
    member = sw.member_scenario(spec, 267).replace(**{f"options.{k}": v for k, v in options.items()})
    forced = rr.simulate(member).metrics
    assert forced["completed"] and 1 <= forced["forced_steps"] < 8
    stalled = rr.simulate(member.replace(**{"options.force_dt_min": False})).metrics
    assert stalled["status"] == "stalled" and 3.62 < stalled["event_time"] < 3.63
    assert stalled["forced_steps"] == 0 and stalled["event_step_size"] < 1e-8


def test_regionreach_simulate_rechecks_by_default_and_writes_both_verdicts(tmp_path):
    import json

    from regionreach_jax import cli

    path = tmp_path / "stiff.toml"
    rr.preset("paper-stabilized").replace(t_final=0.3, **STIFF).save(path)
    assert cli.main(["simulate", str(path), "--out", str(tmp_path / "re"), "--quiet"]) == 0
    m = json.loads((tmp_path / "re" / "metrics.json").read_text())
    assert m["status"] == "completed" and m["rk4_status"] == "diverged" and m["rechecked"]
    assert "recheck: RK4 diverged" in (tmp_path / "re" / "summary.txt").read_text()
    assert cli.main(["simulate", str(path), "--out", str(tmp_path / "no"), "--quiet", "--no-recheck"]) == 0
    m = json.loads((tmp_path / "no" / "metrics.json").read_text())
    assert m["status"] == "diverged" and "rechecked" not in m
