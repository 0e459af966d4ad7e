"""Modifications: each changes the vector field exactly as its equation says; all off is the paper."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import in_escape_band

import regionreach_jax as rr
from regionreach_jax import controller


@pytest.fixture(scope="module")
def crowded(paper):
    """The paper run at t = 0.45 s, when robots sense each other (Δω ≠ 0) and ρ < 1."""
    scenario = paper.replace(t_final=0.45, save_every=450)
    traj = rr.simulate(scenario).trajectory
    state = controller.State(**{k: jnp.asarray(traj[k][-1]) for k in controller.STATE_FIELDS})
    return scenario, state, float(traj["t"][-1])


def field(scenario, state, t, **mods):
    s = scenario.replace(**{f"modifications.{k}": v for k, v in mods.items()})
    rate, aux = controller.closed_loop(s.config())(jnp.asarray(t), state, s.params())
    return rate, aux


def hand_e(scenario, state, t):
    A = np.zeros((8, 8))
    for i in range(8):
        A[i, (i + 1) % 8] = A[(i + 1) % 8, i] = 1.0
    L = np.diag(A.sum(1)) - A
    pin = np.eye(8)[0]
    x0 = np.array([t, np.sin(t)])
    z = np.asarray(state.z)
    return L @ z + pin[:, None] * (z - x0)


def test_estimator_position_feedback(crowded):
    scenario, state, t = crowded
    base, _ = field(scenario, state, t)
    mod, _ = field(scenario, state, t, estimator_kappa=2.5)
    np.testing.assert_allclose(mod.w - base.w, -2.5 * hand_e(scenario, state, t), rtol=1e-9, atol=1e-9)


def test_collision_coupling_options(crowded):
    scenario, state, t = crowded
    paper, aux = field(scenario, state, t)
    none, _ = field(scenario, state, t, coupling="none")
    floored, _ = field(scenario, state, t, coupling="floored", rho_min=0.05)
    d_omega, rho = np.asarray(aux.d_omega), np.asarray(aux.rho)
    assert np.any(d_omega != 0) and rho.min() < 0.05  # the floor binds for some robot
    np.testing.assert_allclose(paper.w - none.w, -(1 / rho)[:, None] * d_omega, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(
        floored.w - none.w, -np.minimum(1 / rho, 1 / 0.05)[:, None] * d_omega, rtol=1e-9, atol=1e-12
    )


def test_gain_safeguards(crowded):
    scenario, state, t = crowded
    paper, _ = field(scenario, state, t)
    frozen, _ = field(scenario, state, t, gain_law="frozen")
    np.testing.assert_array_equal(frozen.alpha, 0.0)
    np.testing.assert_array_equal(frozen.beta, 0.0)
    sigma, _ = field(scenario, state, t, gain_law="sigma", sigma=0.7)
    np.testing.assert_allclose(sigma.alpha, paper.alpha - 0.7 * (np.asarray(state.alpha) - 1.0), rtol=1e-12)
    np.testing.assert_allclose(sigma.beta, paper.beta - 0.7 * (np.asarray(state.beta) - 1.0), rtol=1e-12)
    lo, hi, width = 0.99, 1.01, 0.02
    proj, _ = field(
        scenario, state, t, gain_law="projection", gain_min=lo, gain_max=hi, projection_width=width
    )
    for name in ("alpha", "beta"):
        g, rate = np.asarray(getattr(state, name)), np.asarray(getattr(paper, name))
        scale = np.where(rate > 0, np.clip((hi - g) / width, 0, 1), np.clip((g - lo) / width, 0, 1))
        np.testing.assert_allclose(getattr(proj, name), rate * scale, rtol=1e-12)


def test_controller_margins(crowded):
    scenario, state, t = crowded
    _, aux = field(scenario, state, t)
    _, aux_m = field(scenario, state, t, region_margin=0.2)
    # v_r = w - α e - β Δξ̂, with Δξ̂ aimed at the circle of radius 1 - margin.
    x, z, beta = np.asarray(state.x), np.asarray(state.z), np.asarray(state.beta)

    def grad(radius):
        d = x - z
        f = np.sum(d**2, 1) - radius**2
        return 0.1 * np.maximum(f, 0)[:, None] * 2 * d

    np.testing.assert_allclose(
        aux_m.v_r - aux.v_r, -beta[:, None] * (grad(0.8) - grad(1.0)), rtol=1e-9, atol=1e-12
    )
    _, aux_r = field(scenario, state, t, repulsion_range=0.8)
    r, Rc = 0.1, 0.8
    diff = x[:, None] - x[None]
    d2 = np.sum(diff**2, -1)
    act = (d2 > r**2) & (d2 < Rc**2)
    coef = np.where(act, 4 * (Rc**2 - r**2) * (d2 - Rc**2) / np.where(act, d2 - r**2, 1) ** 3, 0)
    np.testing.assert_allclose(aux_r.d_omega, np.sum(coef[..., None] * diff, 1), rtol=1e-9, atol=1e-12)


def test_all_options_off_is_the_paper_model(paper):
    """With every modification at its default the run is the literal model: it matches the
    NumPy implementation (which has no modifications) to 0.9 s, and
    escapes at the same step. (The size of the blow-up step itself, alpha ~ 1e23, depends
    on round-off, so it is not compared to the digit. Round-off differences grow from 1e-15
    at 0.5 s to about 1e-8 at 0.9 s as the loop heads for its escape, hence rtol 1e-6 here;
    test_integrate checks 1e-11 over the first 0.5 s.)"""
    from numpy_reference import NumpyClosedLoop

    scenario = paper.replace(t_final=1.1, save_every=100)
    result = rr.simulate(scenario)
    assert in_escape_band(result.metrics["event_time"]), result.metrics["event_time"]
    assert result.metrics["event_values"]["alpha"] > 1e20
    states = NumpyClosedLoop(scenario.data).run(scenario.data, 1000, 1e-3)[::100]
    for name in controller.STATE_FIELDS:
        ref = np.stack([s[name] for s in states])
        np.testing.assert_allclose(result.trajectory[name][:10], ref[:10], rtol=1e-6, atol=1e-8, err_msg=name)


@pytest.mark.parametrize(
    "mods, message",
    [
        ({"coupling": "clamp"}, "modifications.coupling"),
        ({"rho_min": 2.0}, "modifications.rho_min"),
        ({"gain_min": 2.0, "gain_max": 1.0}, "modifications.gain_max"),
        ({"repulsion_range": 0.3}, "modifications.repulsion_range"),
        ({"region_margin": 1.0}, "modifications.region_margin"),
        ({"estimator_kappa": -1.0}, "modifications.estimator_kappa"),
        ({"kappa": 1.0}, "modifications.kappa: unknown key"),
    ],
)
def test_bad_modifications(mods, message):
    with pytest.raises(ValueError, match=message):
        rr.Scenario.from_dict({"modifications": mods})
