"""Members built as arrays equal members resolved one scenario at a time, leaf for leaf."""

import hypothesis
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import regionreach_jax as rr
from regionreach_jax import chunks, ensemble, members
from regionreach_jax import sweeps as sw

BASE = {"base": "paper", "overrides": {"t_final": 0.05}}


def spec(**extra):
    return sw.parse_sweep({**BASE, **extra})


def assert_same_params(built, resolved):
    """Same tree, shapes, dtypes and bits."""
    assert jax.tree.structure(built) == jax.tree.structure(resolved)
    for a, b in zip(jax.tree.leaves(built), jax.tree.leaves(resolved)):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


SWEEPS = {
    "grid of scalars": {
        "axes": {"gains.eta": {"values": [0.0, 2.5]}, "gains.gamma": {"linspace": [1, 3, 3]}}
    },
    "indexed vector entries": {
        "mode": "zip",
        "axes": {"gains.K[1]": {"values": [1.5, 7.0]}, "gains.Gamma[2]": {"values": [0.5, 9.0]}},
    },
    "whole vectors": {
        "mode": "zip",
        "axes": {"gains.K": {"values": [[1, 2], [3, 4]]}, "gains.l": {"values": [[0.2], [3.0]]}},
    },
    "modifications, radius, reference": {
        "base": "paper-stabilized",
        "mode": "random",
        "samples": 5,
        "axes": {
            "modifications.estimator_kappa": {"loguniform": [1.0, 100.0]},
            "modifications.region_margin": {"uniform": [0.0, 0.3]},
            "region.radius": {"uniform": [1.0, 2.0]},
            "region.reference.omega": {"uniform": [0.5, 2.0]},
            "collision.R": {"uniform": [0.6, 0.7]},
        },
    },
    "reference numbers in the paper's form": {
        "mode": "zip",
        "axes": {
            "region.reference.speed": {"values": [0.5, 1.5]},
            "region.reference.amplitude": {"values": [0.2, 2.0]},
            "region.reference.phase": {"values": [0.0, 0.7]},
        },
    },
    "initial conditions with r": {
        "axes": {"collision.r": {"values": [0.05, 0.1]}},
        "initial_conditions": {"perturbations": 3, "x_scale": 0.05},
    },
    "robots' true parameters": {"axes": {"robots.theta": {"values": [[7, 2, 2, 2], [5, 1, 1, 1]]}}},
    "a graph weight (resolved one by one)": {"axes": {"graph.weight": {"values": [1.0, 2.0]}}},
}


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("name", list(SWEEPS))
def test_members_built_as_arrays_equal_resolved_members(name, dtype):
    s = spec(**SWEEPS[name])
    indices = list(range(s.num_members))
    assert_same_params(sw.member_params(s, indices, dtype), sw._resolved_member_params(s, indices, dtype))


def test_only_direct_keys_are_built_as_arrays():
    base = rr.preset("paper")
    assert members.build(base, {"graph.weight": [1.0, 2.0]}, jnp.float64) is None
    assert members.build(base, {"robots.x0": [[[0, 0]] * 8]}, jnp.float64) is None
    assert members.build(base, {"gains.eta": [1.0, 2.0]}, jnp.float64) is not None


@hypothesis.given(
    values=st.lists(
        st.tuples(st.floats(0.1, 100.0), st.floats(0.0, 50.0), st.floats(0.1, 10.0), st.floats(0.01, 0.4)),
        min_size=1,
        max_size=6,
    )
)
@hypothesis.settings(max_examples=15, deadline=None)
def test_any_direct_columns_equal_member_scenarios(values):
    base = rr.preset("paper").replace(t_final=0.05)
    keys = ("gains.K[0]", "gains.eta", "gains.beta0", "collision.r")
    columns = {key: [v[k] for v in values] for k, key in enumerate(keys)}
    built = members.build(base, columns, jnp.float64)
    scenarios = [base.replace(**{key: v[k] for k, key in enumerate(keys)}) for v in values]
    assert_same_params(built, ensemble.stack_members([m.params(jnp.float64) for m in scenarios]))


@pytest.mark.parametrize(
    "columns, message",
    [
        ({"gains.gamma": [1.0, -2.0]}, r"member 1: gains.gamma: must be > 0, got -2.0"),
        ({"gains.eta": [np.nan]}, r"member 0: gains.eta: must be a finite number"),
        ({"gains.K[0]": [1.0, 2.0, 0.0]}, r"member 2: gains.K\[0\]: must be > 0"),
        (
            {"collision.r": [0.1, 0.3], "collision.R": [0.5, 0.25]},
            r"member 1: collision.r: the avoidance radius r = 0.3 must be below the sensing radius R = 0.25",
        ),
        (
            {"modifications.gain_min": [0.5, 20.0]},
            r"member 1: modifications.gain_max: must exceed modifications.gain_min",
        ),
        (
            {"modifications.repulsion_range": [0.0, 0.2]},
            r"member 1: modifications.repulsion_range: R_c = 0.2 must be >= collision.R",
        ),
        ({"modifications.region_margin": [1.5]}, r"member 0: modifications.region_margin: 1.5 must be below"),
        (
            {"collision.R": [2.0, 2.0], "collision.r": [0.1, 1.5]},
            r"member 1: robots.x0: robots \d and \d start .* apart, not farther",
        ),
        ({"gains.eta": [1.0], "gains.gamma": [1.0, 2.0]}, "same number of members"),
    ],
)
def test_bad_member_values_get_the_scenarios_errors_naming_the_member(columns, message):
    with pytest.raises(ValueError, match=message):
        members.build(rr.preset("paper"), columns, jnp.float64)


def test_a_sweep_member_that_breaks_a_joint_rule_is_named():
    s = spec(mode="zip", axes={"collision.r": {"values": [0.1, 0.3]}, "collision.R": {"values": [0.5, 0.25]}})
    with pytest.raises(ValueError, match="member 1: collision.r: the avoidance radius"):
        sw.member_params(s, [0, 1], jnp.float64)


def test_member_blocks_per_backend_and_the_override(monkeypatch):
    monkeypatch.delenv("REGIONREACH_MEMBER_BLOCK", raising=False)
    assert ensemble.member_block(512, "cpu") == ensemble.MEMBER_BLOCK == 48  # 11 blocks: 528 members
    assert ensemble.member_block(10, "cpu") == 10  # never wider than a device's share
    # As few blocks as the width allows, each a whole number of vectors; in two lanes an even
    # count of blocks, so that neither lane waits on the other's extra one.
    assert ensemble.member_block(100, "cpu") == 40  # 3 blocks of 34 -> 40 (120 members)
    assert ensemble.member_block(128, "cpu", lanes=2) == 32  # 3 blocks -> 4
    assert ensemble.member_block(1024, "cpu", lanes=2) == 48  # 22 blocks, 11 a lane
    assert ensemble.member_block(40, "cpu", lanes=2) == 24  # 2 blocks of 20 -> 24
    assert ensemble.member_block(12, "cpu", lanes=2) == 12  # under a vector a lane: one block

    def lane_width(per_device, lanes, block):  # members a lane steps, its blocks one after another
        count = -(-per_device // block)
        return -(-count // min(lanes, count)) * block

    for per_device in range(1, 300):
        for lanes in (1, 2, 3):
            block = ensemble.member_block(per_device, "cpu", lanes)
            assert 1 <= block <= min(per_device, ensemble.MEMBER_BLOCK)
            assert block == per_device or block % ensemble.VECTOR_MEMBERS == 0
            # Never a longer lane than in blocks of the whole width.
            widest = lane_width(per_device, lanes, ensemble.MEMBER_BLOCK)
            assert lane_width(per_device, lanes, block) <= widest
    assert ensemble.member_block(512, "gpu") == 512  # an accelerator steps its whole share at once
    assert chunks.device_layout(1024, "gpu", 2)["member_block"] == 512
    # The recheck queue's narrower block on a CPU; a layout records it only for a recheck.
    assert ensemble.queue_block(32, "cpu") == ensemble.QUEUE_BLOCK < ensemble.MEMBER_BLOCK
    assert ensemble.queue_block(512, "gpu") == 512 and ensemble.queue_block(4, "cpu") == 4
    assert "queue_block" not in chunks.device_layout(1024, "cpu", 2)
    assert chunks.device_layout(1024, "cpu", 2, recheck=True)["queue_block"] == ensemble.QUEUE_BLOCK
    monkeypatch.setenv("REGIONREACH_MEMBER_BLOCK", "8")
    assert ensemble.member_block(512, "gpu") == 8 and chunks.device_layout(64, "cpu", 2)["member_block"] == 8
    assert ensemble.queue_block(512, "cpu") == 8
    monkeypatch.setenv("REGIONREACH_MEMBER_BLOCK", "zero")
    with pytest.raises(ValueError, match="REGIONREACH_MEMBER_BLOCK: expected a positive integer"):
        ensemble.member_block(4, "cpu")


def test_chunk_sizes_are_capped_per_backend():
    assert ensemble.default_chunk_size(10**6, 8, 2, "cpu") == ensemble.CHUNK_CAPS["cpu"]
    assert ensemble.default_chunk_size(10**6, 8, 2, "cpu") < ensemble.default_chunk_size(10**6, 8, 2, "gpu")
    assert ensemble.default_chunk_size(5, 8, 2, "cpu") == 4  # whole members per device


def test_step_cost_counts_the_instructions_of_the_loop_body():
    from step_cost import loop_body_counts

    def body_counts(step):
        run = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda _, y: step(y), x))
        return loop_body_counts(run.lower(jnp.ones(8)).compile().as_text())

    small = body_counts(lambda y: y + 1.0)
    large = body_counts(lambda y: jnp.cumsum(jnp.sort(y * 2.0)) / jnp.sum(y) + jnp.max(jnp.sin(y)))
    assert small["fusions"] >= 1 and large["instructions"] > small["instructions"]

    # A short inner loop (a solver's stage loop) counts once per trip, also where XLA wraps it in a call.
    def stage(i, z):
        return jnp.sin(z) * i + jnp.cumsum(z)

    nested = [body_counts(lambda y, n=n: 2.0 * jax.lax.fori_loop(0, n, stage, y)) for n in (2, 4, 6)]
    per_trip = (nested[1]["instructions"] - nested[0]["instructions"]) / 2
    assert per_trip >= 2 and nested[2]["instructions"] - nested[1]["instructions"] == 2 * per_trip
    for counts in (small, large, *nested):
        kinds = counts["fusions"] + counts["copies"] + counts["custom_calls"] + counts["others"]
        assert counts["instructions"] == kinds


def test_step_profile_attributes_each_instruction_to_its_part_of_the_model():
    """``benchmarks/step_profile.py``: an instruction counts for the package file of its root
    operation; the trace gives a time for instructions of the compiled module only."""
    from step_profile import source_parts, traced_thunks

    from regionreach_jax import robots
    from regionreach_jax.graph import neighbor_sum

    model = robots.get_model("two_link")
    graph = rr.preset("paper").params().graph

    def step(x):
        geo = robots.geometry(model, x)
        return neighbor_sum(graph, x) * geo[0][:, None]

    run = jax.jit(lambda x: jax.lax.fori_loop(0, 50, lambda _, y: step(y), x))
    compiled = run.lower(jnp.ones((8, 2))).compile()
    names = source_parts(compiled.as_text())
    assert {"robot model", "graph sums"} <= {part for part, _ in names.values()}
    micros, calls, wall = traced_thunks(lambda: compiled(jnp.ones((8, 2))), names)
    assert micros and set(micros) <= set(names) and wall > 0
    assert all(calls[name] >= 1 and micros[name] >= 0 for name in micros)
