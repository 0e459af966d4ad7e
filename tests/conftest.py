"""Test setup: float64 everywhere (fidelity checks), and shared short scenarios.

Compiles are the slow part of this suite, so tests reuse a few configurations: the paper
preset over ``SHORT`` seconds is compiled once and shared by most tests.
"""

import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import atexit  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402

# Commands the tests start as processes share one compile cache, never the user's own.
if "REGIONREACH_COMPILE_CACHE" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="regionreach-test-cache-")
    os.environ["REGIONREACH_COMPILE_CACHE"] = _cache
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)

# The tests themselves read and fill that cache too: the suite is compile-bound, and many of
# its programs are the same across files, workers (pytest-xdist) and the fast and slow runs.
from regionreach_jax import compile_cache  # noqa: E402

compile_cache.enable()

import hypothesis  # noqa: E402
import pytest  # noqa: E402

# Property tests draw the same examples on every run (a failure reproduces, CI never flakes);
# HYPOTHESIS_PROFILE=explore draws fresh ones to hunt for new counterexamples.
hypothesis.settings.register_profile("derandomized", derandomize=True, database=None)
hypothesis.settings.register_profile("explore", derandomize=False)
hypothesis.settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "derandomized"))

import regionreach_jax as rr  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

SHORT = 0.1  # seconds of simulated time in unit tests (100 RK4 steps)

# Where the literal paper model escapes with RK4 at dt = 1e-3. The exact step moves with the
# order of floating-point sums (1.009-1.010 s on the builds seen so far); the band is the
# measured spread of 31 of 32 float64 runs from x0 moved by 1e-7 (test_slow), so a test
# fails on a changed model, not on a changed summation order.
PAPER_ESCAPE_BAND = (0.97, 1.05)


STIFF = {  # paper-stabilized gains that leave RK4's stability region within a few steps (dt |λ| ≈ 1e4)
    "gains.K": [42.3, 52.7],
    "gains.Gamma": [24.4, 0.17, 4.1, 1.8],
    "gains.beta0": 6.43,
    "modifications.estimator_kappa": 1.54,
}


def in_escape_band(t) -> bool:
    low, high = PAPER_ESCAPE_BAND
    return t is not None and low <= float(t) <= high


@pytest.fixture(scope="session")
def paper():
    return rr.preset("paper")


@pytest.fixture(scope="session")
def paper_short(paper):
    return paper.replace(t_final=SHORT, save_every=1)


def closing_pair(speed: float, t_final: float, save_every: int = 10) -> rr.Scenario:
    """Two double-integrator robots 0.6 apart driven at each other at ``speed`` each, in a
    static region (force-free until they come within R = 0.5)."""
    return rr.Scenario.from_dict(
        {
            "t_final": t_final,
            "save_every": save_every,
            "robots": {
                "model": "double_integrator",
                "theta": [1.0],
                "theta_hat0": [1.0],
                "x0": [[-0.3, 0.0], [0.3, 0.0]],
                "v0": [[speed, 0.0], [-speed, 0.0]],
            },
            "graph": {"kind": "path", "pinned": [0, 1]},
            "gains": {"Gamma": [1.0]},
            "region": {"reference": {"kind": "static"}},
        }
    )
