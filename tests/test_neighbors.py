"""Large swarms: the neighbour list equals all pairs, position graphs, the swarm preset."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import regionreach_jax as rr
from regionreach_jax import cli, collision, neighbors
from regionreach_jax import graph as graph_lib

R, SMALL_R = 0.5, 0.1
build = jax.jit(neighbors.build, static_argnames="capacity")
CAPACITY = neighbors.Capacity(grid=6, cell_capacity=40, max_neighbors=39, skin=0.1)  # room for all 40


@jax.jit
def _both(x):
    nl = neighbors.build(x, R, CAPACITY)
    return (
        collision.all_pairs_forces(x, SMALL_R, R),
        collision.neighbor_forces(x, nl, SMALL_R, R),
        collision.closest_pairs(x, SMALL_R**2)[0],
        collision.neighbor_closest_pairs(x, nl, SMALL_R**2, (R + CAPACITY.skin) ** 2)[0],
        nl.overflow,
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), spread=st.sampled_from([1.0, 3.0, 50.0]))
def test_neighbor_forces_equal_all_pairs(seed, spread):
    # 40 robots in a box of side `spread` (50: cells far wider than R, a sparse swarm).
    x = np.random.default_rng(seed).uniform(0, spread, (40, 2))
    all_f, nl_f, all_d2, nl_d2, overflow = _both(jnp.asarray(x))
    assert not bool(overflow)
    np.testing.assert_allclose(nl_f, all_f, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(all_f)) + 1))
    if float(all_d2) < (R + CAPACITY.skin) ** 2:  # exact below the list's reach
        assert float(nl_d2) == pytest.approx(float(all_d2), rel=1e-15)


def test_pairs_exactly_at_R_and_far_outliers():
    # Robot 1 sits exactly R from robot 0 (no force by [C1], but in the list); robot 3 is
    # 1e4 away, so the bounding box is huge and the grid stretches to cover it.
    x = jnp.asarray([[0.0, 0.0], [R, 0.0], [0.0, 0.3], [1e4, 1e4]])
    nl = build(x, R, CAPACITY)
    assert 1 in np.asarray(nl.idx[0]) and 3 not in np.asarray(nl.idx[0])
    np.testing.assert_allclose(
        collision.neighbor_forces(x, nl, SMALL_R, R), collision.all_pairs_forces(x, SMALL_R, R), atol=1e-15
    )


def test_overflow_is_flagged():
    x = jnp.asarray(np.random.default_rng(0).uniform(0, 0.4, (30, 2)))  # all within R of each other
    tiny = neighbors.Capacity(grid=4, cell_capacity=4, max_neighbors=3, skin=0.1)
    assert bool(build(x, R, tiny).overflow)
    assert not bool(build(x, R, neighbors.Capacity(4, 32, 32, 0.1)).overflow)


def test_rebuild_rule():
    x = jnp.zeros((3, 2))
    nl = neighbors.build(x, R, CAPACITY)
    v = jnp.zeros((3, 2))
    shift = jnp.asarray([0.04, 0.0])  # under skin / 2 = 0.05
    assert not bool(neighbors.needs_rebuild(nl, x + shift, v, 1e-3, CAPACITY.skin))
    assert bool(neighbors.needs_rebuild(nl, x.at[1, 0].set(0.051), v, 1e-3, CAPACITY.skin))
    # 0.04 moved plus room for the next step's stages (2 dt |v| = 0.02) exceeds 0.05.
    assert bool(neighbors.needs_rebuild(nl, x + shift, jnp.full((3, 2), 10.0), 1e-3, CAPACITY.skin))


@pytest.fixture(scope="module")
def swarm_pair():
    """The swarm preset (300 robots, 0.6 s: robots cross cells) with both interaction paths;
    the neighbour-list run starts from capacities too small, so it overflows and reallocates."""
    s = rr.preset("swarm", num_robots=300).replace(t_final=0.6, save_every=50)
    all_pairs = rr.simulate(s.replace(**{"options.interactions": "all-pairs"}))
    tiny = neighbors.Capacity(grid=8, cell_capacity=4, max_neighbors=2, skin=0.1)
    listed = rr.simulate(s.replace(**{"options.interactions": "neighbor-list"}), capacity=tiny)
    return all_pairs, listed


def test_neighbor_list_run_equals_all_pairs_after_reallocation(swarm_pair):
    all_pairs, listed = swarm_pair
    assert all_pairs.config.interactions == "all-pairs" and listed.config.interactions == "neighbor-list"
    assert listed.config.capacity.max_neighbors > 2  # it grew after the overflow
    assert all_pairs.metrics["completed"] and listed.metrics["completed"]
    for key in ("x", "v", "theta_hat", "z", "w"):
        np.testing.assert_allclose(listed.trajectory[key], all_pairs.trajectory[key], rtol=1e-12, atol=1e-12)
    for key in ("min_distance", "final_min_distance", "final_max_velocity_error", "max_abs_tau"):
        assert listed.metrics[key] == pytest.approx(all_pairs.metrics[key], rel=1e-12)


def test_auto_interactions_by_size(paper):
    assert paper.config().interactions == "all-pairs"
    big = rr.preset("swarm", num_robots=400)
    assert big.config().interactions == "neighbor-list" and big.config().capacity is not None
    assert big.replace(**{"options.interactions": "all-pairs"}).config().capacity is None


def _brute_knn(x, k):
    d = np.linalg.norm(x[:, None] - x[None], axis=-1) + np.diag(np.full(len(x), np.inf))
    nearest = np.argsort(d, axis=1)[:, :k]
    return {(min(i, j), max(i, j)) for i in range(len(x)) for j in nearest[i]}


def test_knn_and_geometric_graphs_match_brute_force():
    x = np.random.default_rng(3).uniform(0, 4, (60, 2))
    knn = graph_lib.knn_edges(x, 5)
    assert {(int(i), int(j)) for i, j, _ in knn} == _brute_knn(x, 5)
    geo = graph_lib.geometric_edges(x, 0.7)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    expected = {(i, j) for i in range(60) for j in range(i + 1, 60) if d[i, j] < 0.7}
    assert {(int(i), int(j)) for i, j, _ in geo} == expected


def test_swarm_preset():
    s = rr.preset("swarm", num_robots=500, seed=3)
    x0 = np.asarray(s.data["robots"]["x0"])
    d = np.linalg.norm(x0[:, None] - x0[None], axis=-1) + np.diag(np.full(500, np.inf))
    assert d.min() > s.data["collision"]["r"]
    assert len(s.data["graph"]["pinned"]) == 25
    g = s.params().graph
    degree = np.bincount(np.asarray(g.receivers), minlength=500)
    assert degree.min() >= 6 and degree.max() <= 30
    assert rr.preset("swarm", num_robots=500, seed=3).data == s.data  # deterministic
    with pytest.raises(ValueError, match="takes no option"):
        rr.preset("paper", num_robots=10)
    with pytest.raises(ValueError, match="num_robots"):
        rr.preset("swarm", num_robots=1)


def test_cli_swarm_options(tmp_path, capsys):
    assert cli.main(["simulate", "--preset", "paper", "--num-robots", "10", "--out", str(tmp_path)]) == 2
    assert "option of --preset swarm" in capsys.readouterr().err


def test_position_graphs_in_scenarios():
    with pytest.raises(ValueError, match="disconnected"):  # the paper's corners are 2 apart
        rr.Scenario.from_dict({"graph": {"kind": "geometric", "radius": 1.5}}).params()
    with pytest.raises(ValueError, match="needs the connection radius"):
        rr.Scenario.from_dict({"graph": {"kind": "geometric"}})
    with pytest.raises(ValueError, match="graph.k: only used with kind = knn"):
        rr.Scenario.from_dict({"graph": {"kind": "ring", "k": 3}})
    knn = rr.Scenario.from_dict({"graph": {"kind": "knn", "k": 3}}).params().graph
    assert len(knn.senders) % 2 == 0 and len(knn.senders) >= 2 * 8 * 3 // 2
