"""A sweep's output folder: its state file, chunk records published exclusively, claims
for processes sharing the folder, and ``results.csv``.

:func:`plan` writes the state (what every chunk must be computed with) and lists pending
chunks; a chunk record is written through a unique temporary name and published with an
exclusive link (:func:`publish`), so racing writers never both write one; :func:`collect`
writes the table from the records.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import pathlib
import socket
import threading
import time
import uuid
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from .ensemble import default_chunk_size, lane_count, member_block, queue_block
from .simulation import RECHECK_DEFAULTS

if TYPE_CHECKING:  # annotations only: the sweep file sits above its storage
    from .sweeps import SweepSpec


STATE_FILE = "sweep_state.json"


CLAIM_LEASE_S = 120.0
"""A claim on a chunk (processes sharing a folder without a scheduler) whose holder on
another host has not refreshed it for this long is taken over; its holder refreshes it every
quarter lease from a heartbeat thread. On the same host a claim is taken over once its
process has died."""
UNREADABLE_CLAIM_S = 5.0
"""A claim that does not parse (its writer died mid-write, or a disk filled) is taken over
after this long: claims are linked into place whole, so it can never become readable."""


class ChunksFailed(RuntimeError):
    """Some chunks of a sweep raised or killed their worker; every other chunk is on disk.

    Attributes:
      failures: chunk id -> the error's text.
    """

    def __init__(self, out: pathlib.Path, failures: dict[int, str], num_chunks: int):
        self.failures = dict(sorted(failures.items()))
        lines = [f"chunk {c}: {text}" for c, text in self.failures.items()]
        super().__init__(
            f"{len(failures)} of {num_chunks} chunks failed ({_id_ranges(self.failures)}); the other "
            f"{num_chunks - len(failures)} are written in {out}/chunks/, and rerunning the same command "
            "retries only the failed ones:\n  " + "\n  ".join(lines)
        )


def _id_ranges(ids) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    ids = sorted(ids)
    spans, start = [], None
    for k, c in enumerate(ids):
        if start is None:
            start = c
        if k + 1 == len(ids) or ids[k + 1] != c + 1:
            spans.append(f"{start}" if start == c else f"{start}-{c}")
            start = None
    return ", ".join(spans)


def host_devices() -> dict:
    """This process' devices, as a sweep's layout records them (an executor's workers are
    asked for theirs before a sweep is planned)."""
    return {
        "backend": jax.default_backend(),
        "local_devices": len(jax.local_devices()),
        "lanes": lane_count(),
    }


def device_layout(
    chunk: int, backend: str, local_devices: int, recheck: bool = False, lanes: int = 1
) -> dict:
    """How :func:`run_members` lays a chunk of ``chunk`` members out on ``local_devices``
    devices stepped in ``lanes`` (:func:`~regionreach_jax.ensemble.lane_count`): the width of
    the member blocks one device steps together (what changes the compiled program, and so
    the last digit of some results); with ``recheck``, also the recheck queue's
    (:func:`run_queue`)."""
    per_device = -(-chunk // min(local_devices, chunk))
    block = member_block(per_device, backend, lanes)
    layout = {"backend": backend, "local_devices": local_devices, "member_block": block}
    if recheck:
        layout["queue_block"] = queue_block(block, backend)
    return layout


def _hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def sweep_digest(spec: SweepSpec) -> str:
    """A hash of everything that defines a sweep's members: its file, the resolved base, the
    recheck and initial-condition settings, and every axis value."""
    if spec.digest is not None:
        return spec.digest
    h = hashlib.sha256()
    # A recheck by default is hashed as such, so that a float32 run (which leaves it out,
    # SweepSpec.for_dtype) meets its folder's float64 plan at the dtype check, named.
    recheck = ["default", RECHECK_DEFAULTS] if spec.recheck_by_default else spec.recheck
    head = {"source": spec.source, "recheck": recheck, "ic": spec.ic, "members": spec.num_members}
    h.update((spec.base.to_toml() + json.dumps(head, sort_keys=True)).encode())
    for key, values in spec.axes.items():
        h.update(key.encode())
        try:  # numbers: their bytes (fast for a million members)
            h.update(np.asarray(values, dtype=float).tobytes())
        except (TypeError, ValueError):
            h.update(json.dumps(values).encode())
    return h.hexdigest()


def folder_state(spec: SweepSpec, chunk: int, dtype_name: str, layout: dict) -> dict:
    """The sweep state: what every chunk in a folder must have been computed with."""
    sweep_hash = sweep_digest(spec)
    setup = f"chunk={chunk} dtype={dtype_name} layout={json.dumps(layout, sort_keys=True)}"
    return {
        "fingerprint": _hash(sweep_hash + setup),
        "sweep": sweep_hash,
        "num_members": spec.num_members,
        "chunk_size": chunk,
        "num_chunks": -(-spec.num_members // chunk),
        "dtype": dtype_name,
        "layout": layout,
    }


def check_state(previous: dict, wanted: dict, out: pathlib.Path) -> None:
    if previous.get("fingerprint") == wanted["fingerprint"]:
        return
    if "layout" not in previous:
        differences = ["an older version of regionreach_jax (another chunk format)"]
    elif previous.get("sweep") != wanted["sweep"]:
        differences = ["a different sweep file, base scenario or recheck setting"]
    else:
        differences = [
            f"{name} {previous.get(key)} (here: {wanted[key]})"
            for key, name in (("chunk_size", "chunk size"), ("dtype", "dtype"), ("layout", "device layout"))
            if previous.get(key) != wanted[key]
        ]
    hint = ""
    if previous.get("layout") != wanted["layout"]:
        hint = (
            "; results computed on different layouts can differ in the last digit, so they are "
            "never mixed: give the same devices per process (XLA_FLAGS="
            "--xla_force_host_platform_device_count=K, or --dask local:N)"
        )
        block = (previous.get("layout") or {}).get("member_block")
        if block is not None and block != wanted["layout"].get("member_block"):
            # Folders planned before 2026-12-25 stepped blocks of 32 on a CPU (now at most 48).
            hint += f" and the same member block (REGIONREACH_MEMBER_BLOCK={block})"
    raise ValueError(
        f"{out}: holds chunks of a different sweep setup: {', '.join(differences)}{hint}; "
        "use another --out folder or the same settings"
    )


def _unique_tmp(path: pathlib.Path) -> pathlib.Path:
    """A temporary name no other writer, on this host or another, can pick."""
    return path.with_name(f".{path.name}.{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def write_atomic(path: pathlib.Path, text: str) -> None:
    """Replace ``path``'s content at once (readers see the old or the new text, never half)."""
    tmp = _unique_tmp(path)
    tmp.write_text(text)
    tmp.replace(path)


def publish(path: pathlib.Path, text: str) -> bool:
    """Create ``path`` with ``text`` unless it exists; atomic, and only one of several
    concurrent writers wins. Returns whether this call wrote it."""
    tmp = _unique_tmp(path)
    tmp.write_text(text)
    try:
        os.link(tmp, path)  # fails if path exists: exactly one writer
        return True
    except FileExistsError:
        return False
    except OSError:  # a filesystem without hard links: nearly as good
        if path.exists():
            return False
        tmp.replace(path)
        return True
    finally:
        tmp.unlink(missing_ok=True)


def chunk_path(out_dir, chunk_id: int) -> pathlib.Path:
    return pathlib.Path(out_dir) / "chunks" / f"chunk_{chunk_id:05d}.json"


def read_state(out_dir) -> dict:
    """A planned sweep folder's state (chunk size, chunk count, dtype, device layout)."""
    path = pathlib.Path(out_dir) / STATE_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: not a sweep folder (`regionreach sweep FILE --out DIR`)")
    return json.loads(path.read_text())


@dataclasses.dataclass(frozen=True)
class Plan:
    """A sweep's output folder, ready for chunks (see :func:`plan`).

    Attributes:
      out: the folder.
      state: what every chunk must be computed with (``chunk_size``, ``num_chunks``,
        ``dtype``, ``layout``, ``fingerprint``), as saved in ``sweep_state.json``.
      pending: ids of the chunks not on disk when planned.
    """

    out: pathlib.Path
    state: dict
    pending: tuple[int, ...]

    @property
    def num_chunks(self) -> int:
        return self.state["num_chunks"]

    def members(self, chunk_id: int) -> list[int]:
        return chunk_members(chunk_id, self.state["chunk_size"], self.state["num_members"])


def chunk_size_for(
    spec: SweepSpec, chunk_size: int | None, local_devices: int, backend: str | None = None
) -> int:
    """The members per chunk: ``chunk_size``, or from memory; the base must be sweepable."""
    cfg = spec.base.config()
    if cfg.uses_neighbor_list:
        raise ValueError(
            "options.interactions: sweeps batch members on all pairs (neighbour lists are for single "
            f"large runs); set options.interactions = 'all-pairs' for this {cfg.num_robots}-robot base"
        )
    chunk = chunk_size or default_chunk_size(spec.num_members, cfg.num_robots, local_devices, backend)
    if chunk < 1:
        raise ValueError(f"chunk_size: must be >= 1, got {chunk}")
    return chunk


def chunk_members(chunk_id: int, chunk: int, num_members: int) -> list[int]:
    return list(range(chunk_id * chunk, min((chunk_id + 1) * chunk, num_members)))


def plan(spec: SweepSpec, out_dir, *, chunk_size: int | None = None, dtype=None, devices: dict | None = None):
    """Prepare ``out_dir`` for a sweep and list its pending chunks.

    Writes the sweep state (``sweep_state.json``: chunk size, dtype, device layout and their
    fingerprint), the sweep file and the resolved base scenario, each atomically; several
    processes may plan the same folder at once. A folder that holds chunks of another setup
    (another sweep, chunk size, dtype or device layout) is refused with the differences named.

    ``devices``: ``{"backend", "local_devices", "lanes"}`` of the processes that will run the chunks
    (default: this one's, :func:`host_devices`).
    """
    dtype_name = jnp.dtype(dtype or jnp.result_type(float)).name
    spec = spec.for_dtype(dtype_name)
    devices = devices or host_devices()
    chunk = chunk_size_for(spec, chunk_size, devices["local_devices"], devices["backend"])
    layout = device_layout(chunk, **devices, recheck=spec.recheck is not None)
    wanted = folder_state(spec, chunk, dtype_name, layout)
    out = pathlib.Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    if not publish(out / STATE_FILE, json.dumps(wanted, indent=1)):
        check_state(read_state(out), wanted, out)
    write_atomic(out / "sweep.toml", spec.source)
    write_atomic(out / "base_scenario.toml", spec.base.to_toml())
    pending = tuple(c for c in range(wanted["num_chunks"]) if not chunk_path(out, c).exists())
    return Plan(out, wanted, pending)


def collect(spec: SweepSpec | None, out_dir) -> list[dict]:
    """Write ``results.csv`` from a sweep folder's chunks and return its rows, or raise an
    error naming the missing chunks. ``spec`` (optional) must be the folder's sweep."""
    out = pathlib.Path(out_dir)
    state = read_state(out)
    if spec is not None and state["sweep"] != sweep_digest(spec.for_dtype(state["dtype"])):
        raise ValueError(f"{out}: holds chunks of a different sweep file, base scenario or recheck setting")
    missing = [c for c in range(state["num_chunks"]) if not chunk_path(out, c).exists()]
    if missing:
        raise ValueError(
            f"{out}: {len(missing)} of {state['num_chunks']} chunks missing "
            f"(chunk ids {_id_ranges(missing)}); "
            "run the processes that own them, or the sweep again with the same --out, to finish them"
        )
    rows = present_rows(out, state)
    write_table(rows, out / "results.csv")
    return rows


def present_rows(out: pathlib.Path, state: dict) -> list[dict]:
    paths = (chunk_path(out, c) for c in range(state["num_chunks"]))
    return [row for path in paths if path.exists() for row in json.loads(path.read_text())["rows"]]


class Claims:
    """Advisory claims on chunks for processes that share a folder without a scheduler, so
    they split the work as it goes instead of by a fixed rule (no stragglers, no holes left
    by a dead process). Correctness never rests on them: :func:`run_chunk` publishes
    exclusively. A claim is ``chunk_NNNNN.claim``, created exclusively, holding its host and
    pid; see :data:`CLAIM_LEASE_S` for when a claim is taken over."""

    def __init__(self, out: pathlib.Path, lease: float = CLAIM_LEASE_S):
        self.out, self.lease = out, lease
        self.me = {"host": socket.gethostname(), "pid": os.getpid()}
        self.held: set[int] = set()
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.heartbeat = threading.Thread(target=self._refresh, daemon=True)
        self.heartbeat.start()

    def path(self, chunk_id: int) -> pathlib.Path:
        return chunk_path(self.out, chunk_id).with_suffix(".claim")

    def _refresh(self):
        while not self.stop.wait(self.lease / 4):
            with self.lock:
                for c in self.held:
                    self.path(c).touch()

    def _stale(self, path: pathlib.Path) -> bool:
        try:
            age = time.time() - path.stat().st_mtime
            text = path.read_text()
        except OSError:  # just released
            return False
        try:
            holder = json.loads(text)
        except ValueError:  # claims appear whole (try_claim), so this one's writer failed
            return age > UNREADABLE_CLAIM_S
        if holder.get("host") == self.me["host"]:
            if holder.get("pid") == os.getpid():  # a claim of an earlier process with our pid
                return True
            try:
                os.kill(holder["pid"], 0)
            except ProcessLookupError:
                return True
            except PermissionError:
                pass
            return False
        return age > self.lease

    def try_claim(self, chunk_id: int) -> bool:
        path = self.path(chunk_id)
        if path.exists() and self._stale(path):
            grave = _unique_tmp(path)
            try:
                path.rename(grave)  # only one process takes a stale claim over
                grave.unlink()
            except FileNotFoundError:
                return False
        # Written whole, then published (exclusive, like O_EXCL): a process killed between
        # creating a claim and writing it left an empty claim nobody took over.
        if not publish(path, json.dumps(self.me)):
            return False
        with self.lock:
            self.held.add(chunk_id)
        return True

    def release(self, chunk_id: int):
        with self.lock:
            self.held.discard(chunk_id)
        self.path(chunk_id).unlink(missing_ok=True)

    def close(self):
        self.stop.set()
        for c in list(self.held):
            self.release(c)


def write_table(rows: list[dict], path) -> None:
    """``results.csv`` (and ``results.parquet`` when pyarrow is installed)."""
    path = pathlib.Path(path)
    columns = list(rows[0])
    tmp = _unique_tmp(path)  # processes sharing a sweep may both write
    with tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row[k] is None else row[k]) for k in columns})
    tmp.replace(path)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return
    parquet = path.with_suffix(".parquet")
    tmp = _unique_tmp(parquet)
    pq.write_table(pa.Table.from_pylist(rows), tmp)
    tmp.replace(parquet)


__all__ = [
    "STATE_FILE",
    "CLAIM_LEASE_S",
    "ChunksFailed",
    "Plan",
    "Claims",
    "plan",
    "chunk_path",
    "read_state",
    "publish",
    "collect",
    "write_table",
    "sweep_digest",
    "device_layout",
    "host_devices",
]
