"""The moving target region: constraint functions, the potential P, and the reference x_0(t).

Paper symbols (docs/MODEL.md "Region", eqs. 2-7):

* ``f_k(Δ) <= 0``: constraint ``k`` about its reference point ``x_0 + c_k``; the region is the
  intersection of all constraints.
  - ``circle``: ``f = |Δ|^2 - radius^2`` (the paper's ``|Δ|^2 - 1`` at radius 1);
  - ``ellipse``: ``f = (Δ_x / A)^2 + (Δ_y / B)^2 - 1``.
* ``P(x; z) = Σ_k (l_k / 2) max(0, f_k(x - z - c_k))^2``: the region potential for a point
  ``x`` and a region reference ``z`` (the true ``x_0`` or robot ``i``'s estimate ``x̂_0^i``).
* ``Δξ̂_i = ∇P(x_i; x̂_0^i)`` comes from ``jax.grad`` and its time derivative
  ``∇²P (v_i - w_i)`` from ``jax.jvp``; nothing here is differentiated by hand.
* ``x_0(t)``, with ``ẋ_0`` and ``ẍ_0`` exact (forward-mode derivatives of ``x_0``).

Layout: points are ``[N, 2, *B]`` (robot, component, then any ensemble axes); per-member
parameters carry the same trailing ``*B`` (``size``: ``[K, 2, *B]``, ``l``: ``[K, *B]``).

Reading [C8]: the indicator ``1{f > 0}`` in ``∇²P`` is 0 at ``f = 0`` exactly, which is what
``where(f > 0, f, 0)`` differentiates to (``max(0, f)`` would give 1/2 there).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

SHAPES = ("circle", "ellipse")
REFERENCES = ("sine", "static")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RegionParams:
    """Numbers of the region's constraints (their shapes are static, in the config).

    Attributes:
      size: ``[K, 2, *B]``; circle: ``(radius, radius)``; ellipse: axes ``(A, B)``.
      offset: ``[K, 2, *B]``, ``c_k``.
      l: ``[K, *B]``, the potential gains ``l_k``.
    """

    size: jax.Array
    offset: jax.Array
    l: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReferenceParams:
    """``x_0(t) = (speed t, amplitude sin(omega t)) + offset`` (``sine``) or ``offset`` (``static``).

    Attributes:
      speed, amplitude, omega: ``[*B]``.
      offset: ``[2, *B]``.
    """

    speed: jax.Array
    amplitude: jax.Array
    omega: jax.Array
    offset: jax.Array


def constraint_value(shape: str, size: jax.Array, delta: jax.Array) -> jax.Array:
    """``f_k(Δ)`` for one constraint; ``delta`` is ``[N, 2, *B]``, ``size`` ``[2, *B]``.

    Returns ``[N, *B]``.
    """
    if shape == "circle":
        return jnp.sum(delta**2, axis=1) - size[0] ** 2
    if shape == "ellipse":
        return jnp.sum((delta / size) ** 2, axis=1) - 1.0
    raise ValueError(f"unknown region shape {shape!r}; expected one of {SHAPES}")


def constraint_values(shapes: tuple[str, ...], region: RegionParams, x, z) -> jax.Array:
    """``[K, N, *B]`` values ``f_k(x_i - z_i - c_k)``; ``x`` is ``[N, 2, *B]``, ``z`` broadcasts."""
    return jnp.stack(
        [constraint_value(shape, region.size[k], x - z - region.offset[k]) for k, shape in enumerate(shapes)]
    )


def potential(shapes: tuple[str, ...], region: RegionParams, x, z) -> jax.Array:
    """``P(x_i; z_i)`` for every robot (eq. 6), ``[N, *B]``."""
    f = constraint_values(shapes, region, x, z)
    violation = jnp.where(f > 0, f, 0.0)  # [C8]: derivative 0 at f = 0
    l = region.l.reshape(region.l.shape[:1] + (1,) + region.l.shape[1:])
    return jnp.sum(0.5 * l * violation**2, axis=0)


def attraction(shapes, region: RegionParams, x, z, v, w):
    """``∇P(x_i; z_i)`` and its rate along the flow ``(ẋ, ż) = (v, w)``, for every robot.

    Each robot's potential depends on its own ``x_i, z_i`` only, so the gradient of the sum
    over robots (and members) is every robot's own gradient.

    Returns:
      ``(grad, rate)``, both ``[N, 2, *B]``: ``Δξ̂_i`` and ``dΔξ̂_i/dt = ∇²P (v_i - w_i)`` (eq. 11).
    """
    grad_fn = jax.grad(lambda x_, z_: jnp.sum(potential(shapes, region, x_, z_)))
    return jax.jvp(grad_fn, (x, z), (v, w))


def reference_position(kind: str, ref: ReferenceParams, t) -> jax.Array:
    """``x_0(t)``, ``[2, *B]`` (``t``: ``[]`` or ``[*B]``)."""
    if kind == "sine":
        return (
            jnp.stack([ref.speed * t + 0.0 * ref.amplitude, ref.amplitude * jnp.sin(ref.omega * t)])
            + ref.offset
        )
    if kind == "static":
        return ref.offset + 0.0 * t
    raise ValueError(f"unknown reference kind {kind!r}; expected one of {REFERENCES}")


def reference_state(kind: str, ref: ReferenceParams, t):
    """``(x_0, ẋ_0, ẍ_0)`` at time ``t``, exact (nested forward-mode derivatives)."""
    t = jnp.asarray(t, dtype=ref.offset.dtype)

    def velocity(t_):
        return jax.jvp(lambda s: reference_position(kind, ref, s), (t_,), (jnp.ones_like(t_),))

    (x0, xd0), (_, xdd0) = jax.jvp(velocity, (t,), (jnp.ones_like(t),))
    return x0, xd0, xdd0


def reference_acceleration_bound(kind: str, ref: ReferenceParams) -> float:
    """``sup_t |ẍ_0(t)|`` (host side): ``|amplitude| omega^2`` for ``sine``, 0 for ``static``."""
    if kind == "sine":
        return float(abs(ref.amplitude) * ref.omega**2)
    return 0.0
