"""Batched gain sweeps: a base scenario plus axes, run as one compiled, batched ensemble.

A sweep file (TOML) names a base scenario (a preset or a scenario file relative to the
sweep file), overrides applied to it, and axes of dotted scenario keys. Members are the
cartesian product of the axes (``grid``), their i-th values (``zip``) or ``samples`` random
draws (``random``). Initial conditions can be one more axis: seeded perturbations of x0 and
v0, each kept more than r apart.

Every member differs from the others only in array values (``Params``), so the whole sweep
compiles once. Members run in chunks, laid out member-minor, split over the local devices
with ``shard_map`` and stepped in cache-sized blocks (see :func:`run_members`). Each
finished chunk is written to ``chunks/`` at once, so an interrupted sweep rerun with the
same output folder skips finished chunks and ends with the same table.
A member that diverges or crosses the barrier is frozen and reported; it never spoils the
other members of its chunk, and a chunk whose members have all stopped stops stepping.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import pathlib
import tomllib

import jax
import jax.numpy as jnp
import numpy as np

from . import integrate, metrics
from .controller import Config, Params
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
    """

    base: Scenario
    axes: dict
    num_members: int
    source: str
    ic: dict
    recheck: dict | None = None

    def recheck_scenario(self) -> Scenario:
        """The base with the recheck's adaptive integrator (``recheck`` must be set)."""
        return self.base.replace(**{f"options.{k}": v for k, v in self.recheck.items()})

    def member_overrides(self, index: int) -> dict:
        return {key: values[index] for key, values in self.axes.items() if key != IC_AXIS}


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
    recheck = _parse_recheck(data.get("recheck", False), base)
    spec = SweepSpec(
        base=base, axes=axes, num_members=num, source=source, ic=dict(ic, seed=seed), recheck=recheck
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


RECHECK_DEFAULTS = {"integrator": "tsit5", "rtol": 1e-8, "atol": 1e-10, "dt_min": 1e-10, "max_steps": 500_000}
"""The recheck's adaptive integrator unless the sweep file's ``[recheck]`` table says otherwise."""


def _parse_recheck(value, base: Scenario) -> dict | None:
    """``recheck = true | false`` or a table of adaptive-integrator options."""
    if value is False:
        return None
    if value is True:
        value = {}
    if not isinstance(value, dict):
        raise ValueError(f"recheck: expected true, false or a table of integrator options, got {value!r}")
    known = {"integrator", "rtol", "atol", "dt_min", "dt_max", "max_steps"}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ValueError(f"recheck.{unknown[0]}: unknown key (known: {sorted(known)})")
    if base.config().adaptive:
        raise ValueError(
            f"recheck: the base already runs the adaptive integrator {base.data['options']['integrator']!r}; "
            "a recheck reruns fixed-step RK4 stops (set options.integrator = 'rk4' or drop recheck)"
        )
    options = dict(RECHECK_DEFAULTS, **value)
    try:
        checked = base.replace(**{f"options.{k}": v for k, v in options.items()})
    except ValueError as err:
        raise ValueError(f"recheck: {err}") from None
    if not checked.config().adaptive:
        raise ValueError(
            f"recheck.integrator: {options['integrator']!r} is not adaptive (use tsit5 or dopri5)"
        )
    return options


def with_recheck(spec: SweepSpec, options: dict | bool = True) -> SweepSpec:
    """``spec`` with the recheck on (``options``: a table as in a sweep file's ``[recheck]``)."""
    recheck = _parse_recheck(options, spec.base)
    return dataclasses.replace(spec, recheck=recheck)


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
        x0, v0 = perturbed_initial_conditions(spec.base, spec.ic, spec.axes[IC_AXIS][index])
        overrides.update({"robots.x0": x0, "robots.v0": v0})
    return spec.base.replace(**overrides)


def member_params(spec: SweepSpec, indices, dtype) -> Params:
    """Stacked ``Params`` of the given members, laid out member-minor: every float leaf gets
    a trailing member axis ``[..., B]``; the graph's structure (``senders``, ``receivers``)
    is shared and must be the same for every member."""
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


def stack_members(members: list[Params]) -> Params:
    """Stack single-run ``Params`` into one member-minor ensemble (``[..., B]`` float leaves)."""

    def stack(*leaves):
        if jnp.issubdtype(leaves[0].dtype, jnp.integer):
            if any(not np.array_equal(leaf, leaves[0]) for leaf in leaves[1:]):
                raise ValueError("members must share the communication graph's edges (only weights may vary)")
            return leaves[0]
        # Stack on the host: a jitted stack of thousands of operands takes minutes to compile.
        return jnp.asarray(np.stack([np.asarray(leaf) for leaf in leaves], axis=-1), dtype=leaves[0].dtype)

    return jax.tree.map(stack, *members)


def select_member(params: Params, index: int) -> Params:
    """The single-run ``Params`` of member ``index`` of a member-minor ensemble."""
    return jax.tree.map(
        lambda leaf: leaf if jnp.issubdtype(leaf.dtype, jnp.integer) else leaf[..., index], params
    )


MEMBER_BLOCK = 32
"""Members one core steps together. Per member, a member-minor step costs least from about
16 to 128 members and 1.35x more at 1024 (measured on the 2-core CI-class machine): a
block's whole working set, ``[N//2, N, 2, 32]`` pair arrays included, then stays in the
core's caches. Larger device batches run as a loop over blocks."""


def _is_member_leaf(leaf) -> bool:
    """Float leaves of ``Params`` carry the member axis; integer ones (graph edges) are shared."""
    return not jnp.issubdtype(leaf.dtype, jnp.integer)


def _member_spec(leaf, batched_ints: bool):
    """Partition spec along the trailing member axis (shared structure leaves replicated;
    every carry leaf, integer ones included, is per member: ``batched_ints``)."""
    if not batched_ints and not _is_member_leaf(leaf):
        return jax.sharding.PartitionSpec()
    return jax.sharding.PartitionSpec(*([None] * (leaf.ndim - 1)), "members")


@functools.partial(jax.jit, static_argnames=("cfg", "blocks", "block_size", "mesh"))
def _ensemble_segment(params: Params, carry: integrate.Carry, *, cfg: Config, blocks, block_size, mesh):
    """``blocks`` saved blocks of a member-minor ensemble: each device steps its own members
    (``shard_map``: no collective, so a device whose members have all stopped skips ahead on
    its own), ``block_size`` members at a time (``lax.map`` over member blocks)."""
    segment = integrate.make_segment(cfg, blocks, save=False)

    def local(params, carry):
        size = carry.monitors.status.shape[-1]
        count = size // block_size

        def split(leaf):  # [..., size] -> [count, ..., block_size]
            return jnp.moveaxis(leaf.reshape(leaf.shape[:-1] + (count, block_size)), -2, 0)

        def merge(leaf):
            return jnp.moveaxis(leaf, 0, -2).reshape(leaf.shape[1:-1] + (size,))

        def for_blocks(leaf):  # shared structure (graph edges, a few ints) is repeated per block
            return split(leaf) if _is_member_leaf(leaf) else jnp.broadcast_to(leaf, (count,) + leaf.shape)

        def run_block(block):
            return segment(*block)[0]

        blocks_in = (jax.tree.map(for_blocks, params), jax.tree.map(split, carry))
        return jax.tree.map(merge, jax.lax.map(run_block, blocks_in))

    specs = (
        jax.tree.map(lambda leaf: _member_spec(leaf, False), params),
        jax.tree.map(lambda leaf: _member_spec(leaf, True), carry),
    )
    return jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=specs[1], check_vma=False)(params, carry)


def _pad_members(params: Params, total: int) -> Params:
    """Repeat the last member up to ``total`` members (padding is sliced off the results)."""

    def pad(leaf):
        if not _is_member_leaf(leaf) or leaf.shape[-1] == total:
            return leaf
        extra = jnp.repeat(leaf[..., -1:], total - leaf.shape[-1], axis=-1)
        return jnp.concatenate([leaf, extra], axis=-1)

    return jax.tree.map(pad, params)


def run_members(
    cfg: Config,
    params: Params,
    *,
    segments: int = 10,
    block_size: int = MEMBER_BLOCK,
    stiffness: bool = False,
    active: int | None = None,
) -> dict:
    """Run a member-minor ensemble to the end (or until every member stopped).

    The physics is written for trailing ensemble axes, so this is the single-run code with
    wider arrays: no ``vmap``, the member axis is the minor, vectorised one. Members are split
    evenly over the local devices and stepped ``block_size`` at a time (padded with copies of
    the last member where the count does not divide). Stopped members are frozen; a block
    whose members have all stopped skips its remaining steps, and the host stops stepping
    once every member has stopped.

    Adaptive integrators run through the same code: every member keeps its own time and step
    size and finishes on its own (a member block's wall time is its slowest member's).

    ``active``: only the first ``active`` members matter (the caller padded the rest); padding
    members, the caller's and the device split's, start frozen, so a block of padding costs
    nothing.

    Returns:
      metrics with a trailing member axis (one entry per member given); with ``stiffness``
      also ``stiffness_hint``, ``dt`` times the Jacobian's estimated spectral radius at each
      member's last good state (:func:`integrate.stiffness_hint`).
    """
    batch = jax.tree.leaves(params)[-1].shape[-1]
    devices = jax.local_devices()[:batch]  # fewer members than devices: one each
    per_device = -(-batch // len(devices))
    block = min(block_size, per_device)
    per_device = -(-per_device // block) * block
    mesh = jax.sharding.Mesh(np.array(devices), ("members",))
    params = _pad_members(params, per_device * len(devices))
    params = jax.tree.map(
        lambda leaf: jax.device_put(leaf, jax.sharding.NamedSharding(mesh, _member_spec(leaf, False))), params
    )
    carry = integrate.start(params, cfg=cfg)
    padding = jnp.arange(per_device * len(devices)) >= (batch if active is None else active)
    sharding = carry.monitors.status.sharding
    carry = integrate.freeze(carry, padding)
    status = jax.device_put(carry.monitors.status, sharding)
    carry = dataclasses.replace(carry, monitors=dataclasses.replace(carry.monitors, status=status))
    total = integrate.num_blocks(cfg)
    blocks = -(-total // min(segments, total))
    for _ in range(-(-total // blocks)):
        carry = _ensemble_segment(params, carry, cfg=cfg, blocks=blocks, block_size=block, mesh=mesh)
        # Reading the flags blocks: no pile-up of dispatched segments.
        if bool(jnp.all(integrate.finished(cfg, carry))):
            break
    summary = metrics.summarize_jit(params, carry, cfg=cfg)
    if stiffness:
        summary["stiffness_hint"] = integrate.stiffness_hint_jit(cfg, params, carry)
    return jax.tree.map(lambda leaf: np.asarray(leaf)[..., :batch], summary)


def metric_rows(batched: dict, dt: float) -> list[dict]:
    """One JSON-ready metrics dict per member (the member axis is the last)."""
    batch = batched["status_code"].shape[-1]
    return [metrics.to_python({k: v[..., i] for k, v in batched.items()}, dt=dt) for i in range(batch)]


def default_chunk_size(num_members: int, num_robots: int, num_devices: int) -> int:
    """Members per chunk from a memory budget: no trajectories are kept, so a member costs
    its carry and the vmapped intermediates (all-pairs arrays of ``N^2``); cap at 1024."""
    try:
        available = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        available = 4 << 30
    per_member = 64 * 8 * (num_robots**2 + 64 * num_robots)  # generous bytes estimate
    size = int(min(1024, max(num_devices, 0.25 * available / per_member), num_members))
    return max(num_devices, size - size % num_devices)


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
RK4_STOPS = ("diverged", "barrier_crossed")


def _axis_cell(value):
    return json.dumps(value) if isinstance(value, list) else value


def sweep(
    spec: SweepSpec,
    out_dir=None,
    *,
    chunk_size: int | None = None,
    dtype=None,
    progress: bool = False,
    max_chunks: int | None = None,
    process: tuple[int, int] | None = None,
) -> list[dict]:
    """Run every member of a sweep; returns the results table (one dict per member).

    With ``out_dir``, each finished chunk is written to ``out_dir/chunks/`` as it completes
    and chunks already there (from the same sweep) are skipped, so an interrupted sweep
    resumes without losing or repeating a member; ``results.csv`` is written at the end with
    the sweep file and the resolved base scenario beside it. ``max_chunks`` stops after that
    many new chunks (for tests of resumption).

    ``process = (index, count)``: this process runs chunks ``index, index + count, ...`` of a
    sweep that ``count`` processes share through the same ``out_dir`` (a shared filesystem);
    members are independent, so hosts never communicate. The default with ``out_dir`` is
    ``(jax.process_index(), jax.process_count())``: after ``jax.distributed.initialize()``
    every host takes its share. Each process returns the rows whose chunks exist when it
    ends; whichever sees the last chunk written writes ``results.csv``.
    """
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    cfg = spec.base.config()
    if cfg.uses_neighbor_list:
        raise ValueError(
            "options.interactions: sweeps batch members on all pairs (neighbour lists are for single "
            f"large runs); set options.interactions = 'all-pairs' for this {cfg.num_robots}-robot base"
        )
    devices = len(jax.local_devices())
    chunk = chunk_size or default_chunk_size(spec.num_members, cfg.num_robots, devices)
    if chunk < 1:
        raise ValueError(f"chunk_size: must be >= 1, got {chunk}")
    starts = list(range(0, spec.num_members, chunk))
    out = pathlib.Path(out_dir) if out_dir is not None else None
    if process is None:
        process = (jax.process_index(), jax.process_count()) if out is not None else (0, 1)
    rank, ranks = process
    if not 0 <= rank < ranks:
        raise ValueError(f"process: expected (index, count) with 0 <= index < count, got {process}")
    if ranks > 1 and out is None:
        raise ValueError("process: a sweep shared by several processes needs an out_dir to meet in")
    chunk_dir = None
    if out is not None:
        chunk_dir = _prepare_output(spec, out, chunk)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        share = [
            min(chunk, spec.num_members - start)
            for c, start in enumerate(starts)
            if c % ranks == rank or (chunk_dir is not None and (chunk_dir / f"chunk_{c:05d}.json").exists())
        ]
        bar = tqdm(total=sum(share), desc="sweep", unit="member")
    rows: list[dict] = []
    new_chunks = 0
    for c, start in enumerate(starts):
        indices = list(range(start, min(start + chunk, spec.num_members)))
        path = chunk_dir / f"chunk_{c:05d}.json" if chunk_dir else None
        if path is not None and path.exists():
            rows.extend(json.loads(path.read_text()))
        elif c % ranks != rank:
            continue  # another process's chunk
        else:
            if max_chunks is not None and new_chunks >= max_chunks:
                break
            chunk_rows = run_chunk_rows(spec, indices, chunk, dtype)
            if path is not None:
                tmp = path.with_suffix(".tmp")
                tmp.write_text(json.dumps(chunk_rows))
                tmp.replace(path)  # atomic: a killed run never leaves half a chunk
            rows.extend(chunk_rows)
            new_chunks += 1
        if bar is not None:
            bar.update(len(indices))
    if bar is not None:
        bar.close()
    if ranks > 1:  # pick up the chunks the other processes finished meanwhile
        done = [chunk_dir / f"chunk_{c:05d}.json" for c in range(len(starts))]
        rows = [row for path in done if path.exists() for row in json.loads(path.read_text())]
    if out is not None and len(rows) == spec.num_members:
        write_table(rows, out / "results.csv")
    return rows


def _member_row(spec: SweepSpec, index: int, m: dict) -> dict:
    row = {"member": index}
    row.update({k: _axis_cell(v[index]) for k, v in spec.axes.items()})
    row.update({k: m[k] for k in COLUMNS_TAIL if k not in ("event_robots", "event_fields")})
    row["event_robots"] = " ".join(map(str, m["event_robots"] or []))
    row["event_fields"] = " ".join(m["event_fields"] or [])
    row[STATUS_COLUMN] = m["status"]
    return row


def run_chunk_rows(spec: SweepSpec, indices: list[int], chunk: int, dtype) -> list[dict]:
    """The result rows of members ``indices`` (run as one batch of ``chunk`` members: one
    shape, one compile). With ``spec.recheck`` the members that stopped under RK4 are rerun,
    batched the same way, with the adaptive integrator, and its verdict becomes ``status``."""
    cfg = spec.base.config()
    padded = indices + [indices[0]] * (chunk - len(indices))
    params = member_params(spec, padded, dtype)
    batched = run_members(cfg, params, stiffness=spec.recheck is not None)
    rows = [_member_row(spec, i, m) for i, m in zip(indices, metric_rows(batched, metrics.fixed_dt(cfg)))]
    if spec.recheck is None:
        return rows
    for row, hint in zip(rows, batched["stiffness_hint"]):
        row.update(
            rk4_status=row[STATUS_COLUMN],
            rk4_event_time=row["event_time"],
            stiffness_hint=float(hint) if row[STATUS_COLUMN] in RK4_STOPS else None,
            rechecked=False,
        )
    stops = [k for k, row in enumerate(rows) if row[STATUS_COLUMN] in RK4_STOPS]
    # Similar stiffness, similar step counts: a member block costs what its slowest member does.
    stops.sort(key=lambda k: rows[k]["stiffness_hint"])
    if stops:
        recheck_cfg = spec.recheck_scenario().config()
        batch = _recheck_batch(chunk)
        for begin in range(0, len(stops), batch):
            group = stops[begin : begin + batch]
            members = [indices[k] for k in group]
            members += [members[-1]] * (batch - len(members))
            rerun = run_members(recheck_cfg, member_params(spec, members, dtype), active=len(group))
            for k, m in zip(group, metric_rows(rerun, None)):
                rk4 = {key: rows[k][key] for key in RECHECK_COLUMNS}
                rows[k] = _member_row(spec, indices[k], m) | rk4 | {"rechecked": True}
    return rows


def _recheck_batch(chunk: int) -> int:
    """Members per recheck batch: a whole number of member blocks on every device (one
    compile for every recheck of a sweep), at most the chunk size."""
    devices = len(jax.local_devices())
    return min(chunk, devices * MEMBER_BLOCK)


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


def _prepare_output(spec: SweepSpec, out: pathlib.Path, chunk: int) -> pathlib.Path:
    out.mkdir(parents=True, exist_ok=True)
    recheck = json.dumps(spec.recheck, sort_keys=True)
    fingerprint = hashlib.sha256(
        (spec.source + spec.base.to_toml() + f"chunk={chunk}" + f"recheck={recheck}").encode()
    ).hexdigest()
    state = out / "sweep_state.json"
    if state.exists():
        previous = json.loads(state.read_text())
        if previous.get("fingerprint") != fingerprint:
            raise ValueError(
                f"{out}: holds results of a different sweep (or chunk size {previous.get('chunk_size')}); "
                "use another --out folder or the same sweep file and --chunk-size"
            )
    else:
        state.write_text(json.dumps({"fingerprint": fingerprint, "chunk_size": chunk}))
    (out / "sweep.toml").write_text(spec.source)
    spec.base.save(out / "base_scenario.toml")
    chunk_dir = out / "chunks"
    chunk_dir.mkdir(exist_ok=True)
    return chunk_dir


def write_table(rows: list[dict], path) -> None:
    """``results.csv`` (and ``results.parquet`` when pyarrow is installed)."""
    path = pathlib.Path(path)
    columns = list(rows[0])
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # processes sharing a sweep may both write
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
    pq.write_table(pa.Table.from_pylist(rows), path.with_suffix(".parquet"))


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
    "parse_sweep",
    "load_sweep",
    "sweep",
    "with_recheck",
    "member_scenario",
    "recheck_summary",
    "summary_lines",
]
