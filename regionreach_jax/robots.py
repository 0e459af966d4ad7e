"""Lagrangian robot models (MODEL.md eq. 1) and their regressor.

``M_i(x) ẍ + C_i(x, ẋ) ẋ + D_i(x) ẋ + g_i(x) = τ_i``, each term linear in the parameter
vector ``θ_i``. A model is written once as ``M, C, D, g`` in terms of ``θ``; the regressor
``Y(x, ẋ, y', y)`` with ``M y' + C y + D y + g = Y θ`` is the Jacobian of that left side with
respect to ``θ`` (``jax.jacfwd``, exact because the left side is linear in ``θ``).

Models:

* ``two_link`` (paper, Section 3; ``θ = (a1, a2, a3, a4)``, true ``(7, 2, 2, 2)``), using the
  second coordinate ``x_y`` as the joint angle:
  ``M11 = a1 + 2 a3 cos x_y + 2 a4 sin x_y``, ``M12 = M21 = a2 + a3 cos x_y + a4 sin x_y``,
  ``M22 = a2``, ``b = a3 sin x_y - a4 cos x_y``,
  ``C = [[-b ẋ_y, -b (ẋ_x + ẋ_y)], [b ẋ_x, 0]]``, ``D = 0``, ``g = 0``.
* ``double_integrator``: ``M = m I``, ``C = D = g = 0``, ``θ = (m,)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


class RobotModel(NamedTuple):
    """A Lagrangian model; every function takes one robot's ``[2]`` vectors and ``θ``."""

    name: str
    num_params: int
    default_theta: tuple[float, ...]
    mass_matrix: Callable  # (x, theta) -> [2, 2]
    coriolis: Callable  # (x, v, theta) -> [2, 2]
    damping: Callable  # (x, theta) -> [2, 2]
    gravity: Callable  # (x, theta) -> [2]


def _two_link_mass(x, theta):
    a1, a2, a3, a4 = theta
    c, s = jnp.cos(x[1]), jnp.sin(x[1])
    m12 = a2 + a3 * c + a4 * s
    return jnp.array([[a1 + 2 * a3 * c + 2 * a4 * s, m12], [m12, a2 + 0 * c]])


def _two_link_coriolis(x, v, theta):
    _, _, a3, a4 = theta
    b = a3 * jnp.sin(x[1]) - a4 * jnp.cos(x[1])
    return jnp.array([[-b * v[1], -b * (v[0] + v[1])], [b * v[0], 0 * b]])


def _zero_matrix(x, theta):
    return jnp.zeros((2, 2), dtype=x.dtype) * theta[0]


def _zero_vector(x, theta):
    return jnp.zeros(2, dtype=x.dtype) * theta[0]


def _double_integrator_mass(x, theta):
    return theta[0] * jnp.eye(2, dtype=x.dtype)


MODELS = {
    "two_link": RobotModel(
        "two_link",
        4,
        (7.0, 2.0, 2.0, 2.0),
        _two_link_mass,
        _two_link_coriolis,
        _zero_matrix,
        _zero_vector,
    ),
    "double_integrator": RobotModel(
        "double_integrator",
        1,
        (1.0,),
        _double_integrator_mass,
        lambda x, v, theta: _zero_matrix(x, theta),
        _zero_matrix,
        _zero_vector,
    ),
}


def get_model(name: str) -> RobotModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown robot model {name!r}; expected one of {sorted(MODELS)}") from None


def left_side(model: RobotModel, theta, x, v, a, y) -> jax.Array:
    """``M(x) a + C(x, v) y + D(x) y + g(x)`` for one robot, ``[2]``."""
    return (
        matvec(model.mass_matrix(x, theta), a)
        + matvec(model.coriolis(x, v, theta) + model.damping(x, theta), y)
        + model.gravity(x, theta)
    )


def matvec(matrix, vector):
    """``matrix @ vector`` as a multiply-and-sum: on CPU, tiny ``dot`` kernels cost more
    than the arithmetic, while elementwise work fuses with its neighbours."""
    return jnp.sum(matrix * vector, axis=-1)


def regressor(model: RobotModel, x, v, a, y) -> jax.Array:
    """``Y(x, v, a, y)``, ``[2, num_params]``, with ``Y θ = left_side(θ, x, v, a, y)``."""
    theta = jnp.zeros(model.num_params, dtype=x.dtype)  # Y does not depend on θ
    return jax.jacfwd(left_side, argnums=1)(model, theta, x, v, a, y)


def acceleration(model: RobotModel, theta, x, v, tau) -> jax.Array:
    """``ẍ = M^{-1} (τ - C v - D v - g)`` for one robot, with the TRUE ``θ``."""
    rhs = tau - matvec(model.coriolis(x, v, theta) + model.damping(x, theta), v) - model.gravity(x, theta)
    return solve_2x2(model.mass_matrix(x, theta), rhs)


def solve_2x2(matrix, rhs):
    """Closed-form ``matrix^{-1} rhs`` (cheaper than a LAPACK call per robot on CPU)."""
    (m11, m12), (m21, m22) = matrix
    det = m11 * m22 - m12 * m21
    return jnp.stack([m22 * rhs[0] - m12 * rhs[1], m11 * rhs[1] - m21 * rhs[0]]) / det
