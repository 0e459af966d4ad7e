"""Robot models: the autodiff regressor against a hand-derived one, and M's properties."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from regionreach_jax import robots

finite = st.floats(-5, 5, allow_nan=False)
vec2 = st.tuples(finite, finite).map(lambda t: jnp.array(t, dtype=jnp.float64))
theta4 = st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 4).map(lambda t: jnp.array(t, dtype=jnp.float64))

TWO_LINK = robots.get_model("two_link")
regressor = jax.jit(lambda x, v, a, y: robots.regressor(TWO_LINK, x, v, a, y))
left_side = jax.jit(lambda th, x, v, a, y: robots.left_side(TWO_LINK, th, x, v, a, y))


def hand_regressor(x, v, a, y):
    """Y for the two-link model, derived by hand from M and C of the paper."""
    c, s = np.cos(x[1]), np.sin(x[1])
    q = -v[1] * y[0] - (v[0] + v[1]) * y[1]
    p = v[0] * y[0]
    return np.array(
        [
            [a[0], a[1], 2 * c * a[0] + c * a[1] + s * q, 2 * s * a[0] + s * a[1] - c * q],
            [0.0, a[0] + a[1], c * a[0] + s * p, s * a[0] - c * p],
        ]
    )


@settings(max_examples=50, deadline=None)
@given(vec2, vec2, vec2, vec2)
def test_autodiff_regressor_equals_hand_derived(x, v, a, y):
    np.testing.assert_allclose(
        regressor(x, v, a, y), hand_regressor(*map(np.asarray, (x, v, a, y))), atol=1e-12
    )


@settings(max_examples=50, deadline=None)
@given(theta4, vec2, vec2, vec2, vec2)
def test_regressor_times_theta_is_left_side(theta, x, v, a, y):
    np.testing.assert_allclose(regressor(x, v, a, y) @ theta, left_side(theta, x, v, a, y), atol=1e-10)


@settings(max_examples=50, deadline=None)
@given(vec2)
def test_mass_matrix_symmetric_positive_definite(x):
    M = np.asarray(TWO_LINK.mass_matrix(x, jnp.array([7.0, 2.0, 2.0, 2.0])))
    np.testing.assert_allclose(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    # det M = 6 - 4 sin(2 x_y) >= 2 (MODEL.md)
    np.testing.assert_allclose(np.linalg.det(M), 6 - 4 * np.sin(2 * float(x[1])), atol=1e-12)


@settings(max_examples=30, deadline=None)
@given(vec2, vec2, vec2)
def test_acceleration_inverts_the_dynamics(x, v, tau):
    theta = jnp.array([7.0, 2.0, 2.0, 2.0])
    acc = robots.acceleration(TWO_LINK, theta, x, v, tau)
    np.testing.assert_allclose(robots.left_side(TWO_LINK, theta, x, v, acc, v), tau, atol=1e-10)


def test_double_integrator():
    model = robots.get_model("double_integrator")
    x, v, a = jnp.array([1.0, 2.0]), jnp.array([0.5, -1.0]), jnp.array([3.0, 4.0])
    np.testing.assert_allclose(robots.regressor(model, x, v, a, v), [[3.0], [4.0]])
    np.testing.assert_allclose(robots.acceleration(model, jnp.array([2.0]), x, v, a), a / 2)
