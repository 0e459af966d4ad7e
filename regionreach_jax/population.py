"""The tuner: a population of gain settings descends together; one start is a population of
one. :func:`tune` is ``regionreach tune``.

Every member's loss and gradient come from one member-minor ensemble rollout, the sweeps'
layout: members split over the local devices (``shard_map``), stepped ``block_size`` at a
time (``lax.map`` over blocks), through :func:`tuning.make_loss`, i.e. the same
``integrate.solve`` core that ``simulate`` runs. The gradient of the sum of the members'
losses is every member's own gradient (members do not interact). Each member has its own
optax state (``vmap`` over the member axis), non-finite guard and step halving; a member that
meets all claims with margin (loss 0) is frozen, and a block whose members are all frozen
skips its rollout.

With ``robust.perturbations`` every member runs once per seeded initial-condition
perturbation (a lane each, ``member * seeds + seed``) and its loss and gradient are the means
over its lanes.

Why one module of about 780 lines: the tuner's loop, its engine, its starts (draws, a sweep's
best rows, a screen), its checkpoints and its outputs share the population layout; split,
each part would import the others' private helpers.

Unconstrained values ``U`` are a dict by tuned key whose arrays carry the member axis last
(``gains.K``: ``[2, P]``), like every float leaf of a member-minor ``Params``.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import pathlib
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from . import cmaes, ensemble, metrics, simulation
from . import members as members_lib
from . import sweeps as sweep_lib
from .controller import Config, Params
from .integrate import broadcast_members
from .simulation import fig1_claims
from .tuning import (
    SEARCHES,
    Parameter,
    Population,
    TuneSpec,
    _with_values,
    _write_history,
    confirm_horizon,
    holdout_seeds,
    make_loss,
    make_optimizer,
    seeded_starts,
    training_seeds,
    tuned_scenario,
)

# ----------------------------------------------------------------------------- entries


def entries(spec: TuneSpec) -> list[tuple[str, Parameter, int | None]]:
    """``(column, parameter, index)`` of every scalar a population varies: ``gains.K`` with
    two entries gives ``gains.K[0]`` and ``gains.K[1]`` (the sweeps' column names)."""
    out = []
    for parameter, value in zip(spec.parameters, spec.start_values().values()):
        if isinstance(value, list):
            out += [(f"{parameter.key}[{i}]", parameter, i) for i in range(len(value))]
        else:
            out.append((parameter.key, parameter, None))
    return out


def _assemble(spec: TuneSpec, columns: dict[str, np.ndarray]) -> dict:
    """Values by tuned key (member axis last) from values by entry column ``[P]``."""
    out = {}
    for parameter, value in zip(spec.parameters, spec.start_values().values()):
        if isinstance(value, list):
            out[parameter.key] = np.stack([columns[f"{parameter.key}[{i}]"] for i in range(len(value))])
        else:
            out[parameter.key] = np.asarray(columns[parameter.key])
    return out


def to_unconstrained(spec: TuneSpec, values: dict, dtype) -> dict:
    by_key = {p.key: p for p in spec.parameters}
    return {k: jnp.asarray(by_key[k].to_unconstrained(v), dtype) for k, v in values.items()}


def to_values(spec: TuneSpec, u: dict) -> dict:
    by_key = {p.key: p for p in spec.parameters}
    return {k: np.asarray(by_key[k].to_value(jnp.asarray(v))) for k, v in u.items()}


def member_values(values: dict, m: int) -> dict:
    """One member's scenario values (lists for vector keys)."""
    return {k: (v[..., m].tolist() if v.ndim > 1 else float(v[m])) for k, v in values.items()}


def draw(spec: TuneSpec, size: int, seed: int) -> dict:
    """``size`` starting values: member 0 is the file's start, the rest are drawn within
    each entry's range (log-uniform for ``log`` parameters, uniform for ``linear``)."""
    rng = np.random.default_rng(seed)
    start = spec.start_values()
    columns = {}
    for column, parameter, index in entries(spec):
        lo, hi = parameter.draw_range()
        drawn = (
            np.exp(rng.uniform(np.log(lo), np.log(hi), size))
            if parameter.transform == "log"
            else rng.uniform(lo, hi, size)
        )
        value = start[parameter.key]
        drawn[0] = value[index] if index is not None else value
        columns[column] = drawn
    return _assemble(spec, columns)


def flat_points(spec: TuneSpec, u: dict) -> np.ndarray:
    """Unconstrained values by key (member axis last) as points ``[P, D]``, one coordinate
    per entry (:func:`entries`' order): the search's coordinates."""
    columns = [
        np.asarray(u[p.key])[i] if i is not None else np.asarray(u[p.key]) for _, p, i in entries(spec)
    ]
    return np.stack(columns, axis=-1)


def from_points(spec: TuneSpec, points: np.ndarray, dtype) -> dict:
    """The inverse of :func:`flat_points`."""
    columns = {column: points[:, j] for j, (column, _, _) in enumerate(entries(spec))}
    return {k: jnp.asarray(v, dtype) for k, v in _assemble(spec, columns).items()}


# ----------------------------------------------------------------------------- ranking


def claims_score(row: dict, r: float, R: float, tolerance: float) -> float:
    """A claims score from a results row's metrics (0: all four claims hold; a stopped or
    malformed member: inf), to rank sweep members for refinement: the squared relative
    shortfall of each claim, summed."""
    try:
        if row["status"] != "completed":
            return math.inf
        shortfalls = (
            1.0 - float(row["min_distance"]) / r,
            float(row["final_max_violation"]),
            1.0 - float(row["final_min_distance"]) / R,
            float(row["final_max_velocity_error"]) / tolerance - 1.0,
        )
    except (KeyError, TypeError, ValueError):
        return math.inf
    return float(sum(max(0.0, s) ** 2 for s in shortfalls))


def _rank_key(row: dict, rank_by: str, r: float, R: float, tolerance: float):
    if rank_by == "claims":
        return (claims_score(row, r, R, tolerance), _number(row.get("final_max_velocity_error")))
    return (_number(row.get(rank_by)),)


def _number(value) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return math.inf
    return value if math.isfinite(value) else math.inf


def from_results(spec: TuneSpec, path, top: int, rank_by: str = "claims") -> dict:
    """The ``top`` members of a finished sweep's ``results.csv``, ranked by ``rank_by``
    (``claims``: :func:`claims_score`, ties by velocity error; or any metric column,
    ascending), as starting values."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / "results.csv"
    if not path.exists():
        raise ValueError(f"population.init_from: {path} does not exist (run the sweep first)")
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    columns = [column for column, _, _ in entries(spec)]
    if not rows:
        raise ValueError(f"population.init_from: {path} has no rows")
    missing = [c for c in columns if c not in rows[0]]
    if missing:
        axes = [k for k in rows[0] if "." in k and not k.startswith("rk4")]
        raise ValueError(
            f"population.init_from: the sweep's axes {axes} are not the tune parameters' entries "
            f"{columns} (missing {missing})"
        )
    if rank_by != "claims" and rank_by not in rows[0]:
        raise ValueError(f"population.rank_by: {rank_by!r} is neither 'claims' nor a column of {path.name}")
    if top > len(rows):
        raise ValueError(f"population.top: {top} is more than the {len(rows)} rows of {path}")
    data = spec.base.data
    r, R = data["collision"]["r"], data["collision"]["R"]
    ranked = sorted(rows, key=lambda row: _rank_key(row, rank_by, r, R, 0.1))[:top]
    return _assemble(spec, {c: np.array([float(row[c]) for row in ranked]) for c in columns})


# ----------------------------------------------------------------------------- the engine


def _member_spec(leaf):
    return ensemble._member_spec(leaf, False)


CPU_GRADIENT_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA:CPU's options for the population's gradient program: its older loop emitters. Measured
on the 64-member batch of ``benchmarks/gradient_cost.py``: in one process, 1,000 steps, 5
interleaved rounds, the gradient 1.53x faster (1.42-1.58 per round); in fresh processes,
10,000 steps, 1.54x (15.3 against 23.7 s) and 515 against 844 MB peak. Not for the forward
programs: the batched forward moved by 0.94-1.14x (within the noise), single rollouts were
slower (0.76-0.94x). Results move by round-off (a gradient by 2e-13 relative). Since every
loop compiles as one kernel (:mod:`~regionreach_jax.xla_setup`) it makes no difference
(6.5-7.4x the forward either way); it stays for a process that turns the hoisting off."""

_POPULATION_STATIC = ("cfg", "settings", "checkpoint_every", "parameters", "block_size", "mesh", "gradient")


def _population_loss(
    u,
    base: Params,
    frozen,
    *,
    cfg: Config,
    settings,
    checkpoint_every,
    parameters,
    block_size,
    mesh,
    gradient,
):
    loss = make_loss(cfg, settings, checkpoint_every)

    def block(args):
        u_b, base_b, frozen_b = args

        def total(u_b):
            values, terms = loss(_with_values(base_b, u_b, parameters), frozen_b)
            return jnp.sum(jnp.where(frozen_b, 0.0, values)), (values, terms)

        if gradient:
            (_, (values, terms)), grads = jax.value_and_grad(total, has_aux=True)(u_b)
        else:
            _, (values, terms) = total(u_b)
            grads = jax.tree.map(jnp.zeros_like, u_b)
        return values, terms, grads

    def local(u, base, frozen):
        size = frozen.shape[-1]
        count = size // block_size

        def split(leaf):  # [..., size] -> [count, ..., block_size]
            return jnp.moveaxis(leaf.reshape(leaf.shape[:-1] + (count, block_size)), -2, 0)

        def merge(leaf):
            return jnp.moveaxis(leaf, 0, -2).reshape(leaf.shape[1:-1] + (size,))

        def for_blocks(leaf):
            return (
                split(leaf)
                if ensemble._is_member_leaf(leaf)
                else jnp.broadcast_to(leaf, (count,) + leaf.shape)
            )

        out = jax.lax.map(block, (jax.tree.map(split, u), jax.tree.map(for_blocks, base), split(frozen)))
        return jax.tree.map(merge, out)

    specs = (
        jax.tree.map(_member_spec, u),
        jax.tree.map(_member_spec, base),
        _member_spec(frozen),
    )
    members = jax.sharding.PartitionSpec("members")  # values and every term: [P]
    out_specs = (members, members, jax.tree.map(_member_spec, u))
    return jax.shard_map(local, mesh=mesh, in_specs=specs, out_specs=out_specs, check_vma=False)(
        u, base, frozen
    )


_POPULATION_ANY = jax.jit(_population_loss, static_argnames=_POPULATION_STATIC)
_POPULATION_GRADIENT_CPU = jax.jit(
    _population_loss, static_argnames=_POPULATION_STATIC, compiler_options=CPU_GRADIENT_OPTIONS
)


def _population_program(gradient: bool):
    """The jitted :func:`_population_loss` for JAX's default backend (on a CPU, the gradient's
    with :data:`CPU_GRADIENT_OPTIONS`)."""
    return _POPULATION_GRADIENT_CPU if gradient and jax.default_backend() == "cpu" else _POPULATION_ANY


class Engine:
    """Losses (and gradients) of a population of ``size`` members in one compiled program.

    ``engine(u, frozen, gradient=True) -> (values [P], terms {[P]}, grads like u)``. With
    ``seeds`` each member runs once per seeded perturbation of the initial conditions (its
    lanes) and gets the means over them. The lanes are padded to fill the devices and member
    blocks (padding starts frozen)."""

    def __init__(self, spec: TuneSpec, size: int, dtype, *, t_final: float | None = None, seeds=()):
        scenario = spec.base if t_final is None else spec.base.replace(t_final=t_final)
        self.cfg = scenario.config()
        self.seeds = list(seeds)
        self.per_member = max(1, len(self.seeds))
        lanes = size * self.per_member
        devices = jax.local_devices()[:lanes]
        per_device = -(-lanes // len(devices))
        self.mesh = jax.sharding.Mesh(np.array(devices), ("members",))
        chosen = spec.population.block_size if spec.population else None
        if chosen:
            self.block_size = min(chosen, per_device)
        else:
            self.block_size = ensemble.member_block(per_device, lanes=ensemble.lane_count(self.mesh))
        per_device = -(-per_device // self.block_size) * self.block_size
        # On one CPU device, the blocks in a thread per core (ensemble.dispatch_lanes).
        self.threads = ensemble.dispatch_lanes(per_device // self.block_size, self.mesh)
        per_device = -(-per_device // (self.threads * self.block_size)) * self.threads * self.block_size
        self.size, self.lanes, self.padded = size, lanes, per_device * len(devices)
        self._compiled = set()
        params = scenario.params(dtype)
        if self.seeds:
            x0s, v0s = seeded_starts(spec, self.seeds, dtype)
            per_seed = [
                dataclasses.replace(params, init=dataclasses.replace(params.init, x0=x0, v0=v0))
                for x0, v0 in zip(x0s, v0s)
            ]
            self.base = ensemble._pad_members(ensemble.stack_members(per_seed * size), self.padded)
        else:
            self.base = broadcast_members(params, self.padded)
        self.spec = spec
        self.dtype = dtype

    def __call__(self, u: dict, frozen=None, *, gradient: bool = True):
        frozen = np.zeros(self.size, bool) if frozen is None else np.asarray(frozen, bool)
        repeat = self.per_member
        if repeat > 1:  # every member's values on each of its lanes
            u = {key: jnp.repeat(jnp.asarray(v), repeat, axis=-1) for key, v in u.items()}
            frozen = np.repeat(frozen, repeat)
        padded_frozen = np.r_[frozen, np.ones(self.padded - self.lanes, bool)]
        args = (ensemble._pad_members(u, self.padded), self.base, padded_frozen)  # copies of the last member
        options = dict(
            cfg=self.cfg,
            settings=self.spec.loss,
            checkpoint_every=self.spec.checkpoint_every,
            parameters=self.spec.parameters,
            block_size=self.block_size,
            mesh=self.mesh,
            gradient=gradient,
        )
        values, terms, grads = self._run(_population_program(gradient), args, options)

        def per_member(leaf):  # the mean over a member's lanes (exact for one lane)
            leaf = np.asarray(leaf)[..., : self.lanes]
            return leaf.reshape(leaf.shape[:-1] + (self.size, repeat)).mean(axis=-1)

        return per_member(values), jax.tree.map(per_member, terms), jax.tree.map(per_member, grads)

    def _run(self, program, args, options):
        """``program(*args)`` over the padded members, in :attr:`threads` lanes of members side
        by side (each lane's outputs joined along the member axis); the same numbers either way."""
        if self.threads == 1:
            return program(*args, **options)
        share = self.padded // self.threads
        parts = [ensemble._take_members(args, slice(k * share, (k + 1) * share)) for k in range(self.threads)]
        if options["gradient"] not in self._compiled:  # once, here: not once per thread
            program.lower(*parts[0], **options).compile()
            self._compiled.add(options["gradient"])
        outputs = ensemble.side_by_side(
            lambda stop, *part: jax.block_until_ready(program(*part, **options)), parts
        )
        return ensemble._joined(outputs)


# ----------------------------------------------------------------------------- claims of members


def evaluate(spec: TuneSpec, values: dict, dtype, *, t_final: float | None = None) -> list[dict]:
    """Each member's metrics and Fig. 1 claims, from one batched forward run of the sweep
    engine (``ensemble.run_members``); ``t_final`` overrides the horizon (the 30 s check)."""
    scenario = spec.base if t_final is None else spec.base.replace(t_final=t_final)
    size = next(iter(values.values())).shape[-1]
    columns = {key: np.moveaxis(np.asarray(v), -1, 0) for key, v in values.items()}
    params = members_lib.build(scenario, columns, dtype)
    if params is None:  # a key that is not laid into one leaf: resolve each member
        members = [scenario.replace(**member_values(values, m)) for m in range(size)]
        params = ensemble.stack_members([m.params(dtype) for m in members])
    batched = ensemble.run_members(scenario.config(), params)
    out = []
    for m in range(size):
        row = metrics.to_python(
            {k: v[..., m] for k, v in batched.items()}, dt=metrics.fixed_dt(scenario.config())
        )
        claims = fig1_claims(scenario, row)
        out.append({"metrics": row, "claims": [c.held for c in claims], "met": all(c.held for c in claims)})
    return out


# ----------------------------------------------------------------------------- the loop


def fingerprint(spec: TuneSpec, starts: dict) -> str:
    """What a checkpoint must match to be resumed: the tune file, the resolved base
    scenario and the starting population."""
    digest = hashlib.sha256()
    digest.update((spec.source or "").encode())
    digest.update(spec.base.to_toml().encode())
    for key in sorted(starts):
        digest.update(key.encode())
        digest.update(np.ascontiguousarray(np.asarray(starts[key], np.float64)).tobytes())
    return digest.hexdigest()[:16]


@dataclasses.dataclass
class TuneResult:
    """What :func:`tune` returns: the history (a row per member and step), the start and
    final values by key (member axis last), the final losses, the best member; after the
    finish its claims, the tuned scenario and the summary; with held-out seeds, every
    member's mean loss on them at the start and at the end (``holdout``); with
    ``options.confirm_t_final``, the longer run's :func:`evaluate` entry of each member that
    met the claims at the horizon (``confirmed``, by member)."""

    history: list[dict]
    start: dict  # values by key, member axis last
    final: dict
    losses: np.ndarray
    best: int
    claims: list[dict] | None = None
    tuned_scenario: object = None
    summary: dict | None = None
    holdout: dict | None = None
    search: dict | None = None  # how a search chose the starts (``cma-es``), if one did
    confirmed: dict | None = None


def _member_fields(member, value, terms, values) -> dict:
    """A member's loss, loss terms and values (an entry per column), for a history row."""
    row = {"member": member, "loss": float(value)}
    row |= {name: float(v[member]) for name, v in terms.items() if name != "completed"}
    row["completed"] = bool(terms["completed"][member] >= 0.5)
    for key, v in member_values(values, member).items():
        row |= {f"{key}[{i}]": x for i, x in enumerate(v)} if isinstance(v, list) else {key: v}
    return row


def _row(step, member, value, terms, values, grad_norm, lr_scale, rejected, frozen) -> dict:
    row = {"step": step} | _member_fields(member, value, terms, values)
    row |= {"grad_norm": float(grad_norm), "lr_scale": float(lr_scale), "rejected": int(rejected)}
    row["frozen"] = bool(frozen)
    return row


def _member_norms(grads: dict) -> np.ndarray:
    return np.sqrt(sum(np.sum(np.asarray(g) ** 2, axis=tuple(range(np.ndim(g) - 1))) for g in grads.values()))


def _finite_members(values, grads) -> np.ndarray:
    ok = np.isfinite(values)
    for g in grads.values():
        ok &= np.all(np.isfinite(np.asarray(g)), axis=tuple(range(np.ndim(g) - 1)))
    return ok


def tune_population(
    spec: TuneSpec,
    out_dir=None,
    *,
    starts: dict | None = None,
    steps: int | None = None,
    dtype=None,
    progress: bool = False,
    max_steps: int | None = None,
    finish: bool = True,
    budget_s: float | None = None,
    known: tuple | None = None,
    origin: dict | None = None,
) -> TuneResult:
    """Descend every member of a population at once (see the module docstring).

    ``starts``: starting values (member axis last); default from ``spec.population``
    (``size`` draws, or ``init_from``), or without one the file's own start. With ``out_dir``
    the state is saved after every step (``checkpoint.npz`` with the fingerprint of the tune
    file, the base scenario and the starts; ``history.csv``) and a rerun resumes to the
    identical history; a checkpoint of another tune is refused. ``max_steps`` stops after
    that many new steps (to test resumption); ``budget_s`` stops once that much wall time
    has passed (benchmarks). ``known = (losses, terms)``: the starts' losses, already
    rolled out by a search; when they meet ``stop_when_met`` (or the budget is spent) no
    gradient is computed. ``origin``: how the starts were chosen (the summary's ``search``).
    At the end (``finish``): ``population.csv``, ``tuned.toml`` (the best member),
    ``tune_summary.json``, ``final_metrics.json``, ``loss_curve.png``, ``before_after.png``.
    """
    import time

    clock0 = time.perf_counter()
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    steps = steps or spec.steps
    population = spec.population
    if starts is None:
        if population is not None and population.screen:
            raise ValueError("population.screen: run screen_then_refine (tune does)")
        starts = single_start(spec) if population is None else _population_starts(spec, population)
    size = next(iter(starts.values())).shape[-1]
    u = to_unconstrained(spec, starts, dtype)
    engine = Engine(spec, size, dtype, seeds=training_seeds(spec))
    optimizer = make_optimizer(spec)
    init = jax.vmap(optimizer.init, in_axes=-1, out_axes=-1)
    update = jax.jit(jax.vmap(optimizer.update, in_axes=-1, out_axes=-1))
    opt_state = init(u)
    step, lr_scale, frozen = 0, np.ones(size), np.zeros(size, bool)
    history: list[dict] = []
    out = pathlib.Path(out_dir) if out_dir is not None else None
    stamp = fingerprint(spec, starts)
    checkpoint = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        checkpoint = out / "checkpoint.npz"
        if checkpoint.exists():
            step, u, opt_state, lr_scale, frozen = _load(checkpoint, stamp, (u, opt_state))
            history = [row for row in _read_history(out / "history.csv") if row["step"] <= step]
        (out / "tune.toml").write_text(spec.source or "")
        (out / "base_scenario.toml").write_text(spec.base.to_toml())
    stop_when_met = population.stop_when_met if population else 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=step, desc=f"tune {size} members", unit="step")
    # Every member once, the frozen ones of a resumed run included: a frozen member's rollout
    # is skipped, and it must start from its real loss (0), not from a skipped run's.
    settled = None  # the starts' known losses, when there is nothing to descend
    if known is not None and not history:
        spent = budget_s is not None and time.perf_counter() - clock0 > budget_s
        if spent or (stop_when_met and int(np.sum(np.asarray(known[0]) <= 0.0)) >= stop_when_met):
            settled = (np.asarray(known[0]), dict(known[1]))
    if settled is None:
        values, terms, grads = engine(u, np.zeros_like(frozen))
        check_start(values, grads, frozen)
    else:
        (values, terms), grads = settled, None
    if not history:
        history += _rows(0, values, terms, to_values(spec, u), grads, lr_scale, np.zeros(size), frozen)
    new_steps = 0
    while step < steps:
        frozen = frozen | (values <= 0.0)  # loss 0: every claim holds with margin
        if stop_when_met and int(np.sum(values <= 0.0)) >= stop_when_met:
            break
        if budget_s is not None and time.perf_counter() - clock0 > budget_s:
            break
        if max_steps is not None and new_steps >= max_steps:
            break
        point = (u, opt_state, values, terms, grads)
        (u, opt_state, values, terms, grads), lr_scale, ok = guarded_step(
            engine, update, point, lr_scale, frozen
        )
        step += 1
        new_steps += 1
        history += _rows(step, values, terms, to_values(spec, u), grads, lr_scale, ~ok, frozen)
        if checkpoint is not None:
            _save(checkpoint, stamp, step, u, opt_state, lr_scale, frozen)
            _write_history(history, out / "history.csv")
        _advance(bar, values)
    if bar is not None:
        bar.close()
    if checkpoint is not None:
        _write_history(history, out / "history.csv")
    final = to_values(spec, u)
    best = int(np.argmin(values))
    result = TuneResult(history, starts, final, values, best, search=origin)
    if max_steps is not None and step < steps and new_steps >= max_steps:
        return result  # interrupted on purpose: the checkpoint holds the state
    if spec.holdout:  # the same members on initial conditions they were not tuned on
        held = Engine(spec, size, dtype, seeds=holdout_seeds(spec))
        before = held(to_unconstrained(spec, starts, dtype), gradient=False)[0]
        result.holdout = {
            "seeds": holdout_seeds(spec),
            "loss_start": before.tolist(),
            "loss_tuned": held(u, gradient=False)[0].tolist(),
        }
    if finish:
        _finish(spec, result, out, dtype)
    return result


def single_start(spec: TuneSpec) -> dict:
    """The tune file's own start as a population of one (member axis last)."""
    return {key: np.asarray(value, float)[..., None] for key, value in spec.start_values().items()}


def _population_starts(spec: TuneSpec, population: Population) -> dict:
    if population.init_from:
        return from_results(spec, population.init_from, population.top, population.rank_by)
    return draw(spec, population.size, population.seed)


def check_start(values, grads, frozen) -> None:
    """Every member not frozen must start from a finite loss and gradient."""
    bad = np.flatnonzero(~(_finite_members(values, grads) | frozen))
    if bad.size:
        raise FloatingPointError(
            f"members {bad.tolist()}: the starting point gives a non-finite loss or gradient"
        )


def guarded_step(engine, update, point, lr_scale, frozen):
    """One optimiser step of every member not frozen, guarded: a member whose new point gives
    a non-finite loss or gradient goes back and halves its step size for its next step; the
    others move.

    ``point = (u, opt_state, values, terms, grads)`` (member axis last); ``engine(u, frozen)
    -> (values, terms, grads)``; ``update``: the optimiser's update, vmapped over members.
    Returns ``(point, lr_scale, accepted)``."""
    u, opt_state, values, terms, grads = point
    dtype = np.asarray(values).dtype
    updates, new_state = update(grads, opt_state, u)
    trial = _choose(~frozen, _moved(u, updates, jnp.asarray(lr_scale, dtype)), u)
    t_values, t_terms, t_grads = engine(trial, frozen)
    ok = _finite_members(t_values, t_grads) | frozen
    # A frozen member's rollout is skipped (its lanes report a run of length 0), so it keeps
    # the loss, terms and point it was frozen with.
    moved = ok & ~frozen
    u, opt_state = _choose(moved, trial, u), _choose(moved, new_state, opt_state)
    values = np.where(moved, t_values, values)
    terms = {k: np.where(moved, t_terms[k], terms[k]) for k in terms}
    grads = {k: np.where(moved, np.asarray(t_grads[k]), np.asarray(grads[k])) for k in grads}
    return (u, opt_state, values, terms, grads), np.where(ok, lr_scale, 0.5 * lr_scale), ok


def _moved(u, updates, scale):
    return jax.tree.map(lambda p, d: p + scale * d, u, updates)


def _choose(mask, new, old):
    """Per member (the trailing axis): ``new`` where ``mask``, else ``old``."""
    mask = jnp.asarray(mask)
    return jax.tree.map(lambda a, b: jnp.where(mask, a, b), new, old)


def _rows(step, values, terms, member_vals, grads, lr_scale, rejected, frozen) -> list[dict]:
    norms = np.full(len(values), np.nan) if grads is None else _member_norms(grads)  # None: not computed
    return [
        _row(step, m, values[m], terms, member_vals, norms[m], lr_scale[m], rejected[m], frozen[m])
        for m in range(len(values))
    ]


def confirm_members(spec: TuneSpec, values: dict, met: list[bool], dtype) -> dict | None:
    """With ``options.confirm_t_final``: the members meeting every claim at the horizon
    (``met``) rerun over that longer run in one batched forward run, ``{member: its
    evaluate entry}``; ``None`` without it."""
    if spec.confirm_t_final is None:
        return None
    members = [m for m, ok in enumerate(met) if ok]
    if not members:
        return {}
    subset = {key: np.asarray(v)[..., members] for key, v in values.items()}
    return dict(zip(members, evaluate(spec, subset, dtype, t_final=spec.confirm_t_final)))


def choose_member(losses, met: list[bool], confirmed: dict | None = None) -> int:
    """The tuned member: the lowest loss (then the lowest index) among the members that meet
    every claim at the tune horizon and, where ``confirmed`` (member -> its :func:`evaluate`
    entry over ``options.confirm_t_final``) holds them, over that longer run too; failing
    that, among those meeting them at the horizon; failing that, among all."""
    everyone = range(len(met))
    at_horizon = [m for m in everyone if met[m]]
    held = [m for m in at_horizon if confirmed and confirmed.get(m, {}).get("met")]
    return min(held or at_horizon or everyone, key=lambda m: (float(losses[m]), m))


def _finish(spec: TuneSpec, result: TuneResult, out, dtype):
    """Claims of every member at the horizon (and over ``options.confirm_t_final``); the
    best member (:func:`choose_member`) rerun by ``simulate``; the output files."""
    from .simulation import simulate

    claims = evaluate(spec, result.final, dtype)
    met = [c["met"] for c in claims]
    confirmed = confirm_members(spec, result.final, met, dtype)
    result.best = choose_member(result.losses, met, confirmed)
    result.claims = claims
    result.confirmed = confirmed
    best_values = member_values(result.final, result.best)
    scenario = tuned_scenario(spec, best_values)
    result.tuned_scenario = scenario
    after = simulate(scenario, dtype=dtype)
    result.summary = {
        "members": len(claims),
        "members_meeting_all_claims": sum(met),
        "best_member": result.best,
        "best_loss": float(result.losses[result.best]),
        "start": member_values(result.start, result.best),
        "tuned": best_values,
        "metrics": after.metrics,
        "claims": {c.text: bool(c.held) for c in fig1_claims(scenario, after.metrics)},
        "steps": max(row["step"] for row in result.history),
    }
    if result.search:  # the search's members start from the file: show that start
        result.summary["search"] = result.search
        result.summary["refined_from"] = result.summary["start"]
        result.summary["start"] = spec.start_values()
    if confirmed is not None:
        chosen = confirmed.get(result.best)
        result.summary["confirm"] = {
            "t_final": spec.confirm_t_final,
            "members_checked": len(confirmed),
            "members_meeting_all_claims": sum(c["met"] for c in confirmed.values()),
            "best_meets_all_claims": None if chosen is None else chosen["met"],
            "best_metrics": None if chosen is None else chosen["metrics"],
        }
    if result.holdout:
        result.summary["holdout"] = {
            "seeds": result.holdout["seeds"],
            "loss_start": result.holdout["loss_start"][result.best],
            "loss_tuned": result.holdout["loss_tuned"][result.best],
        }
    if out is None:
        return
    from . import plotting
    from .simulation import simulate as rerun

    scenario.save(out / "tuned.toml")
    (out / "final_metrics.json").write_text(json.dumps(after.metrics, indent=2) + "\n")
    (out / "tune_summary.json").write_text(json.dumps(result.summary, indent=2) + "\n")
    _write_population(out / "population.csv", spec, result)
    best_history = [row for row in result.history if row["member"] == result.best]
    search_rows = _read_history(out / "search" / "history.csv") if result.search else None
    plotting.loss_curve(best_history, out / "loss_curve.png", search=search_rows)
    plotting.before_after(rerun(spec.base, dtype=dtype), after, out / "before_after.png")


def _write_population(path, spec: TuneSpec, result: TuneResult):
    rows = []
    for m, c in enumerate(result.claims):
        row = {"member": m, "loss": float(result.losses[m]), "met_all_claims": c["met"]}
        if result.confirmed is not None:  # blank: not rerun (it missed a claim at the horizon)
            longer = result.confirmed.get(m)
            row[f"met_all_claims_{spec.confirm_t_final:g}s"] = "" if longer is None else longer["met"]
        for prefix, vals in (("start", result.start), ("end", result.final)):
            for key, v in member_values(vals, m).items():
                if isinstance(v, list):
                    row |= {f"{prefix}:{key}[{i}]": x for i, x in enumerate(v)}
                else:
                    row[f"{prefix}:{key}"] = v
        for name, held in zip(
            ("claim_distance", "claim_inside", "claim_spacing", "claim_velocity"), c["claims"]
        ):
            row[name] = held
        for key in (
            "status",
            "min_distance",
            "fraction_inside_final",
            "final_min_distance",
            "final_max_velocity_error",
        ):
            row[key] = c["metrics"][key]
        rows.append(row)
    _write_history(rows, path)


def _read_history(path: pathlib.Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    ints, bools = ("step", "generation", "member", "rejected"), ("completed", "frozen")
    return [
        {k: int(v) if k in ints else (v == "True") if k in bools else float(v) for k, v in row.items()}
        for row in rows
    ]


def _save(path: pathlib.Path, stamp, step, u, opt_state, lr_scale, frozen):
    leaves = jax.tree.leaves((u, opt_state))
    tmp = path.with_suffix(".tmp.npz")
    meta = json.dumps({"fingerprint": stamp, "step": step})
    np.savez(tmp, *[np.asarray(leaf) for leaf in leaves], lr_scale=lr_scale, frozen=frozen, meta=meta)
    tmp.replace(path)


def _load(path: pathlib.Path, stamp, template):
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
        if meta.get("fingerprint") != stamp:
            raise ValueError(
                f"{path}: this checkpoint belongs to another tune (a different tune file, base scenario "
                "or starting population); use another --out folder, or delete the checkpoint to start over"
            )
        like = jax.tree.leaves(template)
        leaves = [jnp.asarray(data[f"arr_{i}"], dtype=jnp.asarray(t).dtype) for i, t in enumerate(like)]
        lr_scale, frozen = data["lr_scale"], data["frozen"]
    u, opt_state = jax.tree.unflatten(jax.tree.structure(template), leaves)
    return meta["step"], u, opt_state, lr_scale, frozen


def screen(
    spec: TuneSpec, members: int, out_dir, *, seed: int = 0, dtype=None, progress=False
) -> pathlib.Path:
    """A random sweep of ``members`` over the parameters' ranges through the sweep engine
    (resumable chunks in ``out_dir``); returns its ``results.csv``."""
    axes = {}
    for column, parameter, _ in entries(spec):
        lo, hi = parameter.draw_range()
        axes[column] = {"loguniform" if parameter.transform == "log" else "uniform": [lo, hi]}
    # Judged by RK4, as the tuner's rollouts are: a start RK4 cannot run is no start.
    data = dict(spec.sweep_base, mode="random", samples=members, seed=seed, axes=axes, recheck=False)
    base_dir = pathlib.Path(spec.base_dir) if spec.base_dir else None
    sweep_spec = sweep_lib.parse_sweep(data, source=json.dumps(data), base_dir=base_dir)
    out = pathlib.Path(out_dir)
    sweep_lib.sweep(sweep_spec, out, dtype=dtype, progress=progress)
    return out / "results.csv"


SEARCH_SIGMA = 0.25
"""CMA-ES's first spread, as a fraction of each entry's draw range (its width in unconstrained
coordinates; 4 for a logit coordinate drawn over its bounds, whose ends are infinite)."""


def _spreads(spec: TuneSpec) -> np.ndarray:
    widths = []
    for _, parameter, _ in entries(spec):
        if parameter.range is None and parameter.bounds is not None:
            widths.append(4.0)
            continue
        lo, hi = (parameter.to_unconstrained(v) for v in parameter.draw_range())
        widths.append(abs(float(hi) - float(lo)))
    return np.asarray(widths)


def cma_search(
    spec: TuneSpec,
    rollouts: int,
    out_dir=None,
    *,
    popsize: int = 32,
    seed: int = 0,
    dtype=None,
    enough: int = 1,
    budget_s: float | None = None,
    progress: bool = False,
) -> dict:
    """CMA-ES (:mod:`cmaes`) on the forward claims loss, in the tune file's unconstrained
    coordinates, from the file's start: one generation of ``popsize`` members is one batched
    forward rollout (:class:`Engine`, no gradient), for at most ``rollouts`` members, until
    ``enough`` members have loss 0 or ``budget_s`` has passed.

    With ``out_dir`` the search saves its state after every generation (``checkpoint.npz``,
    ``history.csv``: a row per member) and a rerun resumes it to the identical history.
    Returns every member it rolled out: ``{"points" [K, D], "losses" [K], "terms" {[K]},
    "generations", "sigma"}``."""
    import time

    clock0 = time.perf_counter()
    dtype = jnp.dtype(dtype or jnp.result_type(float))
    start = flat_points(spec, to_unconstrained(spec, single_start(spec), dtype))[0]
    state = cmaes.init(start, _spreads(spec), sigma=SEARCH_SIGMA, popsize=popsize, seed=seed)
    stamp = fingerprint(spec, {"start": start, "popsize": np.array([popsize]), "seed": np.array([seed])})
    points, losses, terms, history = np.zeros((0, start.size)), np.zeros(0), {}, []
    out = pathlib.Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        if (out / "checkpoint.npz").exists():
            state, points, losses, terms = _load_search(out / "checkpoint.npz", stamp)
            history = [r for r in _read_history(out / "history.csv") if r["generation"] < state.generation]
    generations = -(-rollouts // popsize)
    engine = Engine(spec, popsize, dtype, seeds=training_seeds(spec))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(
            total=generations, initial=state.generation, desc=f"cma-es {popsize} a generation", unit="gen"
        )
    while state.generation < generations and int(np.sum(losses <= 0.0)) < enough:
        if budget_s is not None and time.perf_counter() - clock0 > budget_s:
            break
        trial = cmaes.ask(state)
        t_losses, t_terms, _ = engine(from_points(spec, trial, dtype), gradient=False)
        history += _search_rows(spec, state, trial, t_losses, t_terms, dtype)
        state = cmaes.tell(state, trial, t_losses)
        points, losses = np.concatenate([points, trial]), np.concatenate([losses, t_losses])
        terms = {k: np.concatenate([terms.get(k, np.zeros(0)), np.asarray(v)]) for k, v in t_terms.items()}
        if out is not None:
            _save_search(out / "checkpoint.npz", stamp, state, points, losses, terms)
            _write_history(history, out / "history.csv")
        _advance(bar, losses)
    if bar is not None:
        bar.close()
    return {
        "points": points,
        "losses": losses,
        "terms": terms,
        "generations": state.generation,
        "sigma": state.sigma,
    }


def _advance(bar, losses):
    """One step (or generation) more on the progress bar, with the best loss so far."""
    if bar is not None:
        bar.update(1)
        bar.set_postfix_str(f"best {np.min(losses):.4g}, {int(np.sum(losses <= 0))} meet")


def _search_rows(spec, state, trial, losses, terms, dtype) -> list[dict]:
    values = to_values(spec, from_points(spec, trial, dtype))
    return [
        {"generation": state.generation}
        | _member_fields(m, losses[m], terms, values)
        | {"sigma": state.sigma}
        for m in range(len(losses))
    ]


def _save_search(path: pathlib.Path, stamp, state, points, losses, terms):
    tmp = path.with_suffix(".tmp.npz")
    arrays = {f"state_{k}": v for k, v in state.to_arrays().items()}
    arrays |= {f"terms_{k}": v for k, v in terms.items()}
    np.savez(tmp, points=points, losses=losses, meta=json.dumps({"fingerprint": stamp}), **arrays)
    tmp.replace(path)


def _load_search(path: pathlib.Path, stamp):
    with np.load(path) as data:
        if json.loads(str(data["meta"])).get("fingerprint") != stamp:
            raise ValueError(
                f"{path}: this search belongs to another tune (a different tune file, base scenario, "
                "popsize or seed); use another --out folder, or delete it to start over"
            )
        state = cmaes.State.from_arrays({k[6:]: data[k] for k in data.files if k.startswith("state_")})
        terms = {k[6:]: np.array(data[k]) for k in data.files if k.startswith("terms_")}
        return state, np.array(data["points"]), np.array(data["losses"]), terms


def from_search(spec: TuneSpec, found: dict, top: int, dtype) -> tuple[dict, tuple]:
    """The ``top`` lowest-loss members a search rolled out (ties: the earlier first), as
    starting values, with their ``(losses, terms)``."""
    if top > len(found["losses"]):
        raise ValueError(
            f"population.top: {top} is more than the {len(found['losses'])} members the search rolled out"
        )
    losses = np.where(np.isfinite(found["losses"]), found["losses"], np.inf)
    order = np.argsort(losses, kind="stable")[:top]
    starts = to_values(spec, from_points(spec, found["points"][order], dtype))
    return starts, (found["losses"][order], {k: v[order] for k, v in found["terms"].items()})


def screen_then_refine(
    spec: TuneSpec,
    out_dir=None,
    *,
    members: int,
    dtype=None,
    progress=False,
    search: str | None = None,
    budget_s: float | None = None,
    **kwargs,
) -> TuneResult:
    """``regionreach tune FILE --screen N``: a search of ``members`` rollouts, then the
    gradient refinement of its ``population.top`` best members.

    ``search`` (default ``population.search``): ``cma-es`` (:func:`cma_search`, in
    ``OUT/search``; it stops once the refinement has nothing left to do: ``top`` members,
    or ``stop_when_met`` of them, with loss 0), or ``random`` (a random sweep over the
    parameters' ranges in ``OUT/screen``, ranked by ``population.rank_by``). Both resume.
    ``budget_s`` bounds the search and the refinement together."""
    import time

    clock0 = time.perf_counter()
    population = spec.population or Population()
    search = search or population.search
    if search not in SEARCHES:  # the Python API's argument (files and the CLI are checked)
        raise ValueError(f"--search {search!r}: expected one of {', '.join(SEARCHES)}")
    if members < population.top:
        raise ValueError(
            f"--screen {members}: too few members to pick the top {population.top} from "
            f"(population.top); screen at least {population.top}"
        )
    out = pathlib.Path(out_dir) if out_dir is not None else None
    known = origin = None
    if search == "cma-es":
        dtype = jnp.dtype(dtype or jnp.result_type(float))
        enough = min(population.top, population.stop_when_met or population.top)
        found = cma_search(
            spec,
            members,
            out / "search" if out is not None else None,
            popsize=population.popsize,
            seed=population.seed,
            dtype=dtype,
            enough=enough,
            budget_s=budget_s,
            progress=progress,
        )
        starts, known = from_search(spec, found, population.top, dtype)
        origin = {
            "method": "cma-es",
            "rollouts": len(found["losses"]),
            "generations": found["generations"],
            "popsize": population.popsize,
            "best_loss": float(np.min(found["losses"])),
            "members_with_loss_0": int(np.sum(found["losses"] <= 0.0)),
        }
    else:
        screen_dir = out / "screen" if out is not None else pathlib.Path(tempfile.mkdtemp(prefix="screen"))
        table = screen(spec, members, screen_dir, seed=population.seed, dtype=dtype, progress=progress)
        starts = from_results(spec, table, population.top, population.rank_by)
        origin = {"method": "random", "rollouts": members}
    if budget_s is not None:
        budget_s -= time.perf_counter() - clock0
    return tune_population(
        dataclasses.replace(spec, population=population),
        out,
        starts=starts,
        dtype=dtype,
        progress=progress,
        budget_s=budget_s,
        known=known,
        origin=origin,
        **kwargs,
    )


def summary_lines(result: TuneResult) -> list[str]:
    s = result.summary
    lines = []
    if "search" in s:
        found = s["search"]
        lines.append(f"search: {found['method']}, {found['rollouts']} rollouts")
        if found["method"] == "cma-es":
            lines[-1] += (
                f" ({found['generations']} generations of {found['popsize']}), best loss "
                f"{found['best_loss']:.4g}, {found['members_with_loss_0']} with loss 0"
            )
    lines += [
        f"{s['members']} members, {s['steps']} gradient steps: {s['members_meeting_all_claims']} meet all "
        "four claims at the tune horizon",
        f"best member {s['best_member']}: loss {s['best_loss']:.4g}",
    ]
    for key in s["tuned"]:
        lines.append(f"  {key}: {s['start'][key]} -> {s['tuned'][key]}")
    if "confirm" in s:
        c = s["confirm"]
        verdict = {True: "the best meets them", False: "the best does not", None: "none to rerun"}
        lines.append(
            f"rerun over {c['t_final']:g} s: {c['members_meeting_all_claims']} of the "
            f"{c['members_checked']} members meeting all claims at the horizon still meet them; "
            + verdict[c["best_meets_all_claims"]]
        )
    if "holdout" in s:
        held = s["holdout"]
        lines.append(
            f"held-out seeds {held['seeds']}: loss {held['loss_start']:.4g} -> {held['loss_tuned']:.4g}"
        )
    m = s["metrics"]
    lines.append(
        f"tuned rerun: {m['status']}; min distance {m['min_distance']:.3g}, inside "
        f"{m['fraction_inside_final']:.3g}, final min distance {m['final_min_distance']:.3g}, "
        f"velocity error {m['final_max_velocity_error']:.3g}; claims "
        + (
            "all hold"
            if all(s["claims"].values())
            else "fail: " + "; ".join(k for k, v in s["claims"].items() if not v)
        )
    )
    return lines


def tune(
    spec: TuneSpec,
    out_dir=None,
    *,
    screen: int | None = None,
    search: str | None = None,
    confirm_t_final: float | None = None,
    **kwargs,
) -> TuneResult:
    """``regionreach tune FILE --out DIR [--screen N] [--search cma-es|random]
    [--confirm-t-final T]``: the one tuner.

    Search then refine (``--screen N`` or ``population.screen`` rollouts of the search:
    CMA-ES by default, see :func:`screen_then_refine`); or refine the file's
    ``[population]`` (draws or ``init_from``); or, without one, the file's own start as a
    population of one. ``confirm_t_final`` overrides ``options.confirm_t_final`` (the members
    meeting every claim at the horizon rerun over that long; the choice prefers those that
    still meet them). ``kwargs`` go to :func:`tune_population` (``steps``, ``dtype``,
    ``progress``, ``max_steps``, ``finish``, ``budget_s``, ``starts``)."""
    dtype = jnp.dtype(kwargs.get("dtype") or jnp.result_type(float))
    simulation.warn_if_roundoff_bound(spec.base.config(), dtype)
    if confirm_t_final is not None:
        value = confirm_horizon(confirm_t_final, spec.base, "--confirm-t-final")
        spec = dataclasses.replace(spec, confirm_t_final=value)
    screen = screen if screen is not None else (spec.population.screen if spec.population else 0) or None
    if screen is not None:
        return screen_then_refine(spec, out_dir, members=screen, search=search, **kwargs)
    if search is not None:
        raise ValueError("--search: a search needs its size (--screen N or population.screen)")
    return tune_population(spec, out_dir, **kwargs)


__all__ = [
    "tune",
    "tune_population",
    "screen_then_refine",
    "cma_search",
    "TuneResult",
    "Engine",
    "evaluate",
    "confirm_members",
    "choose_member",
    "guarded_step",
]
