"""Full-length checks (``make test-slow``): the paper preset over its whole 30 s horizon."""

import json

import jax.numpy as jnp
import pytest

import regionreach_jax as rr
from regionreach_jax import cli


@pytest.mark.slow
def test_paper_preset_full_run_reports_the_escape(tmp_path):
    out = tmp_path / "paper"
    assert cli.main(["simulate", "--preset", "paper", "--out", str(out), "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] and m["event_time"] == pytest.approx(1.010)
    assert m["event_values"]["alpha"] > 1e20  # alpha runs away within the event step
    assert m["min_distance"] > 0.1  # the barrier held until the escape


@pytest.mark.slow
def test_float32_escapes_earlier_than_float64():
    m32 = rr.simulate(rr.preset("paper"), dtype=jnp.float32).metrics
    m64 = rr.simulate(rr.preset("paper"), dtype=jnp.float64).metrics
    assert m32["diverged"] and m64["diverged"]
    assert m32["event_time"] < m64["event_time"]
