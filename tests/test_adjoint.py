"""RK4's hand-written reverse pass (``solvers.rk4_adjoint``) and the tuner's left-point loss:
the adjoint against autodiff of the same step, its per-member guard, and the tuning gradient
against forward mode and central differences on the paper, ``paper-stabilized`` and a
diverging rollout; the left-point rule against an independent sum and its stated error."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import in_escape_band

import regionreach_jax as rr
from regionreach_jax import integrate, regions, solvers
from regionreach_jax import population as pop
from regionreach_jax import tuning as tune_lib

DT = 0.01


def _toy_field(t, y, args):
    """A nonlinear, time-dependent field over a pytree, with aux and an integer leaf in args."""
    weights, count = args["w"], args["count"]
    x, v = y["x"], y["v"]
    force = -weights[0] * jnp.sin(x) - weights[1] * v * jnp.sum(x**2, axis=0) + jnp.cos(3.0 * t) * count
    aux = {"energy": jnp.sum(v**2, axis=0) + weights[2] * jnp.sum(x, axis=0)}
    return {"x": v, "v": force}, aux


def _rollout(step, y0, w, steps=40):
    args = {"w": w, "count": jnp.int32(2)}

    def body(y, k):
        y_next, aux = step(k * DT, y, args)
        return y_next, aux["energy"]

    y, energies = jax.lax.scan(body, y0, jnp.arange(steps, dtype=y0["x"].dtype))
    return jnp.sum(y["x"] ** 3) + jnp.sum(y["v"]) + jnp.sum(jnp.sin(energies))


def _toy_start(batch=()):
    rng = np.random.default_rng(1)
    return {
        "x": jnp.asarray(rng.standard_normal((3,) + batch)),
        "v": jnp.asarray(rng.standard_normal((3,) + batch)),
    }


def test_the_hand_written_reverse_pass_is_autodiffs():
    """Cotangents of the state, the float args and ``aux`` (the first stage's) all flow."""
    y0, w = _toy_start(), jnp.asarray([1.3, 0.2, 0.7])
    plain = jax.grad(lambda y, w: _rollout(solvers.rk4(_toy_field, DT), y, w), argnums=(0, 1))
    hand = jax.grad(lambda y, w: _rollout(solvers.rk4_adjoint(_toy_field, DT), y, w), argnums=(0, 1))
    expected, got = plain(y0, w), hand(y0, w)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(got)):
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-14)
    assert float(jnp.abs(got[1][2])) > 1e-3  # w[2] acts only through aux: that path is live


def test_the_reverse_pass_zeroes_only_the_member_whose_step_is_not_finite():
    y0, w = _toy_start((3,)), jnp.asarray([1.3, 0.2, 0.7])
    y0["v"] = y0["v"].at[0, 1].set(jnp.inf)  # member 1's first step is not finite

    def loss(step, y):
        def one(k, y):  # a single step for every member, t [B]
            return step(jnp.full(y["x"].shape[-1:], k * DT), y, {"w": w, "count": jnp.int32(2)})[0]

        y = one(0.0, y)
        return jnp.sum(jnp.where(jnp.isfinite(y["x"]), y["x"], 0.0) ** 2)

    grads = jax.grad(lambda y: loss(solvers.rk4_adjoint(_toy_field, DT), y))(y0)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree.leaves(grads))
    assert all(bool(jnp.all(g[:, 1] == 0.0)) for g in jax.tree.leaves(grads))
    finite = jax.tree.map(lambda a: a[:, ::2], y0)  # the other members alone, by autodiff
    expected = jax.grad(lambda y: loss(solvers.rk4(_toy_field, DT), y))(finite)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(grads)):
        np.testing.assert_allclose(b[:, ::2], a, rtol=1e-12, atol=1e-14)
        assert float(jnp.max(jnp.abs(a))) > 0.0


def _claims_spec(base, t_final, keys, **overrides):
    return tune_lib.parse_tune(
        {
            "base": base,
            "overrides": {"t_final": t_final, **overrides},
            "parameters": {k: {} for k in keys},
            "loss": {"kind": "claims", "window": min(0.2, t_final)},
            "options": {"checkpoint_every": 50},
        }
    )


def _start(spec):
    return {
        p.key: jnp.asarray(p.to_unconstrained(v), jnp.float64)
        for p, v in zip(spec.parameters, spec.start_values().values())
    }


CASES = {  # base, horizon, tuned keys: the literal paper before and through its escape
    "paper": ("paper", 0.3, ["gains.K", "gains.gamma", "gains.l[0]"]),
    "paper-stabilized": (
        "paper-stabilized",
        0.3,
        ["gains.Gamma", "gains.l[0]", "modifications.estimator_kappa"],
    ),
    "diverging": ("paper", 1.05, ["gains.K", "gains.eta"]),
}


@pytest.mark.slow  # a gradient and a forward-mode compile per case (~1.5 min each on 2 cores)
@pytest.mark.parametrize("case", CASES)
def test_the_tuning_gradient_matches_forward_mode_and_central_differences(case):
    """Against plain reverse-mode autodiff of the same rollout (the same map: to round-off),
    forward mode and central differences. The diverging run is the exception that proves
    the guard: its loss is round-off chaotic near the escape (central differences at
    h = 1e-7 ... 1e-10 scatter over ±1e9 around a gradient of -7e8), so there the check is
    autodiff's, and forward mode agrees only to the 4e-5 that reverse and forward autodiff
    also differ by on the code before the hand-written pass (measured)."""
    base, t_final, keys = CASES[case]
    spec = _claims_spec(base, t_final, keys)
    u0 = _start(spec)
    (value, terms), grads = tune_lib.objective(spec, gradient=True)(u0)
    diverging = case == "diverging"
    assert bool(terms["completed"]) != diverging
    if diverging:  # stopped at the escape, scored above every completed run
        assert in_escape_band(terms["t_stop"]) and float(value) >= spec.loss.cap
    plain = tune_lib.objective(spec, jit=False, safe_backward=False)
    autodiff = jax.jit(jax.grad(lambda u: plain(u)[0]))(u0)
    # Forward mode through the same rollout (jvp refuses a custom_vjp).
    tangent_of = jax.jit(lambda u, d: jax.jvp(lambda u: plain(u)[0], (u,), (d,))[1])
    forward = tune_lib.objective(spec)
    h = 1e-6
    for key in u0:
        g = float(jnp.sum(grads[key]))
        assert np.isfinite(g) and abs(g) > 1e-6, key
        assert g == pytest.approx(float(jnp.sum(autodiff[key])), rel=1e-12), key
        direction = {k: jnp.ones_like(v) if k == key else jnp.zeros_like(v) for k, v in u0.items()}
        assert g == pytest.approx(float(tangent_of(u0, direction)), rel=2e-4 if diverging else 1e-9), key
        if diverging:
            continue
        bumped = [float(forward(dict(u0, **{key: u0[key] + sign * h}))[0]) for sign in (1.0, -1.0)]
        assert g == pytest.approx((bumped[0] - bumped[1]) / (2 * h), rel=1e-5), key


@pytest.mark.slow  # one batched gradient compile (~1 min on 2 cores)
def test_a_frozen_members_gradient_is_exactly_zero_and_a_diverging_one_spoils_no_other():
    spec = _claims_spec("paper", 1.05, ["gains.K", "gains.eta"])
    u0 = _start(spec)
    # Member 0 the literal paper (it escapes), member 1 with a smaller K (it escapes later),
    # member 2 frozen.
    u = {k: jnp.stack([v, v - 0.1, v], axis=-1) for k, v in u0.items()}
    engine = pop.Engine(spec, 3, jnp.float64)
    values, terms, grads = engine(u, np.array([False, False, True]))
    # Lanes are independent: each member gives bit for bit the same value and gradient when
    # the other lanes are frozen instead (no recompile: the mask is an input), so member 0's
    # escape spoils nothing of member 1, and member 1 nothing of member 0.
    for m in (0, 1):
        alone = np.array([m != 0, m != 1, True])
        values_alone, _, grads_alone = engine(u, alone)
        assert float(values_alone[m]) == float(values[m])
        for key in grads:
            np.testing.assert_array_equal(grads_alone[key][..., m], grads[key][..., m])
            assert bool(jnp.all(jnp.isfinite(grads[key][..., m])))
    # The same function as one start's objective. That is another program (its own kernel),
    # whose last bits these escaping runs amplify: measured 3e-8 and 6e-5 in the values,
    # 1.4e-5 and 2.6e-2 in the gradients (whose entries are 1e8-1e11), where the bitwise check
    # above carries the isolation claim.
    single = jax.jit(tune_lib.objective(spec, gradient=True, jit=False))
    for m in (0, 1):
        (value, _), g = single({k: v[..., m] for k, v in u.items()})
        assert float(values[m]) == pytest.approx(float(value), rel=1e-3)
        for key in g:
            np.testing.assert_allclose(grads[key][..., m], g[key], rtol=0.1)
    for key in grads:
        assert bool(jnp.all(grads[key][..., 2] == 0.0)), key


# ----------------------------------------------------------------------------- the left-point rule


@pytest.fixture(scope="module")
def near_run():
    """The claims rates of a short ``paper-stabilized`` run, by both rules, with what the
    independent check needs: every step's state from ``simulate``."""
    scenario = rr.preset("paper-stabilized").replace(t_final=0.4, save_every=1)  # every step saved
    cfg, params = scenario.config(), scenario.params()
    settings = tune_lib.LossSettings(kind="claims", window=0.2)
    rates = tune_lib.claims_rates(cfg, settings, 0.2, 0.4)
    zero = {name: jnp.zeros((), jnp.float64) for name in ("near", "matching")}

    def integrals(quadrature):
        carry = integrate.solve(cfg, params, accumulate=rates, loss0=zero, quadrature=quadrature)
        return {k: float(v) for k, v in carry.loss.items()}

    result = rr.simulate(scenario, recheck=False)
    return cfg, params, settings, rates, integrals("left"), integrals("stages"), result


def test_the_left_point_loss_is_the_sum_over_steps_of_its_rates(near_run):
    """``Σ_k r(t_k) dt`` over the steps' starting states, the rates recomputed in NumPy from
    ``simulate``'s saved states (independent of the accumulator)."""
    cfg, params, settings, _, left, _, result = near_run
    x, v, t = (
        np.asarray(result.trajectory["x"]),
        np.asarray(result.trajectory["v"]),
        np.asarray(result.trajectory["t"]),
    )
    assert x.shape[0] == cfg.num_steps + 1
    w, tol, r = settings.softmin_width, settings.velocity_tolerance, float(params.r)
    i, j = np.triu_indices(x.shape[1], k=1)
    near = matching = 0.0
    for k in range(cfg.num_steps):  # the left points: every step's start, not the end
        d = np.linalg.norm(x[k, i] - x[k, j], axis=-1)
        soft = -w * np.log(np.sum(np.exp(-d / w)))
        near += np.exp((r - soft) / w)  # (1/dt) ∫ ... dt, each step dt long
        xd0 = np.asarray(regions.reference_state(cfg.reference, params.reference, jnp.asarray(t[k]))[1])
        excess = np.maximum(0.0, np.linalg.norm(v[k] - xd0, axis=-1) - tol) / tol
        if t[k] >= 0.4 - 0.2 - 0.5 * cfg.dt:
            matching += cfg.dt / 0.2 * np.sum(excess**2)
    assert left["near"] == pytest.approx(near, rel=1e-10)
    assert left["matching"] == pytest.approx(matching, rel=1e-10, abs=1e-15)


def test_the_left_point_error_is_the_trapezoid_end_correction(near_run):
    """Left-point minus the fourth-order (stages) integral is ``-dt/2 (r(T) - r(0))`` up to
    ``O(dt²)``, for the smooth ``near`` integrand. Here ``r`` grows e-fold in about 0.03 s
    (the robots close in), so the correction is 6 % of ``near`` and the ``dt²/12 (r'(T) -
    r'(0))`` remainder about ``dt/(6 × 0.03)`` ≈ 0.6 % of the correction (measured 1.4 %).
    What the claims read moves far less: the soft-min distance ``r - w log(near)`` by 3e-4 m
    (the distance claim's margin is 0.05 m)."""
    cfg, params, settings, rates, left, stages, result = near_run
    carry = integrate.init_carry(cfg, params)
    final = dataclasses.replace(
        carry.state, x=jnp.asarray(result.trajectory["x"][-1]), v=jnp.asarray(result.trajectory["v"][-1])
    )
    rate = lambda t, state: float(rates(t, state, None, params)["near"])  # noqa: E731 (no aux needed)
    predicted = -cfg.dt / 2 * (rate(0.4, final) - rate(0.0, carry.state))
    difference = left["near"] - stages["near"]
    assert difference == pytest.approx(predicted, rel=3e-2)
    shift = settings.softmin_width * abs(np.log(left["near"] / stages["near"]))
    assert 1e-5 < shift < 1e-3


def test_an_unknown_quadrature_is_named():
    data = {"base": "paper", "parameters": {"gains.K": {}}, "loss": {"quadrature": "midpoint"}}
    with pytest.raises(ValueError, match=r"loss.quadrature: 'midpoint' is not one of \('left', 'stages'\)"):
        tune_lib.parse_tune(data)
    scenario = rr.preset("paper").replace(t_final=0.01)
    with pytest.raises(ValueError, match="quadrature: expected one of"):
        integrate.make_attempt(scenario.config(), quadrature="midpoint")
