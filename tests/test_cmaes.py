"""The tuner's CMA-ES (``regionreach_jax.cmaes``): it learns a badly scaled, rotated problem,
it is translation-invariant, deterministic for a seed, resumes from its arrays bit for bit,
and refuses bad settings."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from regionreach_jax import cmaes

DIM = 8
ROTATION, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((DIM, DIM)))
SCALES = 10.0 ** (6 * np.arange(DIM) / (DIM - 1))  # condition number 1e6


def ellipsoid(x):
    return np.sum(SCALES * (x @ ROTATION.T) ** 2, axis=-1)


def run(loss, state, generations, target=-np.inf):
    for _ in range(generations):
        points = cmaes.ask(state)
        values = loss(points)
        state = cmaes.tell(state, points, values)
        if values.min() < target:
            break
    return state, values.min()


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("active, within", [(False, 450), (True, 320)])
def test_it_learns_a_rotated_ill_conditioned_ellipsoid(seed, active, within):
    """Only a learned covariance reaches 1e-8 here within 600 generations: this one takes
    about 350 (pycma without its active update the same), about 260 with it (pycma's
    default about 240); an isotropic search is still above 100 after 600, on the
    condition number of 1e6."""
    state = cmaes.init(np.full(DIM, 3.0), 1.0, sigma=1.0, popsize=12, seed=seed, active=active)
    state, best = run(ellipsoid, state, 600, target=1e-8)
    assert best < 1e-8 and state.generation < within
    # The learned covariance is shaped like the inverse Hessian: its eigenvalues spread by
    # orders of magnitude, the smallest along the stiffest axis.
    eigenvalues, basis = np.linalg.eigh(state.cov)
    assert eigenvalues[-1] / eigenvalues[0] > 1e4
    assert abs(basis[:, 0] @ ROTATION[-1]) > 0.9


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=3, max_size=3), st.integers(0, 2**16))
def test_translating_the_problem_translates_the_search(shift, seed):
    shift = np.asarray(shift)
    start = np.array([1.0, -2.0, 0.5])
    here = cmaes.init(start, [1.0, 2.0, 0.5], sigma=0.3, popsize=6, seed=seed)
    there = cmaes.init(start + shift, [1.0, 2.0, 0.5], sigma=0.3, popsize=6, seed=seed)
    for _ in range(5):
        points, moved = cmaes.ask(here), cmaes.ask(there)
        np.testing.assert_allclose(moved - shift, points, atol=1e-9 * (1 + np.abs(shift).max()))
        losses = np.sum(points**2, axis=-1)
        here, there = cmaes.tell(here, points, losses), cmaes.tell(there, moved, losses)
    assert here.sigma == pytest.approx(there.sigma, rel=1e-9)
    np.testing.assert_allclose(there.mean - shift, here.mean, atol=1e-8 * (1 + np.abs(shift).max()))


def test_a_search_is_deterministic_and_resumes_from_its_arrays(tmp_path):
    state = cmaes.init(np.zeros(4), [1.0, 2.0, 3.0, 4.0], popsize=8, seed=5, active=True)
    whole, _ = run(lambda x: np.sum((x - 1) ** 2, axis=-1), state, 10)
    half, _ = run(lambda x: np.sum((x - 1) ** 2, axis=-1), state, 4)
    np.savez(tmp_path / "state.npz", **half.to_arrays())
    with np.load(tmp_path / "state.npz") as data:
        restored = cmaes.State.from_arrays(data)
    resumed, _ = run(lambda x: np.sum((x - 1) ** 2, axis=-1), restored, 6)
    for name, value in whole.to_arrays().items():
        np.testing.assert_array_equal(resumed.to_arrays()[name], value, err_msg=name)
    assert not np.array_equal(cmaes.ask(state), cmaes.ask(cmaes.init(np.zeros(4), 1.0, popsize=8, seed=6)))


@pytest.mark.parametrize("active", [False, True])
def test_non_finite_losses_rank_last(active):
    state = cmaes.init(np.zeros(3), 1.0, popsize=6, seed=0, active=active)
    points = cmaes.ask(state)
    losses = np.sum(points**2, axis=-1)
    worst = int(np.argmax(losses))
    as_inf, as_nan = losses.copy(), losses.copy()
    as_inf[worst], as_nan[worst] = np.inf, np.nan
    expected = cmaes.tell(state, points, losses).to_arrays()
    for stopped in (as_inf, as_nan):
        for name, value in cmaes.tell(state, points, stopped).to_arrays().items():
            np.testing.assert_array_equal(value, expected[name], err_msg=name)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mean": np.zeros((2, 2)), "stds": 1.0}, r"expected a 1-D start"),
        ({"mean": np.zeros(3), "stds": [1.0, 0.0, 1.0]}, r"initial spreads must be positive"),
        ({"mean": np.zeros(3), "stds": 1.0, "popsize": 3}, r"popsize 3 is below 4"),
    ],
)
def test_bad_settings_get_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        cmaes.init(**kwargs)
