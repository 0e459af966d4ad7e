"""Batched gain sweeps: a base scenario plus axes, run as one compiled, batched ensemble.

A sweep file (TOML) names a base scenario (a preset or a scenario file relative to the
sweep file), overrides applied to it, and axes of dotted scenario keys. Members are the
cartesian product of the axes (``grid``), their i-th values (``zip``) or ``samples`` random
draws (``random``). Initial conditions can be one more axis: seeded perturbations of x0 and
v0, each kept more than r apart.

Every member differs from the others only in array values (``Params``), so the whole sweep
compiles once. Members run in chunks, laid out member-minor, split over the local devices
with ``shard_map`` and stepped in cache-sized blocks (see :func:`run_members`).

A sweep with an output folder runs in three steps that may happen in different processes
or on different hosts: :func:`plan` (the folder's state and pending chunks), :func:`run_chunk`
(one chunk, idempotent, published exclusively) and :func:`collect` (``results.csv``). An
interrupted sweep rerun with the same folder skips finished chunks and ends with the same
table; :func:`sweep` runs all three here, or hands the chunks to an executor (Dask).
A member that diverges or crosses the barrier is frozen and reported; it never spoils the
other members of its chunk, and a chunk whose members have all stopped stops stepping.
"""

from __future__ import annotations

import concurrent.futures
import csv
import dataclasses
import functools
import hashlib
import itertools
import json
import math
import os
import pathlib
import signal
import socket
import threading
import time
import tomllib
import uuid

import jax
import jax.numpy as jnp
import numpy as np

from . import graph as graph_lib
from . import integrate, metrics, simulation
from . import members as members_lib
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
      first_member, digest: set by :meth:`subset` only (the axes then start at member
        ``first_member``; ``digest`` is the whole sweep's, see :func:`sweep_digest`).
    """

    base: Scenario
    axes: dict
    num_members: int
    source: str
    ic: dict
    recheck: dict | None = None
    first_member: int = 0
    digest: str | None = None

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


RECHECK_DEFAULTS = simulation.RECHECK_DEFAULTS
_parse_recheck = simulation.recheck_options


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
"""Members one CPU core steps together. Per member, a member-minor step costs least from
about 16 to 128 members and 1.35x more at 1024 (measured on the 2-core CI-class machine): a
block's whole working set, ``[N//2, N, 2, 32]`` pair arrays included, then stays in the
core's caches. Larger device batches run as a loop over blocks."""

MEMBER_BLOCKS = {"cpu": MEMBER_BLOCK}
"""Member block per backend. A backend not named here (a GPU) steps a device's whole share
of a chunk as one block: its cost is per kernel launch, and a loop over blocks only
multiplies the launches. ``REGIONREACH_MEMBER_BLOCK=K`` overrides it (recorded in the
sweep's device layout, so a folder is never continued with another block)."""


def member_block(per_device: int, backend: str | None = None) -> int:
    """Members stepped together on one device of ``backend`` (default: JAX's), at most
    ``per_device``."""
    override = os.environ.get("REGIONREACH_MEMBER_BLOCK", "")
    if override:
        if not override.isdigit() or int(override) < 1:
            raise ValueError(f"REGIONREACH_MEMBER_BLOCK: expected a positive integer, got {override!r}")
        block = int(override)
    else:
        block = MEMBER_BLOCKS.get(backend or jax.default_backend(), per_device)
    return max(1, min(block, per_device))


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
    block_size: int | None = None,
    stiffness: bool = False,
    active: int | None = None,
) -> dict:
    """Run a member-minor ensemble to the end (or until every member stopped).

    The physics is written for trailing ensemble axes, so this is the single-run code with
    wider arrays: no ``vmap``, the member axis is the minor, vectorised one. Members are split
    evenly over the local devices and stepped ``block_size`` at a time (default
    :func:`member_block`: 32 on a CPU, a device's whole share elsewhere; padded with copies of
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
    mesh, size, block = _member_layout(batch, block_size)
    params = _on_mesh(_pad_members(params, size), mesh)
    carry = _started(cfg, params, jnp.arange(size) >= (batch if active is None else active), mesh)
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


def _member_layout(batch: int, block_size: int | None = None):
    """``(mesh, size, block)`` for ``batch`` members: the local devices (one member each if
    fewer), ``size`` members in all (padded to whole blocks on every device), ``block`` per
    member block."""
    devices = jax.local_devices()[:batch]  # fewer members than devices: one each
    per_device = -(-batch // len(devices))
    block = min(block_size, per_device) if block_size else member_block(per_device)
    per_device = -(-per_device // block) * block
    return jax.sharding.Mesh(np.array(devices), ("members",)), per_device * len(devices), block


def _on_mesh(params: Params, mesh) -> Params:
    return jax.tree.map(
        lambda leaf: jax.device_put(leaf, jax.sharding.NamedSharding(mesh, _member_spec(leaf, False))), params
    )


def _started(cfg: Config, params: Params, frozen, mesh) -> integrate.Carry:
    """The starting carry of ``params``' members, ``frozen`` ones (padding) stopped, laid out
    as :func:`_ensemble_segment` returns it: the first segment then runs the same compiled
    program as the others (measured: a carry as ``start`` lays it out compiled every sweep's
    segment twice)."""
    carry = integrate.freeze(integrate.start(params, cfg=cfg), frozen)
    return jax.tree.map(
        lambda leaf: jax.device_put(leaf, jax.sharding.NamedSharding(mesh, _member_spec(leaf, True))), carry
    )


@jax.jit
def _take_members(params: Params, members) -> Params:
    """``params`` of the members ``members`` (indices along the member axis)."""
    return jax.tree.map(lambda leaf: leaf[..., members] if _is_member_leaf(leaf) else leaf, params)


@jax.jit
def _refilled(fresh: integrate.Carry, carry: integrate.Carry, slots) -> integrate.Carry:
    """``carry`` with the member slots ``slots`` (a mask) restarted from ``fresh``."""
    return jax.tree.map(lambda a, b: jnp.where(slots, a, b), fresh, carry)


def run_queue(
    cfg: Config, params: Params, *, slots: int, segments: int = 10, active: int | None = None
) -> dict:
    """:func:`run_members` for members whose costs differ widely (the adaptive recheck):
    ``slots`` member slots step at a time, and a slot whose member has finished takes the next
    waiting member at the next segment's end, so a member block costs about its members'
    mean, not its slowest member (a block of 32 costs what its slowest member does).

    Each member takes the steps of its own run whatever its slot and its block-mates, so the
    metrics equal :func:`run_members`' (to round-off). Returns the same dict (no stiffness).
    """
    batch = jax.tree.leaves(params)[-1].shape[-1]
    active = batch if active is None else active
    mesh, size, block = _member_layout(min(slots, active), None)
    waiting = list(range(active))
    member_of = np.array([waiting.pop(0) if waiting else -1 for _ in range(size)])
    slot_params = _on_mesh(_take_members(params, np.maximum(member_of, 0)), mesh)
    carry = _started(cfg, slot_params, member_of < 0, mesh)
    total = integrate.num_blocks(cfg)
    blocks = -(-total // min(segments, total))
    results: dict[int, dict] = {}
    while len(results) < active:
        carry = _ensemble_segment(slot_params, carry, cfg=cfg, blocks=blocks, block_size=block, mesh=mesh)
        done = np.asarray(integrate.finished(cfg, carry)) & (member_of >= 0)
        if not done.any():
            continue
        summary = jax.tree.map(np.asarray, metrics.summarize_jit(slot_params, carry, cfg=cfg))
        for slot in np.flatnonzero(done):
            results[int(member_of[slot])] = {k: v[..., slot] for k, v in summary.items()}
            member_of[slot] = waiting.pop(0) if waiting else -1
        refill = done & (member_of >= 0)
        if refill.any():
            slot_params = _on_mesh(_take_members(params, np.maximum(member_of, 0)), mesh)
            fresh = _started(cfg, slot_params, member_of < 0, mesh)
            restarted = _refilled(fresh, carry, jnp.asarray(refill))
            # Keep the carry's layout: another sharding would compile the segment again.
            carry = jax.tree.map(lambda new, old: jax.device_put(new, old.sharding), restarted, carry)
    return {k: np.stack([results[i][k] for i in range(active)], axis=-1) for k in results[0]}


def metric_rows(batched: dict, dt: float) -> list[dict]:
    """One JSON-ready metrics dict per member (the member axis is the last)."""
    batch = batched["status_code"].shape[-1]
    return [metrics.to_python({k: v[..., i] for k, v in batched.items()}, dt=dt) for i in range(batch)]


CHUNK_CAPS = {"cpu": 1024}
"""Most members per chunk per backend (others: 16,384): a chunk is the unit saved to disk and
resumed, and on a CPU 1,024 members already take seconds to minutes per chunk."""


def _memory_budget(backend: str) -> int:
    """Bytes a chunk may use: the device's memory on an accelerator, free host RAM on a CPU."""
    if backend != "cpu":
        stats = jax.local_devices()[0].memory_stats() or {}
        if "bytes_limit" in stats:
            return int(stats["bytes_limit"])
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return 4 << 30


def default_chunk_size(
    num_members: int, num_robots: int, num_devices: int, backend: str | None = None
) -> int:
    """Members per chunk from a memory budget (:func:`_memory_budget`): no trajectories are
    kept, so a member costs its carry and the vmapped intermediates (all-pairs arrays of
    ``N^2``); capped per backend (:data:`CHUNK_CAPS`)."""
    backend = backend or jax.default_backend()
    per_member = 64 * 8 * (num_robots**2 + 64 * num_robots)  # generous bytes estimate
    cap = CHUNK_CAPS.get(backend, 16_384)
    size = int(min(cap, max(num_devices, 0.25 * _memory_budget(backend) / per_member), num_members))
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
RK4_STOPS = simulation.RK4_STOPS


def _axis_cell(value):
    return json.dumps(value) if isinstance(value, list) else value


STATE_FILE = "sweep_state.json"
CLAIM_LEASE_S = 120.0
"""A claim on a chunk (processes sharing a folder without a scheduler) whose holder on
another host has not refreshed it for this long is taken over; its holder refreshes it every
quarter lease from a heartbeat thread. On the same host a claim is taken over once its
process has died."""
FAULT_ENV = "REGIONREACH_FAULT_KILL_CHUNKS"
"""Fault injection for the tests: a comma-separated list of chunk ids whose run SIGKILLs its
own process (a poison chunk), as a segfault or the out-of-memory killer would."""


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
    return {"backend": jax.default_backend(), "local_devices": len(jax.local_devices())}


def device_layout(chunk: int, backend: str, local_devices: int) -> dict:
    """How :func:`run_members` lays a chunk of ``chunk`` members out on ``local_devices``
    devices: the width of the member blocks one device steps together (what changes the
    compiled program, and so the last digit of some results)."""
    per_device = -(-chunk // min(local_devices, chunk))
    return {
        "backend": backend,
        "local_devices": local_devices,
        "member_block": member_block(per_device, backend),
    }


def _hash(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def sweep_digest(spec: SweepSpec) -> str:
    """A hash of everything that defines a sweep's members: its file, the resolved base, the
    recheck and initial-condition settings, and every axis value."""
    if spec.digest is not None:
        return spec.digest
    h = hashlib.sha256()
    head = {"source": spec.source, "recheck": spec.recheck, "ic": spec.ic, "members": spec.num_members}
    h.update((spec.base.to_toml() + json.dumps(head, sort_keys=True)).encode())
    for key, values in spec.axes.items():
        h.update(key.encode())
        try:  # numbers: their bytes (fast for a million members)
            h.update(np.asarray(values, dtype=float).tobytes())
        except (TypeError, ValueError):
            h.update(json.dumps(values).encode())
    return h.hexdigest()


def _state(spec: SweepSpec, chunk: int, dtype_name: str, layout: dict) -> dict:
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


def _check_state(previous: dict, wanted: dict, out: pathlib.Path) -> None:
    if previous.get("fingerprint") == wanted["fingerprint"]:
        return
    if "layout" not in previous:
        differences = ["an older version of regionreach_jax (another chunk format)"]
    elif previous.get("sweep") != wanted["sweep"]:
        differences = ["a different sweep file or base scenario"]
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
    raise ValueError(
        f"{out}: holds chunks of a different sweep setup: {', '.join(differences)}{hint}; "
        "use another --out folder or the same settings"
    )


def _unique_tmp(path: pathlib.Path) -> pathlib.Path:
    """A temporary name no other writer, on this host or another, can pick."""
    return path.with_name(f".{path.name}.{socket.gethostname()}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")


def _write_atomic(path: pathlib.Path, text: str) -> None:
    """Replace ``path``'s content at once (readers see the old or the new text, never half)."""
    tmp = _unique_tmp(path)
    tmp.write_text(text)
    tmp.replace(path)


def _publish(path: pathlib.Path, text: str) -> bool:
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
        return _chunk_members(chunk_id, self.state["chunk_size"], self.state["num_members"])


def _chunk_size(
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


def _chunk_members(chunk_id: int, chunk: int, num_members: int) -> list[int]:
    return list(range(chunk_id * chunk, min((chunk_id + 1) * chunk, num_members)))


def plan(spec: SweepSpec, out_dir, *, chunk_size: int | None = None, dtype=None, devices: dict | None = None):
    """Prepare ``out_dir`` for a sweep and list its pending chunks.

    Writes the sweep state (``sweep_state.json``: chunk size, dtype, device layout and their
    fingerprint), the sweep file and the resolved base scenario, each atomically; several
    processes may plan the same folder at once. A folder that holds chunks of another setup
    (another sweep, chunk size, dtype or device layout) is refused with the differences named.

    ``devices``: ``{"backend", "local_devices"}`` of the processes that will run the chunks
    (default: this one's, :func:`host_devices`).
    """
    dtype_name = jnp.dtype(dtype or jnp.result_type(float)).name
    devices = devices or host_devices()
    chunk = _chunk_size(spec, chunk_size, devices["local_devices"], devices["backend"])
    wanted = _state(spec, chunk, dtype_name, device_layout(chunk, **devices))
    out = pathlib.Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    if not _publish(out / STATE_FILE, json.dumps(wanted, indent=1)):
        _check_state(read_state(out), wanted, out)
    _write_atomic(out / "sweep.toml", spec.source)
    _write_atomic(out / "base_scenario.toml", spec.base.to_toml())
    pending = tuple(c for c in range(wanted["num_chunks"]) if not chunk_path(out, c).exists())
    return Plan(out, wanted, pending)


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
    chunk = state["chunk_size"]
    _check_state(state, _state(spec, chunk, dtype.name, device_layout(chunk, **host_devices())), out)
    _inject_fault(chunk_id)
    indices = _chunk_members(chunk_id, chunk, spec.num_members)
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
    written = _publish(path, json.dumps(record))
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


def collect(spec: SweepSpec | None, out_dir) -> list[dict]:
    """Write ``results.csv`` from a sweep folder's chunks and return its rows, or raise an
    error naming the missing chunks. ``spec`` (optional) must be the folder's sweep."""
    out = pathlib.Path(out_dir)
    state = read_state(out)
    if spec is not None and state["sweep"] != sweep_digest(spec):
        raise ValueError(f"{out}: holds chunks of a different sweep file or base scenario")
    missing = [c for c in range(state["num_chunks"]) if not chunk_path(out, c).exists()]
    if missing:
        raise ValueError(
            f"{out}: {len(missing)} of {state['num_chunks']} chunks missing "
            f"(chunk ids {_id_ranges(missing)}); "
            "run the processes that own them, or the sweep again with the same --out, to finish them"
        )
    rows = _present_rows(out, state)
    write_table(rows, out / "results.csv")
    return rows


def _present_rows(out: pathlib.Path, state: dict) -> list[dict]:
    paths = (chunk_path(out, c) for c in range(state["num_chunks"]))
    return [row for path in paths if path.exists() for row in json.loads(path.read_text())["rows"]]


class _Claims:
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
            holder = json.loads(path.read_text())
            age = time.time() - path.stat().st_mtime
        except (OSError, ValueError):  # just created (still empty) or just released
            return False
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
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as fh:
            json.dump(self.me, fh)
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


def _run_here(spec: SweepSpec, p: Plan, chunk_ids, *, claims: bool, max_chunks, bar) -> int:
    """Run ``chunk_ids`` in this process; with ``claims``, chunks another live process has
    claimed are left to it, and waited for at the end (or taken over if it dies). Returns
    how many chunks this process wrote."""
    claimer = _Claims(p.out) if claims else None
    todo, written = list(chunk_ids), 0
    try:
        while todo:
            waiting = []
            for c in todo:
                if chunk_path(p.out, c).exists():
                    bar.update(len(p.members(c)))
                    continue
                if max_chunks is not None and written >= max_chunks:
                    return written
                if claimer is not None and not claimer.try_claim(c):
                    waiting.append(c)
                    continue
                try:
                    written += run_chunk(spec, p.out, c)["written"]
                finally:
                    if claimer is not None:
                        claimer.release(c)
                bar.update(len(p.members(c)))
            todo = waiting
            if todo:
                time.sleep(0.2)
    finally:
        if claimer is not None:
            claimer.close()
    return written


def _run_on(executor, spec: SweepSpec, p: Plan, bar) -> dict[int, str]:
    """Submit every pending chunk to ``executor``; returns the failures (chunk id -> error).

    A worker that dies takes every chunk it held with it, so a poison chunk can fail a
    healthy one that happened to wait on the same worker: chunks lost that way are rerun one
    at a time, where a death names only the chunk that caused it. A chunk whose record is on
    disk is done, whatever its future says (its worker died after writing it)."""
    tasks = {c: spec.subset(p.members(c)[0], p.members(c)[-1] + 1) for c in p.pending}
    futures = {executor.submit(chunk_task, task, p.out, c): c for c, task in tasks.items()}
    errors = {}
    for future in concurrent.futures.as_completed(futures):
        c = futures[future]
        try:
            future.result()
        except Exception as err:  # a worker's error or its death: the other chunks go on
            errors[c] = err
        bar.update(len(p.members(c)))
    lost = [c for c, err in sorted(errors.items()) if type(err).__name__ in WORKER_DEATHS]
    if len(lost) > 1:  # a single lost chunk is the one that killed its workers
        for c in (c for c in lost if not chunk_path(p.out, c).exists()):
            try:
                executor.submit(chunk_task, tasks[c], p.out, c).result()
                del errors[c]
            except Exception as err:  # noqa: BLE001 - this chunk's own failure now
                errors[c] = err
    failed = (c for c in errors if not chunk_path(p.out, c).exists())
    return {c: f"{type(errors[c]).__name__}: {errors[c]}" for c in failed}


WORKER_DEATHS = ("KilledWorker",)
"""Errors an executor raises for a chunk whose worker died (Dask's name), not for an error of
the chunk itself."""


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
    if out_dir is None:
        if process is not None or executor is not None:
            raise ValueError("process, executor: a sweep shared by processes needs an out_dir to meet in")
        chunk = _chunk_size(spec, chunk_size, len(jax.local_devices()))
        chunks = range(-(-spec.num_members // chunk))
        members = (_chunk_members(c, chunk, spec.num_members) for c in chunks)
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
            failures = _run_on(executor, spec, p, bar)
            if failures:
                raise ChunksFailed(p.out, failures, p.num_chunks)
        else:
            _run_here(spec, p, share, claims=process is None, max_chunks=max_chunks, bar=bar)
    finally:
        bar.close()
    present = [c for c in range(p.num_chunks) if chunk_path(p.out, c).exists()]
    if (process is not None and process[1] > 1) or len(present) < p.num_chunks:
        return _present_rows(p.out, p.state)
    return collect(spec, p.out)


SLURM_VARIABLES = ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_MIN", "SLURM_ARRAY_TASK_COUNT")


def slurm_process(environ=None) -> tuple[int, int]:
    """``(index, count)`` of this Slurm job array task (``--process slurm``), from the array's
    task id, minimum id, step and count; an error outside a job array."""
    environ = os.environ if environ is None else environ
    missing = [name for name in SLURM_VARIABLES if not environ.get(name)]
    if missing:
        raise ValueError(
            f"--process slurm: {', '.join(missing)} not set: run it as a task of a Slurm job array "
            "(sbatch --array=0-K ...), or give --process INDEX COUNT"
        )
    task, low, count = (int(environ[name]) for name in SLURM_VARIABLES)
    step = int(environ.get("SLURM_ARRAY_TASK_STEP") or 1)
    return (task - low) // step, count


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
    if stops:
        recheck_cfg = spec.recheck_scenario().config()
        slots = _recheck_batch(chunk)
        # Padded to whole slot sets: few distinct shapes, few compiles of the member gather.
        members = [indices[k] for k in stops]
        members += [members[-1]] * (-len(members) % slots)
        rerun = run_queue(recheck_cfg, member_params(spec, members, dtype), slots=slots, active=len(stops))
        for k, m in zip(stops, metric_rows(rerun, None)):
            rk4 = {key: rows[k][key] for key in RECHECK_COLUMNS}
            rows[k] = _member_row(spec, indices[k], m) | rk4 | {"rechecked": True}
    return rows


def _recheck_batch(chunk: int) -> int:
    """Member slots of the recheck's queue: a whole number of member blocks on every device
    (one compile for every recheck of a sweep), at most the chunk size."""
    devices = len(jax.local_devices())
    return min(chunk, devices * member_block(-(-chunk // devices)))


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
    "member_scenario",
    "recheck_summary",
    "summary_lines",
]
