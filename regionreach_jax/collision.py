"""Collision avoidance (docs/MODEL.md eqs. 8-9): the pair potential V_ij and its gradient.

For ``d = |x_i - x_j|``, avoidance radius ``r`` and sensing radius ``R > r``:

    V_ij = (min{0, (d^2 - R^2) / (d^2 - r^2)})^2,      Δω^ij = ∂V_ij / ∂x_i,
    Δω^ij = 4 (R^2 - r^2)(d^2 - R^2) / (d^2 - r^2)^3 (x_i - x_j)    for r < d < R,

and ``Δω^ij = 0`` for ``d >= R`` (reading [C1]) and, by [C8], for ``d <= r`` (reaching it is
an event reported by the integrator, never a silent state). ``V`` depends on ``x`` only
through ``s = d^2``, so the force is ``2 V'(s) (x_i - x_j)``: no square root, finite
gradients even where two robots coincide.

This module holds the all-pairs lift (``O(N^2)``, right for small swarms). Positions are
``[N, n, *B]``; trailing ``*B`` axes are ensemble members (see ``ensemble.py``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .graph import take_rows


def pair_potential(s, r, R) -> jax.Array:
    """``V_ij`` as a function of the squared distance ``s``; 0 outside ``r^2 < s < R^2``."""
    inside = (s > r**2) & (s < R**2)
    safe_s = jnp.where(inside, s, 0.5 * (r**2 + R**2))  # double-where: finite gradients
    ratio = (safe_s - R**2) / (safe_s - r**2)
    return jnp.where(inside, jnp.minimum(0.0, ratio) ** 2, 0.0)


def pair_force(diff, r, R) -> jax.Array:
    """``Δω^ij = ∂V_ij/∂x_i`` for one pair, ``diff = x_i - x_j`` (``[n, *B]``)."""
    s = jnp.sum(diff**2, axis=0)
    return 2.0 * _potential_slope(s, r, R) * diff


def _potential_slope(s, r, R):
    """``dV/ds = 2 (s - R^2)(R^2 - r^2) / (s - r^2)^3`` elementwise on ``r^2 < s < R^2``, else 0.

    Written out rather than ``jax.grad`` of :func:`pair_potential` (the tests check the two
    agree): it is the innermost all-pairs term, and the closed form needs one division.
    """
    inside = (s > r**2) & (s < R**2)
    gap = jnp.where(inside, s - r**2, 1.0)  # double-where: finite gradients outside
    inv_gap = 1.0 / gap
    return jnp.where(inside, 2.0 * (s - R**2) * (R**2 - r**2) * inv_gap * inv_gap * inv_gap, 0.0)


def pairwise_differences(x) -> jax.Array:
    """``[N, N, n, *B]`` array of ``x_i - x_j``."""
    return x[:, None] - x[None, :]


def _cyclic_pairs(num_robots: int):
    """Every unordered pair once as ``(i, (i + k) mod N)`` for shifts ``k = 1..N//2``.

    Returns ``(partner, back, once)``: ``[K, N]`` indices ``(i + k) mod N`` and
    ``(i - k) mod N``, and ``[K]`` whether shift ``k``'s row holds each pair once (for even
    ``N`` the shift ``N/2`` lists every pair twice, once from each end). Static NumPy arrays.
    """
    shifts = np.arange(1, num_robots // 2 + 1)
    robots = np.arange(num_robots)
    partner = (robots[None, :] + shifts[:, None]) % num_robots
    back = (robots[None, :] - shifts[:, None]) % num_robots
    once = ~((num_robots % 2 == 0) & (shifts == num_robots // 2))
    return partner, back, once


def _cyclic_differences(x):
    """``x_i - x_{(i + k) mod N}``, ``[K, N, n, *B]``, with :func:`_cyclic_pairs`' ``back`` and ``once``."""
    partner, back, once = _cyclic_pairs(x.shape[0])
    return x[None] - take_rows(x, partner), back, once


def _from_partners(values, back):
    """``[K, N, ...]`` per-pair values seen from the other end: row ``k``, robot ``j`` gets
    the value of the pair ``((j - k) mod N, j)``."""
    rows, robots = back.shape
    flat = (np.arange(rows)[:, None] * robots + back).reshape(-1)  # a permutation of the K N entries
    picked = take_rows(values.reshape((rows * robots,) + values.shape[2:]), flat)
    return picked.reshape(values.shape)


def all_pairs_forces(x, r, R) -> jax.Array:
    """``Δω_i = Σ_{j≠i} Δω^ij`` for every robot, ``[N, n, *B]``.

    Each unordered pair is evaluated once (``N(N-1)/2`` pairs, :func:`_cyclic_pairs`) and
    gives ``+Δω^ij`` to ``i`` and ``Δω^ji = -Δω^ij`` to ``j`` (exact: ``s`` is the same
    number from both ends): half the work of the ``N x N`` sum, which the ensembles feel.
    """
    diff, back, once = _cyclic_differences(x)
    s = jnp.sum(diff**2, axis=2)
    force = 2.0 * _potential_slope(s, r, R)[:, :, None] * diff
    mirrored = jnp.where(once.reshape((-1,) + (1,) * (force.ndim - 1)), _from_partners(force, back), 0.0)
    return jnp.sum(force, axis=0) - jnp.sum(mirrored, axis=0)


def squared_distances(x) -> jax.Array:
    """``[N, N, *B]`` squared pairwise distances with ``+inf`` on the diagonal."""
    s = jnp.sum(pairwise_differences(x) ** 2, axis=2)
    eye = jnp.eye(x.shape[0], dtype=bool).reshape(s.shape[:2] + (1,) * (s.ndim - 2))
    return jnp.where(eye, jnp.inf, s)


def closest_pairs(x, threshold2):
    """Smallest squared pairwise distance and the robots within ``sqrt(threshold2)`` of another.

    Returns:
      ``(min_s, close)``: ``[*B]`` smallest ``d^2`` (``inf`` for one robot) and ``[N, *B]``
      bool mask of robots having a partner at ``d^2 <= threshold2``.
    """
    diff, back, _ = _cyclic_differences(x)
    s = jnp.sum(diff**2, axis=2)  # [K, N, *B], each pair once (twice for k = N/2)
    near = s <= threshold2
    close = jnp.any(near, axis=0) | jnp.any(_from_partners(near, back), axis=0)
    return jnp.min(s, axis=(0, 1), initial=jnp.inf), close


# ----------------------------------------------------------------------------- neighbour lists
# The same sums over a fixed-capacity neighbour list (``neighbors.py``): O(N), single runs.


def neighbor_forces(x, neighbors, r, R) -> jax.Array:
    """``Δω_i`` summed over the neighbour slots, ``[N, n]`` (exact while the list is valid:
    every pair within ``R`` is in it)."""
    from .neighbors import neighbor_differences

    diff, _ = neighbor_differences(x, neighbors)  # empty slots: diff = 0, so s = 0 and no force
    s = jnp.sum(diff**2, axis=-1)
    return jnp.sum(2.0 * _potential_slope(s, r, R)[..., None] * diff, axis=1)


def neighbor_closest_pairs(x, neighbors, threshold2, reach2):
    """:func:`closest_pairs` over the neighbour slots: exact for ``d^2 < reach2`` (the list's
    ``(cutoff + skin)^2``); with no pair that close it returns ``reach2``, a lower bound."""
    from .neighbors import neighbor_differences

    diff, valid = neighbor_differences(x, neighbors)
    s = jnp.where(valid, jnp.sum(diff**2, axis=-1), jnp.inf)
    return jnp.minimum(jnp.min(s), reach2), jnp.any(s <= threshold2, axis=1)


def forces(x, r, R, neighbors=None) -> jax.Array:
    """``Δω_i`` for every robot: all pairs, or over ``neighbors`` when given."""
    return all_pairs_forces(x, r, R) if neighbors is None else neighbor_forces(x, neighbors, r, R)
