"""The reproduction report's own arithmetic, on hand-made trajectories (no long runs)."""

import numpy as np
import pytest

import regionreach_jax as rr
from regionreach_jax import report


class _FakeResult:
    """What the report reads from a Result: scenario, config, metrics, trajectory."""

    def __init__(self, scenario, trajectory, completed=True):
        self.scenario = scenario
        self.config = scenario.config()
        self.metrics = {"completed": completed}
        self.trajectory = trajectory


def _trajectory(t, n=8):
    zeros = np.zeros((len(t), n, 2))
    return {
        "t": t,
        "x": zeros,
        "v": zeros.copy(),
        "z": zeros.copy(),
        "w": zeros.copy(),
        "alpha": np.ones((len(t), n)),
        "beta": np.ones((len(t), n)),
        "I": np.zeros((len(t), n)),
    }


def test_last_window_velocity_error_uses_only_the_window(paper):
    scenario = paper.replace(t_final=10.0)
    t = np.linspace(0.0, 10.0, 101)
    traj = _trajectory(t)
    traj["v"][:, :, 0] = 1.0  # region velocity is (1, cos t): the error is |cos t|
    traj["v"][t < 5.0 - 1e-9, 3, 0] = 100.0  # a large error before the window is ignored
    err = report.last_window_velocity_error(_FakeResult(scenario, traj), window=5.0)
    assert err == pytest.approx(np.max(np.abs(np.cos(t[t >= 5.0 - 1e-9]))))
    assert report.last_window_velocity_error(_FakeResult(scenario, traj, completed=False)) is None


def test_escape_analysis_orders_the_runaways(paper):
    t = np.linspace(0.0, 1.0, 11)
    traj = _trajectory(t)
    eta = paper.data["gains"]["eta"]
    traj["I"][:, 2] = np.log(10.0) * 6.5 * t / eta  # 1/rho = 10^(6.5 t): 1000-fold at t ≈ 0.46
    traj["alpha"][:, 5] = 10.0 ** (3.5 * t)  # 1000-fold at t ≈ 0.86
    out = report.escape_analysis(_FakeResult(paper, traj), factor=1e3)
    assert out["order"][:2] == ["1/ρ_i", "alpha"]
    assert out["quantities"]["1/ρ_i"]["time_grown"] == pytest.approx(0.5)  # first sample above 1e3
    assert out["quantities"]["alpha"]["time_grown"] == pytest.approx(0.9)
    assert out["quantities"]["beta"]["time_grown"] is None


def test_paper_stabilized_preset_is_the_paper_plus_its_modifications():
    stabilized, paper = rr.preset("paper-stabilized"), rr.preset("paper")
    assert stabilized.data["modifications"]["coupling"] == "none"
    assert stabilized.data["modifications"]["gain_law"] == "frozen"
    changed = {k for k in paper.data if paper.data[k] != stabilized.data[k]}
    assert changed == {"name", "modifications", "gains"}
    assert stabilized.data["collision"] == paper.data["collision"]  # metrics keep r and R
