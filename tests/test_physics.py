"""Regions, collision potential and graph: autodiff against hand formulas, and invariants."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from regionreach_jax import collision, graph, regions

R_AV, R_SENSE = 0.1, 0.5


def hand_force(diff, r, R):
    """docs/MODEL.md eq. 9 written out."""
    d2 = float(np.sum(diff**2))
    if d2 <= r**2 or d2 >= R**2:
        return np.zeros(2)
    return 4 * (R**2 - r**2) * (d2 - R**2) / (d2 - r**2) ** 3 * np.asarray(diff)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 0.7), st.floats(0, 2 * np.pi))
def test_pair_force_equals_hand_formula(d, phi):
    diff = jnp.array([d * np.cos(phi), d * np.sin(phi)])
    np.testing.assert_allclose(
        collision.pair_force(diff, R_AV, R_SENSE), hand_force(diff, R_AV, R_SENSE), rtol=1e-10, atol=1e-12
    )


def test_pair_force_zero_at_and_beyond_R_and_inside_r():
    for d in (R_SENSE, 0.6, R_AV, 0.05, 0.0):
        np.testing.assert_array_equal(collision.pair_force(jnp.array([d, 0.0]), R_AV, R_SENSE), 0.0)
    grad = jax.grad(lambda x: jnp.sum(collision.all_pairs_forces(x, R_AV, R_SENSE)))(jnp.zeros((2, 2)))
    assert np.all(np.isfinite(grad))  # coincident robots: finite gradients (double-where)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6)), min_size=2, max_size=9))
def test_pairwise_forces_cancel(points):
    x = jnp.array(points, dtype=jnp.float64)
    forces = collision.all_pairs_forces(x, R_AV, R_SENSE)
    scale = 1.0 + float(jnp.max(jnp.abs(forces)))
    np.testing.assert_allclose(jnp.sum(forces, axis=0), 0.0, atol=1e-9 * scale)
    pair = jax.vmap(jax.vmap(collision.pair_force, (0, None, None)), (0, None, None))(
        collision.pairwise_differences(x), R_AV, R_SENSE
    )
    np.testing.assert_allclose(pair, -jnp.swapaxes(pair, 0, 1), atol=1e-12 * scale)


@settings(max_examples=100, deadline=None)
@given(st.floats(0.0, 0.7))
def test_closed_form_potential_slope_equals_autodiff(d):
    s = jnp.float64(d) ** 2
    autodiff = jax.grad(lambda s_: collision.pair_potential(s_, R_AV, R_SENSE))(s)
    np.testing.assert_allclose(collision._potential_slope(s, R_AV, R_SENSE), autodiff, rtol=1e-12, atol=1e-15)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6)), min_size=1, max_size=9))
def test_each_pair_once_equals_the_dense_double_sum(points):
    """Odd and even N (and N = 1): the cyclic half of the pairs gives the N x N sums."""
    x = jnp.array(points, dtype=jnp.float64)
    pair = jax.vmap(jax.vmap(collision.pair_force, (0, None, None)), (0, None, None))(
        collision.pairwise_differences(x), R_AV, R_SENSE
    )
    dense = jnp.sum(pair, axis=1)  # diagonal pairs are 0 by [C8]
    scale = 1.0 + float(jnp.max(jnp.abs(dense)))
    np.testing.assert_allclose(collision.all_pairs_forces(x, R_AV, R_SENSE), dense, atol=1e-12 * scale)
    s = collision.squared_distances(x)
    threshold2 = 0.3**2
    min_s, close = collision.closest_pairs(x, threshold2)
    np.testing.assert_array_equal(min_s, jnp.min(s))
    np.testing.assert_array_equal(close, jnp.any(s <= threshold2, axis=1))


def hand_potential_grad_hess(x, z, offsets, sizes, shapes, l):
    grad, hess = np.zeros(2), np.zeros((2, 2))
    for c, size, shape, lk in zip(offsets, sizes, shapes, l):
        d = x - z - c
        if shape == "circle":
            f, df, d2f = d @ d - size[0] ** 2, 2 * d, 2 * np.eye(2)
        else:
            f, df, d2f = np.sum((d / size) ** 2) - 1, 2 * d / size**2, np.diag(2 / size**2)
        if f > 0:
            grad += lk * f * df
            hess += lk * (np.outer(df, df) + f * d2f)
    return grad, hess


@settings(max_examples=60, deadline=None)
@given(*[st.floats(-3, 3)] * 8)
def test_attraction_gradient_and_rate_equal_hand_formulas(x1, x2, z1, z2, v1, v2, w1, w2):
    shapes = ("circle", "ellipse")
    region = regions.RegionParams(
        size=jnp.array([[1.0, 1.0], [2.0, 0.5]]),
        offset=jnp.array([[0.0, 0.0], [0.3, -0.2]]),
        l=jnp.array([0.1, 0.7]),
    )
    x, z, v, w = (jnp.array(p) for p in ((x1, x2), (z1, z2), (v1, v2), (w1, w2)))
    grad, rate = (a[0] for a in regions.attraction(shapes, region, x[None], z[None], v[None], w[None]))
    g, H = hand_potential_grad_hess(
        *(np.asarray(a) for a in (x, z, region.offset, region.size)), shapes, np.asarray(region.l)
    )
    np.testing.assert_allclose(grad, g, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(rate, H @ np.asarray(v - w), rtol=1e-10, atol=1e-12)


def test_indicator_is_zero_on_the_boundary():
    """[C8]: exactly on f = 0 the Hessian term 1{f > 0} ∇f ∇f^T vanishes."""
    region = regions.RegionParams(size=jnp.array([[1.0, 1.0]]), offset=jnp.zeros((1, 2)), l=jnp.array([1.0]))
    _, rate = regions.attraction(
        ("circle",),
        region,
        jnp.array([[1.0, 0.0]]),
        jnp.zeros((1, 2)),
        jnp.array([[1.0, 0.0]]),
        jnp.zeros((1, 2)),
    )
    np.testing.assert_array_equal(rate, 0.0)


def test_reference_derivatives_exact():
    """The paper's form (speed on axis 0, the sine on axis 1) and a 3-D helix, per axis."""
    ref = regions.ReferenceParams(
        speed=jnp.array(1.5),
        amplitude=jnp.array(0.7),
        omega=jnp.array(2.0),
        phase=jnp.array(0.0),
        offset=jnp.array([1.0, -1.0]),
    )
    t = 0.8
    x0, xd0, xdd0 = regions.reference_state("sine", ref, t)
    np.testing.assert_allclose(x0, [1.5 * t + 1.0, 0.7 * np.sin(2 * t) - 1.0])
    np.testing.assert_allclose(xd0, [1.5, 1.4 * np.cos(2 * t)])
    np.testing.assert_allclose(xdd0, [0.0, -2.8 * np.sin(2 * t)])
    x0, xd0, xdd0 = regions.reference_state("static", ref, t)
    np.testing.assert_allclose(x0, [1.0, -1.0])
    np.testing.assert_allclose(xd0, 0.0)
    helix = regions.ReferenceParams(
        speed=jnp.array([0.0, 0.0, 0.3]),
        amplitude=jnp.array([2.0, 2.0, 0.0]),
        omega=jnp.array([1.5, 1.5, 0.0]),
        phase=jnp.array([np.pi / 2, 0.0, 0.0]),
        offset=jnp.zeros(3),
    )
    x0, xd0, xdd0 = regions.reference_state("sine_axes", helix, t)
    np.testing.assert_allclose(x0, [2 * np.cos(1.5 * t), 2 * np.sin(1.5 * t), 0.3 * t], atol=1e-15)
    np.testing.assert_allclose(xd0, [-3 * np.sin(1.5 * t), 3 * np.cos(1.5 * t), 0.3], atol=1e-15)
    np.testing.assert_allclose(xdd0, [-4.5 * np.cos(1.5 * t), -4.5 * np.sin(1.5 * t), 0.0], atol=1e-15)


def test_graph_builders_and_neighbor_sum_match_dense_laplacian():
    rng = np.random.default_rng(0)
    for kind in ("ring", "path", "complete", "star"):
        n = 7
        edges = graph.BUILDERS[kind](n, 0.5)
        g = graph.make_graph(n, edges, np.eye(n)[2])
        A = np.zeros((n, n))
        for i, j, w in edges:
            A[int(i), int(j)] = A[int(j), int(i)] = w
        L = np.diag(A.sum(1)) - A
        q = rng.normal(size=(n, 2))
        np.testing.assert_allclose(graph.neighbor_sum(g, jnp.asarray(q)), L @ q, atol=1e-12)
        np.testing.assert_allclose(
            graph.lambda_min(g), np.linalg.eigvalsh(L + np.diag(np.eye(n)[2]))[0], atol=1e-12
        )


@pytest.mark.parametrize(
    "edges, pin, message",
    [
        ([[0, 1, 1.0], [2, 3, 1.0]], [1, 0, 0, 0], "disconnected"),
        ([[0, 1, 1.0], [1, 2, 1.0], [2, 3, 1.0]], [0, 0, 0, 0], "no robot sees the region"),
        ([[0, 0, 1.0], [1, 2, 1.0], [2, 3, 1.0]], [1, 0, 0, 0], "self-loop"),
        ([[0, 1, -1.0], [1, 2, 1.0], [2, 3, 1.0]], [1, 0, 0, 0], "negative weight"),
        ([[0, 1, 1.0], [1, 0, 1.0], [2, 3, 1.0]], [1, 0, 0, 0], "listed twice"),
        ([[0, 9, 1.0]], [1, 0, 0, 0], "outside"),
    ],
)
def test_graph_validation(edges, pin, message):
    with pytest.raises(ValueError, match=message):
        graph.make_graph(4, edges, pin)
