"""The tuner: gradients through the rollout (vs finite differences and forward mode), the
checkpointed scan, the non-finite guard, descent, resumption and the tune file's errors."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import in_escape_band

from regionreach_jax import cli, integrate
from regionreach_jax import population as pop
from regionreach_jax import tuning as tune_lib

# η is checked separately: with rho floored near 1 (so rho_min matters) it has no effect.
GAINS = ["gains.K", "gains.Gamma", "gains.gamma", "gains.alpha0", "gains.beta0", "gains.l[0]"]
MODS = [
    "modifications.estimator_kappa",
    "modifications.rho_min",
    "modifications.gain_min",
    "modifications.gain_max",
    "modifications.projection_width",
    "modifications.region_margin",
    "modifications.repulsion_range",
]
# Robots start inside each other's sensing range (Δω ≠ 0, so η, ρ_min and R_c matter) and
# outside the region (so l_1 and the margin matter); every modification is active.
CLOSE = {
    "t_final": 0.05,
    "robots.x0": (
        0.2 * np.array([[-1, 1], [-1, -1], [1, 1], [1, -1], [-2, 2], [-2, -2], [2, 2], [2, -2]])
    ).tolist(),
    "region.reference.offset": [1.5, 0.0],
    "estimator.z0": [1.5, 0.0],  # the estimate starts at the region: the robots see they are outside
    "modifications.coupling": "floored",
    "modifications.rho_min": 0.999,
    "modifications.gain_law": "projection",
    "modifications.gain_min": 0.5,
    "modifications.gain_max": 1.05,
    "modifications.estimator_kappa": 50.0,
    "modifications.region_margin": 0.2,
    "modifications.repulsion_range": 0.7,
}


def _spec(parameters, overrides=CLOSE, checkpoint_every=10, **tables):
    data = {
        "base": "paper",
        "overrides": overrides,
        "parameters": {k: {} for k in parameters},
        "loss": {"effort": 1e-4},
        "options": {"checkpoint_every": checkpoint_every},
    }
    data.update(tables)
    return tune_lib.parse_tune(data)


def _start(spec):
    return {
        p.key: jnp.asarray(p.to_unconstrained(v), jnp.float64)
        for p, v in zip(spec.parameters, spec.start_values().values())
    }


@pytest.fixture(scope="module")
def close_spec():
    return _spec(GAINS + MODS)


def test_gradients_match_central_differences_and_forward_mode(close_spec):
    spec = close_spec
    u0 = _start(spec)
    (value, terms), grads = tune_lib.objective(spec, gradient=True)(u0)
    assert bool(terms["completed"]) and all(float(terms[t]) > 0 for t in tune_lib.TERMS)
    forward = tune_lib.objective(spec)
    h = 1e-6
    checked = 0
    for key in u0:
        for idx in np.ndindex(u0[key].shape):
            up = dict(u0, **{key: u0[key].at[idx].add(h)})
            down = dict(u0, **{key: u0[key].at[idx].add(-h)})
            fd = (float(forward(up)[0]) - float(forward(down)[0])) / (2 * h)
            g = float(grads[key][idx])
            assert abs(fd) > 1e-8, f"{key}{idx}: the loss does not depend on it here (test setup)"
            assert abs(g - fd) <= 1e-5 * abs(fd), (key, idx, g, fd)
            checked += 1
    assert checked == len(GAINS) + len(MODS) + 1 + 3  # K has 2 entries, Gamma 4
    direction = {k: jnp.asarray(np.random.default_rng(0).standard_normal(v.shape)) for k, v in u0.items()}
    # Forward mode through the same rollout (without the custom_vjp guard, which jvp refuses).
    plain = tune_lib.objective(spec, jit=False, safe_backward=False)
    _, tangent = jax.jit(lambda u, d: jax.jvp(lambda u: plain(u)[0], (u,), (d,)))(u0, direction)
    dot = sum(float(jnp.sum(grads[k] * direction[k])) for k in u0)
    assert float(tangent) == pytest.approx(dot, rel=1e-9)


@pytest.mark.slow  # one more gradient compile (~45 s on 2 cores)
def test_eta_and_sigma_gradients_match_central_differences():
    # The paper's coupling (so η acts through 1/ρ) and σ-modification of the gain laws.
    overrides = dict(
        CLOSE,
        **{"modifications.coupling": "paper", "modifications.gain_law": "sigma", "modifications.sigma": 2.0},
    )
    spec = _spec(["gains.eta", "modifications.sigma"], overrides=overrides)
    u0 = _start(spec)
    (_, _), grads = tune_lib.objective(spec, gradient=True)(u0)
    forward = tune_lib.objective(spec)
    h = 1e-6
    for key in u0:
        fd = float(forward(dict(u0, **{key: u0[key] + h}))[0]) - float(
            forward(dict(u0, **{key: u0[key] - h}))[0]
        )
        fd /= 2 * h
        assert abs(fd) > 1e-8, key
        assert float(grads[key]) == pytest.approx(fd, rel=1e-5), key


@pytest.mark.slow  # two more gradient compiles (~45 s each on 2 cores)
def test_checkpointed_stored_and_plain_gradients_agree(close_spec):
    """Replayed chunks of 10 (close_spec), stored chunks ("auto", the residuals fit) and one
    plain scan: the same rollout differentiated three ways."""
    plain = _spec(GAINS + MODS, checkpoint_every=10_000)  # >= the horizon: one plain scan
    stored = _spec(GAINS + MODS, checkpoint_every="auto")
    u0 = _start(close_spec)
    (v1, _), g1 = tune_lib.objective(close_spec, gradient=True)(u0)
    for other in (plain, stored):
        (v2, _), g2 = tune_lib.objective(other, gradient=True)(u0)
        assert float(v1) == pytest.approx(float(v2), rel=1e-13)
        for key in g1:
            np.testing.assert_allclose(g1[key], g2[key], rtol=1e-10, atol=1e-14)


def test_auto_checkpointing_stores_its_chunks_only_where_the_residuals_fit(monkeypatch):
    """``checkpoint_every = "auto"`` (the default): chunks of CHECKPOINT_CHUNK, stored where
    the estimate (the attempts times the stage inputs and the state, per member) fits the
    budget, replayed in the backward pass (``jax.checkpoint``) over it."""
    spec = _spec(["gains.K"], checkpoint_every="auto")
    assert tune_lib.parse_tune({"base": "paper", "parameters": {"gains.K": {}}}).checkpoint_every == "auto"
    cfg, params = spec.base.config(), spec.base.params(jnp.float64)
    carry = integrate.init_carry(cfg, params, {"near": jnp.zeros(()), "matching": jnp.zeros(())})
    state_bytes = 8 * (cfg.num_robots * 15 + 2)  # 15 numbers per two-link robot, two loss integrals
    assert integrate.residual_bytes(cfg, carry) == cfg.num_steps * 5 * state_bytes
    assert integrate.checkpoint_chunk(cfg, carry, "auto") == (integrate.CHECKPOINT_CHUNK, False)
    assert integrate.checkpoint_chunk(cfg, carry, 50) == (50, True)
    assert integrate.checkpoint_chunk(cfg, carry, None) == (None, True)
    monkeypatch.setattr(integrate, "STORED_RESIDUAL_BYTES", cfg.num_steps * 5 * state_bytes - 1)
    assert integrate.checkpoint_chunk(cfg, carry, "auto") == (integrate.CHECKPOINT_CHUNK, True)


@pytest.mark.slow  # one more gradient compile (~45 s on 2 cores)
def test_a_diverging_run_scores_worse_than_any_completed_one_with_finite_gradients():
    # The literal paper model escapes near t = 1.01 s.
    spec = _spec(["gains.K", "gains.eta"], overrides={"t_final": 1.05}, checkpoint_every=50)
    (value, terms), grads = tune_lib.objective(spec, gradient=True)(_start(spec))
    assert not bool(terms["completed"])
    assert in_escape_band(terms["t_stop"]), float(terms["t_stop"])
    assert float(value) >= spec.loss.cap  # completed runs score below cap
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))


def test_the_guard_sends_a_non_finite_step_back_and_halves_only_that_members_step():
    import optax

    # A bowl whose loss is NaN on (1.5, 2.5): member 0's first Adam step (size 3, from -1 to 2)
    # lands there, member 1's (from 4 to 1) does not.
    def engine(u, frozen):
        x = jnp.asarray(u["x"])
        bad = (x > 1.5) & (x < 2.5)
        values = jnp.where(bad, jnp.nan, (x - 1.0) ** 2)
        return np.asarray(values), {}, {"x": np.asarray(jnp.where(bad, jnp.nan, 2 * (x - 1.0)))}

    optimizer = optax.adam(3.0)
    update = jax.jit(jax.vmap(optimizer.update, in_axes=-1, out_axes=-1))
    u = {"x": jnp.asarray([-1.0, 4.0])}
    frozen = np.zeros(2, bool)
    values, terms, grads = engine(u, frozen)
    point = (u, jax.vmap(optimizer.init, in_axes=-1, out_axes=-1)(u), values, terms, grads)
    point, lr_scale, ok = pop.guarded_step(engine, update, point, np.ones(2), frozen)
    assert ok.tolist() == [False, True] and lr_scale.tolist() == [0.5, 1.0]
    assert np.allclose(point[0]["x"], [-1.0, 1.0])  # member 0 went back, member 1 moved
    point, lr_scale, ok = pop.guarded_step(engine, update, point, lr_scale, frozen)
    assert ok.tolist() == [True, True] and np.isclose(point[0]["x"][0], 0.5)  # half the step

    # A frozen member keeps the loss it was frozen with, not what the engine reports for its
    # skipped rollout (the loss of a run of length 0), so it stays ranked where it was.
    def skipping(u, frozen):
        values, terms, grads = engine(u, frozen)
        return np.where(frozen, 276.0, values), terms, grads

    frozen = np.array([False, True])
    held = (point[0], point[1], np.array([0.25, 0.0]), {}, point[4])
    after, _, ok = pop.guarded_step(skipping, update, held, lr_scale, frozen)
    assert bool(ok[1]) and after[2][1] == 0.0  # not the 276 of its skipped rollout
    assert float(after[0]["x"][1]) == float(point[0]["x"][1])  # and it did not move
    with pytest.raises(FloatingPointError, match=r"members \[0\]: the starting point"):
        start_values, _, start_grads = engine({"x": jnp.asarray([2.0, 0.0])}, frozen)
        pop.check_start(start_values, start_grads, frozen)


TUNE_FILE = """
base = "paper-stabilized"
[overrides]
t_final = 0.3
"gains.K" = [3.0, 3.0]
"modifications.estimator_kappa" = 20.0
[parameters]
"gains.K" = {}
"modifications.estimator_kappa" = { bounds = [1.0, 1000.0] }
[loss]
window = 0.1
[optimizer]
learning_rate = 0.5
steps = 6
[options]
checkpoint_every = 50
"""


def test_tuning_lowers_the_loss_and_resumes_the_same_history(tmp_path):
    path = tmp_path / "tune.toml"
    path.write_text(TUNE_FILE)
    spec = tune_lib.load_tune(path)
    full = pop.tune(spec, tmp_path / "full", finish=False)
    losses = [row["loss"] for row in full.history]
    assert len(losses) == 7 and losses[-1] < 0.7 * losses[0]  # measured: 41.5 -> 24.4
    assert np.polyfit(np.arange(len(losses)), losses, 1)[0] < 0  # downhill on average
    part = pop.tune(spec, tmp_path / "part", max_steps=3, finish=False)
    assert [row["step"] for row in part.history] == [0, 1, 2, 3]
    resumed = pop.tune(spec, tmp_path / "part", finish=False)
    assert resumed.history == full.history
    assert (tmp_path / "part" / "history.csv").read_text() == (tmp_path / "full" / "history.csv").read_text()


def test_tune_cli_writes_every_output_and_the_tuned_scenario_reruns(tmp_path):
    path = tmp_path / "tune.toml"
    path.write_text(TUNE_FILE.replace("steps = 6", "steps = 2"))
    out = tmp_path / "out"
    assert cli.main(["tune", str(path), "--out", str(out), "--quiet"]) == 0
    for name in ("history.csv", "tuned.toml", "final_metrics.json", "loss_curve.png", "before_after.png"):
        assert (out / name).exists(), name
    assert cli.main(["simulate", str(out / "tuned.toml"), "--out", str(tmp_path / "rerun"), "--quiet"]) == 0
    recorded = json.loads((out / "final_metrics.json").read_text())
    rerun = json.loads((tmp_path / "rerun" / "metrics.json").read_text())
    assert rerun == recorded


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"parameters": {"gains.bogus": {}}}, "not tunable"),
        ({"parameters": {}}, "at least one"),
        ({"parameters": {"gains.K": {"transform": "cube"}}}, "transform"),
        ({"parameters": {"gains.K": {"bounds": [5.0, 1.0]}}}, "lo < hi"),
        ({"parameters": {"gains.K": {"bounds": [5.0, 10.0]}}}, "inside bounds"),
        ({"loss": {"velocity": -1.0}}, "loss.velocity"),
        ({"loss": {"wieght": 1.0}}, "loss.wieght"),
        ({"optimizer": {"name": "newton"}}, "optimizer.name"),
        ({"optimizer": {"steps": 0}}, "optimizer.steps"),
        ({"base": "nowhere.toml"}, "neither a preset"),
        ({"extra": 1}, "tune.extra"),
        ({"options": {"confirm_t_final": 30.0}}, r"confirm_t_final: 30 is not longer than the tune horizon"),
        ({"options": {"confirm_t_final": -1.0}}, r"options.confirm_t_final: expected a positive number"),
        ({"options": {"confirm_t_final": True}}, r"options.confirm_t_final: expected a positive number"),
        ({"options": {"confirm_t_final": 30.00025}}, r"options.confirm_t_final: t_final: .* whole number"),
        ({"options": {"checkpoint_every": "fast"}}, r"checkpoint_every: expected 'auto' or a positive"),
        ({"options": {"checkpoint_every": 0}}, r"options.checkpoint_every: expected a positive integer"),
    ],
)
def test_bad_tune_files(change, message):
    data = {"base": "paper", "parameters": {"gains.K": {}}}
    data.update(change)
    with pytest.raises(ValueError, match=message):
        tune_lib.parse_tune(data)


@pytest.mark.slow  # a vmapped gradient compile (~60 s on 2 cores)
def test_robust_loss_is_the_mean_over_seeded_perturbations(tmp_path):
    data = {
        "base": "paper-stabilized",
        "overrides": {"t_final": 0.1},
        "parameters": {"gains.K": {}},
        "robust": {"perturbations": 2, "holdout": 1, "x_scale": 0.05, "v_scale": 0.05},
        "optimizer": {"steps": 1},
        "options": {"checkpoint_every": 50},
    }
    spec = tune_lib.parse_tune(data)
    u0 = _start(spec)
    mean, _ = tune_lib.objective(spec, seeds=[0, 1])(u0)
    singles = [float(tune_lib.objective(spec, seeds=[s])(u0)[0]) for s in (0, 1)]
    assert float(mean) == pytest.approx(np.mean(singles), rel=1e-12)
    result = pop.tune(spec, tmp_path, finish=False)
    lanes = pop.Engine(spec, 1, jnp.float64, seeds=[0, 1])  # the tuner's: a lane per seed
    batched, _, _ = lanes({k: v[..., None] for k, v in u0.items()}, gradient=False)
    assert float(batched[0]) == pytest.approx(float(mean), rel=1e-9)
    assert result.holdout["seeds"] == [2] and np.all(np.isfinite(result.holdout["loss_tuned"]))


@pytest.mark.parametrize(
    "integrator", [{}, {"options.integrator": "tsit5", "options.rtol": 1e-8}], ids=["rk4", "tsit5"]
)
def test_the_tuners_rollout_ends_where_simulate_does(integrator):
    """One time-stepping core: the tuner's bounded, checkpointed scan of attempts and
    simulate's segmented rollout take the same steps to the same final state."""
    import regionreach_jax as rr
    from regionreach_jax.controller import STATE_FIELDS

    scenario = rr.preset("paper-stabilized").replace(t_final=0.3, **integrator)
    cfg, params = scenario.config(), scenario.params()
    carry = jax.jit(tune_lib.make_loss(cfg, tune_lib.LossSettings(), checkpoint_every=50).rollout)(params)
    result = rr.simulate(scenario)
    assert result.metrics["completed"] and result.metrics["steps"] == int(carry.monitors.steps_done)
    assert float(carry.clock.t) == result.metrics["final_time"] == pytest.approx(0.3)
    for name in STATE_FIELDS:
        np.testing.assert_allclose(
            getattr(carry.state, name), result.trajectory[name][-1], rtol=1e-12, atol=1e-13
        )


@pytest.mark.slow  # two gradient compiles through 3000 attempts (~90 s on 2 cores)
def test_adaptive_gradients_match_forward_mode_and_central_differences():
    """Reverse mode through the adaptive pair: a bounded, checkpointed scan of
    options.max_steps attempts. Like diffrax, no gradient flows through the step-size
    controller, so the gradient is the solution's for the steps taken: it equals forward
    mode through the same map to round-off, and central differences of the whole adaptive
    map (whose steps move with the gains) to the tolerance's effect, measured 8e-5 relative
    at rtol 1e-10 (finite differences at 1e-3 and 1e-4 agree to 1e-5: the map is smooth)."""
    tight = {
        "options.integrator": "tsit5",
        "options.rtol": 1e-10,
        "options.atol": 1e-10,
        "options.max_steps": 3000,
    }
    spec = _spec(
        ["gains.gamma", "modifications.estimator_kappa"], overrides=dict(CLOSE, **tight), checkpoint_every=100
    )
    u0 = _start(spec)
    (value, terms), grads = tune_lib.objective(spec, gradient=True)(u0)
    assert bool(terms["completed"])
    plain = tune_lib.objective(spec, jit=False, safe_backward=False)
    ones = {k: jnp.ones_like(v) for k, v in u0.items()}
    forward = tune_lib.objective(spec)
    h = 1e-4
    for key in u0:
        direction = {k: (ones[k] if k == key else 0.0 * ones[k]) for k in u0}
        _, tangent = jax.jit(lambda u, d: jax.jvp(lambda u: plain(u)[0], (u,), (d,)))(u0, direction)
        assert float(grads[key]) == pytest.approx(float(tangent), rel=1e-5), key
        fd = float(forward(dict(u0, **{key: u0[key] + h}))[0]) - float(
            forward(dict(u0, **{key: u0[key] - h}))[0]
        )
        fd /= 2 * h
        assert abs(fd) > 1e-3, key
        assert float(grads[key]) == pytest.approx(fd, rel=5e-4), key
