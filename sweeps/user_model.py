"""A robot model of one's own: a small underwater vehicle's translational dynamics in 3-D.

``M = m I``, ``D = diag(d_h, d_h, d_v)`` (horizontal and vertical drag), ``g = (0, 0, m g0 - b)``
(weight less buoyancy), ``C = 0``; ``θ = (m, d_h, d_v, b)``, each term linear in ``θ`` as the
controller needs. Scenario files name it by file and attribute, relative to the working
directory: ``robots.model = "sweeps/user_model.py:underwater_vehicle"`` (see
``sweeps/underwater_3d.toml``); in a script, ``import`` this file (or call
``rr.define_model`` there) and use the registered name ``"underwater_vehicle"``.
"""

import jax.numpy as jnp

import regionreach_jax as rr

G0 = 9.81


def mass_matrix(q, theta):  # q: [3] position, theta: [4]
    return theta[0] * jnp.eye(3, dtype=q.dtype)


def damping(q, theta):
    return jnp.diag(jnp.stack([theta[1], theta[1], theta[2]]))


def gravity(q, theta):
    zero = 0.0 * theta[0]
    return jnp.stack([zero, zero, G0 * theta[0] - theta[3]])


underwater_vehicle = rr.define_model(
    "underwater_vehicle",
    dim=3,
    num_params=4,
    default_theta=(1.0, 0.4, 0.8, 9.0),
    mass_matrix=mass_matrix,
    damping=damping,
    gravity=gravity,
)
