"""The moving target region: constraint functions, the potential P, and the reference x_0(t).

Paper symbols (docs/MODEL.md "Region", eqs. 2-7):

* ``f_k(Δ) <= 0``: constraint ``k`` about its reference point ``x_0 + c_k``; the region is the
  intersection of all constraints. In ``n`` dimensions (``Δ ∈ R^n``):
  - ``circle`` / ``ball``: ``f = |Δ|^2 - radius^2`` (the paper's ``|Δ|^2 - 1`` at radius 1);
  - ``ellipse`` / ``ellipsoid`` (axis-aligned): ``f = Σ_c (Δ_c / a_c)^2 - 1``;
  - ``halfspace``: ``f = n̂ · (x - x_0) - b`` for a unit normal ``n̂`` and an offset ``b``
    (stored as ``size = n̂``, ``c_k = b n̂``, so ``f = n̂ · Δ``); slabs and boxes are
    intersections of half-spaces.
* ``P(x; z) = Σ_k (l_k / 2) max(0, f_k(x - z - c_k))^2``: the region potential for a point
  ``x`` and a region reference ``z`` (the true ``x_0`` or robot ``i``'s estimate ``x̂_0^i``).
* ``Δξ̂_i = ∇P(x_i; x̂_0^i)`` comes from ``jax.grad`` and its time derivative
  ``∇²P (v_i - w_i)`` from ``jax.jvp``; nothing here is differentiated by hand.
* ``x_0(t)``, with ``ẋ_0`` and ``ẍ_0`` exact (forward-mode derivatives of ``x_0``):
  ``sine``, the paper's form ``(speed t, amplitude sin(omega t + phase)) + offset`` (numbers;
  axes 0 and 1, both on axis 0 in 1-D); ``sine_axes``, per axis ``c``:
  ``offset_c + speed_c t + amplitude_c sin(omega_c t + phase_c)`` (a scenario whose reference
  gives any of them as a list); ``static``, ``offset``. The paper's form stays a kind of its
  own so its step computes one sine per member, not one per axis.

Layout: points are ``[N, n, *B]`` (robot, component, then any ensemble axes); per-member
parameters carry the same trailing ``*B`` (``size``: ``[K, n, *B]``, ``l``: ``[K, *B]``).

Reading [C8]: the indicator ``1{f > 0}`` in ``∇²P`` is 0 at ``f = 0`` exactly, which is what
``where(f > 0, f, 0)`` differentiates to (``max(0, f)`` would give 1/2 there).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

SHAPES = ("circle", "ball", "ellipse", "ellipsoid", "halfspace")
ROUND = ("circle", "ball")
ELLIPTIC = ("ellipse", "ellipsoid")
REFERENCES = ("sine", "static")
"""Reference kinds of a scenario file; the config's kind is ``sine_axes`` for a per-axis sine."""
KINDS = ("sine", "sine_axes", "static")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RegionParams:
    """Numbers of the region's constraints (their shapes are static, in the config).

    Attributes:
      size: ``[K, n, *B]``; ball: ``radius`` in every entry; ellipsoid: its axes; half-space:
        the unit normal ``n̂``.
      offset: ``[K, n, *B]``, ``c_k`` (a half-space's ``b n̂``).
      l: ``[K, *B]``, the potential gains ``l_k``.
    """

    size: jax.Array
    offset: jax.Array
    l: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ReferenceParams:
    """The reference's numbers (see :func:`reference_position` for the formulas).

    Attributes:
      speed, amplitude, omega, phase: ``[*B]`` (``sine``, ``static``) or ``[n, *B]`` (``sine_axes``).
      offset: ``[n, *B]``.
    """

    speed: jax.Array
    amplitude: jax.Array
    omega: jax.Array
    phase: jax.Array
    offset: jax.Array


def constraint_value(shape: str, size: jax.Array, delta: jax.Array) -> jax.Array:
    """``f_k(Δ)`` for one constraint; ``delta`` is ``[N, n, *B]``, ``size`` ``[n, *B]``.

    Returns ``[N, *B]``.
    """
    if shape in ROUND:
        return jnp.sum(delta**2, axis=1) - size[0] ** 2
    if shape in ELLIPTIC:
        return jnp.sum((delta / size) ** 2, axis=1) - 1.0
    if shape == "halfspace":
        return jnp.sum(delta * size, axis=1)
    raise ValueError(f"unknown region shape {shape!r}; expected one of {SHAPES}")


def constraint_values(shapes: tuple[str, ...], region: RegionParams, x, z) -> jax.Array:
    """``[K, N, *B]`` values ``f_k(x_i - z_i - c_k)``; ``x`` is ``[N, n, *B]``, ``z`` broadcasts."""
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
      ``(grad, rate)``, both ``[N, n, *B]``: ``Δξ̂_i`` and ``dΔξ̂_i/dt = ∇²P (v_i - w_i)`` (eq. 11).
    """
    grad_fn = jax.grad(lambda x_, z_: jnp.sum(potential(shapes, region, x_, z_)))
    return jax.jvp(grad_fn, (x, z), (v, w))


def shrunk(shapes: tuple[str, ...], region: RegionParams, margin) -> RegionParams:
    """The region with every constraint moved ``margin`` inwards (the ``region_margin``
    modification): a ball's radius and an ellipsoid's axes shrink by it, a half-space's
    boundary moves along its normal."""
    if "halfspace" not in shapes:
        return dataclasses.replace(region, size=region.size - margin)
    size = [
        region.size[k] if shape == "halfspace" else region.size[k] - margin for k, shape in enumerate(shapes)
    ]
    offset = [
        region.offset[k] - margin * region.size[k] if shape == "halfspace" else region.offset[k]
        for k, shape in enumerate(shapes)
    ]
    return dataclasses.replace(region, size=jnp.stack(size), offset=jnp.stack(offset))


def reference_position(kind: str, ref: ReferenceParams, t) -> jax.Array:
    """``x_0(t)``, ``[n, *B]`` (``t``: ``[]`` or ``[*B]``)."""
    if kind == "sine":
        along = ref.speed * t + 0.0 * ref.amplitude
        wave = ref.amplitude * jnp.sin(ref.omega * t + ref.phase)
        dim = ref.offset.shape[0]
        if dim == 1:
            return jnp.stack([along + wave]) + ref.offset
        return jnp.stack([along, wave] + [0.0 * along] * (dim - 2)) + ref.offset
    if kind == "sine_axes":
        return ref.speed * t + ref.amplitude * jnp.sin(ref.omega * t + ref.phase) + ref.offset
    if kind == "static":
        return ref.offset + 0.0 * t
    raise ValueError(f"unknown reference kind {kind!r}; expected one of {KINDS}")


def reference_state(kind: str, ref: ReferenceParams, t):
    """``(x_0, ẋ_0, ẍ_0)`` at time ``t``, exact (nested forward-mode derivatives)."""
    t = jnp.asarray(t, dtype=ref.offset.dtype)

    def velocity(t_):
        return jax.jvp(lambda s: reference_position(kind, ref, s), (t_,), (jnp.ones_like(t_),))

    (x0, xd0), (_, xdd0) = jax.jvp(velocity, (t,), (jnp.ones_like(t),))
    return x0, xd0, xdd0


def reference_acceleration_bound(kind: str, ref: ReferenceParams) -> float:
    """A bound on ``sup_t |ẍ_0(t)|`` (host side): ``|amplitude| omega^2`` for ``sine`` (exact),
    ``|(amplitude_c omega_c^2)_c|`` for ``sine_axes`` (attained when the axes' sines peak
    together), 0 for ``static``."""
    if kind == "sine":
        return float(abs(ref.amplitude) * ref.omega**2)
    if kind == "sine_axes":
        return float(np.linalg.norm(np.asarray(ref.amplitude) * np.asarray(ref.omega) ** 2))
    return 0.0
