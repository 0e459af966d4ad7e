"""Scenario files: defaults, round trips, and a clear error for every bad input."""

import json

import numpy as np
import pytest

import regionreach_jax as rr
from regionreach_jax import cli


def test_paper_preset_has_the_papers_values(paper):
    d = paper.data
    assert d["t_final"] == 30.0 and d["dt"] == 0.001 and d["save_every"] == 10
    assert d["gains"] == {
        "K": [3.0, 3.0],
        "Gamma": [1.0] * 4,
        "gamma": 15.0,
        "eta": 10.0,
        "l": [0.1],
        "alpha0": 1.0,
        "beta0": 1.0,
    }
    assert d["robots"]["v0"] == [[0, -2], [0, 2], [0, -2], [0, 2]] * 2  # [C5]
    assert d["robots"]["theta_hat0"] == [0.0] * 4  # [C4]
    assert d["collision"] == {"r": 0.1, "R": 0.5}
    cfg = paper.config()
    assert cfg.num_robots == 8 and cfg.num_steps == 30_000


def test_toml_and_json_round_trip(tmp_path, paper):
    paper.save(tmp_path / "s.toml")
    assert rr.load_scenario(tmp_path / "s.toml").data == paper.data
    (tmp_path / "s.json").write_text(json.dumps(paper.data))
    assert rr.load_scenario(tmp_path / "s.json").data == paper.data


def test_multiple_constraints_and_per_robot_rows():
    s = rr.Scenario.from_dict(
        {
            "robots": {"x0": [[0, 0], [1, 0]], "v0": [[0, 0], [0, 0]], "theta": [[7, 2, 2, 2], [6, 2, 1, 1]]},
            "estimator": {"z0": [[0, 0], [0.5, 0.5]]},
            "region": {
                "constraints": [
                    {"shape": "circle", "radius": 2.0},
                    {"shape": "ellipse", "axes": [3, 1], "offset": [0, 0.5]},
                ]
            },
            "gains": {"l": [0.1, 0.2]},
            "graph": {"kind": "edges", "edges": [[0, 1, 0.5]], "pinned": [1], "pin_weight": [2.0]},
        }
    )
    cfg, params = s.config(), s.params()
    assert cfg.shapes == ("circle", "ellipse")
    np.testing.assert_allclose(params.region.size, [[2, 2], [3, 1]])
    np.testing.assert_allclose(params.theta[1], [6, 2, 1, 1])
    np.testing.assert_allclose(params.graph.pin, [0, 2])


BAD = [
    (
        {"robots": {"x0": [[0, 0], [0.05, 0], [1, 1]], "v0": [[0, 0]] * 3}},
        r"robots 0 and 1 start 0\.05 apart",
    ),
    ({"graph": {"kind": "edges", "edges": [[0, 1, 1.0], [2, 3, 1.0]]}}, "disconnected"),
    ({"graph": {"pinned": []}}, "no robot sees the region"),
    ({"graph": {"pin_weight": 0.0}}, "graph.pin_weight: must be > 0"),
    ({"gains": {"K": [3.0, 0.0]}}, r"gains\.K: every entry must be > 0"),
    ({"gains": {"Gamma": [1, 1, -1, 1]}}, r"gains\.Gamma: every entry must be > 0"),
    ({"gains": {"gamma": 0}}, r"gains\.gamma: must be > 0"),
    ({"gains": {"l": [-0.1]}}, r"gains\.l: every entry must be > 0"),
    ({"collision": {"r": 0.5, "R": 0.5}}, r"collision\.r: .* must be below the sensing radius"),
    ({"robots": {"v0": [[0, 1]] * 7}}, r"robots\.v0: expected shape \(8, 2\)"),
    ({"gains": {"Gamma": [1, 1]}}, r"gains\.Gamma: expected shape \(4,\)"),
    ({"gains": {"eta": float("nan")}}, r"gains\.eta: must be a finite number"),
    ({"robots": {"theta": [7, 2, float("inf"), 2]}}, r"robots\.theta: every entry must be a finite"),
    ({"gains": {"kappa": 1.0}}, r"gains\.kappa: unknown key"),
    ({"colision": {}}, r"colision: unknown key"),
    ({"region": {"shape": "square"}}, r"region\.shape: 'square' is not one of"),
    ({"region": {"shape": "ellipse"}}, r"region\.axes: an ellipse needs axes"),
    ({"dt": 0.0007}, r"t_final: .* whole number of steps"),
    ({"robots": {"model": "quadrotor"}}, r"robots\.model: 'quadrotor' is not one of"),
    ({"graph": {"kind": "edges"}}, r"graph\.edges: kind = 'edges' needs edges"),
    ({"options": {"rho_mode": "both"}}, r"options\.rho_mode"),
    ({"save_every": 0}, r"save_every: must be > 0"),
    ({"t_final": "long"}, r"t_final: expected a number"),
]


@pytest.mark.parametrize("data, message", BAD, ids=[m for _, m in BAD])
def test_bad_input_gets_a_clear_error(data, message):
    with pytest.raises(ValueError, match=message):
        rr.Scenario.from_dict(data)


def test_unknown_preset_and_bad_files(tmp_path):
    with pytest.raises(ValueError, match="unknown preset 'papr'.*paper"):
        rr.preset("papr")
    bad = tmp_path / "bad.toml"
    bad.write_text("t_final = [1,\n")
    with pytest.raises(ValueError, match="not a valid TOML"):
        rr.load_scenario(bad)
    nan = tmp_path / "nan.toml"
    nan.write_text("[gains]\neta = nan\n")
    with pytest.raises(ValueError, match="gains.eta"):
        rr.load_scenario(nan)


def test_replace_rejects_unknown_keys(paper):
    with pytest.raises(ValueError, match="gains.kappa: unknown scenario key"):
        paper.replace(**{"gains.kappa": 1.0})
    assert paper.replace(**{"gains.K[1]": 5.0}).data["gains"]["K"] == [3.0, 5.0]


def test_cli_simulate_writes_every_output(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["simulate", "--preset", "paper", "--t-final", "0.1", "--out", str(out), "--quiet"]) == 0
    for name in ("metrics.json", "trajectory.npz", "scenario.toml", "figure.png", "diagnostics.png"):
        assert (out / name).stat().st_size > 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["completed"] and metrics["final_time"] == pytest.approx(0.1)
    traj = np.load(out / "trajectory.npz")
    assert (
        traj["x"].shape == (11, 8, 2)
        and traj["theta_hat"].shape == (11, 8, 4)
        and traj["alpha"].shape == (11, 8)
    )
    assert rr.load_scenario(out / "scenario.toml").data["t_final"] == 0.1
    printed = capsys.readouterr().out
    assert "Fig. 1 claims" in printed and "theorem condition" in printed


def test_cli_prints_the_packages_warnings_as_one_line(tmp_path, capsys, monkeypatch):
    """A float32 Tsit5 run at rtol 1e-6 is warned about as ``regionreach: warning: ...`` on
    stderr, one line, no source line (the run is stopped at its start: no compile)."""

    def stop(*args, **kwargs):
        raise ValueError("stopped before the run")

    monkeypatch.setattr(rr.simulation.integrate, "start", stop)
    flags = ["--preset", "paper-stabilized", "--integrator", "tsit5", "--rtol", "1e-6", "--f32"]
    assert cli.main(["simulate", *flags, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("regionreach: warning: options.rtol = 1e-06 is within 1000 ulps of float32")
    assert err[1:] == ["regionreach: error: stopped before the run"]


def test_cli_reports_bad_input(tmp_path, capsys):
    bad = tmp_path / "s.toml"
    bad.write_text("[gains]\nK = [1.0]\n")
    assert cli.main(["simulate", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "gains.K: expected shape (2,)" in capsys.readouterr().err
