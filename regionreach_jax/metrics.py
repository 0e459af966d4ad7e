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
``stalled``                adaptive integrators: the step fell below ``dt_min`` (a finite-time
                           escape, or stiffness the explicit pair cannot pass), or, with
                           ``options.escape_windows``, the steps' progress shrank toward a
                           finite time
``event_time``             time of the first event (NaN / ``null``: none); a barrier crossing is
                           located inside its step
``event_step_size``        the step size at the event (for ``stalled``: the one below ``dt_min``,
                           or the next step when ``options.escape_windows`` stopped the run)
``escape_time``            ``stalled`` only: the time the run approaches (the steps' advances
                           continued geometrically when ``escape_windows`` stopped it; the time
                           reached at a ``dt_min`` stall); NaN / ``null`` otherwise
``completed``              the run reached ``t_final`` with no event
``final_time``             time of the final (last good) state
``steps``                  accepted steps;  ``rejected_steps``: attempts the error test rejected
``forced_steps``           adaptive with ``options.force_dt_min``: steps accepted at ``dt_min``
                           above the tolerance (a jump in the vector field); 0 otherwise
``final_step_size``        the step size the run would take next (``dt`` for RK4)
``status``                 ``completed``, ``barrier_crossed``, ``diverged``, ``stalled``,
                           ``max_steps`` (the adaptive step budget ran out before ``t_final``),
                           ``incomplete`` (stopped short of ``t_final`` with no event)
=========================  ====================================================================

:func:`summarize` works on arrays (under ``jit``/``vmap``), so it returns ``status_code``, an
int array whose names are ``integrate.STATUS_NAMES`` (also ``rr.STATUS_NAMES``);
:func:`status_names` maps an array of codes to names, and :func:`to_python` (``Result.metrics``,
``metrics.json``, ``results.csv``) gives the name as ``status``.

"Final" means the last good state: after an event the state is frozen there.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import integrate, regions
from .controller import STATE_FIELDS, Config, Params
from .integrate import BARRIER_CROSSED, DIVERGED, INCOMPLETE, RUNNING, STALLED, STATUS_NAMES, Carry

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
    "event_step_size",
    "final_step_size",
    "escape_time",
)
BOOL_KEYS = ("barrier_crossed", "diverged", "stalled", "completed")
INT_KEYS = ("steps", "rejected_steps", "forced_steps")


def summarize(cfg: Config, params: Params, carry: Carry) -> dict:
    """Metrics of a finished rollout: ``[*B]`` arrays (plus the event masks, ``[N or F, *B]``)."""
    state, mon, clock = carry.state, carry.monitors, carry.clock
    dtype = state.x.dtype
    t_end = clock.t
    x0, xd0, _ = regions.reference_state(cfg.reference, params.reference, t_end)
    f = regions.constraint_values(cfg.shapes, params.region, state.x, x0)  # [K, N, *B]
    final_d2, _ = integrate.closest(cfg, params, state.x, carry.neighbors)
    velocity_error = jnp.sqrt(jnp.sum((state.v - xd0) ** 2, axis=1))  # [N, *B]
    completed = (mon.status == RUNNING) & (clock.next_save > integrate.num_blocks(cfg))
    nan = jnp.array(jnp.nan, dtype)
    stalled = mon.status == STALLED
    approached = mon.event_time if clock.escape is None else clock.escape.projected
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
        "stalled": stalled,
        "event_time": mon.event_time,
        "escape_time": jnp.where(stalled, approached, nan),
        "event_step_size": mon.event_step_size,
        "final_step_size": clock.h,
        "completed": completed,
        "final_time": t_end,
        "steps": mon.steps_done,
        "rejected_steps": clock.rejected,
        "forced_steps": jnp.zeros_like(clock.rejected) if clock.forced is None else clock.forced,
        "status_code": jnp.where((mon.status == RUNNING) & ~completed, INCOMPLETE, mon.status),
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


def fixed_dt(cfg: Config) -> float | None:
    """The step of a fixed-step run (``None`` for adaptive ones): what :func:`to_python` needs."""
    return None if cfg.adaptive else cfg.dt


def to_python(metrics: dict, dt: float | None = None) -> dict:
    """Host-side JSON-ready metrics of ONE run: floats (``None`` for NaN), bools, lists.

    With ``dt`` (fixed-step runs, :func:`fixed_dt`), times on the step grid are recomputed in
    double precision from the step counts (a float32 run would otherwise report 0.9600000381
    for step 960); a barrier crossing, located inside its step, keeps its own time.
    """
    out = {}
    for key in FLOAT_KEYS:
        value = float(np.asarray(metrics[key]))
        out[key] = None if np.isnan(value) else value
    for key in INT_KEYS:
        out[key] = int(np.asarray(metrics[key]))
    status = int(np.asarray(metrics["status_code"]))
    if dt is not None:
        event_step = int(np.asarray(metrics["event_step"]))
        if event_step >= 0 and status != BARRIER_CROSSED:
            out["event_time"] = event_step * dt
        out["final_time"] = int(np.asarray(metrics["steps_done"])) * dt
    for key in BOOL_KEYS:
        out[key] = bool(np.asarray(metrics[key]))
    out["status"] = STATUS_NAMES[status]
    has_event = status not in (RUNNING, INCOMPLETE)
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


def status_names(status_code) -> np.ndarray:
    """Names of an array of :func:`summarize` ``status_code`` values (any shape)."""
    codes = np.asarray(status_code)
    return (
        np.vectorize(STATUS_NAMES.__getitem__, otypes=[object])(codes) if codes.size else codes.astype(object)
    )


def _json_float(value):
    """JSON has no inf/NaN: keep finite floats, spell the rest as strings."""
    value = float(value)
    return value if np.isfinite(value) else str(value)
