"""Adaptive steps span save times: the pairs' continuous extensions, and saves taken from them."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import regionreach_jax as rr
from regionreach_jax import integrate, solvers

PAIRS = [solvers.TSIT5, solvers.DOPRI5]


def _pendulum(t, y, args):
    return {"q": y["p"], "p": -jnp.sin(y["q"]) + 0.1 * jnp.cos(t)}, None


def _exact(t_end):
    from scipy.integrate import solve_ivp

    solution = solve_ivp(
        lambda t, y: [y[1], -np.sin(y[0]) + 0.1 * np.cos(t)],
        (0, t_end),
        [1.0, 0.0],
        "DOP853",
        rtol=1e-13,
        atol=1e-14,
    )
    return solution.y[:, -1]


@pytest.mark.parametrize("tableau", PAIRS, ids=lambda t: t.name)
def test_the_extension_is_consistent_with_its_step(tableau):
    """``b_i(1) = b_i``, ``Σ b_i(θ) = θ``, and the ends: ``y(0) = y``, ``y(1) = y_new``, ``y'(0) = k1``."""
    dense = np.asarray(tableau.dense)
    np.testing.assert_allclose(dense.sum(axis=1), np.asarray(tableau.b + (0.0,)), atol=1e-13)
    np.testing.assert_allclose(dense.sum(axis=0), [1.0, 0.0, 0.0, 0.0], atol=1e-13)
    np.testing.assert_allclose(dense[:, 0], np.eye(len(dense))[0], atol=1e-13)  # y'(0) = k1
    step = solvers.embedded_step(tableau, _pendulum)
    y0 = {"q": jnp.array(1.0), "p": jnp.array(0.0)}
    h = jnp.asarray(0.3)
    y_new, _, _, _, stages = step(0.0, y0, h, None, _pendulum(0.0, y0, None)[0])
    at = lambda theta: solvers.interpolate(tableau, y0, h, stages, jnp.asarray(theta))  # noqa: E731
    for key in y0:
        assert float(at(0.0)[key]) == float(y0[key])
        assert float(at(1.0)[key]) == pytest.approx(float(y_new[key]), abs=1e-14)


@pytest.mark.parametrize("tableau", PAIRS, ids=lambda t: t.name)
def test_the_extension_is_fourth_order(tableau):
    """Inside one step from the exact start, the interpolant's error shrinks like h^5 (a
    4th-order continuous extension: local error O(h^5))."""
    step = solvers.embedded_step(tableau, _pendulum)
    y0 = {"q": jnp.array(1.0), "p": jnp.array(0.0)}
    theta = 0.37

    def error(h):
        _, _, _, _, stages = step(0.0, y0, jnp.asarray(h), None, _pendulum(0.0, y0, None)[0])
        y = solvers.interpolate(tableau, y0, jnp.asarray(h), stages, jnp.asarray(theta))
        exact = _exact(theta * h)
        return np.hypot(float(y["q"]) - exact[0], float(y["p"]) - exact[1])

    errors = np.array([error(h) for h in (0.4, 0.2, 0.1)])
    orders = np.log2(errors[:-1] / errors[1:])
    assert np.all(orders > 4.5), orders


@pytest.fixture(scope="module")
def stabilized_tsit5():
    """paper-stabilized over 1 s with Tsit5 at rtol 1e-8, saving every millisecond."""
    scenario = rr.preset("paper-stabilized").replace(
        t_final=1.0, save_every=1, **{"options.integrator": "tsit5", "options.rtol": 1e-8}
    )
    return scenario, rr.simulate(scenario)


def test_steps_span_save_times(stabilized_tsit5):
    """1,000 save times, fewer steps (a step clamped to each save would take at least 1,000)."""
    scenario, result = stabilized_tsit5
    m = result.metrics
    assert m["status"] == "completed" and len(result.trajectory["t"]) == 1001
    assert m["steps"] < 700, m["steps"]
    np.testing.assert_array_equal(result.trajectory["t"], np.arange(1001) * 1e-3)


def test_saved_rows_follow_the_solution(stabilized_tsit5):
    """The saves inside steps agree with an RK4 run at dt = 1e-4 (error ~1e-10) to the pair's
    tolerance, at every save time."""
    scenario, result = stabilized_tsit5
    reference = rr.simulate(scenario.replace(dt=1e-4, save_every=10, **{"options.integrator": "rk4"}))
    for name in ("x", "v", "z", "w", "alpha", "beta", "theta_hat"):
        np.testing.assert_allclose(
            result.trajectory[name], reference.trajectory[name], rtol=1e-6, atol=1e-6, err_msg=name
        )


def test_saved_rows_are_the_interpolant_of_their_step():
    """A save inside a step is the continuous extension of that step, evaluated at the save
    time: rerunning to the step's start and interpolating gives the saved row."""
    scenario = rr.preset("paper-stabilized").replace(
        t_final=0.2, save_every=1, **{"options.integrator": "tsit5", "options.rtol": 1e-6}
    )
    cfg, params = scenario.config(), scenario.params()
    attempt = jax.jit(integrate.make_attempt(cfg, dense_output=True))
    carry = integrate.init_carry(cfg, params)
    rows = rr.simulate(scenario).trajectory
    checked = 0
    while not bool(integrate.finished(cfg, carry)) and checked < 5:
        before = int(carry.clock.next_save)
        carry, (t0, h, y0, stages) = attempt(params, carry)
        for j in range(before, int(carry.clock.next_save)):
            t_j = j * 1e-3
            state = solvers.interpolate(solvers.TSIT5, y0, h, stages, (t_j - t0) / h)
            np.testing.assert_allclose(rows["x"][j], state.x, rtol=1e-12, atol=1e-13)
            checked += int(int(carry.clock.next_save) - before > 1)
    assert checked >= 5  # steps that passed two or more saves


def test_time_all_inside_is_found_between_steps():
    """``time_all_inside`` (the first save time from which every robot stays inside) is the
    same on the save grid whether the steps land on the saves (RK4) or pass them (Tsit5)."""
    base = rr.preset("paper-stabilized").replace(t_final=12.0)
    rk4 = rr.simulate(base.replace(dt=5e-4, save_every=20)).metrics
    tsit5 = rr.simulate(base.replace(**{"options.integrator": "tsit5", "options.rtol": 1e-8})).metrics
    assert rk4["time_all_inside"] is not None
    assert tsit5["time_all_inside"] == pytest.approx(rk4["time_all_inside"], abs=1e-9)
