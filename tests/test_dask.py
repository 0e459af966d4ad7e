"""Dask as the sweep engine, on localhost: equal tables, a killed worker, a killed driver,
a poison chunk, and an unreachable scheduler. Tiny sweeps: compiles dominate."""

import concurrent.futures
import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

distributed = pytest.importorskip("distributed")

from regionreach_jax import dask_cluster  # noqa: E402
from regionreach_jax import sweeps as sw  # noqa: E402

# paper-stabilized never escapes, so every member steps the whole horizon: 1 s is about
# 0.15 s of stepping per one-member chunk, long enough to kill a worker inside one.
SWEEP_TOML = (
    'base = "paper-stabilized"\n[overrides]\nt_final = 1.0\nsave_every = 100\n'
    '[axes]\n"gains.eta" = { linspace = [0.5, 8.0, 6] }\n'
)
NUM_CHUNKS = 6  # --chunk-size 1


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("dask") / "stabilized.toml"
    path.write_text(SWEEP_TOML)
    return path


@pytest.fixture(scope="module")
def reference(sweep_file, tmp_path_factory):
    """results.csv of the sweep in this process, on its one device."""
    out = tmp_path_factory.mktemp("reference")
    sw.sweep(sw.load_sweep(sweep_file), out, chunk_size=1)
    return (out / "results.csv").read_bytes()


@pytest.fixture(scope="module")
def client():
    """2 workers x 1 device, sharing the test session's compile cache."""
    with dask_cluster.local_cluster(2, devices_per_worker=1) as cluster, distributed.Client(cluster) as c:
        yield c


def test_two_workers_give_the_single_process_table(client, sweep_file, reference, tmp_path):
    rows = sw.sweep(sw.load_sweep(sweep_file), tmp_path, chunk_size=1, executor=client.get_executor())
    assert (tmp_path / "results.csv").read_bytes() == reference and len(rows) == NUM_CHUNKS
    state = sw.read_state(tmp_path)
    assert state["layout"] == {"backend": "cpu", "local_devices": 1, "member_block": 1, "queue_block": 1}
    writers = {json.loads(sw.chunk_path(tmp_path, c).read_text())["writer"]["pid"] for c in range(NUM_CHUNKS)}
    workers = set(client.run(os.getpid).values())
    assert writers <= workers and os.getpid() not in writers


def test_sigkilled_worker_its_chunk_reruns(client, sweep_file, reference, tmp_path):
    """SIGKILL a worker inside a chunk: the nanny restarts it, the scheduler reruns the
    chunk, and the table is the undisturbed one."""
    spec = sw.load_sweep(sweep_file)
    result, errors = [], []

    def run():
        try:
            result.extend(sw.sweep(spec, tmp_path, chunk_size=1, executor=client.get_executor()))
        except Exception as err:  # noqa: BLE001 - reported below
            errors.append(err)

    runner = threading.Thread(target=run)
    runner.start()
    deadline = time.time() + 300
    busy = []
    while not busy:  # a worker that is running a chunk task
        assert time.time() < deadline and runner.is_alive(), errors
        busy = [w for w, keys in client.processing().items() if any("chunk_task" in str(k) for k in keys)]
        time.sleep(0.02)
    done_before = {c for c in range(NUM_CHUNKS) if sw.chunk_path(tmp_path, c).exists()}
    victim = client.run(os.getpid, workers=busy[:1])[busy[0]]
    os.kill(victim, signal.SIGKILL)
    runner.join(300)
    assert not runner.is_alive() and not errors, errors
    assert (tmp_path / "results.csv").read_bytes() == reference and len(done_before) < NUM_CHUNKS
    client.wait_for_workers(2, timeout=60)  # the nanny brought a fresh worker up
    assert victim not in client.run(os.getpid).values()


def _command(sweep_file, out, *extra):
    return [sys.executable, "-m", "regionreach_jax.cli", "sweep", str(sweep_file), "--out", str(out)] + [
        "--chunk-size",
        "1",
        "--dask",
        "local:2",
        "--quiet",
        *extra,
    ]


def _chunks(out):
    return {
        p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted((out / "chunks").glob("chunk_*.json"))
    }


def test_killed_driver_resumes_without_losing_or_repeating(sweep_file, reference, tmp_path):
    """SIGKILL the CLI driver (and its local cluster) once a chunk is on disk; the rerun
    keeps those chunks untouched, runs only the others, and ends with the same table."""
    proc = subprocess.Popen(
        _command(sweep_file, tmp_path), start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    deadline = time.time() + 300
    while not (tmp_path / "chunks").exists() or not _chunks(tmp_path):
        assert proc.poll() is None and time.time() < deadline, proc.stderr.read().decode()
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = _chunks(tmp_path)
    assert 1 <= len(before) < NUM_CHUNKS and not (tmp_path / "results.csv").exists()
    done = subprocess.run(_command(sweep_file, tmp_path), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    after = _chunks(tmp_path)
    assert {name: after[name] for name in before} == before  # not rewritten
    assert len(after) == NUM_CHUNKS and (tmp_path / "results.csv").read_bytes() == reference


def test_poison_chunk_fails_alone(sweep_file, reference, tmp_path):
    """A chunk that SIGKILLs every worker that runs it: the CLI names it, exits 1, and every
    other chunk is on disk; the rerun (healthy now) runs only that chunk."""
    env = dict(
        os.environ, REGIONREACH_FAULT_KILL_CHUNKS="2", DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES="1"
    )
    failed = subprocess.run(
        _command(sweep_file, tmp_path), capture_output=True, text=True, env=env, timeout=600
    )
    assert failed.returncode == 1, failed.stderr
    assert "1 of 6 chunks failed (2)" in failed.stderr and "chunk 2: KilledWorker" in failed.stderr
    before = _chunks(tmp_path)
    assert sorted(before) == [f"chunk_{c:05d}.json" for c in range(NUM_CHUNKS) if c != 2]
    done = subprocess.run(_command(sweep_file, tmp_path), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert {name: _chunks(tmp_path)[name] for name in before} == before
    assert (tmp_path / "results.csv").read_bytes() == reference


class KilledWorker(Exception):
    """Named as Dask's error for a task whose worker died."""


class _DyingWorkers(concurrent.futures.Executor):
    """Runs each task here when it is submitted; ``before[c]`` times chunk ``c``'s worker dies
    before running it (as a chunk queued behind a poison chunk does), ``after[c]`` times it
    dies once the chunk's record is written."""

    def __init__(self, before=(), after=()):
        self.before, self.after, self.runs = dict(before), dict(after), {}

    def submit(self, fn, *args):
        future = concurrent.futures.Future()
        if fn is not sw.chunk_task:
            future.set_result(fn(*args))
            return future
        chunk = args[2]
        if self.before.get(chunk, 0) > 0:
            self.before[chunk] -= 1
            future.set_exception(KilledWorker(f"chunk {chunk}'s worker died"))
            return future
        sw.run_chunk(*args)  # not chunk_task: this process' JAX set-up is the tests'
        self.runs[chunk] = self.runs.get(chunk, 0) + 1
        if self.after.get(chunk, 0) > 0:
            self.after[chunk] -= 1
            future.set_exception(KilledWorker(f"chunk {chunk}'s worker died after it"))
        else:
            future.set_result({})
        return future


def test_chunks_lost_beside_a_poison_chunk_rerun_alone(sweep_file, reference, tmp_path):
    """Chunk 2 kills every worker; chunk 4 was lost with one of them, and chunk 5's worker
    died after writing it: only chunk 2 is named, 4 runs once more, 5 is not repeated."""
    spec = sw.load_sweep(sweep_file)
    dying = _DyingWorkers(before={2: 99, 4: 1}, after={5: 1})
    with pytest.raises(sw.ChunksFailed, match=r"1 of 6 chunks failed \(2\)") as failed:
        sw.sweep(spec, tmp_path, chunk_size=1, executor=dying)
    assert list(failed.value.failures) == [2] and "KilledWorker" in failed.value.failures[2]
    assert dying.runs == {0: 1, 1: 1, 3: 1, 4: 1, 5: 1}
    rows = sw.sweep(spec, tmp_path, chunk_size=1, executor=_DyingWorkers())
    assert len(rows) == NUM_CHUNKS and (tmp_path / "results.csv").read_bytes() == reference


def test_unreachable_scheduler_is_named_quickly():
    start = time.perf_counter()
    with pytest.raises(ValueError, match=r"--dask tcp://127.0.0.1:9: no Dask scheduler answered within 1 s"):
        with dask_cluster.client("tcp://127.0.0.1:9", timeout=1):
            pass
    assert time.perf_counter() - start < 30


def test_worker_environment_sets_devices_and_cache(monkeypatch):
    monkeypatch.setenv(
        "XLA_FLAGS", "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=8"
    )
    env = dask_cluster.worker_environment(3, cache="/some/cache")
    assert env["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=3"
    assert env["REGIONREACH_COMPILE_CACHE"] == "/some/cache"
    assert dask_cluster.worker_environment(1, cache="")["REGIONREACH_COMPILE_CACHE"] == ""
