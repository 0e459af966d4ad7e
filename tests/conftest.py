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
