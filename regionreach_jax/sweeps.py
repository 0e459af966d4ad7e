"""Batched gain sweeps: a base scenario plus axes, run as one compiled, batched ensemble.

A sweep file (TOML) names a base scenario (a preset or a scenario file relative to the
sweep file), overrides applied to it, and axes of dotted scenario keys. Members are the
cartesian product of the axes (``grid``), their i-th values (``zip``) or ``samples`` random
draws (``random``). Initial conditions can be one more axis: seeded perturbations of x0 and
v0, each kept more than r apart.

This module holds the sweep file, its members and their result rows; the rest lives below
it: every member differs from the others only in array values (``Params``), so a chunk of
members runs as one compiled ensemble (:mod:`ensemble`); a sweep with an output folder is
planned, published chunk by chunk and collected there (:mod:`chunks`), and its chunks run
in this process, on an executor (Dask) or as a Slurm share (:mod:`executors`). An
interrupted sweep rerun with the same folder skips finished chunks and ends with the same
table. A member that diverges or crosses the barrier is frozen and reported; it never
spoils the other members of its chunk, and a chunk whose members have all stopped stops
stepping.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import os
import pathlib
import signal
import socket
import time
import tomllib

import jax
import jax.numpy as jnp
import numpy as np

from . import executors, integrate, metrics, simulation
from . import graph as graph_lib
from . import members as members_lib
from .chunks import (
    ChunksFailed,
    Plan,
    check_state,
    chunk_members,
    chunk_path,
    chunk_size_for,
    collect,
    device_layout,
    folder_state,
    host_devices,
    plan,
    present_rows,
    publish,
    read_state,
    sweep_digest,
    write_table,
)
from .controller import Params
from .ensemble import (
    metric_rows,
    queue_block,
    queue_programs,
    run_members,
    run_queue,
    stack_members,
)
from .executors import slurm_process
from .scenario import PRESETS, Scenario, load_scenario, preset

MODES = ("grid", "zip", "random")
_AXIS_KINDS = ("values", "linspace", "logspace", "uniform", "loguniform")
STATUS_COLUMN = "status"
IC_AXIS = "initial_conditions"
MAX_MEMBERS = 2_000_000
"""Default cap on a sweep's members (and any one axis' count), checked before anything is
allocated: a typo such as ``linspace = [1, 2, 1e12]`` gets an error, not a MemoryError. Each
member's values are held in memory (tens of bytes per axis), so 2e6 members of 8 axes take
about 0.5 GB; a sweep file raises the cap with a top-level ``max_members = N``."""


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep file.

    Attributes:
      base: the base scenario with the overrides applied.
      axes: axis key -> list of member values, in expansion order (one entry per member).
      num_members: B.
      source: the sweep file's text (saved beside the results).
      ic: initial-condition perturbation settings (``perturbations``, ``x_scale``,
        ``v_scale``, ``seed``); member values of the ``initial_conditions`` axis index them.
      recheck: ``None``, or the adaptive integrator's options (``integrator``, ``rtol``,
        ``atol``, ``dt_min``, ``dt_max``, ``max_steps``) with which every member that stops
        under RK4 is rerun; its verdict then is the member's ``status``.
      recheck_by_default: the file did not ask for the recheck (no ``recheck`` key): it is
        on wherever it can run, and a float32 sweep leaves it out (:meth:`for_dtype`).
      first_member, digest: set by :meth:`subset` only (the axes then start at member
        ``first_member``; ``digest`` is the whole sweep's, see :func:`sweep_digest`).
    """

    base: Scenario
    axes: dict
    num_members: int
    source: str
    ic: dict
    recheck: dict | None = None
    recheck_by_default: bool = False
    first_member: int = 0
    digest: str | None = None

    def for_dtype(self, dtype) -> SweepSpec:
        """The sweep as it runs in ``dtype``: float32 leaves out a recheck the file did not
        ask for (its rtol of 1e-8 is below float32's round-off), as ``simulate --f32`` does."""
        if self.recheck_by_default and jnp.dtype(dtype) != jnp.float64:
            return dataclasses.replace(self, recheck=None)
        return self

    def recheck_scenario(self) -> Scenario:
        """The base with the recheck's adaptive integrator (``recheck`` must be set)."""
        return self.base.replace(**{f"options.{k}": v for k, v in self.recheck.items()})

    def member_overrides(self, index: int) -> dict:
        return {key: self.axis_value(key, index) for key in self.axes if key != IC_AXIS}

    def axis_value(self, key: str, index: int):
        """Member ``index``'s value on axis ``key``."""
        return self.axes[key][index - self.first_member]

    def subset(self, start: int, stop: int) -> SweepSpec:
        """The same sweep holding only members ``start..stop-1``'s axis values: what one
        chunk's task needs (a million-member sweep's axes are tens of MB; a chunk's, kB)."""
        axes = {k: v[start - self.first_member : stop - self.first_member] for k, v in self.axes.items()}
        return dataclasses.replace(self, axes=axes, first_member=start, digest=sweep_digest(self))


def _check_count(name: str, count: int, limit: int):
    if count > limit:
        raise ValueError(
            f"{name}: {count:,} members exceed the sweep limit of {limit:,} "
            "(set max_members = N at the top of the sweep file to allow more)"
        )


def _axis_values(key, spec, mode, rng, samples, limit):
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in _AXIS_KINDS:
        raise ValueError(f"axes.{key}: expected one of {{{', '.join(_AXIS_KINDS)} = ...}}, got {spec!r}")
    kind, arg = next(iter(spec.items()))
    if kind == "values":
        if not isinstance(arg, list) or not arg:
            raise ValueError(f"axes.{key}.values: expected a non-empty list")
        return list(arg)
    if not isinstance(arg, list) or not all(
        isinstance(a, (int, float)) and not isinstance(a, bool) for a in arg
    ):
        raise ValueError(f"axes.{key}.{kind}: expected a list of numbers, got {arg!r}")
    if kind in ("linspace", "logspace"):
        if len(arg) != 3:
            raise ValueError(f"axes.{key}.{kind}: expected [start, stop, count], got {arg!r}")
        start, stop, count = arg
        if count != int(count) or count < 1:
            raise ValueError(f"axes.{key}.{kind}: count must be a positive integer, got {count!r}")
        _check_count(f"axes.{key}.{kind}", int(count), limit)
        fn = np.linspace if kind == "linspace" else np.logspace
        return fn(start, stop, int(count)).tolist()
    if mode != "random":
        raise ValueError(f"axes.{key}.{kind}: random ranges need mode = 'random'")
    if len(arg) != 2 or not arg[0] < arg[1]:
        raise ValueError(f"axes.{key}.{kind}: expected [low, high] with low < high, got {arg!r}")
    if kind == "uniform":
        return rng.uniform(arg[0], arg[1], samples).tolist()
    if arg[0] <= 0:
        raise ValueError(f"axes.{key}.loguniform: bounds must be > 0, got {arg!r}")
    return np.exp(rng.uniform(np.log(arg[0]), np.log(arg[1]), samples)).tolist()


def base_scenario(data: dict, base_dir: pathlib.Path | None = None) -> Scenario:
    """The ``base`` (a preset name or a scenario file relative to ``base_dir``) of a sweep or
    tune file, with its ``[overrides]`` applied."""
    base_name = data.get("base", "paper")
    if not isinstance(base_name, str):
        raise ValueError(f"base: expected a preset name or a scenario path, got {base_name!r}")
    if base_name in PRESETS:
        base = preset(base_name)
    else:
        path = (base_dir or pathlib.Path.cwd()) / base_name
        if not path.exists():
            raise ValueError(f"base: {base_name!r} is neither a preset ({sorted(PRESETS)}) nor a file")
        base = load_scenario(path)
    overrides = data.get("overrides", {})
    if not isinstance(overrides, dict):
        raise ValueError("overrides: expected a table of dotted scenario keys")
    return base.replace(**_flatten(overrides))


def parse_sweep(data: dict, *, source: str = "", base_dir: pathlib.Path | None = None) -> SweepSpec:
    """Validate a sweep dict and expand its members.

    Raises:
      ValueError: naming the offending key (unknown field, empty axis, bad count, a value
        that makes the scenario invalid, an axis that changes the static structure).
    """
    known = {"base", "mode", "samples", "seed", "max_members", "overrides", "axes"}
    known |= {"initial_conditions", "recheck"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"{unknown[0]}: unknown sweep key (known: {sorted(known)})")
    base = base_scenario(data, base_dir)
    mode = data.get("mode", "grid")
    if mode not in MODES:
        raise ValueError(f"mode: {mode!r} is not one of {list(MODES)}")
    seed = data.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ValueError(f"seed: expected an integer, got {seed!r}")
    limit = data.get("max_members", MAX_MEMBERS)
    if not isinstance(limit, int) or isinstance(limit, bool) or limit < 1:
        raise ValueError(f"max_members: expected a positive integer, got {limit!r}")
    samples = data.get("samples")
    if mode == "random":
        if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
            raise ValueError(f"samples: mode = 'random' needs a positive integer count, got {samples!r}")
        _check_count("samples", samples, limit)
    elif samples is not None:
        raise ValueError("samples: only used with mode = 'random'")
    axes_in = data.get("axes", {})
    if not isinstance(axes_in, dict):
        raise ValueError("axes: expected a table")
    rng = np.random.default_rng(seed)
    raw = {key: _axis_values(key, spec, mode, rng, samples, limit) for key, spec in axes_in.items()}
    ic = _parse_ic(data.get("initial_conditions", {}))
    _check_count("initial_conditions.perturbations", ic["perturbations"], limit)
    if ic["perturbations"] > 0:
        raw[IC_AXIS] = list(range(ic["perturbations"]))
    if not raw:
        raise ValueError("axes: a sweep needs at least one axis (or initial_conditions.perturbations > 0)")
    if mode == "grid":
        counts = {k: len(v) for k, v in raw.items()}
        if math.prod(counts.values()) > limit:
            product = " x ".join(f"{k} ({n:,})" for k, n in counts.items())
            _check_count(f"mode = 'grid', axes {product}", math.prod(counts.values()), limit)
        keys = list(raw)
        combos = list(itertools.product(*(raw[k] for k in keys)))
        axes = {k: [c[i] for c in combos] for i, k in enumerate(keys)}
    elif mode == "zip":
        lengths = {k: len(v) for k, v in raw.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"axes: mode = 'zip' needs axes of equal length, got {lengths}")
        axes = raw
    else:
        axes = {
            k: (v if len(v) == samples else [v[i % len(v)] for i in rng.integers(0, len(v), samples)])
            for k, v in raw.items()
        }
        if IC_AXIS in axes:
            axes[IC_AXIS] = [int(i) for i in rng.integers(0, ic["perturbations"], samples)]
    num = len(next(iter(axes.values())))
    by_default = "recheck" not in data
    recheck = default_recheck(base) if by_default else _parse_recheck(data["recheck"], base)
    spec = SweepSpec(
        base=base,
        axes=axes,
        num_members=num,
        source=source,
        ic=dict(ic, seed=seed),
        recheck=recheck,
        recheck_by_default=by_default and recheck is not None,
    )
    for key in axes:  # validate each axis' values once through the scenario checks
        if key == IC_AXIS:
            continue
        values = axes[key]
        if "." in key and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
            # Each scenario check on one number in a table is an interval: its extremes decide.
            values = [min(values), max(values)]
        for value in {json.dumps(v) for v in values}:
            try:
                base.replace(**{key: json.loads(value)})
            except ValueError as err:
                raise ValueError(f"axes.{key}: value {json.loads(value)!r} is invalid: {err}") from None
    return spec


RECHECK_DEFAULTS = simulation.RECHECK_DEFAULTS
_parse_recheck = simulation.recheck_options


def default_recheck(base: Scenario) -> dict | None:
    """A sweep file without a ``recheck`` key rechecks its RK4 stops (the default options),
    unless its base already runs an adaptive pair or sums over a neighbour list (the adaptive
    pairs run over all pairs), as ``regionreach simulate`` does."""
    cfg = base.config()
    if cfg.adaptive or cfg.uses_neighbor_list:
        return None
    return _parse_recheck(True, base)


def with_recheck(spec: SweepSpec, options: dict | bool = True) -> SweepSpec:
    """``spec`` with the recheck set as asked (``options``: ``True``, ``False`` or a table as
    in a sweep file's ``[recheck]``)."""
    recheck = _parse_recheck(options, spec.base)
    return dataclasses.replace(spec, recheck=recheck, recheck_by_default=False)


def _flatten(table: dict, prefix: str = "") -> dict:
    """``{"gains": {"eta": 1}}`` or ``{"gains.eta": 1}`` -> ``{"gains.eta": 1}``."""
    out = {}
    for key, value in table.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(_flatten(value, full + "."))
        else:
            out[full] = value
    return out


def _parse_ic(table) -> dict:
    known = {"perturbations", "x_scale", "v_scale"}
    if not isinstance(table, dict) or set(table) - known:
        raise ValueError(
            f"initial_conditions: unknown key {sorted(set(table) - known)} (known: {sorted(known)})"
        )
    count = table.get("perturbations", 0)
    if not isinstance(count, int) or isinstance(count, bool) or count < 0:
        raise ValueError(f"initial_conditions.perturbations: expected a count >= 0, got {count!r}")
    scales = {k: table.get(k, 0.1) for k in ("x_scale", "v_scale")}
    for k, v in scales.items():
        if not isinstance(v, (int, float)) or v < 0:
            raise ValueError(f"initial_conditions.{k}: expected a number >= 0, got {v!r}")
    return {"perturbations": count, **scales}


def read_toml(path) -> tuple[dict, str, pathlib.Path]:
    """``(data, text, folder)`` of a sweep or tune file, with a clear error for bad TOML."""
    path = pathlib.Path(path)
    text = path.read_text()
    try:
        return tomllib.loads(text), text, path.parent
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not a valid TOML file: {err}") from None


def load_sweep(path) -> SweepSpec:
    data, text, folder = read_toml(path)
    return parse_sweep(data, source=text, base_dir=folder)


def perturbed_initial_conditions(base: Scenario, ic: dict, index: int):
    """x0, v0 of perturbation ``index``: Gaussian offsets, redrawn until all pairs exceed r."""
    x0 = np.asarray(base.data["robots"]["x0"], float)
    v0 = np.asarray(base.data["robots"]["v0"], float)
    r = base.data["collision"]["r"]
    rng = np.random.default_rng([ic["seed"], index])
    for _ in range(1000):
        x = x0 + ic["x_scale"] * rng.standard_normal(x0.shape)
        d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.diag(np.full(len(x), np.inf))
        if d.min() > r:
            return x.tolist(), (v0 + ic["v_scale"] * rng.standard_normal(v0.shape)).tolist()
    raise ValueError("initial_conditions.x_scale: could not keep perturbed robots more than r apart")


def member_scenario(spec: SweepSpec, index: int) -> Scenario:
    """The full scenario of member ``index`` (what a single run of it would use)."""
    overrides = spec.member_overrides(index)
    if IC_AXIS in spec.axes:
        x0, v0 = perturbed_initial_conditions(spec.base, spec.ic, spec.axis_value(IC_AXIS, index))
        overrides.update({"robots.x0": x0, "robots.v0": v0})
    return spec.base.replace(**overrides)


def member_params(spec: SweepSpec, indices, dtype) -> Params:
    """Stacked ``Params`` of the given members, laid out member-minor: every float leaf gets
    a trailing member axis ``[..., B]``; the graph's structure (``senders``, ``receivers``)
    is shared and must be the same for every member.

    Built as arrays from the axis columns (:func:`members.build`) where every axis is a
    number laid into one leaf; otherwise one scenario is resolved per member."""
    indices = list(indices)
    columns = {key: [spec.axis_value(key, i) for i in indices] for key in spec.axes if key != IC_AXIS}
    x0 = v0 = None
    graph_from_positions = spec.base.data["graph"]["kind"] in graph_lib.POSITION_BUILDERS
    if IC_AXIS in spec.axes and not graph_from_positions:
        starts = {}
        for i in indices:
            draw = spec.axis_value(IC_AXIS, i)
            if draw not in starts:
                starts[draw] = perturbed_initial_conditions(spec.base, spec.ic, draw)
        x0 = np.asarray([starts[spec.axis_value(IC_AXIS, i)][0] for i in indices])
        v0 = np.asarray([starts[spec.axis_value(IC_AXIS, i)][1] for i in indices])
    if IC_AXIS not in spec.axes or not graph_from_positions:
        built = members_lib.build(spec.base, columns, dtype, x0=x0, v0=v0, members=indices)
        if built is not None:
            return built
    return _resolved_member_params(spec, indices, dtype)


def _resolved_member_params(spec: SweepSpec, indices, dtype) -> Params:
    """:func:`member_params` by resolving each member's scenario (any axis)."""
    cfg = spec.base.config()
    stacked = []
    for i in indices:
        scenario = member_scenario(spec, i)
        if scenario.config() != cfg:
            raise ValueError(
                f"member {i}: its axes change the static structure ({scenario.config()} vs {cfg})"
            )
        stacked.append(scenario.params(dtype))
    return stack_members(stacked)


COLUMNS_TAIL = (
    list(metrics.FLOAT_KEYS)
    + list(metrics.INT_KEYS)
    + list(metrics.BOOL_KEYS)
    + ["event_robots", "event_fields", STATUS_COLUMN]
)
RECHECK_COLUMNS = ("rk4_status", "rk4_event_time", "stiffness_hint", "rechecked")
"""Extra columns of a rechecked sweep: RK4's own verdict and event time, ``dt`` times the
Jacobian's estimated spectral radius at RK4's last good state (RK4 is stable up to about
2.8), and whether the member was rerun with the adaptive integrator."""
RK4_STOPS = simulation.RK4_STOPS


def _axis_cell(value):
    return json.dumps(value) if isinstance(value, list) else value


FAULT_ENV = "REGIONREACH_FAULT_KILL_CHUNKS"
"""Fault injection for the tests: a comma-separated list of chunk ids whose run SIGKILLs its
own process (a poison chunk), as a segfault or the out-of-memory killer would."""


def _inject_fault(chunk_id: int) -> None:
    poison = os.environ.get(FAULT_ENV, "")
    if str(chunk_id) in poison.split(","):
        os.kill(os.getpid(), signal.SIGKILL)


def run_chunk(spec: SweepSpec, out_dir, chunk_id: int) -> dict:
    """Run chunk ``chunk_id`` of a planned sweep (:func:`plan`) and write it; idempotent.

    A chunk already on disk is read, not rerun. A new one is written through a temporary
    name unique to this writer and published with an exclusive link, so of several writers
    racing on one chunk exactly one writes it and the others count it done. The chunk is
    refused unless this process' device layout and dtype are the ones the folder was
    planned with.

    Returns the chunk's record: ``chunk``, ``members`` (first, end), ``layout``, ``writer``
    (host, pid), ``seconds``, ``rows``, and ``written`` (whether this call wrote it).
    """
    out = pathlib.Path(out_dir)
    state = read_state(out)
    path = chunk_path(out, chunk_id)
    if path.exists():
        return json.loads(path.read_text()) | {"written": False}
    if not 0 <= chunk_id < state["num_chunks"]:
        raise ValueError(f"chunk_id: {chunk_id} is not a chunk of {out} (0..{state['num_chunks'] - 1})")
    dtype = jnp.dtype(state["dtype"])
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError(f"{out} is a float64 sweep: enable jax_enable_x64 before running its chunks")
    spec = spec.for_dtype(dtype)
    chunk = state["chunk_size"]
    layout = device_layout(chunk, **host_devices(), recheck=spec.recheck is not None)
    check_state(state, folder_state(spec, chunk, dtype.name, layout), out)
    _inject_fault(chunk_id)
    indices = chunk_members(chunk_id, chunk, spec.num_members)
    start = time.perf_counter()
    rows = run_chunk_rows(spec, indices, chunk, dtype)
    record = {
        "chunk": chunk_id,
        "members": [indices[0], indices[-1] + 1],
        "layout": state["layout"],
        "writer": {"host": socket.gethostname(), "pid": os.getpid()},
        "seconds": round(time.perf_counter() - start, 3),
        "rows": rows,
    }
    written = publish(path, json.dumps(record))
    return (record if written else json.loads(path.read_text())) | {"written": written}


def chunk_task(spec: SweepSpec, out_dir, chunk_id: int) -> dict:
    """:func:`run_chunk` as an executor's task in a worker process: first sets JAX up as the
    sweep asks (float64; the compile cache of ``REGIONREACH_COMPILE_CACHE`` or the default
    one, unless this process already chose). Returns the record without its rows."""
    from . import compile_cache

    if read_state(out_dir)["dtype"] == "float64":
        jax.config.update("jax_enable_x64", True)
    if jax.config.jax_compilation_cache_dir is None:
        compile_cache.enable()
    record = run_chunk(spec, out_dir, chunk_id)
    return {k: v for k, v in record.items() if k != "rows"}


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def sweep(
    spec: SweepSpec,
    out_dir=None,
    *,
    chunk_size: int | None = None,
    dtype=None,
    progress: bool = False,
    max_chunks: int | None = None,
    process: tuple[int, int] | None = None,
    executor=None,
) -> list[dict]:
    """Run every member of a sweep; returns the results table (one dict per member).

    Without ``out_dir`` the chunks run here, in memory. With it, the sweep is planned there
    (:func:`plan`), each chunk is written to ``out_dir/chunks/`` as it finishes
    (:func:`run_chunk`), chunks already there are skipped, and ``results.csv`` is written
    at the end (:func:`collect`) beside the sweep file and the resolved base scenario. An
    interrupted sweep rerun with the same folder resumes without losing or repeating a
    member. ``max_chunks`` stops after that many new chunks (for tests of resumption).

    Where the chunks run:

    - by default, in this process. Several processes started on the same folder (a shared
      filesystem) split the chunks as they go through claims, and each ends by writing
      ``results.csv`` once every chunk is on disk;
    - ``process = (index, count)``: only chunks ``index, index + count, ...``; with
      ``count > 1`` this returns the rows on disk when it ends and writes no
      ``results.csv``: run :func:`collect` (``regionreach sweep-collect DIR``) after all
      processes ended (Slurm job arrays: :func:`slurm_process`);
    - ``executor``: any ``concurrent.futures.Executor`` whose workers are fresh processes
      (for Dask: ``client.get_executor()``; see :mod:`regionreach_jax.dask_cluster`). A
      chunk that raises or kills its worker is named in :class:`ChunksFailed`, raised after
      every other chunk is on disk.
    """
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    spec = spec.for_dtype(dtype)
    simulation.warn_if_roundoff_bound(spec.base.config(), dtype, spec.recheck)
    if out_dir is None:
        if process is not None or executor is not None:
            raise ValueError("process, executor: a sweep shared by processes needs an out_dir to meet in")
        chunk = chunk_size_for(spec, chunk_size, len(jax.local_devices()))
        chunks = range(-(-spec.num_members // chunk))
        members = (chunk_members(c, chunk, spec.num_members) for c in chunks)
        return [row for ids in members for row in run_chunk_rows(spec, ids, chunk, dtype)]
    if process is not None and executor is not None:
        raise ValueError("process and executor: give one (an executor shares the chunks out itself)")
    spec = dataclasses.replace(spec, digest=sweep_digest(spec))  # hashed once, not per chunk
    if process is not None and not (len(process) == 2 and 0 <= process[0] < process[1]):
        raise ValueError(f"process: expected (index, count) with 0 <= index < count, got {process}")
    devices = executor.submit(host_devices).result() if executor is not None else None
    p = plan(spec, out_dir, chunk_size=chunk_size, dtype=dtype, devices=devices)
    share = p.pending if process is None else [c for c in p.pending if c % process[1] == process[0]]
    bar = _NoBar()
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=sum(len(p.members(c)) for c in share), desc="sweep", unit="member")
    try:
        if executor is not None:
            arguments = {c: (spec.subset(p.members(c)[0], p.members(c)[-1] + 1), p.out, c) for c in p.pending}
            failures = executors.run_on(executor, chunk_task, arguments, p, bar)
            if failures:
                raise ChunksFailed(p.out, failures, p.num_chunks)
        else:
            run = functools.partial(run_chunk, spec, p.out)
            executors.run_here(run, p, share, claims=process is None, max_chunks=max_chunks, bar=bar)
    finally:
        bar.close()
    present = [c for c in range(p.num_chunks) if chunk_path(p.out, c).exists()]
    if (process is not None and process[1] > 1) or len(present) < p.num_chunks:
        return present_rows(p.out, p.state)
    return collect(spec, p.out)


def _member_row(spec: SweepSpec, index: int, m: dict) -> dict:
    row = {"member": index}
    row.update({k: _axis_cell(spec.axis_value(k, index)) for k in spec.axes})
    row.update({k: m[k] for k in COLUMNS_TAIL if k not in ("event_robots", "event_fields")})
    row["event_robots"] = " ".join(map(str, m["event_robots"] or []))
    row["event_fields"] = " ".join(m["event_fields"] or [])
    row[STATUS_COLUMN] = m["status"]
    return row


def run_chunk_rows(spec: SweepSpec, indices: list[int], chunk: int, dtype) -> list[dict]:
    """The result rows of members ``indices`` (run as one batch of ``chunk`` members: one
    shape, one compile). With ``spec.recheck`` the members that stopped under RK4 are rerun,
    through a queue of member slots (:func:`run_queue`), with the adaptive integrator, and its
    verdict becomes ``status``."""
    cfg = spec.base.config()
    padded = indices + [indices[0]] * (chunk - len(indices))
    params = member_params(spec, padded, dtype)
    early = None
    if spec.recheck is not None:
        slots, recheck_cfg = _recheck_batch(chunk), spec.recheck_scenario().config()
        # The recheck's queue compiled beside the RK4 run once as many members have stopped
        # as the queue has slots: the queue will then have these shapes (any members') and
        # finds its programs compiled; a sweep with fewer stops compiles nothing early
        # (measured, 512 stabilised members, cold, fresh-process pairs: 30.3 s against 31.9).
        early = (
            slots,
            lambda: queue_programs(recheck_cfg, member_params(spec, padded[:slots], dtype), slots=slots),
        )
    # The chunk's padding frozen (not counted as stops); last: for the recheck's hints.
    batched, last = run_members(cfg, params, active=len(indices), keep_last=True, compile_after_stops=early)
    rows = [_member_row(spec, i, m) for i, m in zip(indices, metric_rows(batched, metrics.fixed_dt(cfg)))]
    if spec.recheck is None:
        return rows
    for row in rows:
        row.update(
            rk4_status=row[STATUS_COLUMN],
            rk4_event_time=row["event_time"],
            stiffness_hint=None,
            rechecked=False,
        )
    stops = [k for k, row in enumerate(rows) if row[STATUS_COLUMN] in RK4_STOPS]
    if not stops:
        return rows
    # Longest first: the queue ends with its slowest member stepping a whole block alone, and
    # the members RK4 stops earliest take the most adaptive attempts (on the stabilised
    # sweep's 131 stops, rank correlation -0.72; the slowest stopped at the first event).
    stops.sort(key=lambda k: _earliest_first(rows[k]["event_time"]))
    # Padded to whole slot sets: few distinct shapes, few compiles of the member gather.
    members = [indices[k] for k in stops]
    members += [members[-1]] * (-len(members) % slots)
    rerun = run_queue(recheck_cfg, member_params(spec, members, dtype), slots=slots, active=len(stops))
    rerun_rows = metric_rows(rerun, None)
    # The hint explains a stop the recheck overturned; where the rerun stops too, the stop is
    # the controller's and the hint (a state already running away) would only mislead.
    hints = last.stiffness_hints() if any(m["completed"] for m in rerun_rows) else None
    for k, m in zip(stops, rerun_rows):
        rk4 = {key: rows[k][key] for key in RECHECK_COLUMNS}
        if m["completed"]:
            rk4["stiffness_hint"] = float(hints[k])
        rows[k] = _member_row(spec, indices[k], m) | rk4 | {"rechecked": True}
    return rows


def _earliest_first(event_time) -> float:
    """A stop's queue key: its time, a stop with none (or NaN) last."""
    return math.inf if event_time is None or not math.isfinite(event_time) else float(event_time)


def _recheck_batch(chunk: int) -> int:
    """Member slots of the recheck's queue: one queue block on every device (one compile for
    every recheck of a sweep), at most the chunk size."""
    devices = len(jax.local_devices())
    return min(chunk, devices * queue_block(-(-chunk // devices)))


def recheck_summary(rows: list[dict]) -> dict:
    """How a recheck changed the verdicts: counts by ``(rk4_status, status)`` for rechecked rows."""
    changes: dict = {}
    for row in rows:
        if row.get("rechecked") in (True, "True"):
            key = f"{row['rk4_status']} -> {row[STATUS_COLUMN]}"
            changes[key] = changes.get(key, 0) + 1
    rechecked = sum(changes.values())
    changed = sum(n for key, n in changes.items() if key.split(" -> ")[0] != key.split(" -> ")[1])
    return {"rechecked": rechecked, "changed": changed, "transitions": changes}


def summary_lines(rows: list[dict], metric: str = "final_max_velocity_error", top: int = 5) -> list[str]:
    names = list(integrate.STATUS_NAMES.values())
    counts = {s: sum(r[STATUS_COLUMN] == s for r in rows) for s in names}
    counts = {s: n for s, n in counts.items() if n or s in ("completed", "diverged", "barrier_crossed")}
    lines = [f"{len(rows)} members: " + ", ".join(f"{n} {s}" for s, n in counts.items())]
    if rows and "rechecked" in rows[0]:
        summary = recheck_summary(rows)
        rk4 = {s: sum(r["rk4_status"] == s for r in rows) for s in RK4_STOPS}
        lines.append(
            f"recheck: {summary['rechecked']} RK4 stops ({rk4['diverged']} diverged, "
            f"{rk4['barrier_crossed']} barrier crossed) rerun adaptively; "
            f"{summary['changed']} verdicts changed"
            + "".join(f"; {key}: {n}" for key, n in sorted(summary["transitions"].items()))
        )
    done = [r for r in rows if r[STATUS_COLUMN] == "completed" and r[metric] is not None]
    if done:
        lines.append(f"best completed members by {metric}:")
        for r in sorted(done, key=lambda r: r[metric])[:top]:
            lines.append(f"  member {r['member']}: {metric} = {r[metric]:.4g}")
    survivors = [r for r in rows if r["final_time"] is not None]
    if survivors and not done:
        best = max(survivors, key=lambda r: r["final_time"])
        lines.append(f"longest survival: member {best['member']} reached t = {best['final_time']:.4g} s")
    return lines


__all__ = [
    "SweepSpec",
    "write_table",
    "Plan",
    "ChunksFailed",
    "parse_sweep",
    "load_sweep",
    "sweep",
    "plan",
    "run_chunk",
    "chunk_task",
    "collect",
    "read_state",
    "slurm_process",
    "with_recheck",
    "default_recheck",
    "member_scenario",
    "recheck_summary",
    "summary_lines",
]
