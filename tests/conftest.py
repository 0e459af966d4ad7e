"""Test setup: float64 everywhere (fidelity checks), and shared short scenarios.

Compiles are the slow part of this suite, so tests reuse a few configurations: the paper
preset over ``SHORT`` seconds is compiled once and shared by most tests.
"""

import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

import regionreach_jax as rr  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

SHORT = 0.1  # seconds of simulated time in unit tests (100 RK4 steps)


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
