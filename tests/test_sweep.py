"""Sweeps: expansion, validation, batched members equal single runs, isolation, resumption."""

import csv
import os

import numpy as np
import pytest
from conftest import STIFF

import regionreach_jax as rr
from regionreach_jax import ensemble
from regionreach_jax import sweeps as sw

BASE = {"base": "paper", "overrides": {"t_final": 0.05, "save_every": 10}}
CHUNK = 4


def spec(**extra):
    return sw.parse_sweep({**BASE, **extra})


def test_grid_and_zip_expansion():
    grid = spec(axes={"gains.eta": {"values": [1.0, 2.0]}, "gains.gamma": {"linspace": [1, 3, 3]}})
    assert grid.num_members == 6
    assert grid.axes["gains.eta"] == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]
    assert grid.axes["gains.gamma"] == [1.0, 2.0, 3.0] * 2
    zipped = spec(
        mode="zip", axes={"gains.eta": {"logspace": [0, 1, 2]}, "gains.K": {"values": [[1, 1], [2, 2]]}}
    )
    assert zipped.num_members == 2 and zipped.axes["gains.eta"] == [1.0, 10.0]
    assert sw.member_scenario(zipped, 1).data["gains"]["K"] == [2, 2]


def test_random_mode_is_seeded_and_in_range():
    a = spec(mode="random", samples=50, seed=3, axes={"gains.eta": {"loguniform": [0.1, 10.0]}})
    b = spec(mode="random", samples=50, seed=3, axes={"gains.eta": {"loguniform": [0.1, 10.0]}})
    assert a.axes == b.axes and a.num_members == 50
    assert all(0.1 <= v <= 10.0 for v in a.axes["gains.eta"])


def test_initial_condition_perturbations_keep_robots_apart():
    s = spec(initial_conditions={"perturbations": 5, "x_scale": 0.3, "v_scale": 0.1})
    assert s.num_members == 5
    for i in range(5):
        x0 = np.asarray(sw.member_scenario(s, i).data["robots"]["x0"])
        d = np.linalg.norm(x0[:, None] - x0[None], axis=-1) + np.eye(len(x0)) * 9
        assert d.min() > 0.1
    assert sw.member_scenario(s, 0).data["robots"]["x0"] != sw.member_scenario(s, 1).data["robots"]["x0"]


@pytest.mark.parametrize(
    "extra, message",
    [
        ({"axes": {"gains.eta": {"values": [1.0]}}, "colour": 1}, "colour: unknown sweep key"),
        ({"axes": {"gains.eta": {"values": []}}}, r"axes.gains.eta.values: expected a non-empty list"),
        ({"axes": {"gains.eta": {"linspace": [1, 2, -3]}}}, "count must be a positive integer"),
        (
            {"axes": {"gains.gamma": {"linspace": [-1, 2, 3]}}},
            r"axes.gains.gamma: value -1.0 is invalid: gains.gamma: must be > 0",
        ),
        ({"axes": {"gains.kappa": {"values": [1.0]}}}, "gains.kappa: unknown scenario key"),
        ({"axes": {"gains.eta": {"uniform": [0, 1]}}}, "random ranges need mode = 'random'"),
        (
            {"mode": "zip", "axes": {"gains.eta": {"values": [1, 2]}, "gains.gamma": {"values": [1]}}},
            "equal length",
        ),
        ({"mode": "random", "axes": {"gains.eta": {"uniform": [0, 1]}}}, "samples: mode = 'random' needs"),
        ({"base": "nonexistent"}, "neither a preset"),
        ({}, "at least one axis"),
        # Sizes beyond the member limit are refused before anything is allocated.
        (
            {"axes": {"gains.eta": {"linspace": [1, 2, 1e12]}}},
            r"axes.gains.eta.linspace: 1,000,000,000,000 members exceed the sweep limit of 2,000,000",
        ),
        (
            {
                "max_members": 50,
                "axes": {
                    "gains.eta": {"logspace": [0, 1, 10]},
                    "gains.K": {"values": [1, 2]},
                    "gains.gamma": {"linspace": [1, 2, 3]},
                },
            },
            r"mode = 'grid', axes gains.eta \(10\) x gains.K \(2\) x gains.gamma \(3\): 60 members exceed "
            r"the sweep limit of 50 \(set max_members",
        ),
        (
            {"mode": "random", "samples": 10**9, "axes": {"gains.eta": {"uniform": [0, 1]}}},
            "samples: 1,000,000,000",
        ),
        ({"initial_conditions": {"perturbations": 10**8}}, "initial_conditions.perturbations: 100,000,000"),
        ({"max_members": 0, "axes": {"gains.eta": {"values": [1.0]}}}, "max_members: expected a positive"),
    ],
)
def test_malformed_sweeps_get_clear_errors(extra, message):
    with pytest.raises(ValueError, match=message):
        spec(**extra)


MIXED = {  # RK4's verdicts, compared with single runs: no recheck
    "mode": "zip",
    "recheck": False,
    "axes": {
        "gains.eta": {"values": [0.5, 1.0, 2.0, 5.0, 10.0, 20.0]},
        "options.divergence_threshold": {"values": [1e8, 1e8, 2.0005, 1e8, 1e8, 1e8]},
    },
}


@pytest.fixture(scope="module")
def mixed():
    """Six members; member 2 diverges at once (a tiny divergence threshold)."""
    return spec(**MIXED)


@pytest.fixture(scope="module")
def mixed_rows(mixed):
    return sw.sweep(mixed, chunk_size=CHUNK)


def test_each_member_equals_its_single_run_and_a_bad_member_spoils_nothing(mixed, mixed_rows):
    assert [r["status"] for r in mixed_rows] == [
        "completed",
        "completed",
        "diverged",
        "completed",
        "completed",
        "completed",
    ]
    for i, row in enumerate(mixed_rows):
        single = rr.simulate(sw.member_scenario(mixed, i)).metrics
        for key in (
            "min_distance",
            "final_max_velocity_error",
            "max_alpha",
            "max_abs_tau",
            "min_rho",
            "event_time",
        ):
            if single[key] is None:
                assert row[key] is None
            else:
                np.testing.assert_allclose(row[key], single[key], rtol=1e-12, err_msg=f"member {i} {key}")


def test_member_blocks_and_padding_change_no_result(mixed, mixed_rows):
    """Five members in blocks of two (three blocks, the last padded) equal one block of five,
    and the array status codes name the statuses of the rows (one table, rr.STATUS_NAMES)."""
    import jax.numpy as jnp

    cfg = mixed.base.config()
    params = sw.member_params(mixed, range(5), jnp.float64)
    whole = ensemble.run_members(cfg, params, block_size=8)
    blocked = ensemble.run_members(cfg, params, block_size=2)
    assert whole["status_code"].shape == blocked["status_code"].shape == (5,)
    assert whole.keys() == blocked.keys()
    assert list(rr.status_names(whole["status_code"])) == [r["status"] for r in mixed_rows[:5]]
    for key in whole:
        np.testing.assert_allclose(blocked[key], whole[key], rtol=1e-12, err_msg=key)


def test_dispatch_lanes_run_members_side_by_side_bit_for_bit(mixed, monkeypatch):
    """Six members in blocks of two dealt into one lane or three (a thread each): the same
    metrics, bit for bit; the diverging member stays in its lane. A member's stiffness hint
    is its own run's, whatever its lane (the power iteration starts alike in every member),
    to 1e-6: programs of other widths differ in the last bit, and the hint's forward
    differences (a step of sqrt(eps)) magnify that to about 1e-10."""
    import jax.numpy as jnp

    from regionreach_jax import integrate

    cfg = mixed.base.config()
    params = sw.member_params(mixed, range(6), jnp.float64)
    results = {}
    for lanes in ("1", "3"):
        monkeypatch.setenv("REGIONREACH_LANES", lanes)
        assert ensemble.dispatch_lanes(3) == int(lanes)
        summary, last = ensemble.run_members(cfg, params, block_size=2, keep_last=True)
        assert len(last.carries) == int(lanes)
        results[lanes] = summary, last.stiffness_hints()
    (one, one_hints), (three, three_hints) = results["1"], results["3"]
    assert list(rr.status_names(three["status_code"]))[2] == "diverged"
    for key in one:
        np.testing.assert_array_equal(three[key], one[key], err_msg=key)
    np.testing.assert_allclose(three_hints, one_hints, rtol=1e-6)
    alone = sw.member_scenario(mixed, 4)
    carry = integrate.rollout(alone.config(), alone.params(), save=False)[0]
    hint = integrate.stiffness_hint_jit(alone.config(), alone.params(), carry)
    np.testing.assert_allclose(one_hints[4], hint, rtol=1e-6)


def test_a_failing_lane_stops_the_others_between_their_segments():
    """``side_by_side``: an exception in one lane (or Ctrl-C in the caller) reaches the caller,
    and the other lanes stop at their next check, not at their last segment."""
    import time

    seen = []

    def lane(stop, name):
        if name == "bad":
            raise RuntimeError("lane failed")
        deadline = time.monotonic() + 30.0
        while not stop.is_set() and time.monotonic() < deadline:  # a long lane, segment by segment
            time.sleep(0.01)
        seen.append(stop.is_set())

    with pytest.raises(RuntimeError, match="lane failed"):
        ensemble.side_by_side(lane, [("long",), ("bad",)])  # the caller waits on "long" first
    assert seen == [True]
    assert ensemble.side_by_side(lambda stop, a, b: a + b, [(1, 2), (3, 4)]) == [3, 7]


def test_dispatch_lanes_follow_the_devices_the_process_chose(monkeypatch):
    monkeypatch.delenv("REGIONREACH_LANES", raising=False)
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert ensemble.dispatch_lanes(64) == min(cores, 64)  # one CPU device: a lane per core
    assert ensemble.dispatch_lanes(1) == 1
    assert ensemble.dispatch_lanes(64, backend="gpu") == 1  # a GPU steps a device's share at once
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    assert ensemble.dispatch_lanes(64) == 1  # the CLI's and Dask's device per core
    monkeypatch.setenv("REGIONREACH_LANES", "two")
    with pytest.raises(ValueError, match="REGIONREACH_LANES: expected a positive integer"):
        ensemble.dispatch_lanes(64)


def test_interrupted_sweep_resumes_to_the_identical_table(mixed, mixed_rows, tmp_path):
    out = tmp_path / "sweep"
    partial = sw.sweep(mixed, out, chunk_size=CHUNK, max_chunks=1)
    assert len(partial) == CHUNK and not (out / "results.csv").exists()
    resumed = sw.sweep(mixed, out, chunk_size=CHUNK)
    assert resumed == mixed_rows
    text = (out / "results.csv").read_text().splitlines()
    assert text[0].startswith("member,gains.eta,options.divergence_threshold,min_distance")
    assert len(text) == 1 + mixed.num_members
    assert (out / "sweep.toml").exists() and (out / "base_scenario.toml").exists()
    with pytest.raises(ValueError, match="different sweep"):
        sw.sweep(mixed, out, chunk_size=CHUNK + 1)


def test_two_processes_share_a_sweep_through_its_folder(mixed, mixed_rows, tmp_path):
    """Fixed shares (``process``) write no results.csv, even the last to end (that was a
    race); ``collect`` writes it once every chunk is there, and names the missing ones."""
    out = tmp_path / "shared"
    first = sw.sweep(mixed, out, chunk_size=CHUNK, process=(0, 2))
    assert first == mixed_rows[:CHUNK] and not (out / "results.csv").exists()
    with pytest.raises(ValueError, match=r"1 of 2 chunks missing \(chunk ids 1\)"):
        sw.collect(mixed, out)
    second = sw.sweep(mixed, out, chunk_size=CHUNK, process=(1, 2))
    assert second == mixed_rows and not (out / "results.csv").exists()
    assert sw.collect(mixed, out) == mixed_rows
    assert len((out / "results.csv").read_text().splitlines()) == 1 + mixed.num_members
    with pytest.raises(ValueError, match="out_dir"):
        sw.sweep(mixed, chunk_size=CHUNK, process=(0, 2))
    with pytest.raises(ValueError, match="index < count"):
        sw.sweep(mixed, out, chunk_size=CHUNK, process=(2, 2))
    with pytest.raises(ValueError, match="different sweep file"):
        sw.collect(spec(axes={"gains.eta": {"values": [1.0]}}), out)


def test_two_host_devices_equal_one(mixed_rows, tmp_path):
    """The same sweep sharded over 2 forced host devices (own process) gives the same table."""
    import json
    import os
    import subprocess
    import sys

    script = (
        "import jax, json; jax.config.update('jax_enable_x64', True)\n"
        "from regionreach_jax import sweeps as sw\n"
        "assert len(jax.local_devices()) == 2\n"
        f"spec = sw.parse_sweep({ {**BASE, **MIXED}!r})\n"
        f"print(json.dumps(sw.sweep(spec, chunk_size={CHUNK})))\n"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    done = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1]) == mixed_rows


def test_cli_sweep_and_plot(tmp_path, capsys):
    from regionreach_jax import cli

    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        'base = "paper"\n[overrides]\nt_final = 0.05\nsave_every = 10\n'
        '[axes]\n"gains.eta" = { logspace = [-1, 1, 2] }\n"gains.gamma" = { values = [5.0, 15.0] }\n'
    )
    out = tmp_path / "out"
    flags = os.environ.get("XLA_FLAGS")
    assert cli.main(["sweep", str(sweep_file), "--out", str(out), "--chunk-size", str(CHUNK), "--quiet"]) == 0
    assert os.environ.get("XLA_FLAGS") == flags  # a call from Python leaves the environment alone
    assert "4 members: 4 completed" in capsys.readouterr().out
    assert (
        cli.main(
            ["plot-sweep", str(out), "--x", "gains.eta", "--y", "gains.gamma", "--metric", "min_distance"]
        )
        == 0
    )
    assert (out / "sweep_min_distance_gains.eta_gains.gamma.png").stat().st_size > 0
    assert (
        cli.main(["plot-sweep", str(out), "--x", "gains.eta", "--y", "gains.K", "--metric", "min_distance"])
        == 2
    )


def test_killed_sweep_resumes_without_losing_or_repeating(tmp_path):
    """SIGKILL the CLI once its first chunk is on disk, rerun it: results.csv is byte for byte
    the table of an uninterrupted run."""
    import signal
    import subprocess
    import sys
    import time

    import tomli_w

    sweep_file = tmp_path / "mixed.toml"
    longer = {**BASE, "overrides": {"t_final": 3.0, "save_every": 10}}  # chunks take ~0.2 s
    sweep_file.write_text(tomli_w.dumps({**longer, **MIXED}))

    def command(out):
        return [
            sys.executable,
            "-m",
            "regionreach_jax.cli",
            "sweep",
            str(sweep_file),
            "--out",
            str(out),
            "--chunk-size",
            "2",
            "--quiet",
        ]

    def finished_chunks(out):
        return sorted((out / "chunks").glob("chunk_*.json")) if (out / "chunks").exists() else []

    killed = tmp_path / "killed"
    proc = subprocess.Popen(command(killed), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while not finished_chunks(killed):
        assert proc.poll() is None, proc.stderr.read().decode()
        assert time.time() < deadline
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert 1 <= len(finished_chunks(killed)) < 3 and not (killed / "results.csv").exists()
    subprocess.run(command(killed), check=True, capture_output=True, timeout=600)
    whole = tmp_path / "whole"
    subprocess.run(command(whole), check=True, capture_output=True, timeout=600)
    assert (killed / "results.csv").read_bytes() == (whole / "results.csv").read_bytes()


KAPPA = "modifications.estimator_kappa"


def test_a_recheck_with_no_rk4_stop_skips_the_stiffness_hint(monkeypatch):
    """With nothing to explain, the hint (a 1.6-2.5 s compile) is not computed at all."""
    from regionreach_jax import integrate

    def fail(*args, **kwargs):
        raise AssertionError("stiffness hint computed although no member stopped")

    monkeypatch.setattr(integrate, "stiffness_hint_jit", fail)
    data = {
        "base": "paper-stabilized",
        "mode": "zip",
        "overrides": {"t_final": 0.3, "gains.K": [3.0, 3.0], "gains.Gamma": [1.0, 1.0, 1.0, 1.0]},
        "axes": {"gains.beta0": {"values": [1.0, 2.0]}},
    }
    rows = sw.sweep(sw.with_recheck(sw.parse_sweep(data)), progress=False)
    assert [row["status"] for row in rows] == ["completed", "completed"]
    assert [row["stiffness_hint"] for row in rows] == [None, None]


def test_recheck_turns_rk4_artifacts_into_the_adaptive_verdict(tmp_path, capsys):
    """A stiff member that RK4 calls diverged is rerun adaptively and completes; its RK4
    verdict stays in rk4_status, the summary counts the change, and plot-sweep rings it."""
    from regionreach_jax import cli

    path = tmp_path / "recheck.toml"
    path.write_text(
        'base = "paper-stabilized"\nmode = "zip"\nrecheck = true\n[overrides]\nt_final = 0.3\n'
        '"gains.K" = [3.0, 3.0]\n"gains.Gamma" = [1.0, 1.0, 1.0, 1.0]\n[axes]\n'
        f'"gains.K" = {{ values = [[3.0, 3.0], {STIFF["gains.K"]}] }}\n'
        f'"gains.Gamma" = {{ values = [[1.0, 1.0, 1.0, 1.0], {STIFF["gains.Gamma"]}] }}\n'
        f'"gains.beta0" = {{ values = [1.0, {STIFF["gains.beta0"]}] }}\n'
        f'"modifications.estimator_kappa" = {{ values = [300.0, {STIFF[KAPPA]}] }}\n'
    )
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    rows = list(csv.DictReader((out / "results.csv").open()))
    calm, stiff = rows
    assert calm["rk4_status"] == calm["status"] == "completed" and calm["rechecked"] == "False"
    assert calm["stiffness_hint"] == ""  # only for RK4 stops
    assert stiff["rk4_status"] == "diverged" and float(stiff["rk4_event_time"]) < 0.05
    assert stiff["rechecked"] == "True" and stiff["status"] == "completed"
    assert float(stiff["stiffness_hint"]) > 2.8  # beyond RK4's stability bound
    assert int(stiff["steps"]) > 300  # the adaptive pair's own steps, shorter than dt
    assert "recheck: 1 RK4 stops (1 diverged, 0 barrier crossed)" in printed
    assert "1 verdicts changed; diverged -> completed: 1" in printed
    assert cli.main(["plot-sweep", str(out), "--x", "gains.beta0", "--y", "gains.beta0"]) == 0
    # The same sweep without the recheck key: rechecked by default, or RK4's alone on request.
    unset = tmp_path / "unset.toml"
    unset.write_text(path.read_text().replace("recheck = true\n", ""))
    assert cli.main(["sweep", str(unset), "--out", str(tmp_path / "default"), "--quiet"]) == 0
    assert list(csv.DictReader((tmp_path / "default" / "results.csv").open())) == rows
    assert cli.main(["sweep", str(unset), "--out", str(tmp_path / "off"), "--quiet", "--no-recheck"]) == 0
    plain = list(csv.DictReader((tmp_path / "off" / "results.csv").open()))
    assert [row["status"] for row in plain] == ["completed", "diverged"] and "rechecked" not in plain[0]
    assert cli.main(["sweep", str(path), "--out", str(tmp_path / "file_on"), "--quiet", "--no-recheck"]) == 0
    assert list(csv.DictReader((tmp_path / "file_on" / "results.csv").open())) == plain
    # The literal model's escape stays an escape under the recheck.
    literal = sw.with_recheck(
        sw.parse_sweep(
            {"base": "paper", "overrides": {"t_final": 1.3}, "axes": {"gains.eta": {"values": [10.0]}}}
        )
    )
    (row,) = sw.sweep(literal)
    assert row["rk4_status"] == "diverged" and row["status"] in ("stalled", "diverged")
    assert 1.1 <= row["event_time"] <= 1.25
    assert row["stiffness_hint"] is None  # only a stop the recheck overturns has one to explain


def test_a_float32_sweep_follows_the_float64_one(mixed_rows):
    """float32 on request: the same statuses, and metrics within float32's round-off grown
    over the run (the largest gap measured here is about 1e-6 relative)."""
    import jax.numpy as jnp

    mixed32 = sw.parse_sweep({**BASE, **MIXED})
    rows32 = sw.sweep(mixed32, chunk_size=CHUNK, dtype=jnp.float32)
    assert [r["status"] for r in rows32] == [r["status"] for r in mixed_rows]
    for row32, row64 in zip(rows32, mixed_rows):
        for key in ("min_distance", "final_min_distance", "final_max_velocity_error", "max_alpha"):
            assert row32[key] == pytest.approx(row64[key], rel=1e-4), key


def test_the_queue_packs_running_members_into_each_devices_first_slots():
    """Ranks are dealt round the devices, each device filling its slots from the first, so
    the member blocks behind hold only finished slots (and skip their attempts)."""
    assert ensemble._packed_slots(5, 2, 8).tolist() == [0, 8, 1, 9, 2]
    assert ensemble._packed_slots(3, 1, 4).tolist() == [0, 1, 2]
    slots = ensemble._packed_slots(16, 2, 8)
    assert sorted(slots.tolist()) == list(range(16))  # a full queue uses every slot once


def test_a_recheck_queue_gives_each_member_its_own_run(monkeypatch):
    """``run_queue``: 5 members through 2 slots (finished slots refilled at segment ends)
    equal ``run_members`` on all 5 at once, member by member (to round-off, as in
    test_solvers' ensemble test: an accept/reject at a ratio within round-off of 1 may flip);
    dealt into one queue or three (dispatch lanes, a thread each), bit for bit."""
    base = rr.preset("paper-stabilized").replace(
        t_final=0.3, **{"options.integrator": "tsit5", "options.rtol": 1e-8}
    )
    scenarios = [
        base.replace(**{"gains.K": [k, k + 1.0], "modifications.estimator_kappa": kappa})
        for k, kappa in ((3.0, 20.0), (42.3, 1.5), (10.0, 300.0), (5.0, 0.0), (20.0, 50.0))
    ]
    params = ensemble.stack_members([s.params() for s in scenarios])
    together = ensemble.metric_rows(ensemble.run_members(base.config(), params), None)
    queued = ensemble.metric_rows(ensemble.run_queue(base.config(), params, slots=2), None)
    assert len({row["steps"] for row in together}) > 2  # the members' costs differ
    for a, b in zip(together, queued):
        assert a["status"] == b["status"] == "completed"
        assert a["steps"] == pytest.approx(b["steps"], rel=0.02)
        for key in ("min_distance", "final_max_velocity_error", "final_max_violation", "max_abs_tau"):
            assert a[key] == pytest.approx(b[key], rel=1e-8, abs=1e-12), key
    lanes = {}
    for count in ("1", "3"):
        monkeypatch.setenv("REGIONREACH_LANES", count)
        lanes[count] = ensemble.run_queue(base.config(), params, slots=2)
    for key in lanes["1"]:
        np.testing.assert_array_equal(lanes["3"][key], lanes["1"][key], err_msg=key)


def test_the_recheck_queues_the_earliest_rk4_stops_first(monkeypatch):
    """A member RK4 stops early tends to take the most adaptive attempts, and a queue ends
    with its slowest member stepping a block alone: the stops are queued earliest first,
    while the rows keep the members' order."""
    queued = []

    def spy(cfg, params, **options):
        queued.append(np.asarray(params.divergence_threshold)[: options["active"]].tolist())
        return real(cfg, params, **options)

    real = sw.run_queue
    monkeypatch.setattr(sw, "run_queue", spy)
    thresholds = [1e8, 2.05, 2.0005, 2.02]  # RK4: completed, then diverged at 5, 1 and 2 ms
    rows = sw.sweep(
        sw.with_recheck(spec(mode="zip", axes={"options.divergence_threshold": {"values": thresholds}})),
        chunk_size=CHUNK,
        progress=False,
    )
    assert queued == [[2.0005, 2.02, 2.05]]
    assert [row["member"] for row in rows] == [0, 1, 2, 3]
    assert [row["rk4_event_time"] for row in rows[1:]] == pytest.approx([0.005, 0.001, 0.002])
    assert [row["rechecked"] for row in rows] == [False, True, True, True]


def test_the_recheck_queue_compiled_early_is_the_one_it_runs(monkeypatch):
    """Once as many members have stopped under RK4 as the recheck's queue has slots, the
    queue's programs compile beside the rest of the RK4 run (``ensemble.queue_programs``):
    the very programs the queue then runs (so it compiles nothing more), and the same rows.
    With fewer stops nothing compiles early."""
    lowered = []
    real = ensemble.compile_side_by_side

    def spy(programs):
        lowered.append([program.as_text() for program in programs])
        return real(programs)

    monkeypatch.setattr(ensemble, "compile_side_by_side", spy)

    def sweep(thresholds):
        lowered.clear()
        axes = {"options.divergence_threshold": {"values": thresholds}}
        return sw.sweep(sw.with_recheck(spec(mode="zip", axes=axes)), chunk_size=CHUNK, progress=False)

    full = [2.05, 2.0005, 2.02, 2.01]  # every member diverges under RK4: a full queue
    early = sweep(full)
    assert [len(programs) for programs in lowered] == [2, 2, 2]  # RK4's, the queue's early, the queue's
    rk4, queued_early, queue = lowered
    assert queue == queued_early != rk4 and all(row["rechecked"] for row in early)
    sweep([1e8, 2.05, 2.0005, 2.02])  # 3 stops, 4 slots
    assert [len(programs) for programs in lowered] == [2, 2]
    monkeypatch.setattr(sw, "queue_programs", lambda *args, **kwargs: [])  # nothing early
    assert sweep(full) == early
