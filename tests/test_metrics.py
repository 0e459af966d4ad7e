"""The Fig. 1 claims and the metrics behind them, on hand-made final states and numbers."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import regionreach_jax as rr
from regionreach_jax import integrate, metrics, regions
from regionreach_jax.simulation import VELOCITY_TOLERANCE

r, R = 0.1, 0.5  # the paper's collision radii
PASSING = {
    "min_distance": 0.3,
    "fraction_inside_final": 1.0,
    "final_min_distance": 0.6,
    "final_max_velocity_error": 0.05,
}


def held(**changes) -> list[bool]:
    return [claim.held for claim in rr.fig1_claims(rr.preset("paper"), PASSING | changes)]


@pytest.mark.parametrize(
    "changes, expected",
    [
        ({}, [True, True, True, True]),
        # Claim 1 is strict: reaching r is the barrier, not a near miss.
        ({"min_distance": r}, [False, True, True, True]),
        ({"min_distance": np.nextafter(r, 1.0)}, [True, True, True, True]),
        # Claim 2 needs every robot: one of eight outside fails it.
        ({"fraction_inside_final": 7 / 8}, [True, False, True, True]),
        ({"fraction_inside_final": np.nextafter(1.0, 0.0)}, [True, False, True, True]),
        # Claim 3 is strict too: a pair at exactly R still feels the repulsion's edge.
        ({"final_min_distance": R}, [True, True, False, True]),
        ({"final_min_distance": np.nextafter(R, 1.0)}, [True, True, True, True]),
        # Claim 4 accepts the tolerance itself.
        ({"final_max_velocity_error": VELOCITY_TOLERANCE}, [True, True, True, True]),
        ({"final_max_velocity_error": np.nextafter(VELOCITY_TOLERANCE, 1.0)}, [True, True, True, False]),
    ],
)
def test_each_claim_flips_exactly_at_its_threshold(changes, expected):
    assert held(**changes) == expected


def test_the_claims_take_a_custom_velocity_tolerance():
    claims = rr.fig1_claims(rr.preset("paper"), PASSING, velocity_tolerance=0.01)
    assert claims[3].threshold == 0.01 and not claims[3].held


RING = 0.8  # robots on a ring of radius 0.8 about the region's centre: 0.61 apart


def hand_made_metrics(scenario: rr.Scenario, radius=RING, outlier=None, speed_offset=0.05, min_gap=0.3):
    """Metrics of a hand-made final state at ``t_final``: the eight robots on a ring about the
    true region's centre, moving with the region (robot 0 ``speed_offset`` faster); robot 7 at
    ``outlier`` (a radius) if given; the run's smallest distance ``min_gap``."""
    cfg, params = scenario.config(), scenario.params(jnp.float64)
    carry = integrate.init_carry(cfg, params)
    t_end = jnp.asarray(scenario.data["t_final"], jnp.float64)
    centre, velocity, _ = regions.reference_state(cfg.reference, params.reference, t_end)
    angles = 2 * np.pi * np.arange(8) / 8
    radii = np.full(8, radius) if outlier is None else np.r_[np.full(7, radius), outlier]
    x = np.asarray(centre) + radii[:, None] * np.stack([np.cos(angles), np.sin(angles)], 1)
    v = np.tile(np.asarray(velocity), (8, 1))
    v[0, 0] += speed_offset
    state = dataclasses.replace(carry.state, x=jnp.asarray(x), v=jnp.asarray(v))
    clock = dataclasses.replace(carry.clock, t=t_end, next_save=jnp.asarray(integrate.num_blocks(cfg) + 1))
    monitors = dataclasses.replace(carry.monitors, min_dist2=jnp.asarray(min_gap**2))
    carry = dataclasses.replace(carry, state=state, clock=clock, monitors=monitors)
    return metrics.to_python(metrics.summarize(cfg, params, carry), dt=metrics.fixed_dt(cfg))


@pytest.fixture(scope="module")
def stabilized():
    """paper-stabilized: the controller aims at radius 0.65 (region_margin 0.35) and repels
    within R_c = 0.7 (repulsion_range); the claims are about radius 1 and R = 0.5."""
    scenario = rr.preset("paper-stabilized").replace(t_final=2.5)
    mods = scenario.data["modifications"]
    assert mods["region_margin"] == 0.35 and mods["repulsion_range"] == 0.7
    return scenario


def test_metrics_use_the_true_region_r_and_R_not_the_controllers_margins(stabilized):
    """A ring of radius 0.8 is outside the aimed-at circle (0.65) but inside the true one (1),
    and its 0.61 spacing is inside R_c = 0.7 but beyond R = 0.5: every claim holds, and the
    numbers equal those with both modifications off."""
    m = hand_made_metrics(stabilized)
    spacing = 2 * RING * np.sin(np.pi / 8)
    assert m["completed"] and m["status"] == "completed"
    assert m["fraction_inside_final"] == 1.0
    assert m["final_max_violation"] == pytest.approx(RING**2 - 1.0, rel=1e-12)  # f = |p|^2 - 1
    assert m["final_min_distance"] == pytest.approx(spacing, rel=1e-12)
    assert m["final_max_velocity_error"] == pytest.approx(0.05, rel=1e-12)
    assert m["min_distance"] == pytest.approx(0.3)
    assert all(claim.held for claim in rr.fig1_claims(stabilized, m))
    plain = stabilized.replace(**{"modifications.region_margin": 0.0, "modifications.repulsion_range": 0.0})
    assert hand_made_metrics(plain) == m


@pytest.mark.parametrize(
    "kwargs, failing",
    [
        ({"outlier": 1.0 + 1e-6}, [1]),  # robot 7 just outside the true circle
        ({"outlier": 1.0 - 1e-6}, []),  # ... and just inside it
        ({"radius": 0.5 / (2 * np.sin(np.pi / 8)) - 1e-6}, [2]),  # neighbours just closer than R
        ({"speed_offset": 0.1 + 1e-6}, [3]),
        ({"min_gap": r}, [0]),
    ],
)
def test_hand_made_final_states_fail_exactly_the_claim_they_break(stabilized, kwargs, failing):
    m = hand_made_metrics(stabilized, **kwargs)
    claims = rr.fig1_claims(stabilized, m)
    assert [i for i, claim in enumerate(claims) if not claim.held] == failing, claims
