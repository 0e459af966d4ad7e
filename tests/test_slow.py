"""Full-length checks (``make test-slow``): the paper preset over its whole 30 s horizon."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import in_escape_band

import regionreach_jax as rr
from regionreach_jax import cli


@pytest.mark.slow
def test_paper_preset_full_run_reports_the_escape(tmp_path):
    out = tmp_path / "paper"
    assert cli.main(["simulate", "--preset", "paper", "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] and in_escape_band(m["event_time"]), m["event_time"]
    assert m["event_values"]["alpha"] > 1e20  # alpha runs away within the event step
    assert m["min_distance"] > 0.1  # the barrier held until the escape


@pytest.mark.slow
def test_float32_escapes_within_the_float64_spread_of_round_off_sized_perturbations():
    """The escape is the model's, and float32 changes it no more than round-off does.

    Near the escape the run is sensitive. The start's positions are 1 and 2 m, where float32's
    spacing is 1.2e-7 and 2.4e-7: of 32 float64 runs started from x0 moved by 3e-7 (one or
    two float32 ulps), 31 escape in 0.95-1.1 s and one at 1.5 s, 84 % of them within 5 % of
    the median (measured; at 1e-7 with 64 runs: 0.966-1.95 s, 89 %). Float32's escape time
    must lie in that spread (measured 0.964 s with the stages as a loop, 1.028 s unrolled: a
    change of round-off moves it within the spread), and most runs must escape close together.
    """
    from regionreach_jax import sweeps as sw

    base = {"base": "paper", "overrides": {"t_final": 2.5}, "recheck": False}  # RK4's own escapes
    m32 = rr.simulate(rr.preset("paper").replace(t_final=2.5), dtype=jnp.float32).metrics
    spec = sw.parse_sweep(
        {**base, "initial_conditions": {"perturbations": 32, "x_scale": 3e-7, "v_scale": 0.0}}
    )
    rows = sw.sweep(spec, chunk_size=32, dtype=jnp.float64)
    assert m32["diverged"] and all(row["status"] == "diverged" for row in rows)
    times = np.array([row["event_time"] for row in rows])
    assert times.min() <= m32["event_time"] <= times.max(), (m32["event_time"], times)
    assert np.mean(np.abs(times - np.median(times)) < 0.05 * np.median(times)) >= 0.75, times


@pytest.mark.slow
def test_paper_stabilized_meets_the_claims_at_dt_and_dt_half():
    scenario = rr.preset("paper-stabilized")
    full = rr.simulate(scenario)
    half = rr.simulate(scenario.replace(dt=scenario.data["dt"] / 2))
    for result in (full, half):
        assert result.metrics["completed"]
        assert all(claim.held for claim in result.claims()), result.claims()
    gap = np.linalg.norm(full.trajectory["x"][-1] - half.trajectory["x"][-1], axis=-1)
    assert gap.max() < 1e-3


@pytest.mark.slow
def test_reproduction_report_quick(tmp_path):
    from regionreach_jax import report

    numbers = report.reproduction(
        tmp_path, settings=report.Settings.quick(), progress=False, log=lambda _: None
    )
    text = (tmp_path / "REPRODUCTION.md").read_text()
    for figure in ("repro_literal_fig1.png", "repro_survival_eta_gamma.png", "repro_stabilized_fig1.png"):
        assert (tmp_path / figure).exists() and figure in text
    assert numbers["literal"]["escape"]["order"][0] == "1/ρ_i"  # the 1/rho term runs away first
    assert len(numbers["alone"]) == len(report.ALONE) and len(numbers["minus_one"]) == len(report.MINUS_ONE)
    assert json.loads((tmp_path / "reproduction.json").read_text())["theorem"]["holds"] is False


@pytest.mark.slow
def test_adaptive_paper_stabilized_agrees_with_fine_rk4():
    """tsit5 at rtol 1e-9 ends within 1e-5 of RK4 at dt = 1e-4 (measured 3.6e-6; RK4 there is
    the less accurate of the two: 3.7e-6 from tsit5 at rtol 1e-12), both completing the claims."""
    from regionreach_jax.controller import STATE_FIELDS

    base = rr.preset("paper-stabilized")
    fine = rr.simulate(base.replace(dt=1e-4, save_every=100))
    adaptive = rr.simulate(base.replace(**{"options.integrator": "tsit5", "options.rtol": 1e-9}))
    for result in (fine, adaptive):
        assert result.metrics["completed"] and all(c.held for c in result.claims())
    np.testing.assert_allclose(adaptive.trajectory["t"], fine.trajectory["t"], rtol=0, atol=1e-12)  # one grid
    gap = max(np.max(np.abs(adaptive.trajectory[k][-1] - fine.trajectory[k][-1])) for k in STATE_FIELDS)
    assert gap < 1e-5, gap
    assert adaptive.metrics["steps"] < 0.05 * fine.metrics["steps"]
