"""Pure reductions of a rollout's final carry into the metrics of a result (``metrics.json``).

Every metric comes from the carried monitors and the final state, so a sweep member that
keeps no trajectory has the same metrics as a single run. Keys:

=========================  ====================================================================
``min_distance``           smallest pairwise distance over the run (every RK4 step)
``final_min_distance``     smallest pairwise distance at the final state
``final_max_violation``    max over robots and constraints of ``f_k(x_i - x_0 - c_k)`` (<= 0: inside)
``fraction_inside_final``  share of robots with every ``f_k <= 0`` at the final state
``final_max_velocity_error``  max over robots of ``|v_i - ẋ_0|`` at the final state
``time_all_inside``        first saved time from which every robot stays inside until
                           ``t_final`` (NaN / ``null``: never, or the run stopped early)
``min_rho`` ...            ``min_rho``, ``max_alpha``, ``max_beta``, ``max_abs_tau``: run extremes
``barrier_crossed``        a pairwise distance reached ``r`` or less
``diverged``               a state entry became non-finite or exceeded the threshold
``event_time``             time of the first event (NaN / ``null``: none)
``completed``              the run reached ``t_final`` with no event
``final_time``             time of the final (last good) state
=========================  ====================================================================

"Final" means the last good state: after an event the state is frozen there.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import integrate, regions
from .controller import STATE_FIELDS, Config, Params
from .integrate import BARRIER_CROSSED, DIVERGED, RUNNING, STATUS_NAMES, Carry

FLOAT_KEYS = (
    "min_distance",
    "final_min_distance",
    "final_max_violation",
    "fraction_inside_final",
    "final_max_velocity_error",
    "time_all_inside",
    "min_rho",
    "max_alpha",
    "max_beta",
    "max_abs_tau",
    "event_time",
    "final_time",
)
BOOL_KEYS = ("barrier_crossed", "diverged", "completed")


def summarize(cfg: Config, params: Params, carry: Carry) -> dict:
    """Metrics of a finished rollout: ``[*B]`` arrays (plus the event masks, ``[N or F, *B]``)."""
    state, mon = carry.state, carry.monitors
    dtype = state.x.dtype
    t_end = mon.steps_done.astype(dtype) * cfg.dt
    x0, xd0, _ = regions.reference_state(cfg.reference, params.reference, t_end)
    f = regions.constraint_values(cfg.shapes, params.region, state.x, x0)  # [K, N, *B]
    final_d2, _ = integrate.closest(cfg, params, state.x, carry.neighbors)
    velocity_error = jnp.sqrt(jnp.sum((state.v - xd0) ** 2, axis=1))  # [N, *B]
    completed = (mon.status == RUNNING) & (mon.steps_done == cfg.num_steps)
    nan = jnp.array(jnp.nan, dtype)
    return {
        "min_distance": jnp.sqrt(mon.min_dist2),
        "final_min_distance": jnp.sqrt(final_d2),
        "final_max_violation": jnp.max(f, axis=(0, 1)),
        "fraction_inside_final": jnp.mean(jnp.all(f <= 0, axis=0).astype(dtype), axis=0),
        "final_max_velocity_error": jnp.max(velocity_error, axis=0),
        "time_all_inside": jnp.where(completed, mon.inside_since, nan),
        "min_rho": mon.min_rho,
        "max_alpha": mon.max_alpha,
        "max_beta": mon.max_beta,
        "max_abs_tau": mon.max_abs_tau,
        "barrier_crossed": mon.status == BARRIER_CROSSED,
        "diverged": mon.status == DIVERGED,
        "event_time": jnp.where(mon.event_step >= 0, mon.event_step.astype(dtype) * cfg.dt, nan),
        "completed": completed,
        "final_time": t_end,
        "status": mon.status,
        "event_step": mon.event_step,
        "steps_done": mon.steps_done,
        "event_robots": mon.event_robots,
        "event_fields": mon.event_fields,
        "event_values": mon.event_values,
    }


@functools.partial(jax.jit, static_argnames="cfg")
def summarize_jit(params: Params, carry: Carry, *, cfg: Config) -> dict:
    """Jitted :func:`summarize` (one run, or a member-minor ensemble)."""
    return summarize(cfg, params, carry)


def to_python(metrics: dict, dt: float | None = None) -> dict:
    """Host-side JSON-ready metrics of ONE run: floats (``None`` for NaN), bools, lists.

    With ``dt``, event and final times are recomputed in double precision from the step
    counts (a float32 run would otherwise report 0.9600000381 for step 960).
    """
    out = {}
    for key in FLOAT_KEYS:
        value = float(np.asarray(metrics[key]))
        out[key] = None if np.isnan(value) else value
    if dt is not None:
        event_step = int(np.asarray(metrics["event_step"]))
        out["event_time"] = event_step * dt if event_step >= 0 else None
        out["final_time"] = int(np.asarray(metrics["steps_done"])) * dt
    for key in BOOL_KEYS:
        out[key] = bool(np.asarray(metrics[key]))
    status = int(np.asarray(metrics["status"]))
    out["status"] = "completed" if out["completed"] else (STATUS_NAMES[status] if status else "incomplete")
    has_event = status != RUNNING
    out["event_robots"] = np.flatnonzero(np.asarray(metrics["event_robots"])).tolist() if has_event else None
    out["event_fields"] = (
        [name for name, bad in zip(STATE_FIELDS, np.asarray(metrics["event_fields"])) if bad]
        if status == DIVERGED
        else None
    )
    out["event_values"] = (
        {name: _json_float(v) for name, v in zip(STATE_FIELDS, np.asarray(metrics["event_values"]))}
        if has_event
        else None
    )
    return out


def _json_float(value):
    """JSON has no inf/NaN: keep finite floats, spell the rest as strings."""
    value = float(value)
    return value if np.isfinite(value) else str(value)
