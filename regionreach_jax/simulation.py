"""One simulation from a scenario: ``simulate(scenario) -> Result`` (host edge).

The rollout runs as equal jitted segments of blocks (one compile per configuration), so a
long run can show progress and stops as soon as an event freezes the state. Results hold
the metrics, the trajectory up to the last good state, the paper's Fig. 1 claims with their
measured numbers, and the theorem's sufficient condition on ``η``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pathlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import graph as graph_lib
from . import integrate, metrics, regions
from .controller import STATE_FIELDS, Config, Params, State
from .scenario import Scenario, reference_kind

RK4_STOPS = ("diverged", "barrier_crossed")
"""Fixed-step verdicts a recheck reruns adaptively (a stop that the step size may have caused)."""
RK4_STABILITY_LIMIT = 2.8  # RK4's stability region along the negative real axis: dt |λ| ≈ 2.785
VELOCITY_TOLERANCE = 0.1  # |v_i - ẋ_0| at the end counted as "matched" (Fig. 1 claim 4)
_TARGET_SEGMENTS = 50  # progress-bar updates of a long run
# A segment is one call of the compiled loop, and each call costs 1-3 ms over its steps (the
# step's worker threads wake again at each call): a short run takes few, long segments.
_MIN_SEGMENT_STEPS = 5_000
# An adaptive run's steps are not known ahead (tens of dt each on the paper's scenarios, so
# 5,000 steps of dt held a few hundred attempts): its segments hold as many save times as a
# row buffer of _ADAPTIVE_ROW_BYTES holds, and a call ends after _SEGMENT_ATTEMPTS attempts.
_ADAPTIVE_ROW_BYTES = 8 * 2**20
_SEGMENT_ATTEMPTS = 5_000


# Below this many ulps of the state's dtype an adaptive pair's error estimate is mostly
# round-off. Measured on paper-stabilized (tsit5, 30 s) in float32 against float64: 1.9x the
# attempts at rtol 1e-4 (840 ulps), 4x at 3e-5, 8x at 1e-5, 33x at 1e-6, a quarter rejected.
ROUNDOFF_ULPS = 1000


def roundoff_warning(rtol: float, dtype, where: str = "options.rtol") -> str | None:
    """The warning for an adaptive tolerance too close to ``dtype``'s resolution, or None."""
    eps = float(jnp.finfo(dtype).eps)
    if rtol >= ROUNDOFF_ULPS * eps:
        return None
    return (
        f"{where} = {rtol:g} is within {ROUNDOFF_ULPS} ulps of {jnp.dtype(dtype).name} ({eps:.1e}): "
        "the adaptive pair's error estimate is then mostly round-off, so it rejects and shrinks "
        "steps (paper-stabilized in float32 takes 1.9x the attempts of float64 at rtol 1e-4, "
        "33x at 1e-6); run float64 (the CLI's default) or raise the tolerance"
    )


def warn_if_roundoff_bound(cfg: Config, dtype, recheck: dict | None = None) -> None:
    """Warn (:func:`roundoff_warning`, pointing at the caller's caller) when ``cfg`` is
    adaptive and its rtol is too tight for ``dtype``, or the ``recheck`` options' rtol is."""
    tolerances = {"options.rtol": cfg.control.rtol if cfg.adaptive else None}
    tolerances["recheck.rtol"] = recheck["rtol"] if recheck else None
    for where, rtol in tolerances.items():
        message = None if rtol is None else roundoff_warning(rtol, dtype, where)
        if message:
            warnings.warn(message, RuntimeWarning, stacklevel=3)


@dataclasses.dataclass(frozen=True)
class Claim:
    """One of the paper's Fig. 1 claims with its measured number."""

    text: str
    value: float
    threshold: float
    held: bool


@dataclasses.dataclass(frozen=True)
class Result:
    """Outcome of :func:`simulate`.

    Attributes:
      scenario: the scenario as run (defaults filled in).
      config: static configuration.
      metrics: JSON-ready dict (see :mod:`regionreach_jax.metrics`).
      trajectory: dict of NumPy arrays ``t [T]``, ``x, v, z, w [T, N, 2]``,
        ``theta_hat [T, N, P]``, ``alpha, beta, I [T, N]``, up to the last good state.
    """

    scenario: Scenario
    config: Config
    metrics: dict
    trajectory: dict

    @property
    def event(self) -> str | None:
        """A sentence describing the run's event, or ``None`` if it completed cleanly."""
        return describe_event(self.metrics, self.trajectory)

    def claims(self, velocity_tolerance: float = VELOCITY_TOLERANCE) -> list[Claim]:
        return fig1_claims(self.scenario, self.metrics, velocity_tolerance)

    def theorem_condition(self) -> dict:
        return theorem_condition(self.scenario)

    def raise_if_failed(self) -> Result:
        """Raise ``RuntimeError`` describing the event if the run did not complete."""
        if not self.metrics["completed"]:
            raise RuntimeError(self.event or "the run did not reach t_final")
        return self

    def save(self, out_dir) -> pathlib.Path:
        """Write ``metrics.json``, ``trajectory.npz`` and ``scenario.toml`` into ``out_dir``."""
        out = pathlib.Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "metrics.json").write_text(json.dumps(self.metrics, indent=2) + "\n")
        np.savez_compressed(out / "trajectory.npz", **self.trajectory)
        self.scenario.save(out / "scenario.toml")
        return out


RECHECK_DEFAULTS = {
    "integrator": "tsit5",
    "rtol": 1e-8,
    "atol": 1e-10,
    "dt_min": 1e-10,
    "max_steps": 500_000,
    "escape_windows": 2,
    "force_dt_min": True,
}
"""The recheck's adaptive integrator unless a ``[recheck]`` table (or ``simulate(recheck=...)``)
says otherwise.
``escape_windows = 2``: an escaping run is stopped (``stalled``) once two doubling windows
of its steps in a row covered less time each than the one before; without it, an escape whose
steps shrink like ``(t* - t)^p`` with ``p > 1`` crawls toward ``dt_min`` for hundreds of
thousands of attempts (measured on the literal model's η × γ map). ``force_dt_min``: a step at
``dt_min`` goes through, so a jump in the vector field (one robot's torque jumping by about 100)
no longer stalls a healthy run (2 of the first 512 members of ``sweeps/stabilized_random.toml``
stalled without it); an escape still stops, by 8 forced steps in a row or by the watch."""


def recheck_options(value, base: Scenario) -> dict | None:
    """The recheck's integrator options from ``recheck = true | false`` or a table of
    adaptive-integrator options (a sweep file's ``[recheck]``, ``simulate(recheck=...)``);
    ``None`` for ``false``."""
    if value is False:
        return None
    if value is True:
        value = {}
    if not isinstance(value, dict):
        raise ValueError(f"recheck: expected true, false or a table of integrator options, got {value!r}")
    known = set(RECHECK_DEFAULTS) | {"dt_max"}
    unknown = sorted(set(value) - known)
    if unknown:
        raise ValueError(f"recheck.{unknown[0]}: unknown key (known: {sorted(known)})")
    if base.config().adaptive:
        raise ValueError(
            f"recheck: the base already runs the adaptive integrator {base.data['options']['integrator']!r}; "
            "a recheck reruns fixed-step RK4 stops (set options.integrator = 'rk4' or drop recheck)"
        )
    options = dict(RECHECK_DEFAULTS, **value)
    try:
        checked = base.replace(**{f"options.{k}": v for k, v in options.items()})
    except ValueError as err:
        raise ValueError(f"recheck: {err}") from None
    if not checked.config().adaptive:
        raise ValueError(
            f"recheck.integrator: {options['integrator']!r} is not adaptive (use tsit5 or dopri5)"
        )
    return options


def simulate(
    scenario: Scenario, *, dtype=None, progress: bool = False, capacity=None, recheck: bool | dict = False
) -> Result:
    """Run one scenario to ``t_final`` (or to its first event).

    Args:
      scenario: a :class:`~regionreach_jax.scenario.Scenario` (``preset("paper")``,
        ``load_scenario(path)``, ...).
      dtype: float dtype of the state; default JAX's default float (float64 when
        ``jax_enable_x64`` is on, as the CLI sets it).
      progress: show a progress bar.
      capacity: initial neighbour-list capacities (``interactions = "neighbor-list"``; default
        sized from ``x0``). An overflow enlarges them and redoes the segment, so the result does
        not depend on this, only the cost does.
      recheck: ``True`` (or a table of adaptive-integrator options, as a sweep's
        ``[recheck]``): when a fixed-step run stops (diverged, barrier crossed), rerun it with
        the adaptive pair (:data:`RECHECK_DEFAULTS`). If the rerun completes, the stop was the
        step size's: the result is the rerun's. If it stops too, the result stays the
        fixed-step run's. Either way ``metrics`` gains ``rk4_status``, ``rk4_event_time``,
        ``stiffness_hint`` (where the rerun completes: ``dt`` times the Jacobian's spectral
        radius at RK4's last good state; past about 2.8 RK4 is unstable; else ``None``),
        ``rechecked``, ``recheck_status``, ``recheck_event_time`` and ``verdict`` (a sentence
        with both verdicts). The CLI's ``simulate`` rechecks by default (``--no-recheck``).

    Returns:
      A :class:`Result`. Events (barrier crossed, divergence) do not raise: they are in
      ``result.metrics`` and ``result.event``; call ``result.raise_if_failed()`` to raise.
    """
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    cfg = scenario.config(capacity)
    options = recheck_options(recheck, scenario) if recheck is not False and not cfg.adaptive else None
    warn_if_roundoff_bound(cfg, dtype, options)
    result, params, carry = _integrate(scenario, dtype, progress, capacity)
    if options is None or result.metrics["status"] not in RK4_STOPS:
        return result
    rerun_scenario = scenario.replace(**{f"options.{k}": v for k, v in options.items()})
    rerun = _integrate(rerun_scenario, dtype, progress, capacity)[0]
    first, second = result.metrics, rerun.metrics
    said = f"RK4 {_verdict(first)}; {options['integrator']} "
    hint = None
    if second["completed"]:  # the hint explains RK4's false stop (a 1.6-3 s compile)
        hint = float(integrate.stiffness_hint_jit(result.config, params, carry))
        said += "completes: the stop is the step size's, not the controller's"
        if hint > RK4_STABILITY_LIMIT:
            said += (
                f" (at RK4's last good state dt·ρ(J) = {hint:.3g}, past RK4's stability limit of "
                f"about {RK4_STABILITY_LIMIT}: a smaller dt or --integrator tsit5 runs it)"
            )
        else:
            said += f" (dt·ρ(J) = {hint:.3g} at RK4's last good state)"
    else:
        said += f"also stops ({_verdict(second)}): the stop is the controller's, not the step size's"
    added = {
        "rk4_status": first["status"],
        "rk4_event_time": first["event_time"],
        "stiffness_hint": hint,
        "rechecked": True,
        "recheck_status": second["status"],
        "recheck_event_time": second["event_time"],
        "verdict": said,
    }
    kept = rerun if second["completed"] else result
    return dataclasses.replace(kept, metrics=kept.metrics | added)


def _verdict(run_metrics: dict) -> str:
    """``diverged at 0.0100 s`` (the status and its time)."""
    when = run_metrics["event_time"]
    name = run_metrics["status"].replace("_", " ")
    return name if when is None else f"{name} at {when:.4f} s"


def _integrate(scenario: Scenario, dtype, progress: bool, capacity) -> tuple[Result, Params, integrate.Carry]:
    """One integration of ``scenario`` in ``dtype`` (resolved by :func:`simulate`): the result,
    its params and the final carry."""
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ValueError("dtype float64 needs jax.config.update('jax_enable_x64', True) first")
    cfg = scenario.config(capacity)
    params = scenario.params(dtype)
    carry = integrate.start(params, cfg=cfg)
    rows = [jax.tree.map(lambda a: np.asarray(a)[None], integrate.first_row(params, carry, cfg=cfg))]
    blocks = segment_blocks(cfg, row_bytes=sum(a.nbytes for a in rows[0].values()))
    cap = _SEGMENT_ATTEMPTS if cfg.adaptive else None
    bar = _progress_bar(progress, cfg.num_steps * cfg.dt, scenario.name)
    done_time = 0.0
    finished = False
    while not finished:
        start = carry
        carry, seg_rows = integrate.run_segment(params, carry, cfg=cfg, blocks=blocks, attempt_cap=cap)
        while carry.neighbors is not None and bool(carry.neighbors.overflow):
            # A capacity was too small: enlarge it and redo the segment (no pair is dropped).
            cfg = scenario.config(capacity=cfg.capacity.grown())
            start = integrate.rebuild_neighbors(params, start, cfg=cfg)
            carry, seg_rows = integrate.run_segment(params, start, cfg=cfg, blocks=blocks, attempt_cap=cap)
        status, next_save = int(carry.monitors.status), int(carry.clock.next_save)
        seg_rows = jax.tree.map(np.asarray, seg_rows)
        if status == integrate.RUNNING:  # an adaptive segment's rows may run past it: keep the saves
            valid = next_save - int(start.clock.next_save)
            seg_rows = jax.tree.map(lambda r, valid=valid: r[:valid], seg_rows)
        rows.append(seg_rows)
        finished = bool(integrate.finished_from(cfg, status, next_save))
        now = float(carry.clock.t)
        if bar is not None:
            bar.update(now - done_time)
            bar.set_postfix_str(integrate.STATUS_NAMES[status] if status else "running")
        done_time = now
    if bar is not None:
        bar.close()
    trajectory = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    keep = np.concatenate([[True], np.diff(trajectory["t"]) > 0])
    if not keep.all():  # (a copy of every row otherwise: 4 ms of a 0.2 s tsit5 run)
        trajectory = {k: v[keep] for k, v in trajectory.items()}
    summary = metrics.summarize_jit(params, carry, cfg=cfg)
    result_metrics = metrics.to_python(summary, dt=metrics.fixed_dt(cfg))
    return Result(scenario=scenario, config=cfg, metrics=result_metrics, trajectory=trajectory), params, carry


def segment_blocks(cfg: Config, row_bytes: int = 0) -> int:
    """Save times per segment: at most :data:`_TARGET_SEGMENTS` segments, each of at least
    :data:`_MIN_SEGMENT_STEPS` steps of ``dt``; an adaptive run's segment holds more where its
    rows (``row_bytes`` each) fit :data:`_ADAPTIVE_ROW_BYTES` (its calls end after
    :data:`_SEGMENT_ATTEMPTS` attempts instead: a 30 s paper run is one call, not six)."""
    total_blocks = integrate.num_blocks(cfg)
    least = -(-_MIN_SEGMENT_STEPS // cfg.save_every)
    blocks = max(-(-total_blocks // _TARGET_SEGMENTS), least)
    if cfg.adaptive:
        blocks = max(blocks, _ADAPTIVE_ROW_BYTES // max(row_bytes, 1))
    return min(total_blocks, blocks)


def _progress_bar(enabled: bool, total: float, name: str):
    if not enabled:
        return None
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        desc=f"simulate {name}",
        unit="s sim",
        bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} s [{elapsed}<{remaining}{postfix}]",
    )


def describe_event(run_metrics: dict, trajectory: dict | None = None) -> str | None:
    """A sentence naming the event, its time, the robots and (divergence) what ran away."""
    if run_metrics["completed"]:
        return None
    if run_metrics["event_time"] is None:
        return "the run stopped before t_final without an event"
    robots = run_metrics["event_robots"]
    when = f"t = {run_metrics['event_time']:.4f} s"
    if run_metrics["barrier_crossed"]:
        return (
            f"collision barrier crossed at {when}: robots {robots} came within r "
            f"(min distance {run_metrics['min_distance']:.4g})"
        )
    approached = run_metrics.get("escape_time")
    if (
        run_metrics["status"] == "stalled"
        and approached is not None
        and approached > run_metrics["event_time"]
    ):
        return (
            f"stalled at {when}: the adaptive steps are shrinking toward a finite time, "
            f"t ≈ {approached:.4f} s (options.escape_windows doubling windows of steps in a row each "
            f"covered less time than the one before; robots {robots} carry the largest local "
            "error): the solution is escaping in finite time"
        )
    if run_metrics["status"] == "stalled":
        return (
            f"stalled at {when}: the adaptive step fell to {run_metrics['event_step_size']:.3g} s, "
            f"below options.dt_min (robots {robots} carry the largest local error): the solution "
            "is escaping in finite time, or is too stiff for an explicit pair"
        )
    if run_metrics["status"] == "max_steps":
        attempts = run_metrics["steps"] + run_metrics["rejected_steps"]
        return (
            f"stopped at {when} after options.max_steps = {attempts} step attempts, before "
            f"t_final (step size {run_metrics['final_step_size']:.3g} s)"
        )
    values = run_metrics.get("event_values") or {}
    ran_away = ", ".join(f"{k} {_fmt(values[k])}" for k in run_metrics["event_fields"])
    text = (
        f"diverged at {when}: in that step robots {robots} left the finite/threshold range "
        f"(largest |entry|: {ran_away})"
    )
    if trajectory is not None and len(trajectory["t"]):
        last = {k: np.asarray(v[-1]) for k, v in trajectory.items()}
        text += (
            f"; at the last good state (t = {float(last['t']):.4f} s) "
            f"max alpha = {np.max(last['alpha']):.3g}, "
            f"max beta = {np.max(last['beta']):.3g}, max I = {np.max(last['I']):.3g}, "
            f"max |w| = {np.max(np.abs(last['w'])):.3g}, max |v| = {np.max(np.abs(last['v'])):.3g}"
        )
    return text


@functools.partial(jax.jit, static_argnames="kind")
def _reference_along(ref, t, *, kind: str):
    # Jitted: op by op, the nested jvps dispatched ~100 small programs (0.4 s per call).
    return jax.vmap(lambda ti: regions.reference_state(kind, ref, ti)[:2])(t)


def reference_along(scenario: Scenario, t) -> tuple[np.ndarray, np.ndarray]:
    """``x_0(t)`` and ``ẋ_0(t)`` at the times ``t [T]``, ``[T, n]`` each (the package's own formula)."""
    ref = scenario.params(jnp.asarray(t).dtype).reference
    kind = reference_kind(scenario.data["region"]["reference"])
    x0, xd0 = _reference_along(ref, jnp.asarray(t), kind=kind)
    return np.asarray(x0), np.asarray(xd0)


def _fmt(value) -> str:
    return value if isinstance(value, str) else f"{value:.3g}"


def fig1_claims(scenario: Scenario, run_metrics: dict, velocity_tolerance=VELOCITY_TOLERANCE) -> list[Claim]:
    """The paper's four Fig. 1 claims, measured (on the last good state for a stopped run)."""
    r, R = scenario.data["collision"]["r"], scenario.data["collision"]["R"]
    m = run_metrics
    return [
        Claim("min pairwise distance over the run > r", m["min_distance"], r, m["min_distance"] > r),
        Claim(
            "all robots inside the region at the end",
            m["fraction_inside_final"],
            1.0,
            m["fraction_inside_final"] >= 1.0,
        ),
        Claim("final pairwise distances > R", m["final_min_distance"], R, m["final_min_distance"] > R),
        Claim(
            "velocities match the region's (max |v_i - dx_0/dt|)",
            m["final_max_velocity_error"],
            velocity_tolerance,
            m["final_max_velocity_error"] <= velocity_tolerance,
        ),
    ]


def theorem_condition(scenario: Scenario) -> dict:
    """The theorem's sufficient condition ``η >= δ0 / λ_min(L + Λ)`` with both sides.

    ``δ0`` must exceed ``√N sup_t |ẍ_0(t)|`` [C9]; we report that bound (the infimum of
    admissible ``δ0``), so ``required_eta`` is the smallest ``η`` the theorem could accept.
    """
    params = scenario.params(jnp.float32)
    accel = regions.reference_acceleration_bound(
        reference_kind(scenario.data["region"]["reference"]), jax.tree.map(np.asarray, params.reference)
    )
    lam = graph_lib.lambda_min(params.graph)
    delta0 = math.sqrt(scenario.num_robots) * accel
    eta = scenario.data["gains"]["eta"]
    required = delta0 / lam
    return {
        "eta": eta,
        "delta0": delta0,
        "lambda_min": lam,
        "required_eta": required,
        "holds": eta >= required,
    }


def summary_lines(result: Result) -> list[str]:
    """The CLI's printed summary."""
    m = result.metrics
    cfg = result.config
    if cfg.adaptive:
        stepping = (
            f"{cfg.integrator} (rtol = {cfg.control.rtol:g}, atol = {cfg.control.atol:g}): "
            f"{m['steps']} steps, {m['rejected_steps']} rejected"
        )
        if m["forced_steps"]:
            dt_min = cfg.control.dt_min
            stepping += f", {m['forced_steps']} forced at dt_min = {dt_min:g} (a jump in the vector field)"
    else:
        stepping = f"RK4, dt = {cfg.dt:g}"
    lines = [
        f"scenario {result.scenario.name!r}: N = {cfg.num_robots}, "
        f"t_final = {cfg.num_steps * cfg.dt:g} s, {stepping}"
    ]
    if m["completed"]:
        lines.append(f"completed t = {m['final_time']:.4g} s without events")
    else:
        lines.append("EVENT: " + (result.event or "stopped"))
    if m.get("rechecked"):
        lines.append("recheck: " + m["verdict"])
    until = "" if m["completed"] else f" (measured on the last good state, t = {m['final_time']:.4f} s)"
    lines.append("Fig. 1 claims" + until + ":")
    for c in result.claims():
        lines.append(
            f"  [{'held' if c.held else 'NOT held'}] {c.text}: {c.value:.4g} (threshold {c.threshold:g})"
        )
    th = result.theorem_condition()
    lines.append(
        f"theorem condition eta >= delta0 / lambda_min(L + Lambda): eta = {th['eta']:g}, "
        f"delta0 = sqrt(N) sup|x0''| = {th['delta0']:.4g}, lambda_min = {th['lambda_min']:.4g}, "
        f"delta0 / lambda_min = {th['required_eta']:.4g} -> {'satisfied' if th['holds'] else 'NOT satisfied'}"
    )
    lines.append(
        f"extremes: min rho = {m['min_rho']:.3g}, max alpha = {m['max_alpha']:.3g}, "
        f"max beta = {m['max_beta']:.3g}, max |tau| = {m['max_abs_tau']:.3g}"
    )
    return lines


__all__ = [
    "Result",
    "Claim",
    "RECHECK_DEFAULTS",
    "recheck_options",
    "simulate",
    "fig1_claims",
    "theorem_condition",
    "summary_lines",
    "STATE_FIELDS",
]


_controls_along = jax.jit(integrate.controls_along, static_argnums=0)


def control_inputs(result: Result) -> np.ndarray:
    """``τ`` at every saved row of a result, ``[T, N, 2]``: the saved ``tau`` rows, or for a
    trajectory saved without them, recomputed from the saved states."""
    traj = result.trajectory
    if "tau" in traj:
        return np.asarray(traj["tau"])
    dtype = traj["x"].dtype
    params = result.scenario.params(dtype)
    states = State(**{k: jnp.asarray(traj[k]) for k in STATE_FIELDS})
    aux = _controls_along(result.config, params, jnp.asarray(traj["t"]), states)
    return np.asarray(aux.tau)
