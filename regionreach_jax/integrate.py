"""Time stepping: the one guarded *attempt* that every rollout is built from.

Why this module is long (about 950 lines): every loop over the attempt (saved blocks,
ensemble segments, the tuner's checkpointed scan, the escape watch, the stiffness hint) lives
beside the attempt itself, so a run, an ensemble and a gradient step the same code and there
is never a second copy of the time stepping.

Solvers (``options.integrator``; the registry :data:`~regionreach_jax.solvers.SOLVERS`):

* ``rk4``: classic fourth-order Runge-Kutta with the fixed step ``dt`` (the default, and the
  reference for the paper comparison).
* ``tsit5``: Tsitouras' 5(4) pair (2011), FSAL, with an embedded error estimate.
* ``dopri5``: Dormand-Prince 5(4) (1980), FSAL, with an embedded error estimate.

The embedded pairs run under a PI step-size controller (Hairer, Nørsett & Wanner II, IV.2)
with ``rtol``, ``atol``, ``dt_min``, ``dt_max`` and ``max_steps``. Time and step size live
in the carry (:class:`Clock`), per run and per ensemble member, so fixed and adaptive steps
share the monitors, events and saves:

* saves land on the scenario's save times ``j * save_every * dt`` exactly (an adaptive step
  that would pass one is clamped to it);
* after every accepted step: the running minimum pairwise distance, extremes of ``ρ``, ``α``,
  ``β``, ``|τ|``, and the events: a crossed collision barrier (``d <= r``; its time located
  inside the step on the cubic Hermite interpolant of the positions) or divergence (a state
  entry non-finite or above ``divergence_threshold``), with the robots involved;
* adaptive only: ``stalled`` when the controller's step falls below ``dt_min`` (how a
  finite-time escape shows), ``max_steps`` when the attempt budget runs out first (or, with
  ``escape_windows``, when the run's pace says it would, many times over).

After an event the state is frozen at the last good step (a ``where``, so it works under
``jit`` and ``vmap``): one member's failure never turns into NaN elsewhere.

:func:`make_attempt` is the core. Three loops drive it, and they differ only in how they
repeat it: :func:`make_block` (to the next save time; single runs with a trajectory, and
sweep chunks), and :func:`solve` (a bounded ``lax.scan`` of attempts with ``jax.checkpoint``
and a loss accumulator: the tuner's reverse-mode rollout). A member-minor ensemble is the
same code with trailing member axes on every array.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

from . import collision, regions
from . import neighbors as nbr
from .controller import STATE_FIELDS, Aux, Config, Params, State, closed_loop, initial_state
from .solvers import (
    SOLVERS,
    StepControl,
    embedded_step,
    error_ratio,
    interpolate,
    next_step_size,
    nonfinite_safe,
    rk4,
    rk4_adjoint,
)

RUNNING, BARRIER_CROSSED, DIVERGED, STALLED, MAX_STEPS, INCOMPLETE = 0, 1, 2, 3, 4, 5
QUADRATURES = ("left", "stages")  # how RK4 integrates an accumulated loss (make_attempt)
STATUS_NAMES = {
    RUNNING: "completed",
    BARRIER_CROSSED: "barrier_crossed",
    DIVERGED: "diverged",
    STALLED: "stalled",
    MAX_STEPS: "max_steps",
    INCOMPLETE: "incomplete",
}
"""The one table of status codes and names. The carried monitors hold codes 0-4 (0: no
event so far); ``metrics.summarize`` returns ``status_code``, where 0 means completed and
:data:`INCOMPLETE` a run stopped short of ``t_final`` with no event; ``Result.metrics``,
``metrics.json`` and ``results.csv`` hold the names (``metrics.status_names`` maps codes)."""

_CONTROL_NAME = "step_control"  # the error ratios, saved (not recomputed) by checkpointed scans
_LOCATE_ITERATIONS = 30  # bisection halvings of the barrier's step: 1e-9 of the step


# ----------------------------------------------------------------------------- the carry


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Monitors:
    """Quantities carried through the rollout.

    Attributes:
      min_dist2: ``[]`` smallest squared pairwise distance so far (every accepted step).
      min_rho, max_alpha, max_beta, max_abs_tau: ``[]`` extremes over the run.
      status: ``[]`` int32, a code of :data:`STATUS_NAMES`.
      event_step: ``[]`` int32, the accepted-step count at the event plus one (-1: none).
      event_time: ``[]`` time of the event (NaN: none): a barrier crossing located inside
        its step; the end of the failed step for a divergence; the time reached when the run
        stalled or ran out of steps.
      event_step_size: ``[]`` the step size at the event (NaN: none; for ``stalled`` the
        controller's step that fell below ``dt_min``).
      event_robots: ``[N]`` bool, robots involved in the event (for ``stalled``: those whose
        local error was largest).
      event_fields: ``[len(STATE_FIELDS)]`` bool, state fields that diverged.
      event_values: ``[len(STATE_FIELDS)]`` largest ``|entry|`` of each field in the rejected
        state of the event step (what ran away, and how far; may be inf or NaN).
      inside_since: ``[]`` first save time from which every robot stayed inside (NaN: none).
      steps_done: ``[]`` int32, accepted steps.
    """

    min_dist2: jax.Array
    min_rho: jax.Array
    max_alpha: jax.Array
    max_beta: jax.Array
    max_abs_tau: jax.Array
    status: jax.Array
    event_step: jax.Array
    event_time: jax.Array
    event_step_size: jax.Array
    event_robots: jax.Array
    event_fields: jax.Array
    event_values: jax.Array
    inside_since: jax.Array
    steps_done: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EscapeWatch:
    """Progress over doubling windows of accepted steps (adaptive runs with
    ``options.escape_windows``), to recognise a finite-time escape long before ``dt_min``.

    The window ending at ``2^j`` accepted steps has twice the steps of the one before. A run
    whose steps keep some size covers at least as much time in it (constant steps: twice as
    much; steps shrinking like ``1/n``, an infinite horizon: the same); one escaping in
    finite time covers less (steps ``h ~ (t* - t)^p``, ``p > 1``: a fixed fraction
    ``2^(-1/(p-1))``), however slowly its steps reach ``dt_min``.

    Attributes (``[*B]``):
      mark: the time at the last power-of-two step count.
      advance: the time the last window covered (NaN before the first).
      shrinking: consecutive windows that covered less than :data:`ESCAPE_RATIO` times the one
        before.
      projected: the windows' advances continued geometrically: the time the run approaches
        (NaN until a window shrinks; at a ``dt_min`` stall, the time reached).
      slow: consecutive windows whose pace (time per accepted step) would need more than
        :data:`PACE_MARGIN` times the attempts left to reach ``t_final`` (``None``: not
        watched); see :func:`out_of_pace`.
    """

    mark: jax.Array
    advance: jax.Array
    shrinking: jax.Array
    projected: jax.Array
    slow: jax.Array | None = None


ESCAPE_RATIO = 0.9
"""A window covering less than this fraction of the time its predecessor covered counts as
shrinking (1 is the boundary between a finite and an infinite horizon; below it by a margin)."""
FORCED_IN_A_ROW = 8
"""With ``force_dt_min``, this many forced steps in a row stop the run as stalled: a jump in
the vector field passes in one or two (measured: one, on the stabilised sweep's member 267);
a run that cannot take a step above ``dt_min`` step after step is escaping or too stiff."""
ESCAPE_FIRST_WINDOW = 512
"""Windows ending before this many accepted steps never count: the start's transients."""
PACE_MARGIN = 10.0
"""A run whose last windows' pace projects more than this many times its attempts left
before ``t_final`` stops as ``max_steps`` at once instead of crawling through its budget
(measured: a literal-model member at steps of 7e-8 s, 500,000 attempts to reach 0.98 s of
10, took 94 % of its 1024-member recheck); a margin, as the pace may still pick up."""


def _window_closed(steps, accept):
    """``(at_mark, counts)``: this accepted step ends a doubling window (``steps`` a power of
    two), and the window is past the start's transients (:data:`ESCAPE_FIRST_WINDOW`)."""
    at_mark = accept & (steps > 0) & ((steps & (steps - 1)) == 0)
    return at_mark, at_mark & (steps >= ESCAPE_FIRST_WINDOW)


def watch_escape(watch: EscapeWatch, steps, t_new, accept, windows: int, t_final):
    """``(watch, escaping)`` after an attempt; ``steps``: accepted steps after it.

    ``escaping``: this accepted step closes the ``windows``-th shrinking window in a row and
    the projection falls before ``t_final``.
    """
    at_mark, counts = _window_closed(steps, accept)
    covered = t_new - watch.mark
    ratio = covered / watch.advance  # NaN for the first window
    shrinks = counts & (ratio < ESCAPE_RATIO)
    projected = t_new + covered * ratio / (1.0 - ratio)
    watch = dataclasses.replace(
        watch,
        mark=jnp.where(at_mark, t_new, watch.mark),
        advance=jnp.where(at_mark, covered, watch.advance),
        shrinking=jnp.where(counts, jnp.where(shrinks, watch.shrinking + 1, 0), watch.shrinking),
        projected=jnp.where(shrinks, projected, watch.projected),
    )
    escaping = shrinks & (watch.shrinking >= windows) & (projected < t_final)
    return watch, escaping


def out_of_pace(watch: EscapeWatch, steps, t_new, accept, attempts_left, windows: int, t_final):
    """``(watch, hopeless)`` after :func:`watch_escape` updated ``watch`` for this attempt:
    ``hopeless`` once ``windows`` counted windows in a row each covered time at a pace that
    needs over :data:`PACE_MARGIN` times ``attempts_left`` accepted steps to reach ``t_final``
    (a run that crawls without shrinking geometrically, which the escape test lets through)."""
    _, counts = _window_closed(steps, accept)
    # The window just closed holds steps / 2 accepted steps and covered watch.advance.
    needed = (t_final - t_new) * (steps // 2) / watch.advance
    slow_window = needed > PACE_MARGIN * attempts_left
    slow = jnp.where(counts, jnp.where(slow_window, watch.slow + 1, 0), watch.slow)
    return dataclasses.replace(watch, slow=slow), counts & (slow >= windows)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Clock:
    """Time and step size, per run (``[*B]`` per member).

    Attributes:
      t: time of the state.   h: the next step size to try (``dt`` for RK4).
      prev_ratio: the last accepted error ratio (the PI controller's memory).
      next_save: index ``j`` of the next save time ``min(j save_every, num_steps) dt``;
        past :func:`num_blocks`: the run reached ``t_final``.
      attempts, rejected: step attempts so far, and how many the error test rejected.
      escape: :class:`EscapeWatch` (adaptive runs with ``escape_windows > 0``; else ``None``).
      forced: steps accepted at ``dt_min`` above the error tolerance (``force_dt_min``; else
        ``None``).   forced_run: how many of the last steps were forced, in a row.
    """

    t: jax.Array
    h: jax.Array
    prev_ratio: jax.Array
    next_save: jax.Array
    attempts: jax.Array
    rejected: jax.Array
    escape: EscapeWatch | None = None
    forced: jax.Array | None = None
    forced_run: jax.Array | None = None


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    """Everything a rollout carries.

    Attributes:
      state: the closed loop's state.   monitors: :class:`Monitors`.   clock: :class:`Clock`.
      first_stage: ``(rate, aux)`` of the vector field at ``(t, state)`` for the FSAL pairs
        (``None`` for RK4).
      loss: a pytree of running integrals (``None`` unless the rollout accumulates a loss).
      neighbors: the neighbour list (``interactions = "neighbor-list"`` only).
    """

    state: State
    monitors: Monitors
    clock: Clock
    first_stage: tuple[State, Aux] | None = None
    loss: dict | None = None
    neighbors: nbr.NeighborList | None = None


@functools.partial(jax.jit, static_argnames="cfg")
def rebuild_neighbors(params: Params, carry: Carry, *, cfg: Config) -> Carry:
    """``carry`` with its neighbour list rebuilt at its positions with ``cfg.capacity``."""
    fresh = nbr.build(carry.state.x, interaction_cutoff(params), cfg.capacity, carry.neighbors.builds)
    return dataclasses.replace(carry, neighbors=fresh)


def interaction_cutoff(params: Params):
    """The collision term's range: ``R``, or ``R_c`` when the repulsion-range modification is on."""
    return jnp.where(params.mods.repulsion_range > 0, params.mods.repulsion_range, params.R)


def closest(cfg: Config, params: Params, x, neighbors):
    """:func:`collision.closest_pairs` over all pairs or over the neighbour list."""
    if neighbors is None:
        return collision.closest_pairs(x, params.r**2)
    reach = interaction_cutoff(params) + cfg.capacity.skin
    return collision.neighbor_closest_pairs(x, neighbors, params.r**2, reach**2)


def all_inside(cfg: Config, params: Params, x, t) -> jax.Array:
    """Whether every robot satisfies every true constraint ``f_k(x_i - x_0(t) - c_k) <= 0``."""
    x0 = regions.reference_position(cfg.reference, params.reference, t)
    f = regions.constraint_values(cfg.shapes, params.region, x, x0)  # [K, N, *B]
    return jnp.all(f <= 0, axis=(0, 1))


def batch_shape(params: Params) -> tuple:
    """Trailing ensemble axes ``*B`` (``()`` for a single run): those of the scalar ``gamma``."""
    return jnp.shape(params.gamma)


def _per_robot_axes(leaf, num_batch: int) -> tuple:
    """Axes of a state leaf between the robot axis and the ensemble axes."""
    return tuple(range(1, leaf.ndim - num_batch))


def num_blocks(cfg: Config) -> int:
    """Save times after ``t = 0``: ``ceil(num_steps / save_every)``."""
    return -(-cfg.num_steps // cfg.save_every)


def _vector_field(cfg: Config):
    field = closed_loop(cfg)
    return lambda t, y, args: field(t, y, *args)


def init_carry(cfg: Config, params: Params, loss=None) -> Carry:
    """The carry at ``t = 0`` (``loss``: the accumulator's zero pytree, if any)."""
    state = initial_state(params)
    dtype = state.x.dtype
    batch = batch_shape(params)
    neighbors = None
    if cfg.uses_neighbor_list:
        if batch:
            raise ValueError("interactions = 'neighbor-list' runs one scenario at a time (no ensemble axes)")
        neighbors = nbr.build(state.x, interaction_cutoff(params), cfg.capacity)
    min_dist2, _ = closest(cfg, params, state.x, neighbors)
    zero = jnp.zeros(batch, dtype)
    inside = all_inside(cfg, params, state.x, zero)
    fields = len(STATE_FIELDS)
    nan = jnp.full(batch, jnp.nan, dtype)
    monitors = Monitors(
        min_dist2=min_dist2,
        min_rho=jnp.ones(batch, dtype),
        max_alpha=jnp.max(state.alpha, axis=0),
        max_beta=jnp.max(state.beta, axis=0),
        max_abs_tau=zero,
        status=jnp.full(batch, RUNNING, jnp.int32),
        event_step=jnp.full(batch, -1, jnp.int32),
        event_time=nan,
        event_step_size=nan,
        event_robots=jnp.zeros((cfg.num_robots,) + batch, bool),
        event_fields=jnp.zeros((fields,) + batch, bool),
        event_values=jnp.zeros((fields,) + batch, dtype),
        inside_since=jnp.where(inside, 0.0, jnp.nan).astype(dtype),
        steps_done=jnp.zeros(batch, jnp.int32),
    )
    control = cfg.control
    first_h = cfg.dt if not cfg.adaptive else min(max(cfg.dt, control.dt_min), control.dt_max)
    forcing = cfg.adaptive and control.force_dt_min
    clock = Clock(
        t=zero,
        h=jnp.full(batch, first_h, dtype),
        prev_ratio=jnp.full(batch, 1e-4, dtype),
        next_save=jnp.ones(batch, jnp.int32),
        attempts=jnp.zeros(batch, jnp.int32),
        rejected=jnp.zeros(batch, jnp.int32),
        escape=EscapeWatch(zero, nan, jnp.zeros(batch, jnp.int32), nan, jnp.zeros(batch, jnp.int32))
        if _watching(cfg)
        else None,
        forced=jnp.zeros(batch, jnp.int32) if forcing else None,
        forced_run=jnp.zeros(batch, jnp.int32) if forcing else None,
    )
    first_stage = _vector_field(cfg)(zero, state, (params, neighbors)) if cfg.adaptive else None
    return Carry(state, jax.lax.stop_gradient(monitors), clock, first_stage, loss, neighbors)


def _watching(cfg: Config) -> bool:
    """Whether the run carries an :class:`EscapeWatch`."""
    return cfg.adaptive and cfg.control.escape_windows > 0


def finished(cfg: Config, carry: Carry) -> jax.Array:
    """``[*B]``: the run has stopped (an event, a stall, the step budget) or reached ``t_final``."""
    return finished_from(cfg, carry.monitors.status, carry.clock.next_save)


def finished_from(cfg: Config, status, next_save):
    """:func:`finished` from the two fields it reads (NumPy arrays too: the host's loops)."""
    return (status != RUNNING) | (next_save > num_blocks(cfg))


def _largest_entry(state: State) -> jax.Array:
    """``[*B]`` largest ``|entry|`` of the state (NaN if any entry is NaN): one reduction
    where a check per field would be one each."""
    batch = jnp.shape(state.alpha)[1:]
    leaves = [jnp.abs(leaf).reshape((-1,) + batch) for leaf in jax.tree.leaves(state)]
    return jnp.max(jnp.concatenate(leaves), axis=0)


def _bad_entries(state: State, threshold, num_batch: int):
    """Per field ``[F, *B]``: any non-finite or too-large entry; per robot ``[N, *B]``: the same
    over all fields."""
    field_bad, robot_bad = [], []
    for name in STATE_FIELDS:
        leaf = getattr(state, name)
        bad = ~jnp.isfinite(leaf) | (jnp.abs(leaf) > threshold)
        per_robot = bad.any(axis=_per_robot_axes(leaf, num_batch))
        field_bad.append(per_robot.any(axis=0))
        robot_bad.append(per_robot)
    return jnp.stack(field_bad), jnp.any(jnp.stack(robot_bad), axis=0)


def _field_magnitudes(state: State, num_batch: int) -> jax.Array:
    """Largest ``|entry|`` of each state field, ``[F, *B]`` (NaN if any entry is NaN)."""
    return jnp.stack(
        [
            jnp.max(jnp.abs(leaf), axis=(0,) + _per_robot_axes(leaf, num_batch))
            for leaf in (getattr(state, name) for name in STATE_FIELDS)
        ]
    )


def _robot_errors(error: State, y: State, control: StepControl, num_batch: int):
    """Largest scaled local error of each robot ``[N, *B]`` (who stalled the controller)."""
    worst = []
    for e, a in zip(jax.tree.leaves(error), jax.tree.leaves(y)):
        scaled = jnp.abs(e) / (control.atol + control.rtol * jnp.abs(a))
        worst.append(jnp.max(scaled, axis=_per_robot_axes(e, num_batch), initial=0.0))
    worst = jnp.max(jnp.stack(worst), axis=0)
    return worst >= jnp.max(worst, axis=0) * 0.5


def _state_at_save(cfg: Config, tableau, j, t, h, state, stages):
    """``(t_j, state at t_j)`` for save ``j`` inside the step ``[t, t + h]``, on the pair's
    continuous extension (a zero-length step gives its end)."""
    t_j = jnp.minimum(j * cfg.save_every, cfg.num_steps).astype(t.dtype) * cfg.dt
    theta = jnp.where(h > 0, jnp.clip((t_j - t) / jnp.where(h > 0, h, 1.0), 0.0, 1.0), 1.0)
    return t_j, interpolate(tableau, state, h, stages, theta)


_GOLDEN_ITERATIONS = 40  # golden-section shrinks [0, 1] by 0.618 per iteration: 4e-9 of a step


def _interior_minimum(d2_at, like):
    """Smallest ``d2_at(θ)`` for ``θ`` in ``[0, 1]`` by golden-section search, per member
    (``like``: a ``[*B]`` array for the shapes)."""
    ratio = (5**0.5 - 1) / 2

    def shrink(_, bounds):
        lo, hi = bounds
        a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
        left = d2_at(a) <= d2_at(b)
        return jnp.where(left, lo, a), jnp.where(left, b, hi)

    lo, hi = jax.lax.fori_loop(0, _GOLDEN_ITERATIONS, shrink, (jnp.zeros_like(like), jnp.ones_like(like)))
    return d2_at(0.5 * (lo + hi))


def _hermite(x0, v0, x1, v1, h, s):
    """Cubic Hermite interpolant of the positions at fraction ``s`` of a step (``ẋ = v``)."""
    s2, s3 = s * s, s * s * s
    return (
        (2 * s3 - 3 * s2 + 1) * x0 + (s3 - 2 * s2 + s) * h * v0 + (-2 * s3 + 3 * s2) * x1 + (s3 - s2) * h * v1
    )


def _locate_crossing(cfg, params, neighbors, old: State, new: State, h, crossed):
    """Fraction ``s`` in ``(0, 1]`` of the step at which the closest pair first reaches ``r``
    (bisection on the Hermite interpolant; 1 where the run did not cross)."""
    r2 = params.r**2

    def below(s):
        x = _hermite(old.x, old.v, new.x, new.v, h, s)
        return closest(cfg, params, x, neighbors)[0] <= r2

    def halve(_, bounds):
        lo, hi = bounds
        mid = 0.5 * (lo + hi)
        hit = below(mid)
        return jnp.where(hit, lo, mid), jnp.where(hit, mid, hi)

    zero = jnp.zeros_like(h)
    _, hi = jax.lax.fori_loop(0, _LOCATE_ITERATIONS, halve, (zero, jnp.ones_like(h)))
    return jnp.where(crossed, hi, 1.0)


def make_attempt(
    cfg: Config,
    *,
    accumulate: Callable | None = None,
    locate_events: bool = True,
    safe_backward: bool = False,
    quadrature: str = "left",
    dense_output: bool = False,
):
    """The core: one guarded step attempt for a run or every member of an ensemble.

    Args:
      cfg: static configuration (``cfg.integrator`` picks the solver).
      accumulate: ``rates(t, state, aux, params) -> pytree`` integrated over the run into
        ``carry.loss`` (the tuner's loss), on accepted steps.
      quadrature: how RK4 integrates ``accumulate``. ``"left"``: once per step, at the
        step's start, from the first stage's ``aux`` (``Σ_k r(t_k) dt``: error
        ``-dt/2 (r(T) - r(0)) + O(dt²)``, the trapezoid rule's end correction; a quarter of
        the rate evaluations and their reverse passes). ``"stages"``: as extra state
        components through the four stages (fourth order). The adaptive pairs always use
        their stages (a step there is long; the left-point rule's error would be its size).
      locate_events: locate a barrier crossing inside its step (a few extra pair scans on
        the rare step that crosses; the tuner, which only needs the stop, turns it off).
      safe_backward: the reverse pass the tuner needs: zero for a member whose step is
        non-finite, so a diverging run's gradient stays finite. RK4's is written by hand
        (:func:`~regionreach_jax.solvers.rk4_adjoint`); the pairs' is autodiff of the step
        recomputed (:func:`~regionreach_jax.solvers.nonfinite_safe`). A ``custom_vjp``:
        forward mode (``jax.jvp``) needs ``False``, plain autodiff. With it RK4 runs its
        stage loop whatever ``options.rk4_stages`` says (the reverse pass is the loop's).
      dense_output: also return what the adaptive pair's interpolant needs (see below).

    Returns:
      ``attempt(params, carry) -> carry``. A finished run's attempt is a no-op. An adaptive
      step is shortened only to land on ``t_final``, never on a save time: what a save needs
      inside a step comes from the pair's continuous extension
      (:func:`~regionreach_jax.solvers.interpolate`). With ``dense_output``,
      ``(carry, (t, h, state, stages))`` of the attempt (for the saved rows).

    Layout (XLA:CPU runs a loop body one operation at a time, at a fixed cost each): the
    common step checks the new state with one reduction and updates only the running
    extremes; everything an event or a stop needs (event times and robots, the barrier's
    location, the diverged fields) sits behind one ``lax.cond`` that it skips, and what a
    save needs (``inside_since`` at each save time passed) behind another.
    """
    vector_field = _vector_field(cfg)
    tableau = SOLVERS[cfg.integrator]
    control = cfg.control
    last_save = num_blocks(cfg)
    if quadrature not in QUADRATURES:
        raise ValueError(f"quadrature: expected one of {QUADRATURES}, got {quadrature!r}")
    # With the stages, the loss rides along as extra state components (so the pair's order,
    # not a left-point rule, sets its quadrature error), left out of the error test (so
    # accumulating a loss never changes the steps).
    left_point = accumulate is not None and tableau is None and quadrature == "left"
    if accumulate is None or left_point:
        field, split, join = vector_field, (lambda y: (y, None)), (lambda y, loss: y)
    else:

        def field(t, y, args):
            rate, aux = vector_field(t, y[0], args)
            return (rate, accumulate(t, y[0], aux, args[0])), aux

        split, join = (lambda y: y), (lambda y, loss: (y, loss))

    if tableau is None:
        if safe_backward:
            solver = rk4_adjoint(field, cfg.dt)
        else:
            solver = rk4(field, cfg.dt, unrolled=cfg.rk4_stages == "unrolled")

        def raw_step(t, y, h, args, first_stage):
            y_new, aux = solver(t, y, args)
            return y_new, None, None, aux, None

    else:
        solver = embedded_step(tableau, field)

        def raw_step(t, y, h, args, first_stage):
            rate, aux = first_stage
            k1 = rate if accumulate is None else (rate, accumulate(t, y[0], aux, args[0]))
            y_new, error, k_last, aux_last, ks = solver(t, y, h, args, k1)
            return y_new, split(error)[0], (split(k_last)[0], aux_last), aux, split(ks)[0]

    step = nonfinite_safe(raw_step) if safe_backward and tableau is not None else raw_step

    def save_time(index, dtype):
        """Time of save ``index`` (``[*B]`` or ``[]`` ints): ``min(j save_every, num_steps) dt``."""
        return jnp.minimum(index * cfg.save_every, cfg.num_steps).astype(dtype) * cfg.dt

    def attempt(params: Params, carry: Carry):
        state, mon, clock, neighbors = carry.state, carry.monitors, carry.clock, carry.neighbors
        num_batch = len(batch_shape(params))
        dtype = state.x.dtype
        active = ~finished(cfg, carry)
        save_step = jnp.minimum(clock.next_save * cfg.save_every, cfg.num_steps)
        k = mon.steps_done
        if tableau is None:  # fixed steps: times from the step count (no drift)
            t = k.astype(dtype) * cfg.dt
            h = jnp.full_like(t, cfg.dt)
            t_new = (k + 1).astype(dtype) * cfg.dt
            lands = (k + 1) == save_step
        else:
            t = clock.t
            t_end = save_time(last_save, dtype)
            lands = t + clock.h >= t_end
            h = jnp.where(lands, t_end - t, clock.h)
            t_new = jnp.where(lands, t_end, t + h)
        if neighbors is not None:
            neighbors = nbr.update(
                neighbors, state.x, state.v, cfg.dt, interaction_cutoff(params), cfg.capacity
            )

        args = (params, neighbors)
        y = state if left_point else join(state, carry.loss)
        new, error, next_stage, aux, stages = step(t, y, h, args, carry.first_stage)
        new, new_loss = split(new)
        if left_point:  # aux is the first stage's, at (t, state)
            # Rematerialised: reverse mode keeps the rates' inputs (three arrays a step), not
            # their intermediates (pair distances and the rest: the stored chunk's forward
            # loop 219 -> 189 instructions, the reverse 155 -> 160).
            rates = jax.checkpoint(accumulate)(t, state, aux, params)
            new_loss = jax.tree.map(lambda total, rate: total + h * rate, carry.loss, rates)
        if tableau is None:
            passed = jnp.ones_like(active)
        else:
            # Named, so that a checkpointed backward pass reuses it instead of recomputing it:
            # a recompute compiled differently can differ in the last bit and flip an
            # accept/reject decision (measured: 2 % off the forward-mode gradient).
            ratio = checkpoint_name(error_ratio(error, state, new, control, num_batch), _CONTROL_NAME)
            passed = ratio <= 1.0
            if control.force_dt_min:  # at the floor the step goes through (a jump in the field)
                forced = active & ~passed & (clock.h <= control.dt_min)
                passed = passed | forced

        d2 = closest(cfg, params, new.x, neighbors)[0]
        # One reduction over every entry (NaN compares false, so a NaN anywhere counts).
        largest = _largest_entry(new)
        diverged = passed & ~(largest <= params.divergence_threshold)
        barrier = passed & ~diverged & (d2 <= params.r**2)
        event = active & (diverged | barrier)
        accept = active & passed & ~event

        # Step-size control and the adaptive stops.
        attempts = clock.attempts + active.astype(jnp.int32)
        if tableau is None:
            h_next, prev_ratio = clock.h, clock.prev_ratio
            stall = jnp.zeros_like(active)
            out_of_steps = jnp.zeros_like(active)
        else:
            # No gradient through the controller (diffrax makes the same choice): a gradient
            # is the solution's for the steps taken. Through the error ratios it is useless:
            # the controller's feedback amplifies it (1e10 times the finite difference,
            # measured, through the ratio of a rejected, blown-up step).
            h_ctrl, prev_ratio = next_step_size(
                control, tableau.order, h, jax.lax.stop_gradient(ratio), clock.prev_ratio, accept
            )
            if control.force_dt_min:
                h_ctrl = jnp.maximum(h_ctrl, control.dt_min)
            h_next = jnp.where(active, h_ctrl, clock.h)
            prev_ratio = jnp.where(active, prev_ratio, clock.prev_ratio)
            reached_end = accept & lands
            stall = active & ~event & ~reached_end & (h_next < control.dt_min)
            forced_run = None
            if control.force_dt_min:
                # A jump passes in a forced step or two; a run forced step after step is stuck.
                forced_run = jnp.where(forced, clock.forced_run + 1, jnp.where(accept, 0, clock.forced_run))
                stall = active & ~event & ~reached_end & (forced_run >= FORCED_IN_A_ROW)
            escape = clock.escape
            if escape is not None:
                t_final = save_time(last_save, dtype)
                escape, escaping = watch_escape(escape, k + 1, t_new, accept, control.escape_windows, t_final)
                stall = stall | (active & ~reached_end & escaping)
                left = control.max_steps - attempts
                escape, hopeless = out_of_pace(
                    escape, k + 1, t_new, accept, left, control.escape_windows, t_final
                )
                # A dt_min stall approaches the time it reached.
                escape = dataclasses.replace(
                    escape,
                    projected=jnp.where(stall & ~escaping, jnp.where(accept, t_new, t), escape.projected),
                )
                escape = jax.lax.stop_gradient(escape)
            out_of_steps = active & ~event & ~reached_end & ~stall & (attempts >= control.max_steps)
            if escape is not None:
                out_of_steps = out_of_steps | (active & ~event & ~reached_end & ~stall & hopeless)

        keep = lambda a, b: jnp.where(accept, a, b)  # noqa: E731
        t_now = jnp.where(accept, t_new, t)
        if tableau is None:
            next_save = clock.next_save + (accept & lands).astype(jnp.int32)
        else:  # every save time the accepted step reached (several, for a long step)
            crossed = jnp.floor(t_new / (cfg.save_every * cfg.dt)).astype(jnp.int32)
            # The quotient may round either way across a save time: settle on the times themselves.
            crossed = jnp.where(save_time(crossed, dtype) > t_new, crossed - 1, crossed)
            crossed = jnp.where(save_time(crossed + 1, dtype) <= t_new, crossed + 1, crossed)
            crossed = jnp.where(reached_end, last_save, jnp.minimum(crossed, last_save))
            next_save = jnp.where(accept, jnp.maximum(clock.next_save, crossed + 1), clock.next_save)
        saved = next_save > clock.next_save
        stopped = stall | out_of_steps

        def inside_at_saves(since):
            """``inside_since`` through the save times the step reached, in order."""
            if tableau is None:
                inside = all_inside(cfg, params, new.x, t_new)
                started = jnp.where(jnp.isnan(since), t_new, since)
                return jnp.where(saved, jnp.where(inside, started, jnp.nan), since)

            def one(passed, since):
                # Each member's own next save: members of a block can be hundreds of saves
                # apart, and a loop over the block's whole range of save indices cost 4x
                # the attempts of a stiff recheck.
                j = clock.next_save + passed
                t_j, at_save = _state_at_save(cfg, tableau, j, t, h, state, stages)
                inside = all_inside(cfg, params, at_save.x, t_j)
                started = jnp.where(jnp.isnan(since), t_j, since)
                return jnp.where(j < next_save, jnp.where(inside, started, jnp.nan), since)

            return jax.lax.fori_loop(0, jnp.max(next_save - clock.next_save), one, since)

        def record_saves(mon: Monitors) -> Monitors:
            return dataclasses.replace(mon, inside_since=inside_at_saves(mon.inside_since))

        def bookkeeping(mon: Monitors) -> Monitors:
            """What only an event or a stop changes (each entry under its own mask)."""
            event_time = t_new
            if locate_events:
                crossing = event & barrier
                fraction = jax.lax.cond(
                    jnp.any(crossing),
                    lambda: _locate_crossing(cfg, params, neighbors, state, new, h, crossing),
                    lambda: jnp.ones_like(h),
                )
                event_time = jnp.where(barrier, t + fraction * h, t_new)
            close = closest(cfg, params, new.x, neighbors)[1]
            field_bad, robot_bad = _bad_entries(new, params.divergence_threshold, num_batch)
            event_robots = jnp.where(event, jnp.where(diverged, robot_bad, close), mon.event_robots)
            if tableau is not None:
                event_robots = jnp.where(stall, _robot_errors(error, state, control, num_batch), event_robots)
            status = jnp.where(event, jnp.where(diverged, DIVERGED, BARRIER_CROSSED), mon.status)
            status = jnp.where(stall, STALLED, jnp.where(out_of_steps, MAX_STEPS, status))
            return dataclasses.replace(
                mon,
                status=status.astype(jnp.int32),
                event_step=jnp.where(event | stopped, k + 1, mon.event_step),
                event_time=jnp.where(event, event_time, jnp.where(stopped, t_now, mon.event_time)),
                event_step_size=jnp.where(event, h, jnp.where(stopped, h_next, mon.event_step_size)),
                event_robots=event_robots,
                event_fields=jnp.where(event & diverged, field_bad, mon.event_fields),
                event_values=jnp.where(event, _field_magnitudes(new, num_batch), mon.event_values),
            )

        # Two rare paths: in a block of members some member passes a save time at almost
        # every attempt, while events and stops stay rare.
        mon = jax.lax.cond(jnp.any(saved), record_saves, lambda m: m, mon)
        mon = jax.lax.cond(jnp.any(event | stopped), bookkeeping, lambda m: m, mon)
        step_d2 = d2
        if tableau is not None:
            # An adaptive step can be long: a close approach inside it would be missed at its
            # ends, and where it falls would depend on the steps taken. Look at the middle
            # too; where the distance dips inside, find the minimum on the interpolant.
            positions = lambda theta: interpolate(tableau, state, h, stages, theta).x  # noqa: E731
            d2_start = closest(cfg, params, state.x, neighbors)[0]
            d2_mid = closest(cfg, params, positions(0.5 * jnp.ones_like(h)), neighbors)[0]
            dips = accept & (d2_mid < d2_start) & (d2_mid < d2)
            inner = jax.lax.cond(
                jnp.any(dips),
                lambda: _interior_minimum(lambda th: closest(cfg, params, positions(th), neighbors)[0], h),
                lambda: d2_mid,
            )
            step_d2 = jnp.minimum(d2, jnp.where(dips, jnp.minimum(inner, d2_mid), d2_mid))
        monitors = dataclasses.replace(
            mon,
            min_dist2=jnp.where(
                accept,
                jnp.minimum(mon.min_dist2, step_d2),
                jnp.where(event & barrier, jnp.minimum(mon.min_dist2, d2), mon.min_dist2),
            ),
            min_rho=jnp.where(active, jnp.minimum(mon.min_rho, jnp.min(aux.rho, axis=0)), mon.min_rho),
            max_alpha=keep(jnp.maximum(mon.max_alpha, jnp.max(new.alpha, axis=0)), mon.max_alpha),
            max_beta=keep(jnp.maximum(mon.max_beta, jnp.max(new.beta, axis=0)), mon.max_beta),
            max_abs_tau=jnp.where(
                active, jnp.maximum(mon.max_abs_tau, jnp.max(jnp.abs(aux.tau), axis=(0, 1))), mon.max_abs_tau
            ),
            steps_done=jnp.where(accept, k + 1, k),
        )
        # Monitors are read, never differentiated (no loss uses them): cutting their tangents
        # spares reverse mode the all-pairs minimum and the extremes at every step.
        monitors = jax.lax.stop_gradient(monitors)
        clock = Clock(
            t=jnp.where(active, t_now, clock.t),
            h=h_next,
            prev_ratio=prev_ratio,
            next_save=next_save,
            attempts=attempts,
            rejected=clock.rejected + (active & ~passed).astype(jnp.int32),
            escape=None if tableau is None else escape,
            forced=None if clock.forced is None else clock.forced + forced.astype(jnp.int32),
            forced_run=None if tableau is None else forced_run,
        )
        first_stage = carry.first_stage
        if tableau is not None:
            first_stage = jax.tree.map(keep, next_stage, first_stage)
        loss = carry.loss if accumulate is None else jax.tree.map(keep, new_loss, carry.loss)
        carry = Carry(jax.tree.map(keep, new, state), monitors, clock, first_stage, loss, neighbors)
        return (carry, (t, h, state, stages)) if dense_output else carry

    return attempt


# ----------------------------------------------------------------------------- loops over attempts


def make_block(cfg: Config, **core_options):
    """``block(params, carry) -> carry``: attempts until every run (member) has passed its
    next save time or stopped. RK4: ``save_every`` steps; adaptive: a ``while_loop``."""
    attempt = make_attempt(cfg, **core_options)
    if not cfg.adaptive:

        def fixed_block(params: Params, carry: Carry) -> Carry:
            return jax.lax.fori_loop(0, cfg.save_every, lambda _, c: attempt(params, c), carry)

        return fixed_block

    def block(params: Params, carry: Carry) -> Carry:
        target = _earliest_save(cfg, carry)

        def pending(c):
            return jnp.any(~finished(cfg, c) & (c.clock.next_save <= target))

        return jax.lax.while_loop(pending, lambda c: attempt(params, c), carry)

    return block


def _earliest_save(cfg: Config, carry: Carry):
    """The next save time index of the run (member) furthest behind, among those still running."""
    return jnp.min(jnp.where(finished(cfg, carry), num_blocks(cfg) + 1, carry.clock.next_save))


def saved_row(cfg: Config, params: Params, carry: Carry) -> dict:
    """One trajectory row: time, every state field, and the control ``tau`` there.

    ``tau`` costs one vector-field evaluation per saved row (one in ``save_every`` steps'
    four or more; an adaptive segment evaluates its rows' after its loop, see
    :func:`_with_taus`); carrying it spares the figures a compile and a pass over the rows."""
    return _row(cfg, params, carry.clock.t, carry.state, carry.neighbors)


def _state_row(t, state: State) -> dict:
    """A row's time and state fields (its ``tau`` comes apart)."""
    return {name: getattr(state, name) for name in STATE_FIELDS} | {"t": t}


def _row(cfg: Config, params: Params, t, state: State, neighbors) -> dict:
    return _state_row(t, state) | {"tau": closed_loop(cfg)(t, state, params, neighbors)[1].tau}


def broadcast_members(params: Params, size: int) -> Params:
    """A single run's ``Params`` repeated into a member-minor ensemble of ``size`` (the
    graph's integer structure stays shared)."""

    def repeated(leaf):
        if jnp.issubdtype(leaf.dtype, jnp.integer):
            return leaf
        return jnp.broadcast_to(leaf[..., None], leaf.shape + (size,))

    return jax.tree.map(repeated, params)


# Rows per batch of :func:`controls_along`: at most a member block (32 rows: 4.4 ms for a 30 s
# run's 3,001, against 8.4 ms for 128, 15 ms for 1,092 and 10.6 ms for one leading-axis
# ``vmap`` of all rows), and at most 1 MiB of their states.
_ROW_BATCH, _ROW_BATCH_BYTES = 32, 2**20


def controls_along(cfg: Config, params: Params, t, states: State) -> Aux:
    """The vector field's :class:`Aux` (``tau`` and the rest) at saved states of one run
    (``t [T]``, ``states`` with a leading row axis), all rows in one pass: batches of rows
    laid out as a member-minor ensemble, the layout the field runs fastest in, padded with
    the last row (one copy of the field in the program). With the neighbour list, row by row,
    each with a fresh list (memory O(N) per row)."""
    field = closed_loop(cfg)
    if cfg.uses_neighbor_list:

        def one(row):
            ti, si = row
            return field(ti, si, params, nbr.build(si.x, interaction_cutoff(params), cfg.capacity))[1]

        return jax.lax.map(one, (t, states))
    count = t.shape[0]
    row_bytes = sum(leaf[0].nbytes for leaf in jax.tree.leaves(states))
    per = max(1, min(count, _ROW_BATCH, _ROW_BATCH_BYTES // max(row_bytes, 1)))
    batches = -(-count // per)
    members = broadcast_members(params, per)

    def batched(a):  # [T, ...] -> [batches, per, ...], padded with the last row
        a = jnp.concatenate([a, jnp.repeat(a[-1:], batches * per - count, axis=0)])
        return a.reshape((batches, per) + a.shape[1:])

    def one(batch):
        tb, sb = batch
        aux = field(tb, jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), sb), members)[1]
        return jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), aux)

    aux = jax.lax.map(one, (batched(t), jax.tree.map(batched, states)))
    return jax.tree.map(lambda a: a.reshape((batches * per,) + a.shape[2:])[:count], aux)


def _with_taus(cfg: Config, params: Params, rows: dict) -> dict:
    """``rows`` (a leading row axis) with each row's ``tau``, from :func:`controls_along`
    after the loop instead of a vector-field evaluation inside it per save: an adaptive step
    passes a save every step or so, and that evaluation was a fifth of a Tsit5 run's time (a
    30 s ``paper-stabilized`` run saving every 0.01 s)."""
    states = State(**{name: rows[name] for name in STATE_FIELDS})
    return rows | {"tau": controls_along(cfg, params, rows["t"], states).tau}


@functools.partial(jax.jit, static_argnames="cfg")
def first_row(params: Params, carry: Carry, *, cfg: Config) -> dict:
    """Jitted :func:`saved_row` of a run's starting carry."""
    return saved_row(cfg, params, carry)


def make_segment(cfg: Config, blocks: int, *, save: bool = True, attempt_cap: int | None = None):
    """``segment(params, carry) -> (carry, rows)``: the next ``blocks`` save times.

    RK4: a ``lax.scan`` of blocks, each skipped with ``lax.cond`` once every run (every
    member of a member-minor ensemble) has stopped; until then stopped members step as
    no-ops (under ``vmap`` the cond becomes a select, which is still correct).
    Adaptive: one ``while_loop`` of attempts until every run has passed the segment's last
    save time or stopped; steps are not shortened to land on save times: each save time a
    step passes is written into a row buffer from the pair's interpolant. The buffer holds
    :func:`spill` rows past the segment (where its last step ends); the saves ``first ..
    next_save - 1`` are the valid ones. Rows after a stop repeat the frozen state, as RK4's do.

    ``attempt_cap`` (adaptive): the segment also ends after that many attempts, so that a
    member crawling in time cannot hold it open (the recheck's queue refills and packs its
    slots at segment ends; ``simulate`` updates its progress bar), with the saves ``first ..
    next_save - 1`` valid; no run's steps depend on where it ends.
    """
    if cfg.adaptive:
        return _adaptive_segment(cfg, blocks, save=save, attempt_cap=attempt_cap)
    block = make_block(cfg)

    def segment(params: Params, carry: Carry):

        def body(carry, _):
            stopped = jnp.all(finished(cfg, carry))
            carry = jax.lax.cond(stopped, lambda c: c, lambda c: block(params, c), carry)
            return carry, (saved_row(cfg, params, carry) if save else None)

        return jax.lax.scan(body, carry, None, length=blocks)

    return segment


def spill(cfg: Config) -> int:
    """Rows an adaptive segment holds past its ``blocks`` save times: its last step, which may
    be as long as ``dt_max``, can pass that many more (0 for RK4, which lands on each)."""
    if not cfg.adaptive:
        return 0
    return min(num_blocks(cfg), int(cfg.control.dt_max / (cfg.save_every * cfg.dt)) + 1)


def _adaptive_segment(cfg: Config, blocks: int, *, save: bool, attempt_cap: int | None = None):
    attempt = make_attempt(cfg, dense_output=save)
    tableau = SOLVERS[cfg.integrator]
    size = blocks + spill(cfg)
    # The rows' taus come after the loop, every row at once (:func:`_with_taus`); adaptive runs
    # are all-pairs (scenario validation), so no row needs its own step's neighbour list.

    def segment(params: Params, carry: Carry):
        first = _earliest_save(cfg, carry)
        end = first + blocks

        def pending(c):
            return jnp.any(~finished(cfg, c) & (c.clock.next_save < end))

        def going(loop):
            c, _, count = loop
            return pending(c) if attempt_cap is None else pending(c) & (count < attempt_cap)

        def write(rows, index, row):
            return jax.tree.map(lambda buf, v: buf.at[index].set(v), rows, row)

        def body(loop):  # save=True is for single runs: the flags are scalars, a real cond
            c, rows, count = loop
            if not save:
                return attempt(params, c), None, count + 1
            before = c.clock.next_save
            c, (t0, h, y0, stages) = attempt(params, c)

            def write_saves(rows):
                def one(j, rows):  # each save time the step passed, on the pair's interpolant
                    t_j, state = _state_at_save(cfg, tableau, j, t0, h, y0, stages)
                    return write(rows, j - first, _state_row(t_j, state))

                return jax.lax.fori_loop(before, jnp.minimum(c.clock.next_save, first + size), one, rows)

            rows = jax.lax.cond(jnp.all(c.clock.next_save > before), write_saves, lambda r: r, rows)
            return c, rows, count + 1

        empty = None
        if save:
            shapes = jax.eval_shape(lambda: _state_row(carry.clock.t, carry.state))
            empty = jax.tree.map(lambda v: jnp.zeros((size,) + v.shape, v.dtype), shapes)
        carry, rows, _ = jax.lax.while_loop(going, body, (carry, empty, jnp.zeros((), jnp.int32)))
        if not save:
            return carry, None
        filled = jnp.arange(size) < carry.clock.next_save - first
        last = _state_row(carry.clock.t, carry.state)
        rows = jax.tree.map(
            lambda buf, v: jnp.where(filled.reshape((size,) + (1,) * v.ndim), buf, v[None]), rows, last
        )
        return carry, _with_taus(cfg, params, rows)

    return segment


TRACE_COUNTS: dict[str, int] = {}


@functools.partial(jax.jit, static_argnames=("cfg", "blocks", "save", "attempt_cap"))
def run_segment(
    params: Params,
    carry: Carry,
    *,
    cfg: Config,
    blocks: int,
    save: bool = True,
    attempt_cap: int | None = None,
):
    """Jitted :func:`make_segment` (one compile per ``(cfg, blocks, save, attempt_cap)``, any values)."""
    TRACE_COUNTS["run_segment"] = TRACE_COUNTS.get("run_segment", 0) + 1
    return make_segment(cfg, blocks, save=save, attempt_cap=attempt_cap)(params, carry)


@functools.partial(jax.jit, static_argnames="cfg")
def start(params: Params, *, cfg: Config) -> Carry:
    """Jitted :func:`init_carry` (one run, or a member-minor ensemble)."""
    return init_carry(cfg, params)


def rollout(cfg: Config, params: Params, *, save: bool = True):
    """The whole run as one scan: ``(final_carry, rows)``; rows include ``t = 0`` first.

    Pure and traceable: ``jit`` and ``vmap`` compose with it (and ``grad`` for RK4; for the
    adaptive pairs reverse mode needs :func:`solve`'s bounded scan).
    """
    carry0 = init_carry(cfg, params)
    carry, rows = make_segment(cfg, num_blocks(cfg), save=save)(params, carry0)
    if save:
        rows = jax.tree.map(lambda r: r[: num_blocks(cfg)], rows)
        first = saved_row(cfg, params, carry0)
        rows = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rows)
    return carry, rows


def freeze(carry: Carry, members: jax.Array) -> Carry:
    """``carry`` with the ensemble ``members`` (a ``[*B]`` mask) marked stopped before they
    start: their attempts are no-ops (sweep padding, tuner members that are done)."""
    status = jnp.where(members, MAX_STEPS, carry.monitors.status).astype(carry.monitors.status.dtype)
    return dataclasses.replace(carry, monitors=dataclasses.replace(carry.monitors, status=status))


def max_attempts(cfg: Config) -> int:
    """Attempts :func:`solve` scans over: ``num_steps`` for RK4, ``max_steps`` adaptive."""
    return cfg.control.max_steps if cfg.adaptive else cfg.num_steps


CHECKPOINT_CHUNK = 200
"""Attempts per chunk of ``checkpoint_every = "auto"`` (stored or ``jax.checkpoint``-ed)."""

STORED_RESIDUAL_BYTES = 256 * 2**20
"""``checkpoint_every = "auto"``: where a run's reverse-pass residuals are estimated under
this, its chunks are stored, not ``jax.checkpoint``-ed (the backward pass replays none).
Measured on the 30,000-step ``paper-stabilized`` gradient (144 MB of residuals by the
estimate): stored chunks 5.2-5.6x the forward at 584-597 MB peak, replayed chunks of 200
6.4-6.8x at 451-453 MB, one plain scan 4.9-5.2x (but it steps a stopped run to the horizon:
the literal paper's 30 s gradient 0.92 s against 0.087 s stored, 0.038 s replayed)."""


def residual_bytes(cfg: Config, carry: Carry) -> int:
    """An upper estimate of what a plain scan of :func:`solve` stores for its reverse pass:
    per attempt, each stage's input state (RK4's hand-written reverse pass keeps those) and
    the attempt's own state, loss included, times the attempts."""
    tableau = SOLVERS[cfg.integrator]
    stages = 4 if tableau is None else len(tableau.c)
    state_bytes = sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves((carry.state, carry.loss)))
    return max_attempts(cfg) * (stages + 1) * state_bytes


def checkpoint_chunk(cfg: Config, carry: Carry, checkpoint_every: int | str | None) -> tuple:
    """``(attempts per chunk or None, replayed)``: ``checkpoint_every`` resolved. ``"auto"``
    is chunks of :data:`CHECKPOINT_CHUNK`, replayed (``jax.checkpoint``-ed) unless
    :func:`residual_bytes` fits :data:`STORED_RESIDUAL_BYTES`; a number, replayed chunks of
    that many; ``None``, one plain scan."""
    if checkpoint_every != "auto":
        return checkpoint_every, True
    return CHECKPOINT_CHUNK, residual_bytes(cfg, carry) > STORED_RESIDUAL_BYTES


def solve(
    cfg: Config,
    params: Params,
    *,
    accumulate: Callable | None = None,
    loss0=None,
    checkpoint_every: int | str | None = "auto",
    locate_events: bool = False,
    safe_backward: bool = False,
    quadrature: str = "left",
    frozen: jax.Array | None = None,
) -> Carry:
    """The whole run as a bounded ``lax.scan`` of :func:`max_attempts` attempts (reverse-mode
    differentiable, for fixed and adaptive steps alike); once every run has finished, the
    remaining checkpoint chunks are skipped by ``lax.cond`` (within a chunk, a finished
    run's attempts are no-ops). ``frozen [*B]``: ensemble members that start stopped (their
    results are meaningless; a batch whose members are all frozen skips every attempt).

    ``checkpoint_every``: attempts per ``jax.checkpoint``-ed chunk of a nested scan (memory
    ``O(attempts / checkpoint_every)`` carries plus one chunk; ``None``: a plain scan;
    ``"auto"``: chunks stored instead of replayed where their residuals fit, see
    :func:`checkpoint_chunk`; a stored chunk is skipped like a replayed one once every run
    has finished, so a run that stops early costs its steps, not the horizon's). The
    estimate counts the members of ``params``: where a caller maps over member blocks, a
    block's (the population engine differentiates inside each block).
    ``accumulate``/``loss0``: the loss accumulator; ``safe_backward``: the guarded reverse
    pass; ``quadrature``: RK4's rule for the loss (see :func:`make_attempt`).
    """
    attempt = make_attempt(
        cfg,
        accumulate=accumulate,
        locate_events=locate_events,
        safe_backward=safe_backward,
        quadrature=quadrature,
    )
    carry = init_carry(cfg, params, loss0)
    if frozen is not None:
        carry = freeze(carry, frozen)
    total = max_attempts(cfg)
    checkpoint_every, replayed = checkpoint_chunk(cfg, carry, checkpoint_every)

    # Finished runs are skipped a chunk at a time, not per attempt: a cond in every attempt
    # measured 20-50 % of a gradient's time (its residuals and its transpose per step).
    def body(c, _):
        return attempt(params, c), None

    def skipping(c, _):
        return jax.lax.cond(jnp.all(finished(cfg, c)), lambda c: c, lambda c: attempt(params, c), c), None

    if checkpoint_every is None or checkpoint_every >= total:
        # One plain scan: an adaptive run's attempt budget is mostly unused, so skip per attempt.
        return jax.lax.scan(skipping if cfg.adaptive else body, carry, None, length=total)[0]
    # Equal chunks of at most checkpoint_every attempts, rounded up: the few attempts past
    # the budget (fewer than one per chunk) are a finished run's no-ops. A separate scan for
    # the remainder traced, compiled and differentiated the whole step a second time.
    chunks = -(-total // checkpoint_every)
    length = -(-total // chunks)

    def chunk(c, _):
        def run(c):
            return jax.lax.scan(body, c, None, length=length)[0]

        return jax.lax.cond(jnp.all(finished(cfg, c)), lambda c: c, run, c), None

    if replayed:
        policy = jax.checkpoint_policies.save_only_these_names(_CONTROL_NAME)
        chunk = jax.checkpoint(chunk, policy=policy)
    return jax.lax.scan(chunk, carry, None, length=chunks)[0]


def stiffness_hint(cfg: Config, params: Params, carry: Carry, *, iterations: int = 20):
    """``dt`` times an estimate of the spectral radius of the closed loop's Jacobian at the
    carried (last good) state, ``[*B]``: power iteration on forward differences of the field.

    RK4's stability region reaches about 2.8 along the negative real axis (and the imaginary
    axis), so a value well above that says a fixed-step stop is probably the step's.
    """
    num_batch = len(batch_shape(params))
    field = _vector_field(cfg)
    args = (params, carry.neighbors)
    t = carry.clock.t

    def norm(tree):
        return jnp.sqrt(
            sum(jnp.sum(leaf**2, axis=tuple(range(leaf.ndim - num_batch))) for leaf in jax.tree.leaves(tree))
        )

    # The start vector: entries spread over [-0.5, 0.5) by the golden ratio's multiples, one
    # index across every leaf (so no leaf repeats another's), the same for every member (so
    # a member's hint is its own run's, whatever its batch). Sampled normals cost more to
    # compile than the power iteration (measured: 6.1 s of 6.9, the normal's inverse erf
    # inlined per leaf); any vector not orthogonal to the dominant eigenvector will do.
    leaves, treedef = jax.tree.flatten(carry.state)
    run_sizes = [math.prod(leaf.shape[: leaf.ndim - num_batch]) for leaf in leaves]
    offsets = itertools.accumulate(run_sizes, initial=0)
    v = jax.tree.unflatten(treedef, [_spread(leaf, start, num_batch) for leaf, start in zip(leaves, offsets)])

    # J v by a forward difference, one field evaluation per iteration: a jvp compiled 2.2x
    # the field alone (the hint 3.2 s against 1.6 s), and the hint's few digits need no
    # more. Trip 0 has a zero step: it evaluates f(y) itself, so the field is traced once.
    y = carry.state
    eps = jnp.sqrt(jnp.finfo(carry.clock.t.dtype).eps) * (1.0 + norm(y))

    def power(trip, loop):
        v, f_y, _ = loop
        size = norm(v)
        unit = jax.tree.map(lambda leaf: leaf / size, v)
        step = jnp.where(trip == 0, 0.0, eps)
        rate = field(t, jax.tree.map(lambda a, b: a + step * b, y, unit), args)[0]
        f_y = jax.tree.map(lambda old, new: jnp.where(trip == 0, new, old), f_y, rate)

        def slope(new, base, start):
            return jnp.where(trip == 0, start, (new - base) / eps)

        jv = jax.tree.map(slope, rate, f_y, v)
        return jv, f_y, norm(jv)

    _, _, radius = jax.lax.fori_loop(0, iterations + 1, power, (v, y, norm(v)))
    return cfg.dt * radius


stiffness_hint_jit = jax.jit(stiffness_hint, static_argnames=("cfg", "iterations"))


def _spread(leaf, start: int, num_batch: int):
    """``leaf``-shaped entries ``frac((start + k) / golden ratio) - 1/2``, ``k`` the flat index
    of an entry within one run (the trailing ``num_batch`` member axes broadcast)."""
    run_shape = leaf.shape[: leaf.ndim - num_batch]
    index = start + jnp.arange(math.prod(run_shape), dtype=leaf.dtype)
    index = index.reshape(run_shape + (1,) * num_batch)
    return jnp.broadcast_to(jnp.mod(index * 0.6180339887498949, 1.0) - 0.5, leaf.shape)
