"""The ``swarm`` and ``swarm3d`` presets: N robots on a jittered lattice, a moving region that fits them, a
bounded-degree k-nearest-neighbour graph and a pinned subset (``preset("swarm",
num_robots=N, seed=S)``; CLI ``--preset swarm --num-robots N --seed S``).

The controller is the ``paper-stabilized`` one (the literal model escapes), the robots the
paper's two-link model. Sizes:

* positions: a square lattice of pitch ``spacing`` (default ``1.2 R_c``; robots that start
  deep inside each other's repulsion range get kicks that the adaptive law, Γ = 10, turns
  into a divergence), each site jittered
  uniformly by up to ``jitter * spacing`` per axis, so every pair starts at least
  ``(1 - 2 jitter) spacing > r`` apart;
* region: a circle of radius ``sqrt(N / π) · 1.1 R_c · 1.3`` (room for N robots more than
  R_c apart, with slack), its centre moving as ``(t, sin t)`` from a quarter radius right of the
  swarm's centre, so part of the swarm starts outside;
* attraction: ``l_1 = 0.5 / ρ^3`` (the circle's ``f = |Δ|^2 - ρ^2`` is not normalised);
* estimates: every robot starts with the region's true ``x_0(0)`` and ``ẋ_0(0)``;
* graph: each robot joined to its ``k`` nearest (symmetrised; degree at least ``k``, at most
  a few times ``k``); a ``pinned_fraction`` of the robots (at least one), drawn with the seed,
  see the region.

``swarm3d`` (``preset("swarm3d", num_robots=512)``) is the same recipe in 3-D with the
``damped_point_mass`` robots (the translational dynamics of a quadrotor: mass, drag, gravity
along the last axis; ``θ = (m, d)``, true ``(1, 0.5)``, estimates from 0): a cubic lattice, a
ball of radius ``(3N / 4π)^{1/3} · 1.1 R_c · 1.3`` whose centre moves along
``(t, sin t, 0.5 cos t)`` from a quarter radius right of the swarm's centre.
"""

from __future__ import annotations

import math

import numpy as np

from . import graph as graph_lib

STABILIZING = {
    "estimator_kappa": 300.0,
    "coupling": "none",
    "gain_law": "frozen",
    "region_margin": 0.35,
    "repulsion_range": 0.7,
}
"""``paper-stabilized``'s modifications, which both swarm presets use (the literal model escapes)."""


def _check(num_robots, jitter, spacing, r):
    if not isinstance(num_robots, int) or num_robots < 2:
        raise ValueError(f"num_robots: the swarm preset needs an integer >= 2, got {num_robots!r}")
    if not 0 <= jitter < 0.5:
        raise ValueError(f"jitter: must be in [0, 0.5) of the spacing, got {jitter}")
    if (1 - 2 * jitter) * spacing <= r:
        raise ValueError(
            f"spacing: robots could start within r = {r}; use a spacing above {r / (1 - 2 * jitter):.3g}"
        )


def _lattice_swarm(rng, num_robots, dim, spacing, jitter, k, pinned_fraction):
    """Jittered lattice positions ``[N, dim]``, the pinned robots and a ``k`` that connects the knn graph."""
    side = math.ceil(num_robots ** (1.0 / dim) - 1e-9)
    lattice = np.stack(np.unravel_index(np.arange(num_robots), (side,) * dim), axis=1).astype(float) * spacing
    lattice -= lattice.mean(axis=0)
    x0 = lattice + rng.uniform(-jitter, jitter, lattice.shape) * spacing
    pinned_count = max(1, int(round(pinned_fraction * num_robots)))
    pinned = np.sort(rng.choice(num_robots, size=pinned_count, replace=False)).tolist()
    connected = (
        graph_lib.connected_components(num_robots, *graph_lib.knn_edges(x0, k)[:, :2].T.astype(int)).max()
        == 0
    )
    if not connected:  # rare for a lattice; a larger k always connects it
        k = 2 * k
    return x0, pinned, k


def swarm_data(
    num_robots: int = 1024,
    seed: int = 0,
    *,
    spacing: float | None = None,
    jitter: float = 0.15,
    k: int = 6,
    pinned_fraction: float = 0.05,
    t_final: float = 5.0,
) -> dict:
    """Scenario data (the dict ``Scenario.from_dict`` takes) of the swarm preset."""
    r, R, repulsion = 0.1, 0.5, STABILIZING["repulsion_range"]  # R_c = 0.7, as in paper-stabilized
    spacing = float(spacing if spacing is not None else 1.2 * repulsion)
    _check(num_robots, jitter, spacing, r)
    rng = np.random.default_rng(seed)
    x0, pinned, k = _lattice_swarm(rng, num_robots, 2, spacing, jitter, k, pinned_fraction)
    radius = math.sqrt(num_robots / math.pi) * 1.1 * repulsion * 1.3
    return {
        "name": f"swarm-{num_robots}",
        "t_final": t_final,
        "save_every": 100,
        "robots": {"x0": x0.tolist(), "v0": np.zeros_like(x0).tolist()},
        "graph": {"kind": "knn", "k": k, "pinned": pinned},
        # Every robot starts with the region's true initial state as its estimate: with the
        # paper's z(0) = 0 the estimator's kick (κ e at a distance that grows like √N) would
        # dominate the torques of a large swarm.
        "estimator": {"z0": [0.25 * radius, 0.0], "w0": [1.0, 1.0]},
        "region": {"radius": radius, "reference": {"offset": [0.25 * radius, 0.0]}},
        "collision": {"r": r, "R": R},
        "modifications": dict(STABILIZING),
        # f = |Δ|² − ρ² grows like ρ² (paper's unnormalised circle), so l_1 = 0.5 / ρ³ keeps the
        # attraction of a robot 1.5 ρ from the centre near 2 (the paper's: about 4 at t = 0).
        "gains": {"K": [10.0, 10.0], "Gamma": [10.0, 10.0, 10.0, 10.0], "l": [0.5 / radius**3]},
    }


def swarm3d_data(
    num_robots: int = 512,
    seed: int = 0,
    *,
    spacing: float | None = None,
    jitter: float = 0.15,
    k: int = 6,
    pinned_fraction: float = 0.05,
    t_final: float = 5.0,
) -> dict:
    """Scenario data of the ``swarm3d`` preset (3-D damped point masses reaching a moving ball)."""
    r, R, repulsion = 0.1, 0.5, STABILIZING["repulsion_range"]
    spacing = float(spacing if spacing is not None else 1.2 * repulsion)
    _check(num_robots, jitter, spacing, r)
    rng = np.random.default_rng(seed)
    x0, pinned, k = _lattice_swarm(rng, num_robots, 3, spacing, jitter, k, pinned_fraction)
    radius = (3 * num_robots / (4 * math.pi)) ** (1 / 3) * 1.1 * repulsion * 1.3
    offset = [0.25 * radius, 0.0, 0.0]
    reference = {
        "speed": [1.0, 0.0, 0.0],
        "amplitude": [0.0, 1.0, 0.5],
        "omega": [1.0, 1.0, 1.0],
        "phase": [0.0, 0.0, math.pi / 2],
        "offset": offset,
    }
    return {
        "name": f"swarm3d-{num_robots}",
        "t_final": t_final,
        "save_every": 100,
        "robots": {
            "model": "damped_point_mass",
            "dim": 3,
            "x0": x0.tolist(),
            "v0": np.zeros_like(x0).tolist(),
        },
        "graph": {"kind": "knn", "k": k, "pinned": pinned},
        # The region's true initial state (x_0(0), ẋ_0(0)) as every robot's estimate.
        "estimator": {"z0": [offset[0], 0.0, 0.5], "w0": [1.0, 1.0, 0.0]},
        "region": {"shape": "ball", "radius": radius, "reference": reference},
        "collision": {"r": r, "R": R},
        "modifications": dict(STABILIZING),
        "gains": {"K": [10.0] * 3, "Gamma": [10.0, 10.0], "l": [0.5 / radius**3]},
    }
