"""Classic RK4 over pytrees and the ``lax.scan`` rollout with monitors carried in the scan.

The rollout advances ``save_every`` RK4 steps per *block* and records one trajectory row per
block. Everything a user needs to judge a run is carried, not recomputed from saved rows:

* the running minimum pairwise distance (checked after every RK4 step);
* extremes of ``ρ``, ``α``, ``β`` and ``|τ|``;
* an event status: a crossed collision barrier (``d <= r``) or divergence (a non-finite
  state entry or one above ``divergence_threshold``), with the step and robots involved.

After an event the state is frozen at the last good step (a ``where``, so it works under
``jit`` and ``vmap``): one member's failure never turns into NaN elsewhere. Steps past
``num_steps`` are no-ops too, so a run can be cut into equal segments for progress bars.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from . import collision, regions
from . import neighbors as nbr
from .controller import STATE_FIELDS, Config, Params, State, closed_loop, initial_state

RUNNING, BARRIER_CROSSED, DIVERGED = 0, 1, 2
STATUS_NAMES = {RUNNING: "completed", BARRIER_CROSSED: "barrier_crossed", DIVERGED: "diverged"}


def rk4(vector_field, dt):
    """Classic fourth-order Runge-Kutta step over pytrees.

    Args:
      vector_field: ``f(t, y, args) -> (dy/dt, aux)`` with ``dy/dt`` shaped like ``y``.
      dt: step size.

    Returns:
      ``step(t, y, args) -> (y_next, aux)``, ``aux`` from the first stage (at ``(t, y)``).
    """

    def axpy(a, x, y):
        return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)

    def step(t, y, args):
        k1, aux = vector_field(t, y, args)
        k2, _ = vector_field(t + 0.5 * dt, axpy(0.5 * dt, k1, y), args)
        k3, _ = vector_field(t + 0.5 * dt, axpy(0.5 * dt, k2, y), args)
        k4, _ = vector_field(t + dt, axpy(dt, k3, y), args)
        y_next = jax.tree.map(
            lambda yi, a, b, c, d: yi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4
        )
        return y_next, aux

    return step


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Monitors:
    """Quantities carried through the scan.

    Attributes:
      min_dist2: ``[]`` smallest squared pairwise distance so far (every RK4 step).
      min_rho, max_alpha, max_beta, max_abs_tau: ``[]`` extremes over the run.
      status: ``[]`` int32, ``RUNNING`` / ``BARRIER_CROSSED`` / ``DIVERGED``.
      event_step: ``[]`` int32, the step whose result triggered the event (-1: none).
      event_robots: ``[N]`` bool, robots involved in the event.
      event_fields: ``[len(STATE_FIELDS)]`` bool, state fields that diverged.
      event_values: ``[len(STATE_FIELDS)]`` largest ``|entry|`` of each field in the rejected
        state of the event step (what ran away, and how far; may be inf or NaN).
      inside_since: ``[]`` first saved time from which every robot stayed inside (NaN: none).
      steps_done: ``[]`` int32, steps accepted so far; the state is at ``steps_done * dt``.
    """

    min_dist2: jax.Array
    min_rho: jax.Array
    max_alpha: jax.Array
    max_beta: jax.Array
    max_abs_tau: jax.Array
    status: jax.Array
    event_step: jax.Array
    event_robots: jax.Array
    event_fields: jax.Array
    event_values: jax.Array
    inside_since: jax.Array
    steps_done: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    state: State
    monitors: Monitors
    neighbors: nbr.NeighborList | None = None  # interactions = "neighbor-list" only


@functools.partial(jax.jit, static_argnames="cfg")
def rebuild_neighbors(params: Params, carry: Carry, *, cfg: Config) -> Carry:
    """``carry`` with its neighbour list rebuilt at its positions with ``cfg.capacity``."""
    fresh = nbr.build(carry.state.x, interaction_cutoff(params), cfg.capacity, carry.neighbors.builds)
    return dataclasses.replace(carry, neighbors=fresh)


def interaction_cutoff(params: Params):
    """The collision term's range: ``R``, or ``R_c`` when the repulsion-range modification is on."""
    return jnp.where(params.mods.repulsion_range > 0, params.mods.repulsion_range, params.R)


def closest(cfg: Config, params: Params, x, neighbors):
    """:func:`collision.closest_pairs` over all pairs or over the neighbour list."""
    if neighbors is None:
        return collision.closest_pairs(x, params.r**2)
    reach = interaction_cutoff(params) + cfg.capacity.skin
    return collision.neighbor_closest_pairs(x, neighbors, params.r**2, reach**2)


def all_inside(cfg: Config, params: Params, x, t) -> jax.Array:
    """Whether every robot satisfies every true constraint ``f_k(x_i - x_0(t) - c_k) <= 0``."""
    x0 = regions.reference_position(cfg.reference, params.reference, t)
    f = regions.constraint_values(cfg.shapes, params.region, x, x0)  # [K, N, *B]
    return jnp.all(f <= 0, axis=(0, 1))


def batch_shape(params: Params) -> tuple:
    """Trailing ensemble axes ``*B`` (``()`` for a single run): those of the scalar ``gamma``."""
    return jnp.shape(params.gamma)


def _per_robot_axes(leaf, num_batch: int) -> tuple:
    """Axes of a state leaf between the robot axis and the ensemble axes."""
    return tuple(range(1, leaf.ndim - num_batch))


def init_carry(cfg: Config, params: Params) -> Carry:
    """The carry at ``t = 0``."""
    state = initial_state(params)
    dtype = state.x.dtype
    batch = batch_shape(params)
    neighbors = None
    if cfg.uses_neighbor_list:
        if batch:
            raise ValueError("interactions = 'neighbor-list' runs one scenario at a time (no ensemble axes)")
        neighbors = nbr.build(state.x, interaction_cutoff(params), cfg.capacity)
    min_dist2, _ = closest(cfg, params, state.x, neighbors)
    inside = all_inside(cfg, params, state.x, jnp.zeros(batch, dtype))
    fields = len(STATE_FIELDS)
    monitors = Monitors(
        min_dist2=min_dist2,
        min_rho=jnp.ones(batch, dtype),
        max_alpha=jnp.max(state.alpha, axis=0),
        max_beta=jnp.max(state.beta, axis=0),
        max_abs_tau=jnp.zeros(batch, dtype),
        status=jnp.full(batch, RUNNING, jnp.int32),
        event_step=jnp.full(batch, -1, jnp.int32),
        event_robots=jnp.zeros((cfg.num_robots,) + batch, bool),
        event_fields=jnp.zeros((fields,) + batch, bool),
        event_values=jnp.zeros((fields,) + batch, dtype),
        inside_since=jnp.where(inside, 0.0, jnp.nan).astype(dtype),
        steps_done=jnp.zeros(batch, jnp.int32),
    )
    return Carry(state, monitors, neighbors)


def _bad_entries(state: State, threshold, num_batch: int):
    """Per field ``[F, *B]``: any non-finite or too-large entry; per robot ``[N, *B]``: the same
    over all fields."""
    field_bad, robot_bad = [], []
    for name in STATE_FIELDS:
        leaf = getattr(state, name)
        bad = ~jnp.isfinite(leaf) | (jnp.abs(leaf) > threshold)
        per_robot = bad.any(axis=_per_robot_axes(leaf, num_batch))
        field_bad.append(per_robot.any(axis=0))
        robot_bad.append(per_robot)
    return jnp.stack(field_bad), jnp.any(jnp.stack(robot_bad), axis=0)


def _field_magnitudes(state: State, num_batch: int) -> jax.Array:
    """Largest ``|entry|`` of each state field, ``[F, *B]`` (NaN if any entry is NaN)."""
    return jnp.stack(
        [
            jnp.max(jnp.abs(leaf), axis=(0,) + _per_robot_axes(leaf, num_batch))
            for leaf in (getattr(state, name) for name in STATE_FIELDS)
        ]
    )


def make_step(cfg: Config):
    """One guarded RK4 step: ``step(params, carry) -> carry``."""
    field = closed_loop(cfg)
    rk4_step = rk4(lambda t, y, args: field(t, y, *args), cfg.dt)

    def step(params: Params, carry: Carry) -> Carry:
        state, mon, neighbors = carry.state, carry.monitors, carry.neighbors
        k = mon.steps_done
        num_batch = len(batch_shape(params))
        dtype = state.x.dtype
        t = k.astype(dtype) * cfg.dt
        active = (mon.status == RUNNING) & (k < cfg.num_steps)
        if neighbors is not None:
            neighbors = nbr.update(
                neighbors, state.x, state.v, cfg.dt, interaction_cutoff(params), cfg.capacity
            )

        new, aux = rk4_step(t, state, (params, neighbors))
        d2, close = closest(cfg, params, new.x, neighbors)
        field_bad, robot_bad = _bad_entries(new, params.divergence_threshold, num_batch)
        diverged = jnp.any(field_bad, axis=0)
        barrier = ~diverged & (d2 <= params.r**2)
        event = active & (diverged | barrier)
        accept = active & ~event

        keep = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        state = jax.tree.map(keep, new, state)
        mon = Monitors(
            min_dist2=jnp.where(accept | (event & barrier), jnp.minimum(mon.min_dist2, d2), mon.min_dist2),
            min_rho=jnp.where(active, jnp.minimum(mon.min_rho, jnp.min(aux.rho, axis=0)), mon.min_rho),
            max_alpha=keep(jnp.maximum(mon.max_alpha, jnp.max(new.alpha, axis=0)), mon.max_alpha),
            max_beta=keep(jnp.maximum(mon.max_beta, jnp.max(new.beta, axis=0)), mon.max_beta),
            max_abs_tau=jnp.where(
                active, jnp.maximum(mon.max_abs_tau, jnp.max(jnp.abs(aux.tau), axis=(0, 1))), mon.max_abs_tau
            ),
            status=jnp.where(event, jnp.where(diverged, DIVERGED, BARRIER_CROSSED), mon.status).astype(
                jnp.int32
            ),
            event_step=jnp.where(event, k + 1, mon.event_step),
            event_robots=jnp.where(event, jnp.where(diverged, robot_bad, close), mon.event_robots),
            event_fields=jnp.where(event & diverged, field_bad, mon.event_fields),
            event_values=jnp.where(event, _field_magnitudes(new, num_batch), mon.event_values),
            inside_since=mon.inside_since,
            steps_done=jnp.where(accept, k + 1, k),
        )
        return Carry(state, mon, neighbors)

    return step


def make_block(cfg: Config):
    """``save_every`` guarded steps, then the saved-time bookkeeping of ``inside_since``."""
    step = make_step(cfg)

    def block(params: Params, carry: Carry) -> Carry:
        start = carry.monitors.steps_done
        carry = jax.lax.fori_loop(0, cfg.save_every, lambda _, c: step(params, c), carry)
        mon = carry.monitors
        advanced = mon.steps_done == jnp.minimum(start + cfg.save_every, cfg.num_steps)
        advanced &= (mon.status == RUNNING) & (mon.steps_done > start)
        dtype = carry.state.x.dtype
        t = mon.steps_done.astype(dtype) * cfg.dt
        inside = all_inside(cfg, params, carry.state.x, t)
        since = jnp.where(inside, jnp.where(jnp.isnan(mon.inside_since), t, mon.inside_since), jnp.nan)
        mon = dataclasses.replace(mon, inside_since=jnp.where(advanced, since, mon.inside_since))
        return Carry(carry.state, mon, carry.neighbors)

    return block


def num_blocks(cfg: Config) -> int:
    """Saved rows after ``t = 0``: ``ceil(num_steps / save_every)``."""
    return -(-cfg.num_steps // cfg.save_every)


def saved_row(carry: Carry, dt) -> dict:
    """One trajectory row: time and every state field."""
    row = {name: getattr(carry.state, name) for name in STATE_FIELDS}
    row["t"] = carry.monitors.steps_done.astype(carry.state.x.dtype) * dt
    return row


def make_segment(cfg: Config, blocks: int, *, save: bool = True):
    """``segment(params, carry) -> (carry, rows)``: ``blocks`` blocks in one ``lax.scan``.

    Blocks are skipped with ``lax.cond`` once every run (every member of a member-minor
    ensemble) has stopped; until then stopped members step as no-ops. Under ``vmap`` the
    cond becomes a select, which is still correct.
    """
    block = make_block(cfg)

    def segment(params: Params, carry: Carry):
        def body(carry, _):
            mon = carry.monitors
            stopped = jnp.all((mon.status != RUNNING) | (mon.steps_done >= cfg.num_steps))
            carry = jax.lax.cond(stopped, lambda c: c, lambda c: block(params, c), carry)
            return carry, (saved_row(carry, cfg.dt) if save else None)

        return jax.lax.scan(body, carry, None, length=blocks)

    return segment


TRACE_COUNTS: dict[str, int] = {}


@functools.partial(jax.jit, static_argnames=("cfg", "blocks", "save"))
def run_segment(params: Params, carry: Carry, *, cfg: Config, blocks: int, save: bool = True):
    """Jitted :func:`make_segment` (one compile per ``(cfg, blocks, save)``, any values)."""
    TRACE_COUNTS["run_segment"] = TRACE_COUNTS.get("run_segment", 0) + 1
    return make_segment(cfg, blocks, save=save)(params, carry)


@functools.partial(jax.jit, static_argnames="cfg")
def start(params: Params, *, cfg: Config) -> Carry:
    """Jitted :func:`init_carry` (one run, or a member-minor ensemble)."""
    return init_carry(cfg, params)


def rollout(cfg: Config, params: Params, *, save: bool = True):
    """The whole run as one scan: ``(final_carry, rows)``; rows include ``t = 0`` first.

    Pure and traceable: ``jit``, ``vmap`` and ``grad`` compose with it.
    """
    carry0 = init_carry(cfg, params)
    carry, rows = make_segment(cfg, num_blocks(cfg), save=save)(params, carry0)
    if save:
        first = saved_row(carry0, cfg.dt)
        rows = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rows)
    return carry, rows
