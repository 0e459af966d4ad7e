"""The ensemble engine: members of one scenario stepped together, the sweeps', the tuner's
screen and ``population.evaluate``'s one batched path.

Members differ only in array values (``Params``), laid out member-minor: every float leaf
carries the member axis last, so the physics is the single-run code with wider arrays. A
batch is split over the local devices (``shard_map``) and stepped in member blocks
(``lax.map``) of a size per backend; padding members start frozen.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np

from . import integrate, metrics
from .controller import Config, Params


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


MEMBER_BLOCK = 48
"""Most members one CPU core steps together. Per member, a member-minor step costs least from
about 16 to 128 members and 1.35x more at 1024 (measured on the 2-core CI-class machine): a
block's whole working set, ``[N//2, N, 2, 48]`` pair arrays included, then stays in the
core's caches. Not a power of two: in blocks of 32 or 64 members every state array of the
8-robot scenario is a multiple of 4 KiB (``[8, 2, 32]`` float64 is 4,096 bytes), and the
1,024-member RK4 ensemble steps 1.1-1.25x fewer member-steps/s than in blocks of 24, 40, 48
or 56 (fresh-process pairs, 1 and 2 devices; 31 and 33 are slower still: the vectors hold 8
float64). The results are the same bit for bit in any block. Larger device batches run as a
loop over blocks (:func:`member_block`)."""


VECTOR_MEMBERS = 8
"""Members per 512-bit vector of float64: :func:`member_block` rounds a block up to a multiple
(an odd block of 31 or 33 members stepped 0.8-1.0x the member-steps/s of 32)."""


MEMBER_BLOCKS = {"cpu": MEMBER_BLOCK}
"""Member block per backend. A backend not named here (a GPU) steps a device's whole share
of a chunk as one block: its cost is per kernel launch, and a loop over blocks only
multiplies the launches. ``REGIONREACH_MEMBER_BLOCK=K`` overrides it (recorded in the
sweep's device layout, so a folder is never continued with another block)."""
QUEUE_BLOCK = 16
"""Member block of :func:`run_queue` on a CPU. The queue packs its running members into each
device's first blocks, so a narrower block lets a member left running alone step 16 lanes,
not 32 (measured, 64 slots on 2 cores, warm: the stabilised sweep's 131 RK4 stops 19.5 s at
16, 26.7 s at 8, 31.8 s at 32; 64 literal escapes 4.8, 4.8, 5.8 s; cold, the whole 512-member
recheck sweep 29.5-30.4 s at 12, 31.8-32.0 s at 24, 30.1-30.5 s at 16). A sweep's recheck gives
each device one such block of slots (``sweeps._recheck_batch``): with two, the loop over a
device's blocks compiled into the kernel too, 3-4 s more of compile for the same attempts."""


QUEUE_SEGMENT = 2000
"""Attempts after which a segment of :func:`run_queue` ends even if a member has not reached
the segment's last save time: a member crawling in time (the literal model's slowest
escapes take 80,000-160,000 attempts to cover 0.1 s) otherwise held every slot of its
device until it stopped, finished members waiting unreplaced."""


def member_block(per_device: int, backend: str | None = None, lanes: int = 1) -> int:
    """Members stepped together on one device of ``backend`` (default: JAX's), at most
    ``per_device``: the device's share in as few blocks of at most :data:`MEMBER_BLOCKS`'s
    width as it takes, their count a multiple of ``lanes`` (the :func:`lane_count` that steps
    them side by side, so that no lane waits on another's extra block) where each block keeps
    a vector of members, each block rounded up to :data:`VECTOR_MEMBERS`. A device's 512
    members: 11 blocks of 48 (528, 16 frozen padding); 128 members in 2 lanes: 4 blocks of 32."""
    override = os.environ.get("REGIONREACH_MEMBER_BLOCK", "")
    if override:
        if not override.isdigit() or int(override) < 1:
            raise ValueError(f"REGIONREACH_MEMBER_BLOCK: expected a positive integer, got {override!r}")
        return max(1, min(int(override), per_device))
    width = MEMBER_BLOCKS.get(backend or jax.default_backend(), per_device)
    count = -(-per_device // width)
    if lanes > 1 and per_device >= lanes * VECTOR_MEMBERS:
        count = -(-count // lanes) * lanes
    block = -(-per_device // count)
    if count > 1:
        block = -(-block // VECTOR_MEMBERS) * VECTOR_MEMBERS
    return max(1, min(block, width, per_device))


def queue_block(per_device: int, backend: str | None = None) -> int:
    """:func:`run_queue`'s member block on ``backend``: :data:`QUEUE_BLOCK` on a CPU, as
    :func:`member_block` elsewhere (``REGIONREACH_MEMBER_BLOCK`` overrides both)."""
    if (backend or jax.default_backend()) != "cpu" or os.environ.get("REGIONREACH_MEMBER_BLOCK"):
        return member_block(per_device, backend)
    return max(1, min(QUEUE_BLOCK, per_device))


def _is_member_leaf(leaf) -> bool:
    """Float leaves of ``Params`` carry the member axis; integer ones (graph edges) are shared."""
    return not jnp.issubdtype(leaf.dtype, jnp.integer)


def _member_spec(leaf, batched_ints: bool):
    """Partition spec along the trailing member axis (shared structure leaves replicated;
    every carry leaf, integer ones included, is per member: ``batched_ints``)."""
    if not batched_ints and not _is_member_leaf(leaf):
        return jax.sharding.PartitionSpec()
    return jax.sharding.PartitionSpec(*([None] * (leaf.ndim - 1)), "members")


@functools.partial(jax.jit, static_argnames=("cfg", "blocks", "block_size", "mesh", "attempt_cap"))
def _ensemble_segment(
    params: Params, carry: integrate.Carry, *, cfg: Config, blocks, block_size, mesh, attempt_cap=None
):
    """``blocks`` saved blocks of a member-minor ensemble: each device steps its own members
    (``shard_map``: no collective, so a device whose members have all stopped skips ahead on
    its own), ``block_size`` members at a time (``lax.map`` over member blocks)."""
    segment = integrate.make_segment(cfg, blocks, save=False, attempt_cap=attempt_cap)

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
    """Repeat the last member up to ``total`` members (padding is sliced off the results), on
    the host (as :func:`_on_mesh` places them)."""

    def pad(leaf):
        if not _is_member_leaf(leaf) or leaf.shape[-1] == total:
            return leaf
        leaf = np.asarray(leaf)
        return np.concatenate([leaf, np.repeat(leaf[..., -1:], total - leaf.shape[-1], axis=-1)], axis=-1)

    return jax.tree.map(pad, params)


def dispatch_lanes(blocks: int, mesh=None, backend: str | None = None) -> int:
    """``blocks`` member blocks' :func:`lane_count`, at most one lane per block."""
    return max(1, min(lane_count(mesh, backend), blocks))


def lane_count(mesh=None, backend: str | None = None) -> int:
    """Independent lanes of member blocks that :func:`run_members`, :func:`run_queue` and the
    tuner's ``population.Engine`` run side by side.

    XLA:CPU compiles a member block's time loop into one kernel, which runs on one core, and
    runs one device's dispatches one after another. A process on one CPU device (the Python
    API's default) would leave its other cores idle, so the blocks are dealt into one lane
    per core, each lane's segments run by a thread of its own (measured, 1,024 members of the
    paper preset over 0.9 s on 2 cores, fresh-process pairs: 1.87x the member-steps/s of one
    lane; two devices instead, 1.8x). One lane where the process chose its devices
    (``--xla_force_host_platform_device_count``: the CLI's one per core, Dask's workers) and
    off a CPU; :func:`dispatch_lanes` uses no more lanes than blocks. ``REGIONREACH_LANES=K``
    overrides. A member's arithmetic does not depend on its lane: the results are the same,
    bit for bit.
    """
    override = os.environ.get("REGIONREACH_LANES", "")
    if override:
        if not override.isdigit() or int(override) < 1:
            raise ValueError(f"REGIONREACH_LANES: expected a positive integer, got {override!r}")
        return int(override)
    devices = len(jax.local_devices()) if mesh is None else mesh.devices.size
    chose_devices = "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    if (backend or jax.default_backend()) != "cpu" or devices > 1 or chose_devices:
        return 1
    return host_cores()


def host_cores() -> int:
    """The CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def compile_side_by_side(lowered: list) -> list:
    """``[program.compile() for program in lowered]``, each in a thread of its own (lowered,
    traced, in the caller's thread). XLA compiles a program on one core and releases the GIL
    meanwhile: two programs compiled together took 3.6 s against 4.7 s one after the other
    (a fixed-step and an adaptive rollout of ``paper-stabilized``, 2 cores). A compiled
    program fills the jit cache, so the calls that follow do not compile again."""
    if len(lowered) < 2:
        return [program.compile() for program in lowered]
    with concurrent.futures.ThreadPoolExecutor(len(lowered)) as pool:
        return list(pool.map(lambda program: program.compile(), lowered))


def _joined(lanes: list):
    """The lanes' outputs (pytrees of ``[..., members]`` leaves) joined along the member axis,
    on the host."""
    return jax.tree.map(lambda *parts: np.concatenate([np.asarray(p) for p in parts], axis=-1), *lanes)


def side_by_side(lane, lanes_args: list) -> list:
    """``[lane(stop, *args) for args in lanes_args]``, each in a thread of its own (results in
    order). An exception in the caller (Ctrl-C) sets the ``threading.Event`` ``stop``, which
    a lane reads between its segments, so its thread ends soon after, not at its last one."""
    stop = threading.Event()
    with concurrent.futures.ThreadPoolExecutor(len(lanes_args)) as pool:
        futures = [pool.submit(lane, stop, *args) for args in lanes_args]
        try:
            done, _ = concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_EXCEPTION)
            for future in done:  # the first failure, whichever lane it is in
                if future.exception() is not None:
                    raise future.exception()
            return [future.result() for future in futures]
        except BaseException:
            stop.set()
            raise


SEGMENTS = 10
"""Segments a run is cut into by default (:func:`run_members`, :func:`run_queue`): the host
reads the stop flags between them."""


def _save_blocks_per_segment(total: int, segments: int) -> int:
    """Save blocks per segment for ``total`` blocks in at most ``segments`` segments."""
    return -(-total // min(segments, total))


def run_members(
    cfg: Config,
    params: Params,
    *,
    segments: int = SEGMENTS,
    block_size: int | None = None,
    active: int | None = None,
    keep_last: bool = False,
    compile_after_stops: tuple | None = None,
):
    """Run a member-minor ensemble to the end (or until every member stopped).

    The physics is written for trailing ensemble axes, so this is the single-run code with
    wider arrays: no ``vmap``, the member axis is the minor, vectorised one. Members are split
    evenly over the local devices and stepped ``block_size`` at a time (default
    :func:`member_block`: at most 48 on a CPU, a device's whole share elsewhere; padded with copies of
    the last member where the count does not divide); on a single CPU device, the blocks run
    in :func:`dispatch_lanes` side by side. Stopped members are frozen; a block whose members
    have all stopped skips its remaining steps, and the host stops stepping once every
    member has stopped.

    Adaptive integrators run through the same code: every member keeps its own time and step
    size and finishes on its own (a member block's wall time is its slowest member's).

    ``active``: only the first ``active`` members matter (the caller padded the rest); padding
    members, the caller's and the device split's, start frozen, so a block of padding costs
    nothing. ``compile_after_stops = (count, programs)``: once ``count`` members have stopped
    (diverged or crossed the barrier), ``programs()``' lowered programs compile in a thread
    beside the run, which waits for them before it returns (the recheck's
    :func:`queue_programs`: the queue then finds them compiled).

    Returns:
      metrics with a trailing member axis (one entry per member given); with ``keep_last``
      ``(metrics, last)``, ``last`` a :class:`LastStates` (the final carries, still on the
      devices) for a later :meth:`LastStates.stiffness_hints`.
    """
    batch = jax.tree.leaves(params)[-1].shape[-1]
    mesh, size, block = _member_layout(batch, block_size)
    lanes = dispatch_lanes(size // block, mesh)
    per_lane = -(-size // (lanes * block)) * block  # whole blocks per lane; the rest padding
    size = per_lane * lanes
    params = _pad_members(params, size)
    frozen = np.arange(size) >= (batch if active is None else active)
    lane_params = [
        _on_mesh(_take_members(params, slice(k * per_lane, (k + 1) * per_lane)), mesh) for k in range(lanes)
    ]
    carries = [
        _started(cfg, p, frozen[k * per_lane : (k + 1) * per_lane], mesh) for k, p in enumerate(lane_params)
    ]
    total = integrate.num_blocks(cfg)
    blocks = _save_blocks_per_segment(total, segments)
    options = dict(cfg=cfg, blocks=blocks, block_size=block, mesh=mesh)

    early = _CompileAfterStops(compile_after_stops, lanes)

    def run_lane(stop, lane_params, carry, lane=0):
        for _ in range(-(-total // blocks)):
            if stop.is_set():
                break
            carry = _ensemble_segment(lane_params, carry, **options)
            # Reading the flags blocks: no pile-up of dispatched segments.
            early.count(lane, carry)
            if _finished(cfg, carry).all():
                break
        return carry

    # The segment and the summary compiled together, first: the threads of the lanes then
    # do not each compile the segment.
    compile_side_by_side(
        [
            _ensemble_segment.lower(lane_params[0], carries[0], **options),
            metrics.summarize_jit.lower(lane_params[0], carries[0], cfg=cfg),
        ]
    )
    with early:
        if lanes == 1:
            carries = [run_lane(threading.Event(), lane_params[0], carries[0])]
        else:
            # One thread per lane: the runtime runs one device's dispatches one after another,
            # a thread's call while the others wait on theirs.
            carries = side_by_side(run_lane, [(*args, k) for k, args in enumerate(zip(lane_params, carries))])
    summaries = _joined([metrics.summarize_jit(p, c, cfg=cfg) for p, c in zip(lane_params, carries)])
    summary = jax.tree.map(lambda leaf: leaf[..., :batch], summaries)
    if not keep_last:
        return summary
    return summary, LastStates(cfg, tuple(lane_params), tuple(carries), batch)


class _CompileAfterStops:
    """:func:`run_members`' ``compile_after_stops``: counts each lane's stopped members after
    its segments and starts the compile, once, when they reach the count. A context: on exit
    it waits for the compile, so that no thread outlives the run."""

    def __init__(self, request: tuple | None, lanes: int):
        self.threshold, self.programs = request if request else (0, None)
        self.stopped = [0] * lanes
        self.lock = threading.Lock()
        self.pool = self.future = None

    def count(self, lane: int, carry: integrate.Carry) -> None:
        if self.programs is None or self.future is not None:
            return
        status = np.asarray(carry.monitors.status)
        self.stopped[lane] = int(np.isin(status, (integrate.DIVERGED, integrate.BARRIER_CROSSED)).sum())
        with self.lock:
            if self.future is None and sum(self.stopped) >= self.threshold:
                self.pool = concurrent.futures.ThreadPoolExecutor(1)
                self.future = self.pool.submit(lambda: compile_side_by_side(self.programs()))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.pool is not None:
            self.pool.shutdown(wait=True)
            if exc[0] is None:
                self.future.result()  # its error, if any, is the caller's
        return False


@dataclasses.dataclass(frozen=True)
class LastStates:
    """An ensemble's final carries as :func:`run_members` left them (on its devices, padded),
    one per dispatch lane."""

    cfg: Config
    params: tuple[Params, ...]
    carries: tuple[integrate.Carry, ...]
    members: int

    def stiffness_hints(self) -> np.ndarray:
        """``[members]`` :func:`integrate.stiffness_hint` at each member's last good state
        (one compile, 1.6-3 s on 2 cores: callers ask only when a hint explains something)."""
        lanes = [integrate.stiffness_hint_jit(self.cfg, p, c) for p, c in zip(self.params, self.carries)]
        return _joined(lanes)[: self.members]


def _member_layout(batch: int, block_size: int | None = None, queue: bool = False):
    """``(mesh, size, block)`` for ``batch`` members: the local devices (one member each if
    fewer), ``size`` members in all (padded to whole blocks on every device), ``block`` per
    member block (default :func:`member_block`, or :func:`queue_block` for a ``queue``)."""
    devices = jax.local_devices()[:batch]  # fewer members than devices: one each
    mesh = jax.sharding.Mesh(np.array(devices), ("members",))
    per_device = -(-batch // len(devices))
    if block_size:
        block = min(block_size, per_device)
    else:
        block = queue_block(per_device) if queue else member_block(per_device, lanes=lane_count(mesh))
    per_device = -(-per_device // block) * block
    return mesh, per_device * len(devices), block


def _on_mesh(params: Params, mesh) -> Params:
    """``params`` split over ``mesh`` from host copies: placing a device array compiled a
    slicing program per leaf shape (9 compiles, 0.55 s of a 512-member sweep's setup)."""

    def place(leaf):
        return jax.device_put(np.asarray(leaf), jax.sharding.NamedSharding(mesh, _member_spec(leaf, False)))

    return jax.tree.map(place, params)


def _started(cfg: Config, params: Params, frozen, mesh) -> integrate.Carry:
    """The starting carry of ``params``' members, ``frozen`` ones (padding) stopped, laid out
    as :func:`_ensemble_segment` returns it: the first segment then runs the same compiled
    program as the others (measured: a carry as ``start`` lays it out compiled every sweep's
    segment twice)."""
    carry = integrate.freeze(integrate.start(params, cfg=cfg), frozen)
    return jax.tree.map(
        lambda leaf: jax.device_put(leaf, jax.sharding.NamedSharding(mesh, _member_spec(leaf, True))), carry
    )


def _take_members(params: Params, members) -> Params:
    """``params`` of the members ``members`` (indices or a slice along the member axis),
    gathered on the host: a few small arrays, where a jitted gather was a compile of its own
    (0.3-0.5 s)."""
    return jax.tree.map(
        lambda leaf: np.asarray(leaf)[..., members] if _is_member_leaf(leaf) else leaf, params
    )


def _arranged(fresh: integrate.Carry, carry: integrate.Carry, source) -> integrate.Carry:
    """Slot ``i`` of the result holds ``carry``'s slot ``source[i]``, or ``fresh``'s slot ``i``
    where ``source[i] < 0`` (a member starting there, or an empty slot); on the host, in the
    carry's own layout (another sharding would compile the segment again)."""

    def arrange(new, old):
        moved = np.where(
            source >= 0, np.take(np.asarray(old), np.maximum(source, 0), axis=-1), np.asarray(new)
        )
        return jax.device_put(moved, old.sharding)

    return jax.tree.map(arrange, fresh, carry)


def _finished(cfg: Config, carry: integrate.Carry) -> np.ndarray:
    """:func:`integrate.finished` on the host (the eager version compiled three tiny programs)."""
    return integrate.finished_from(cfg, np.asarray(carry.monitors.status), np.asarray(carry.clock.next_save))


def _packed_slots(count: int, devices: int, per_device: int) -> np.ndarray:
    """Slots of ranks ``0 .. count-1``: dealt round the devices, each device's from its first
    slot on. Running members then fill a device's first member blocks; the blocks behind
    hold only finished slots and skip their attempts."""
    rank = np.arange(count)
    return (rank % devices) * per_device + rank // devices


def _placed(member_of, running, starting, devices: int):
    """``(source, member_of)`` after a refill: the slots ``running`` keep their members and
    the ``starting`` members join them, all packed (:func:`_packed_slots`, running first, in
    slot order); ``source[i]``: the old slot of slot ``i``'s member, ``-1`` for a new start."""
    size = len(member_of)
    where = _packed_slots(len(running) + len(starting), devices, size // devices)
    source, placed = np.full(size, -1), np.full(size, -1)
    source[where[: len(running)]] = running
    placed[where[: len(running)]] = member_of[running]
    placed[where[len(running) :]] = starting
    return source, placed


def run_queue(
    cfg: Config,
    params: Params,
    *,
    slots: int,
    segments: int = SEGMENTS,
    active: int | None = None,
    block_size: int | None = None,
) -> dict:
    """:func:`run_members` for members whose costs differ widely (the adaptive recheck):
    ``slots`` member slots step at a time, ``block_size`` (default :func:`queue_block`) in
    each member block. At each segment's end a slot whose member has finished takes the next
    waiting member, and the running members are packed into each device's first blocks, so
    a block costs about its members' mean, not its slowest member, and a member left running
    alone steps one narrow block, not a wide one. On one CPU device the members are dealt
    round :func:`dispatch_lanes` (a queue of ``slots`` slots and a thread each), in order.

    Each member takes the steps of its own run whatever its slot, lane and block-mates, so
    the metrics equal :func:`run_members`' (to round-off). Returns the same dict (no stiffness).
    """
    params = jax.tree.map(np.asarray, params)  # gathered on the host at every refill
    active, mesh, size, lanes, options = _queue_layout(cfg, params, slots, segments, active, block_size)
    # Interleaved, so that every lane gets its share of the first (often slowest) members.
    starts = [_queue_start(cfg, params, list(range(k, active, lanes)), mesh, size) for k in range(lanes)]
    lane = functools.partial(_queue_lane, cfg, params, mesh=mesh, options=options)
    # Compiled once, here, together: not once per thread (nothing to do where
    # queue_programs compiled them already).
    compile_side_by_side(_queue_programs(cfg, *starts[0][:2], options))
    if lanes == 1:
        results = lane(threading.Event(), *starts[0])
    else:
        parts = side_by_side(lane, starts)
        results = {member: row for part in parts for member, row in part.items()}
    return {k: np.stack([results[i][k] for i in range(active)], axis=-1) for k in results[0]}


def queue_programs(cfg: Config, params: Params, *, slots: int) -> list:
    """The programs ``run_queue(cfg, params, slots=slots)`` compiles first (its segment and
    summary; its default segments and block, at least ``slots`` members active), lowered, to
    compile early, beside other work (``run_members(compile_after_stops=...)``): only the
    members' shapes count, so any ``slots`` members will do."""
    params = jax.tree.map(np.asarray, params)
    active, mesh, size, _, options = _queue_layout(cfg, params, slots)
    slot_params, carry = _queue_start(cfg, params, list(range(active)), mesh, size)[:2]
    return _queue_programs(cfg, slot_params, carry, options)


def _queue_layout(
    cfg: Config, params: Params, slots: int, segments: int = SEGMENTS, active=None, block_size=None
):
    """``(active, mesh, size, lanes, options)`` of :func:`run_queue`."""
    active = jax.tree.leaves(params)[-1].shape[-1] if active is None else active
    mesh, size, block = _member_layout(min(slots, active), block_size, queue=True)
    lanes = dispatch_lanes(-(-active // block), mesh)
    blocks = _save_blocks_per_segment(integrate.num_blocks(cfg), segments)
    options = dict(cfg=cfg, blocks=blocks, block_size=block, mesh=mesh, attempt_cap=QUEUE_SEGMENT)
    return active, mesh, size, lanes, options


def _queue_programs(cfg: Config, slot_params: Params, carry: integrate.Carry, options: dict) -> list:
    return [
        _ensemble_segment.lower(slot_params, carry, **options),
        metrics.summarize_jit.lower(slot_params, carry, cfg=cfg),
    ]


def _queue_start(cfg: Config, params: Params, waiting: list, mesh, size: int):
    """A queue's first slots: ``(slot_params, carry, member_of, waiting)``, the members of
    ``waiting`` placed in order (:func:`_placed`), those left waiting after them."""
    _, member_of = _placed(np.full(size, -1), [], waiting[:size], mesh.devices.size)
    slot_params = _on_mesh(_take_members(params, np.maximum(member_of, 0)), mesh)
    return slot_params, _started(cfg, slot_params, member_of < 0, mesh), member_of, waiting[size:]


def _queue_lane(
    cfg: Config, params: Params, stop, slot_params, carry, member_of, waiting, *, mesh, options
) -> dict:
    """One queue to its end from :func:`_queue_start` (or until ``stop`` is set):
    ``{member: its metrics}``."""
    size, devices = len(member_of), mesh.devices.size
    count = int(np.sum(member_of >= 0)) + len(waiting)
    waiting = list(waiting)
    results: dict[int, dict] = {}
    while len(results) < count and not stop.is_set():
        carry = _ensemble_segment(slot_params, carry, **options)
        done = _finished(cfg, carry) & (member_of >= 0)
        if not done.any():
            continue
        summary = jax.tree.map(np.asarray, metrics.summarize_jit(slot_params, carry, cfg=cfg))
        for slot in np.flatnonzero(done):
            results[int(member_of[slot])] = {k: v[..., slot] for k, v in summary.items()}
        if len(results) == count:
            break
        running = np.flatnonzero((member_of >= 0) & ~done)
        starting = waiting[: size - len(running)]
        del waiting[: len(starting)]
        source, member_of = _placed(member_of, running, starting, devices)
        slot_params = _on_mesh(_take_members(params, np.maximum(member_of, 0)), mesh)
        fresh = _started(cfg, slot_params, member_of < 0, mesh)
        carry = _arranged(fresh, carry, source)
    return results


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


__all__ = [
    "MEMBER_BLOCK",
    "MEMBER_BLOCKS",
    "CHUNK_CAPS",
    "member_block",
    "LastStates",
    "QUEUE_BLOCK",
    "queue_block",
    "dispatch_lanes",
    "lane_count",
    "compile_side_by_side",
    "queue_programs",
    "run_members",
    "run_queue",
    "stack_members",
    "select_member",
    "metric_rows",
    "default_chunk_size",
]
