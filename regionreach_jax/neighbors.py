"""Fixed-capacity neighbour lists from a cell grid over the swarm's bounding box (free space).

Robots only interact within the repulsion range (``R``, or ``R_c`` when that modification is
on), so the collision term needs, for each robot, the robots within that cutoff. A cell grid
of ``grid^n`` cubic cells (``n``: the robots' dimension) is laid over the swarm's *current*
bounding box at every build (cells are at least ``cutoff + skin`` wide, wider when the swarm is
spread out), so no robot can ever fall outside it. Each robot's candidates are the robots of
its own and the ``3^n - 1`` adjacent cells; those within ``cutoff + skin`` fill its
``max_neighbors`` slots (index ``N`` marks an empty slot). Memory is ``O(N)``: ``[N,
max_neighbors]`` slots, ``[grid^n, cell_capacity]`` cells and ``[N, 3^n cell_capacity]``
candidates during a build.

The list stays valid while no robot has moved more than ``skin / 2`` from where it was at the
build (then every pair now within the cutoff was within ``cutoff + skin`` then).
:func:`needs_rebuild` checks that before each RK4 step, with a margin for the step's own
stages. A cell or a robot with more candidates than its capacity sets ``overflow``: the
caller must then enlarge the capacities (:meth:`Capacity.grown`) and redo the work since the
last good point; no pair is ever silently dropped.

Single runs only (positions ``[N, n]``, no ensemble axes): large swarms are one member.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np


def _offsets(dim: int) -> np.ndarray:
    """``[3^dim, dim]`` cell offsets in ``{-1, 0, 1}^dim`` (lexicographic, the cell itself included)."""
    return (
        np.stack(np.meshgrid(*[(-1, 0, 1)] * dim, indexing="ij"), axis=-1).reshape(-1, dim).astype(np.int32)
    )


def _cell_index(ij, grid: int):
    """Row-major flat index of integer cell coordinates ``[..., dim]``."""
    flat = ij[..., 0]
    for axis in range(1, ij.shape[-1]):
        flat = flat * grid + ij[..., axis]
    return flat


@dataclasses.dataclass(frozen=True)
class Capacity:
    """Static sizes of a neighbour list (part of the compile key).

    Attributes:
      grid: cells per side of the grid over the bounding box (``grid^n`` cells).
      cell_capacity: robots one cell can hold.
      max_neighbors: slots per robot.
      skin: extra distance kept in the list so it survives ``skin / 2`` of motion.
    """

    grid: int
    cell_capacity: int
    max_neighbors: int
    skin: float

    def grown(self) -> Capacity:
        """Twice the cell and neighbour capacities (after an overflow)."""
        return dataclasses.replace(
            self, cell_capacity=2 * self.cell_capacity, max_neighbors=2 * self.max_neighbors
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class NeighborList:
    """Attributes:
    idx: ``[N, max_neighbors]`` int32 neighbour indices, ``N`` for an empty slot.
    x_ref: ``[N, n]`` positions at the build.
    overflow: ``[]`` bool, some cell or robot had more candidates than its capacity.
    builds: ``[]`` int32, how many builds so far (a diagnostic).
    """

    idx: jax.Array
    x_ref: jax.Array
    overflow: jax.Array
    builds: jax.Array


def initial_capacity(x0, cutoff: float, skin: float | None = None) -> Capacity:
    """Capacities sized (with headroom) from the initial positions, on the host."""
    x0 = np.asarray(x0, float)
    n, dim = x0.shape
    skin = float(skin if skin is not None else 0.25 * cutoff)
    reach = cutoff + skin
    extent = float(np.max(x0.max(0) - x0.min(0))) if n > 1 else 0.0
    per_side = math.sqrt(n) if dim == 2 else n ** (1.0 / dim)  # about 2^dim cells per robot at most
    grid = int(min(max(3, math.ceil(extent / reach) + 1), max(3, math.ceil(2.0 * per_side))))
    cell = max(reach, extent / grid * (1 + 1e-9)) if extent > 0 else reach
    ij = np.clip(np.floor((x0 - x0.min(0)) / cell), 0, grid - 1).astype(int)
    counts = np.bincount(_cell_index(ij, grid), minlength=grid**dim)
    cell_capacity = int(max(4, math.ceil(1.5 * counts.max()) + 1))
    found = 0
    if n > 1:
        from scipy.spatial import cKDTree

        found = max(len(p) for p in cKDTree(x0).query_ball_point(x0, reach)) - 1  # minus itself
    # Headroom for a contracting swarm; an overflow reallocates, so this only sets the cost.
    max_neighbors = int(max(8, math.ceil(1.25 * found) + 2))
    return Capacity(grid=grid, cell_capacity=cell_capacity, max_neighbors=max_neighbors, skin=skin)


def build(x, cutoff, capacity: Capacity, builds=None) -> NeighborList:
    """The neighbour list of positions ``x [N, n]`` for pairs within ``cutoff + skin``."""
    n, dim = x.shape
    offsets = _offsets(dim)
    g, cap, m = capacity.grid, capacity.cell_capacity, capacity.max_neighbors
    reach = cutoff + capacity.skin
    lo = jnp.min(x, axis=0)
    extent = jnp.max(jnp.max(x, axis=0) - lo)
    cell = jnp.maximum(reach, extent / g * (1 + 1e-9))  # the grid always covers the swarm
    ij = jnp.clip(jnp.floor((x - lo) / cell), 0, g - 1).astype(jnp.int32)
    cell_id = _cell_index(ij, g)
    order = jnp.argsort(cell_id).astype(jnp.int32)
    sorted_id = cell_id[order]
    cells = jnp.arange(g**dim, dtype=jnp.int32)
    start = jnp.searchsorted(sorted_id, cells, side="left").astype(jnp.int32)
    count = jnp.searchsorted(sorted_id, cells, side="right").astype(jnp.int32) - start
    slot = jnp.arange(cap, dtype=jnp.int32)
    table = jnp.where(slot[None] < count[:, None], order[jnp.clip(start[:, None] + slot[None], 0, n - 1)], n)

    near = ij[:, None, :] + jnp.asarray(offsets)[None]  # [N, 3^n, n]
    inside = jnp.all((near >= 0) & (near < g), axis=-1)
    candidates = jnp.where(inside[..., None], table[jnp.clip(_cell_index(near, g), 0, g**dim - 1)], n)
    candidates = candidates.reshape(n, len(offsets) * cap)
    x_pad = jnp.concatenate([x, jnp.zeros((1, dim), x.dtype)])
    d2 = jnp.sum((x[:, None, :] - x_pad[candidates]) ** 2, axis=-1)
    keep = (candidates < n) & (candidates != jnp.arange(n)[:, None]) & (d2 <= reach**2)
    found = jnp.sum(keep, axis=1)
    # Compact the kept candidates into the first slots (a scatter; slot m collects the rest).
    position = jnp.where(keep, jnp.minimum(jnp.cumsum(keep, axis=1) - 1, m), m)
    rows = jnp.broadcast_to(jnp.arange(n)[:, None], position.shape)
    idx = jnp.full((n, m + 1), n, jnp.int32).at[rows, position].set(jnp.where(keep, candidates, n))[:, :m]
    overflow = (jnp.max(count) > cap) | (jnp.max(found) > m)
    builds = jnp.zeros((), jnp.int32) if builds is None else builds + 1
    return NeighborList(idx=idx, x_ref=x, overflow=overflow, builds=builds)


def needs_rebuild(neighbors: NeighborList, x, v, dt, skin) -> jax.Array:
    """Whether some robot may leave ``skin / 2`` of its build position during the next step:
    its displacement so far plus twice ``dt |v|`` (room for the RK4 stages' positions)."""
    moved = jnp.sqrt(jnp.max(jnp.sum((x - neighbors.x_ref) ** 2, axis=-1)))
    step = 2.0 * dt * jnp.sqrt(jnp.max(jnp.sum(v**2, axis=-1)))
    return moved + step > 0.5 * skin


def update(neighbors: NeighborList, x, v, dt, cutoff, capacity: Capacity) -> NeighborList:
    """Rebuild if needed (``lax.cond``: the common no-rebuild step costs a displacement check);
    an overflow stays flagged."""
    fresh = jax.lax.cond(
        needs_rebuild(neighbors, x, v, dt, capacity.skin),
        lambda: build(x, cutoff, capacity, neighbors.builds),
        lambda: neighbors,
    )
    return dataclasses.replace(fresh, overflow=fresh.overflow | neighbors.overflow)


def neighbor_differences(x, neighbors: NeighborList):
    """``x_i - x_j`` over the slots, ``[N, M, n]``, and the slots' validity ``[N, M]``."""
    n, dim = x.shape
    x_pad = jnp.concatenate([x, jnp.zeros((1, dim), x.dtype)])
    valid = neighbors.idx < n
    diff = x[:, None, :] - x_pad[neighbors.idx]
    return jnp.where(valid[..., None], diff, 0.0), valid


__all__ = ["Capacity", "NeighborList", "initial_capacity", "build", "needs_rebuild", "update"]
