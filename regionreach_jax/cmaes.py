"""CMA-ES on NumPy arrays: the tuner's search (``population.search = "cma-es"``).

The (μ/μ_w, λ) evolution strategy with cumulative step-size adaptation and rank-one plus
rank-μ covariance updates, optionally active (the worse half of a generation, with
negative weights, shrinks the covariance along its directions), with the default constants
of Hansen's tutorial ("The CMA Evolution Strategy: A Tutorial", 2016, Table 1), which are
also pycma's. :func:`ask` samples a generation and
:func:`tell` updates the state from its losses; both are pure functions of a small
:class:`State` of arrays, so a search checkpoints as arrays and resumes bit for bit.

Why not pycma: it draws from NumPy's global random state, which a checkpoint cannot hold
without touching every other user of it; here generation ``g`` draws from
``default_rng([seed, g])``. ``benchmarks/tune_vs_random.py`` runs pycma beside this one as
the independent reference.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class State:
    """One search: ``mean [n]``, ``sigma``, covariance ``cov [n, n]``, evolution paths
    ``path_sigma`` and ``path_cov [n]``, ``generation`` (generations told so far),
    ``popsize`` (λ), ``seed`` and ``active`` (whether the worse half shrinks the covariance)."""

    mean: np.ndarray
    sigma: float
    cov: np.ndarray
    path_sigma: np.ndarray
    path_cov: np.ndarray
    generation: int
    popsize: int
    seed: int
    active: bool = False

    def to_arrays(self) -> dict:
        return {f.name: np.asarray(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_arrays(cls, arrays) -> State:
        scalars = {"sigma": float, "generation": int, "popsize": int, "seed": int, "active": bool}
        return cls(
            **{
                f.name: scalars[f.name](arrays[f.name]) if f.name in scalars else np.array(arrays[f.name])
                for f in dataclasses.fields(cls)
            }
        )


def init(
    mean, stds, *, sigma: float = 0.25, popsize: int | None = None, seed: int = 0, active: bool = False
) -> State:
    """A search from ``mean`` whose first generation spreads each coordinate by
    ``sigma * stds`` (pycma's ``CMA_stds``); ``popsize`` defaults to ``4 + 3 ln n``.

    ``active``: the active rank-μ update (pycma's default). It learns an ill-conditioned
    covariance faster, but over the 8-16 generations a tuning search runs here it measured
    no better (``docs/tuning.md``), so the tuner leaves it off."""
    mean = np.asarray(mean, float)
    stds = np.broadcast_to(np.asarray(stds, float), mean.shape)
    n = mean.size
    if mean.ndim != 1 or n < 1:
        raise ValueError(f"cma-es: expected a 1-D start with at least one coordinate, got shape {mean.shape}")
    if not np.all(np.isfinite(stds) & (stds > 0)) or not sigma > 0:
        raise ValueError(f"cma-es: the initial spreads must be positive and finite, got {sigma} x {stds}")
    popsize = popsize or 4 + int(3 * np.log(n))
    if popsize < 4:
        raise ValueError(f"cma-es: popsize {popsize} is below 4 (two parents at least)")
    zeros = np.zeros(n)
    return State(mean, float(sigma), np.diag(stds**2), zeros, zeros, 0, int(popsize), int(seed), bool(active))


def _constants(n: int, popsize: int):
    """Recombination weights ``[λ]`` (positive for the better half, negative for the rest:
    the active update) and the learning rates, as in the tutorial's Table 1."""
    raw = np.log((popsize + 1) / 2) - np.log(np.arange(1, popsize + 1))
    positive, negative = raw[raw >= 0], raw[raw < 0]
    mu_eff = positive.sum() ** 2 / np.sum(positive**2)
    mu_eff_negative = negative.sum() ** 2 / np.sum(negative**2)
    c_sigma = (mu_eff + 2) / (n + mu_eff + 5)
    d_sigma = 1 + 2 * max(0.0, np.sqrt((mu_eff - 1) / (n + 1)) - 1) + c_sigma
    c_cov = (4 + mu_eff / n) / (n + 4 + 2 * mu_eff / n)
    c_one = 2 / ((n + 1.3) ** 2 + mu_eff)
    c_mu = min(1 - c_one, 2 * (mu_eff - 2 + 1 / mu_eff) / ((n + 2) ** 2 + mu_eff))
    negative_scale = min(
        1 + c_one / c_mu, 1 + 2 * mu_eff_negative / (mu_eff + 2), (1 - c_one - c_mu) / (n * c_mu)
    )
    weights = np.where(raw >= 0, raw / positive.sum(), negative_scale * raw / np.abs(negative).sum())
    chi_n = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))  # E|N(0, I)|
    return weights, mu_eff, c_sigma, d_sigma, c_cov, c_one, c_mu, chi_n


def _factor(cov):
    """``B, D`` with ``cov = B diag(D²) Bᵀ``."""
    eigenvalues, basis = np.linalg.eigh(cov)
    return basis, np.sqrt(np.maximum(eigenvalues, 1e-300))


def ask(state: State) -> np.ndarray:
    """The next generation's ``popsize`` points ``[λ, n]``: ``mean + sigma B D z``."""
    basis, scales = _factor(state.cov)
    z = np.random.default_rng([state.seed, state.generation]).standard_normal(
        (state.popsize, state.mean.size)
    )
    return state.mean + state.sigma * (z * scales) @ basis.T


def tell(state: State, points, losses) -> State:
    """The state after a generation's ``points [λ, n]`` scored ``losses [λ]`` (lower is
    better; NaN or inf rank last)."""
    points, losses = np.asarray(points, float), np.asarray(losses, float)
    n = state.mean.size
    weights, mu_eff, c_sigma, d_sigma, c_cov, c_one, c_mu, chi_n = _constants(n, state.popsize)
    if not state.active:
        weights = np.maximum(weights, 0.0)
    order = np.argsort(np.where(np.isfinite(losses), losses, np.inf), kind="stable")
    steps = (points[order] - state.mean) / state.sigma  # y_i:λ, best first
    step = np.maximum(weights, 0.0) @ steps  # y_w: the better half moves the mean
    basis, scales = _factor(state.cov)

    def whiten(y):  # C^(-1/2) y
        return ((y @ basis) / scales) @ basis.T

    whitened = whiten(step)
    path_sigma = (1 - c_sigma) * state.path_sigma + np.sqrt(c_sigma * (2 - c_sigma) * mu_eff) * whitened
    generation = state.generation + 1
    norm = np.linalg.norm(path_sigma) / np.sqrt(1 - (1 - c_sigma) ** (2 * generation))
    stalled_path = float(norm < (1.4 + 2 / (n + 1)) * chi_n)  # h_σ: no rank-one update while σ grows fast
    path_cov = (1 - c_cov) * state.path_cov + stalled_path * np.sqrt(c_cov * (2 - c_cov) * mu_eff) * step
    # The worse half's negative weights are rescaled by n / |C^(-1/2) y|², which bounds how
    # much they can shrink C (it stays positive definite).
    lengths = np.maximum(np.sum(whiten(steps) ** 2, axis=-1), 1e-300)  # a point at the mean adds 0
    scaled = np.where(weights >= 0, weights, weights * n / lengths)
    rank_mu = (steps * scaled[:, None]).T @ steps
    cov = (
        (1 - c_one - c_mu * weights.sum() + (1 - stalled_path) * c_one * c_cov * (2 - c_cov)) * state.cov
        + c_one * np.outer(path_cov, path_cov)
        + c_mu * rank_mu
    )
    sigma = state.sigma * np.exp((c_sigma / d_sigma) * (np.linalg.norm(path_sigma) / chi_n - 1))
    return dataclasses.replace(
        state,
        mean=state.mean + state.sigma * step,
        sigma=float(sigma),
        cov=(cov + cov.T) / 2,
        path_sigma=path_sigma,
        path_cov=path_cov,
        generation=generation,
    )


__all__ = ["State", "init", "ask", "tell"]
