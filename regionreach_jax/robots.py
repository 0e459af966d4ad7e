"""Lagrangian robot models (docs/MODEL.md eq. 1) and their regressor.

``M_i(x) ẍ + C_i(x, ẋ) ẋ + D_i(x) ẋ + g_i(x) = τ_i``, each term linear in the parameter
vector ``θ_i``. A model is written once as ``M, C, D, g`` in terms of ``θ``; the regressor
``Y(x, ẋ, y', y)`` with ``M y' + C y + D y + g = Y θ`` is the Jacobian of that left side with
respect to ``θ``. Because the left side is linear in ``θ``, the controller never forms ``Y``:
``Y θ̂`` is the left side evaluated at ``θ̂`` and ``Y^T s`` is its reverse-mode derivative
(``jax.vjp``) with cotangent ``s``. :func:`regressor` forms ``Y`` itself with ``jax.jacfwd``
(the tests check it against a hand-derived regressor and the two uses above against it).

Models:

* ``two_link`` (paper, Section 3; ``θ = (a1, a2, a3, a4)``, true ``(7, 2, 2, 2)``), using the
  second coordinate ``x_y`` as the joint angle:
  ``M11 = a1 + 2 a3 cos x_y + 2 a4 sin x_y``, ``M12 = M21 = a2 + a3 cos x_y + a4 sin x_y``,
  ``M22 = a2``, ``b = a3 sin x_y - a4 cos x_y``,
  ``C = [[-b ẋ_y, -b (ẋ_x + ẋ_y)], [b ẋ_x, 0]]``, ``D = 0``, ``g = 0``.
* ``double_integrator``: ``M = m I``, ``C = D = g = 0``, ``θ = (m,)``.

Layout: arrays are robot-major with the component (or parameter) index on axis 1 —
``x: [N, 2, *B]``, ``θ: [N, P, *B]`` — and any trailing axes ``*B`` are ensemble members
(empty for a single run). Model functions see lists of component arrays ``[N, *B]``, so all
arithmetic is elementwise and vectorises along the members (see ``ensemble.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class RobotModel(NamedTuple):
    """A Lagrangian model. ``q``, ``dq`` and ``theta`` are lists of component arrays; matrices
    are nested 2 x 2 lists and vectors lists of two arrays (``0.0`` for a structural zero).

    The matrices see the configuration through ``geometry(q)`` (for the two-link arm
    ``(cos x_y, sin x_y)``): the controller evaluates the left side, its vjp and the true
    dynamics at the same ``x``, so the transcendental functions are computed once per
    evaluation instead of once per use (they dominate the model's cost in float64)."""

    name: str
    num_params: int
    default_theta: tuple[float, ...]
    geometry: Callable  # q -> features of the configuration, any pytree
    mass_matrix: Callable  # (geometry, theta) -> [[m11, m12], [m21, m22]]
    coriolis: Callable  # (geometry, dq, theta) -> 2 x 2
    damping: Callable  # (geometry, theta) -> 2 x 2
    gravity: Callable  # (geometry, theta) -> [g1, g2]


def _two_link_geometry(q):
    return jnp.cos(q[1]), jnp.sin(q[1])


def _two_link_mass(geometry, theta):
    a1, a2, a3, a4 = theta
    c, s = geometry
    m12 = a2 + a3 * c + a4 * s
    return [[a1 + 2 * a3 * c + 2 * a4 * s, m12], [m12, a2]]


def _two_link_coriolis(geometry, dq, theta):
    _, _, a3, a4 = theta
    c, s = geometry
    b = a3 * s - a4 * c
    return [[-b * dq[1], -b * (dq[0] + dq[1])], [b * dq[0], 0.0]]


def _no_geometry(q):
    return ()


def _zero_matrix(*_):
    return [[0.0, 0.0], [0.0, 0.0]]


def _zero_vector(*_):
    return [0.0, 0.0]


def _double_integrator_mass(geometry, theta):
    return [[theta[0], 0.0], [0.0, theta[0]]]


MODELS = {
    "two_link": RobotModel(
        "two_link",
        4,
        (7.0, 2.0, 2.0, 2.0),
        _two_link_geometry,
        _two_link_mass,
        _two_link_coriolis,
        _zero_matrix,
        _zero_vector,
    ),
    "double_integrator": RobotModel(
        "double_integrator",
        1,
        (1.0,),
        _no_geometry,
        _double_integrator_mass,
        _zero_matrix,
        _zero_matrix,
        _zero_vector,
    ),
}


def get_model(name: str) -> RobotModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown robot model {name!r}; expected one of {sorted(MODELS)}") from None


def components(array, count: int = 2) -> list:
    """Split axis 1 (components or parameters) into a list of arrays."""
    return [array[:, k] for k in range(count)]


def _matvec(matrix, vector):
    return [matrix[r][0] * vector[0] + matrix[r][1] * vector[1] for r in range(2)]


def geometry(model: RobotModel, x):
    """The configuration features of every robot at ``x``, computed once (pass them on).

    XLA:CPU fuses elementwise producers into every consumer kernel, so features used by the
    left side, its vjp and the true dynamics would be recomputed in each (and per output
    component); in float64, ``cos`` and ``sin`` then dominate a batched step (member-minor
    ensembles ran 1.3x slower). XLA does not duplicate a division, so dividing by a runtime
    one gives the features a kernel of their own. Exact: ``f / 1 == f`` (a subnormal ``f``
    is flushed to 0, as every multiplication that uses it would do on XLA:CPU), and where
    ``x`` is not finite the features are NaN either way.
    """
    q = components(x)
    one = 1.0 + 0.0 * q[0]  # not a constant, so the division is not folded away
    return jax.tree.map(lambda feature: feature / one, model.geometry(q))


def _velocity_matrix(model, geo, dq, th):
    """``C(q, dq) + D(q)`` as a nested 2 x 2 list."""
    coriolis, damping = model.coriolis(geo, dq, th), model.damping(geo, th)
    return [[coriolis[r][c] + damping[r][c] for c in range(2)] for r in range(2)]


def _left_side_components(model, theta, geo, v, a, y):
    dq = components(v)
    th = components(theta, model.num_params)
    friction = _velocity_matrix(model, geo, dq, th)
    inertia = _matvec(model.mass_matrix(geo, th), components(a))
    drag = _matvec(friction, components(y))
    gravity = model.gravity(geo, th)
    return [inertia[r] + drag[r] + gravity[r] for r in range(2)]


def left_side(model: RobotModel, theta, x, v, a, y, geo=None) -> jax.Array:
    """``M(x) a + C(x, v) y + D(x) y + g(x)`` for every robot, ``[N, 2, *B]`` (= ``Y θ``);
    ``geo``: :func:`geometry` at ``x`` if already computed."""
    geo = geometry(model, x) if geo is None else geo
    out = _left_side_components(model, theta, geo, v, a, y)
    return jnp.stack([jnp.broadcast_to(o, x[:, 0].shape) for o in out], axis=1)


def regressor_transpose_times(model: RobotModel, theta, x, v, a, y, s, geo=None) -> jax.Array:
    """``Y(x, v, a, y)^T s`` per robot, ``[N, P, *B]``: the vjp of the left side in ``θ``."""
    geo = geometry(model, x) if geo is None else geo
    _, pullback = jax.vjp(lambda th: left_side(model, th, x, v, a, y, geo), theta)
    return pullback(s)[0]


def regressor(model: RobotModel, x, v, a, y) -> jax.Array:
    """``Y(x, v, a, y)``, ``[N, 2, P]``, with ``Y θ = left_side(θ, x, v, a, y)``: per robot,
    ``jax.jacfwd`` of the left side with respect to ``θ`` (arrays ``[N, 2]``, one run)."""

    def one_robot(xi, vi, ai, yi):
        theta = jnp.zeros((model.num_params,), xi.dtype)  # Y does not depend on θ
        lhs = lambda th: left_side(model, th[None], xi[None], vi[None], ai[None], yi[None])[0]  # noqa: E731
        return jax.jacfwd(lhs)(theta)

    return jax.vmap(one_robot)(x, v, a, y)


def acceleration(model: RobotModel, theta, x, v, tau, geo=None) -> jax.Array:
    """``ẍ = M^{-1} (τ - C v - D v - g)`` per robot, with the TRUE ``θ``; ``[N, 2, *B]``."""
    geo = geometry(model, x) if geo is None else geo
    dq = components(v)
    th = components(theta, model.num_params)
    drag = _matvec(_velocity_matrix(model, geo, dq, th), dq)
    gravity = model.gravity(geo, th)
    t = components(tau)
    rhs = [t[r] - drag[r] - gravity[r] for r in range(2)]
    (m11, m12), (m21, m22) = model.mass_matrix(geo, th)
    det = m11 * m22 - m12 * m21  # closed-form 2 x 2 solve: cheaper than LAPACK per robot
    out = [(m22 * rhs[0] - m12 * rhs[1]) / det, (m11 * rhs[1] - m21 * rhs[0]) / det]
    return jnp.stack([jnp.broadcast_to(o, x[:, 0].shape) for o in out], axis=1)
