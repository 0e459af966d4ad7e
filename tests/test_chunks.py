"""Sweep chunks shared by processes: plan / run_chunk / collect, races, claims, layouts,
Slurm arrays, and the persistent compile cache. (Dask itself: test_dask.py.)"""

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from regionreach_jax import chunks, cli, executors
from regionreach_jax import sweeps as sw

BASE = {"base": "paper", "overrides": {"t_final": 0.05, "save_every": 10}}
ETAS = {"axes": {"gains.eta": {"values": [0.5, 1.0, 2.0, 4.0, 8.0]}}}
CHUNK = 2  # 5 members: chunks of 2, 2 and 1 (one program: chunks are padded)


@pytest.fixture(scope="module")
def etas():
    return sw.parse_sweep({**BASE, **ETAS})


@pytest.fixture(scope="module")
def reference(etas, tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    rows = sw.sweep(etas, out, chunk_size=CHUNK)
    return rows, (out / "results.csv").read_bytes()


def test_plan_run_chunk_collect(etas, reference, tmp_path):
    p = sw.plan(etas, tmp_path, chunk_size=CHUNK)
    assert p.pending == (0, 1, 2) and p.state["layout"] == {
        "backend": "cpu",
        "local_devices": 1,
        "member_block": 2,
        "queue_block": 2,  # the recheck's, on by default
    }
    assert [list(p.members(c)) for c in p.pending] == [[0, 1], [2, 3], [4]]
    with pytest.raises(ValueError, match=r"3 of 3 chunks missing \(chunk ids 0-2\)"):
        sw.collect(etas, tmp_path)
    for c in (2, 0):
        record = sw.run_chunk(etas, tmp_path, c)
        assert record["written"] and record["members"] == [2 * c, min(2 * c + 2, 5)]
        assert record["writer"]["pid"] == os.getpid() and record["layout"] == p.state["layout"]
    again = sw.run_chunk(etas, tmp_path, 0)  # idempotent: read back, not rerun
    assert not again["written"] and again["rows"] == reference[0][:2]
    assert sw.plan(etas, tmp_path, chunk_size=CHUNK).pending == (1,)
    with pytest.raises(ValueError, match=r"1 of 3 chunks missing \(chunk ids 1\)"):
        sw.collect(None, tmp_path)
    sw.run_chunk(etas, tmp_path, 1)
    assert sw.collect(None, tmp_path) == reference[0]
    assert (tmp_path / "results.csv").read_bytes() == reference[1]
    assert not list(tmp_path.rglob("*.tmp"))
    with pytest.raises(ValueError, match="is not a chunk of"):
        sw.run_chunk(etas, tmp_path, 3)


def test_racing_writers_of_one_chunk_write_it_once(etas, reference, tmp_path):
    """The old shared `chunk_NNNNN.tmp` name crashed 1 in 3 such races with FileNotFoundError."""
    sw.plan(etas, tmp_path, chunk_size=CHUNK)
    for chunk_id in range(3):
        start = threading.Barrier(4)
        records, errors = [], []

        def write(chunk_id=chunk_id, start=start, records=records, errors=errors):
            start.wait()
            try:
                records.append(sw.run_chunk(etas, tmp_path, chunk_id))
            except Exception as err:  # noqa: BLE001 - the test reports any error
                errors.append(err)

        threads = [threading.Thread(target=write) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        assert sum(r["written"] for r in records) == 1  # one writer won; the others read its chunk
        assert all(r["rows"] == records[0]["rows"] for r in records)
    assert sw.collect(etas, tmp_path) == reference[0] and not list(tmp_path.rglob("*.tmp"))


def test_other_setups_are_refused_never_mixed(etas, tmp_path, monkeypatch):
    sw.plan(etas, tmp_path, chunk_size=CHUNK, devices={"backend": "cpu", "local_devices": 2})
    with pytest.raises(ValueError, match=r"device layout .*'local_devices': 2.*never mixed"):
        sw.run_chunk(etas, tmp_path, 0)  # this process has 1 device
    with pytest.raises(ValueError, match="device layout"):
        sw.plan(etas, tmp_path, chunk_size=CHUNK)
    sw.plan(etas, tmp_path / "blocks", chunk_size=CHUNK)  # blocks of 2
    monkeypatch.setenv("REGIONREACH_MEMBER_BLOCK", "1")
    with pytest.raises(ValueError, match=r"the same member block \(REGIONREACH_MEMBER_BLOCK=2\)"):
        sw.plan(etas, tmp_path / "blocks", chunk_size=CHUNK)
    monkeypatch.delenv("REGIONREACH_MEMBER_BLOCK")
    with pytest.raises(ValueError, match=r"dtype float64 \(here: float32\)"):
        sw.plan(
            etas, tmp_path, chunk_size=CHUNK, dtype="float32", devices={"backend": "cpu", "local_devices": 2}
        )
    with pytest.raises(ValueError, match="a different sweep file"):
        sw.plan(sw.parse_sweep({**BASE, "axes": {"gains.eta": {"values": [0.5, 1.0]}}}), tmp_path)
    with pytest.raises(FileNotFoundError, match="not a sweep folder"):
        sw.collect(None, tmp_path / "nothing")


def test_subset_carries_only_its_members(etas, reference):
    part = etas.subset(2, 4)
    assert part.axes["gains.eta"] == [2.0, 4.0] and part.digest == chunks.sweep_digest(etas)
    assert sw.run_chunk_rows(part, [2, 3], CHUNK, "float64") == reference[0][2:4]


def _dead_pid() -> int:
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait()
    return done.pid


def test_claims_share_chunks_and_survive_their_holders(etas, reference, tmp_path):
    """A chunk claimed by a live process is left to it (and waited for); a claim whose
    process died is taken over, so the sweep still ends with the whole table."""
    p = sw.plan(etas, tmp_path, chunk_size=CHUNK)
    claim = sw.chunk_path(tmp_path, 0).with_suffix(".claim")
    claim.write_text(json.dumps({"host": os.uname().nodename, "pid": _dead_pid()}))
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    live = sw.chunk_path(tmp_path, 1).with_suffix(".claim")
    live.write_text(json.dumps({"host": os.uname().nodename, "pid": holder.pid}))
    rows = []
    runner = threading.Thread(target=lambda: rows.extend(sw.sweep(etas, tmp_path, chunk_size=CHUNK)))
    runner.start()
    deadline = time.time() + 120
    while not (sw.chunk_path(tmp_path, 0).exists() and sw.chunk_path(tmp_path, 2).exists()):
        assert time.time() < deadline and runner.is_alive()
        time.sleep(0.05)
    time.sleep(0.5)
    assert runner.is_alive() and not sw.chunk_path(tmp_path, 1).exists()  # waits on the live holder
    holder.kill()
    holder.wait()
    runner.join(120)
    assert not runner.is_alive() and rows == reference[0]
    assert (tmp_path / "results.csv").read_bytes() == reference[1]
    assert not list(p.out.rglob("*.claim")) and not list(p.out.rglob("*.tmp"))


def test_an_unreadable_claim_is_taken_over_and_claims_appear_whole(etas, reference, tmp_path):
    """A claim left empty (a process killed between creating and writing it, as a SIGKILL
    after the first chunk once did) held its chunk forever; now an unreadable claim older
    than a few seconds is stale, and a new claim is linked into place with its holder."""
    p = sw.plan(etas, tmp_path, chunk_size=CHUNK)
    empty = sw.chunk_path(tmp_path, 0).with_suffix(".claim")
    empty.write_text("")
    old = time.time() - 2 * chunks.UNREADABLE_CLAIM_S
    os.utime(empty, (old, old))
    fresh = sw.chunk_path(tmp_path, 1).with_suffix(".claim")
    fresh.write_text("")
    claims = chunks.Claims(p.out)
    try:
        assert claims.try_claim(0) and json.loads(empty.read_text()) == claims.me
        assert not claims.try_claim(1)  # a claim may be seconds old when its writer is slow
        os.utime(fresh, (old, old))
        assert claims.try_claim(1)
        assert not list(p.out.rglob("*.tmp"))
    finally:
        claims.close()
    assert sw.sweep(etas, tmp_path, chunk_size=CHUNK) == reference[0]


def test_slurm_array_index_and_count():
    env = {"SLURM_ARRAY_TASK_ID": "7", "SLURM_ARRAY_TASK_MIN": "3", "SLURM_ARRAY_TASK_COUNT": "3"}
    assert executors.slurm_process(env | {"SLURM_ARRAY_TASK_STEP": "2"}) == (2, 3)
    assert executors.slurm_process({**env, "SLURM_ARRAY_TASK_ID": "4"}) == (1, 3)
    with pytest.raises(ValueError, match="SLURM_ARRAY_TASK_ID.* not set: run it as a task of a Slurm job"):
        executors.slurm_process({"SLURM_JOB_ID": "12"})


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--process", "slurm"], "--process slurm: SLURM_ARRAY_TASK_ID"),
        (["--process", "2", "2"], r"--process 2 2: expected 0 <= INDEX < COUNT"),
        (["--process", "one"], "--process: expected INDEX COUNT or slurm"),
        (["--dask", "local:2", "--process", "0", "2"], "--dask and --process: give one"),
        (["--dask", "local:0"], "local:N needs N >= 1"),
        (["--dask", "localhost"], "expected local:N or a scheduler address"),
    ],
)
def test_cli_rejects_bad_distribution_options(argv, message, tmp_path, monkeypatch, capsys):
    for name in executors.SLURM_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text('base = "paper"\n[axes]\n"gains.eta" = { values = [1.0] }\n')
    assert cli.main(["sweep", str(sweep_file), "--out", str(tmp_path / "o"), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert message.replace("\\", "") in err, err


def test_cli_process_shares_then_sweep_collect(etas, reference, tmp_path, capsys):
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        'base = "paper"\n[overrides]\nt_final = 0.05\nsave_every = 10\n'
        '[axes]\n"gains.eta" = { values = [0.5, 1.0, 2.0, 4.0, 8.0] }\n'
    )
    out = tmp_path / "out"
    args = ["sweep", str(sweep_file), "--out", str(out), "--chunk-size", str(CHUNK), "--quiet"]
    assert cli.main(args + ["--process", "0", "2"]) == 0
    assert (
        f"regionreach sweep-collect {out}" in capsys.readouterr().out and not (out / "results.csv").exists()
    )
    assert cli.main(["sweep-collect", str(out)]) == 2
    assert "1 of 3 chunks missing (chunk ids 1)" in capsys.readouterr().err
    assert cli.main(args + ["--process", "1", "2"]) == 0 and not (out / "results.csv").exists()
    assert cli.main(["sweep-collect", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    rows = (out / "results.csv").read_text().splitlines()
    assert rows == reference[1].decode().splitlines()  # the file's source differs; the rows do not


def _cli(*args, env=None, **kw):
    return subprocess.run(
        [sys.executable, "-m", "regionreach_jax.cli", *args], capture_output=True, text=True, env=env, **kw
    )


def test_two_cli_processes_on_one_folder(tmp_path):
    """Two plain `regionreach sweep` processes on the same folder at once, 5 times over: both
    exit 0, every chunk is written once (by one of them), and every table is the same."""
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(
        'base = "paper-stabilized"\n[overrides]\nt_final = 0.5\nsave_every = 10\n'
        '[axes]\n"gains.eta" = { linspace = [0.5, 8.0, 8] }\n'
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    tables = []
    for attempt in range(5):
        out = tmp_path / f"round{attempt}"
        command = [sys.executable, "-m", "regionreach_jax.cli", "sweep", str(sweep_file), "--out", str(out)]
        command += ["--chunk-size", "1", "--quiet"]
        procs = [
            subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE) for _ in "ab"
        ]
        outputs = [proc.communicate(timeout=600) for proc in procs]
        for proc, (_, err) in zip(procs, outputs):
            assert proc.returncode == 0, err.decode()
        writers = [json.loads(sw.chunk_path(out, c).read_text())["writer"]["pid"] for c in range(8)]
        assert set(writers) <= {proc.pid for proc in procs}
        assert not list(out.rglob("*.tmp")) and not list(out.rglob("*.claim"))
        tables.append((out / "results.csv").read_bytes())
    assert all(table == tables[0] for table in tables) and len(tables[0].splitlines()) == 9


def test_compile_cache_serves_a_repeated_run(tmp_path):
    """The CLI fills the cache on its first run (under a JAX-version and CPU key) and
    compiles nothing new on the second; an empty REGIONREACH_COMPILE_CACHE disables it."""
    from regionreach_jax import compile_cache

    cache = tmp_path / "cache"
    args = ["simulate", "--preset", "paper", "--t-final", "0.01", "--quiet", "--compile-cache", str(cache)]
    first = _cli(*args, "--out", str(tmp_path / "a"), timeout=600)
    assert first.returncode == 0, first.stderr
    (folder,) = cache.iterdir()
    assert folder == compile_cache.cache_dir(cache)
    entries = sorted(p.name for p in folder.iterdir())
    assert len(entries) >= 3
    second = _cli(*args, "--out", str(tmp_path / "b"), timeout=600)
    assert second.returncode == 0 and sorted(p.name for p in folder.iterdir()) == entries
    env = dict(os.environ, REGIONREACH_COMPILE_CACHE="", HOME=str(tmp_path / "home"), XDG_CACHE_HOME="")
    off = _cli(
        "simulate", "--preset", "paper", "--t-final", "0.01", "--quiet", "--out", str(tmp_path / "c"), env=env
    )
    assert off.returncode == 0 and not (tmp_path / "home" / ".cache" / "regionreach_jax").exists()
    assert compile_cache.cache_dir("") is None


def test_dask_is_imported_only_when_asked():
    """The default install needs no dask: the package, its sweeps and its CLI never import it."""
    script = (
        "import sys, regionreach_jax, regionreach_jax.sweeps, regionreach_jax.cli\n"
        "from regionreach_jax import cli\n"
        "cli.build_parser().parse_args(['sweep', 'f.toml', '--out', 'o'])\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
