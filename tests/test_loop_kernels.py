"""Gather-only graph and pair sums, and the XLA:CPU option that compiles a loop as one kernel.

XLA:CPU hoists a ``while`` loop into a single kernel only if the loop holds no scatter, and a
plain gather's reverse pass is a scatter; so the sums over edges and pairs are two linear
primitives that are each other's transpose (``graph.to_edges`` / ``graph.from_edges``).
These tests check them against plain gathers and segment sums in every transformation, and
that the compiled rollout and tuning gradient hold no scatter and are hoisted.
"""

import os
import subprocess
import sys

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from regionreach_jax import graph as G
from regionreach_jax import integrate, tuning, xla_setup


def _random_graph(rng, num_robots, extra_edges):
    ring = G.ring_edges(num_robots)
    i, j = rng.integers(0, num_robots, (2, extra_edges))
    keep = i != j
    on_ring = {(int(a), int(b)) for a, b, _ in ring}
    pairs = {(min(a, b), max(a, b)) for a, b in zip(i[keep], j[keep])} - on_ring
    extra = np.array([[a, b, w] for (a, b), w in zip(sorted(pairs), rng.uniform(0.5, 2.0, len(pairs)))])
    edges = ring if not len(extra) else np.concatenate([ring, extra])
    return G.make_graph(num_robots, edges, np.r_[1.0, np.zeros(num_robots - 1)])


def _reference_sum(graph, values, weights):
    """The segment-sum formulation the primitives replace."""
    term = jnp.sin(values[graph.receivers] - 2.0 * values[graph.senders])
    w = weights.reshape(weights.shape + (1,) * (term.ndim - 1))
    return jax.ops.segment_sum(w * term, graph.receivers, graph.num_robots, indices_are_sorted=True)


def _new_sum(graph, values, weights):
    g = G.Graph(graph.senders, graph.receivers, weights, graph.pin, graph.receiver_slots, graph.sender_slots)
    return G.neighbor_sum(g, values, lambda own, other: jnp.sin(own - 2.0 * other))


def _transformations(f):
    """Value, both gradients, a jvp, the Hessian, and vmap over a leading and a trailing
    (member-minor, as the ensembles lay members out) axis of ``f(values, weights)``: one jit."""
    loss = lambda v, w: jnp.sum(f(v, w) ** 3)  # noqa: E731

    @jax.jit
    def run(values, weights, tangent, members):
        return (
            f(values, weights),
            jax.grad(loss, (0, 1))(values, weights),
            jax.jvp(lambda v: f(v, weights), (values,), (tangent,))[1],
            jax.hessian(loss)(values, weights),
            jax.vmap(lambda v: f(v, weights))(members),
            jax.vmap(lambda v: f(v, weights), in_axes=-1, out_axes=-1)(jnp.moveaxis(members, 0, -1)),
        )

    return run


@settings(max_examples=6, deadline=None)
@given(st.integers(3, 12), st.integers(0, 30), st.integers(0, 2**31 - 1))
def test_neighbor_sum_equals_segment_sum_in_every_transformation(num_robots, extra_edges, seed):
    rng = np.random.default_rng(seed)
    graph = _random_graph(rng, num_robots, extra_edges)
    inputs = (
        jnp.asarray(rng.normal(size=(num_robots, 2))),
        graph.weights,
        jnp.asarray(rng.normal(size=(num_robots, 2))),
        jnp.asarray(rng.normal(size=(3, num_robots, 2))),
    )
    new = _transformations(lambda v, w: _new_sum(graph, v, w))(*inputs)
    ref = _transformations(lambda v, w: _reference_sum(graph, v, w))(*inputs)
    for got, want in zip(jax.tree.leaves(new), jax.tree.leaves(ref)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)


@given(hnp.arrays(np.int64, st.integers(0, 40), elements=st.integers(0, 9)))
def test_slot_table_lists_each_robots_entries_in_order(index):
    table = G.slot_table(index, 10)
    assert table.shape[0] == 10 and table.shape[1] >= 1
    for robot in range(10):
        row = table[robot]
        np.testing.assert_array_equal(row[row < index.size], np.flatnonzero(index == robot))
        assert np.all(row[row >= index.size] == index.size)  # padding only after the entries


def test_take_rows_equals_indexing_and_its_gradient_a_gather():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(7, 3)))
    index = rng.integers(0, 7, (4, 5))
    np.testing.assert_array_equal(G.take_rows(x, index), x[index])
    loss = lambda take: lambda x: jnp.sum(jnp.cos(take(x)) * jnp.arange(20.0).reshape(4, 5, 1))  # noqa: E731
    np.testing.assert_allclose(
        jax.grad(loss(lambda x: G.take_rows(x, index)))(x), jax.grad(loss(lambda x: x[index]))(x), rtol=1e-14
    )
    hlo = jax.jit(jax.grad(loss(lambda x: G.take_rows(x, index)))).lower(x).compile().as_text()
    assert "scatter(" not in hlo


def test_with_loop_hoisting_keeps_the_users_flags():
    option = f"{xla_setup.THRESHOLD_OPTION}={xla_setup.LOOP_BYTE_THRESHOLD}"
    assert xla_setup.with_loop_hoisting("") == f"--xla_backend_extra_options={option}"
    devices = "--xla_force_host_platform_device_count=2"
    assert (
        xla_setup.with_loop_hoisting(f"{devices} --xla_backend_extra_options=a=1")
        == f"{devices} --xla_backend_extra_options=a=1,{option}"
    )
    mine = f"--xla_backend_extra_options={xla_setup.THRESHOLD_OPTION}=0"
    assert xla_setup.with_loop_hoisting(mine) == mine  # a user's own threshold (0: off) is kept
    assert xla_setup.THRESHOLD_OPTION in os.environ["XLA_FLAGS"]  # this process: set on import


def test_reductions_leave_ynnpack_only_where_jaxlib_knows_the_flag():
    first, past = xla_setup.YNN_JAXLIB
    option = f"{xla_setup.YNN_FLAG}={xla_setup.YNN_VALUE}"
    devices = "--xla_force_host_platform_device_count=2"
    assert xla_setup.with_reductions_outside_ynn(devices, first) == f"{devices} {option}"
    assert xla_setup.with_reductions_outside_ynn("", first) == option
    for unknown in (None, (first[0], first[1] - 1), past, (past[0] + 1, 0)):
        assert xla_setup.with_reductions_outside_ynn(devices, unknown) == devices  # XLA aborts on it
    mine = f"{xla_setup.YNN_FLAG}=+LIBRARY_FUSION_TYPE_REDUCE"
    assert xla_setup.with_reductions_outside_ynn(mine, first) == mine  # a user's own list is kept
    if xla_setup.knows_ynn_flag(xla_setup.jaxlib_version()):
        assert option in os.environ["XLA_FLAGS"]  # this process: set on import


def test_wide_vectors_keep_the_users_width():
    option = f"{xla_setup.VECTOR_FLAG}={xla_setup.VECTOR_WIDTH}"
    devices = "--xla_force_host_platform_device_count=2"
    assert xla_setup.with_wide_vectors("") == option
    assert xla_setup.with_wide_vectors(devices) == f"{devices} {option}"
    mine = f"{xla_setup.VECTOR_FLAG}=256"
    assert xla_setup.with_wide_vectors(f"{devices} {mine}") == f"{devices} {mine}"
    assert option in os.environ["XLA_FLAGS"]  # this process: set on import


_BLOCK_FINAL_STATE = """
import hashlib, jax, numpy as np
jax.config.update("jax_enable_x64", True)
import regionreach_jax as rr
from regionreach_jax import ensemble, integrate
scenario = rr.preset("paper").replace(t_final=0.05)
members = [scenario.replace(**{"gains.K": [3.0 + 0.01 * m, 3.0]}).params() for m in range(32)]
carry = integrate.rollout(scenario.config(), ensemble.stack_members(members), save=False)[0]
print(hashlib.sha256(b"".join(np.asarray(a).tobytes() for a in jax.tree.leaves(carry.state))).hexdigest())
"""


def test_a_member_block_is_bit_identical_with_either_vector_width():
    """512-bit vectors change how many members one instruction steps, not the arithmetic."""
    digests = set()
    for width in (256, xla_setup.VECTOR_WIDTH):
        env = {**os.environ, "XLA_FLAGS": f"{xla_setup.VECTOR_FLAG}={width}"}
        done = subprocess.run(
            [sys.executable, "-c", _BLOCK_FINAL_STATE], capture_output=True, text=True, env=env, check=True
        )
        digests.add(done.stdout.strip())
    assert len(digests) == 1


def test_importing_after_jax_started_warns():
    code = "import jax; jax.numpy.zeros(1).block_until_ready(); import regionreach_jax"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert "imported after JAX started its backend" in done.stderr
    done = subprocess.run(
        [sys.executable, "-W", "error", "-c", "import regionreach_jax, jax; jax.numpy.zeros(1)"],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    assert "RuntimeWarning" not in done.stderr


def _every_loop_hoisted(hlo: str) -> bool:
    """Every loop of the optimised module sits inside a hoisted call: the entry computation
    holds no ``while``, so none runs thunk by thunk."""
    entry = hlo[hlo.index("ENTRY") :].split("\n}\n")[0]
    return "xla_cpu_small_call" in hlo and " while(" not in entry


@pytest.fixture(scope="module")
def paper_short():
    import regionreach_jax as rr

    scenario = rr.preset("paper-stabilized").replace(t_final=0.02)
    return scenario, scenario.config(), scenario.params()


def test_rollout_and_tuning_gradient_are_scatter_free_and_hoisted(paper_short):
    scenario, cfg, params = paper_short
    rollout = jax.jit(lambda p: integrate.rollout(cfg, p)).lower(params).compile().as_text()
    assert "scatter(" not in rollout and "xla_cpu_small_call" in rollout
    spec = tuning.parse_tune(
        {
            "base": "paper-stabilized",
            "overrides": {"t_final": 0.02},
            "parameters": {"gains.K": {}, "gains.gamma": {}},
            "loss": {"effort": 1e-6, "window": 0.01},
            "options": {"checkpoint_every": 10},
        }
    )
    start = zip(spec.parameters, spec.start_values().values())
    u0 = {p.key: jnp.asarray(p.to_unconstrained(v)) for p, v in start}
    fun = tuning.objective(spec)
    gradient = jax.jit(jax.grad(lambda u: fun(u)[0])).lower(u0).compile().as_text()
    assert "scatter(" not in gradient and _every_loop_hoisted(gradient)


@pytest.mark.skipif(
    not xla_setup.knows_ynn_flag(xla_setup.jaxlib_version()), reason="this jaxlib may lack the YNN flag"
)
def test_an_adaptive_member_block_is_hoisted_without_library_fusions(paper_short):
    """Tsit5's stage sums over a block of 16 members: reductions that jaxlib 0.10 hands to
    YNNPACK unless told not to, and a loop holding such a library call is not hoisted."""
    from regionreach_jax import ensemble

    scenario, _, params = paper_short
    cfg = scenario.replace(**{"options.integrator": "tsit5"}).config()
    block = ensemble.stack_members([params] * 16)
    hlo = jax.jit(lambda p: integrate.rollout(cfg, p, save=False)[0]).lower(block).compile().as_text()
    assert "__ynn_fusion" not in hlo and _every_loop_hoisted(hlo)
