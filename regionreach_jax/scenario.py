"""Scenario files (TOML or JSON) and presets, validated into ``(Config, Params)``.

A scenario is everything one simulation needs; the format is documented in the README
("Scenario files"). Every key is read and validated: an unknown key, a wrong shape or an
impossible value raises ``ValueError`` naming the key. Optional keys default to the paper's
Section 3 example, so the ``paper`` preset is the empty scenario.

:class:`Scenario` holds the *resolved* scenario: a plain nested dict with every default
filled in, which is what :meth:`Scenario.to_toml` writes back so a result can be rerun
exactly.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import pathlib
import tomllib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from . import graph as graph_lib
from . import regions, robots
from .controller import (
    AUTO_NEIGHBOR_LIST_FROM,
    COUPLINGS,
    GAIN_LAWS,
    INTERACTIONS,
    RHO_MODES,
    RK4_STAGES,
    Config,
    InitialConditions,
    Modifications,
    Params,
)
from .solvers import SOLVERS, StepControl

PAPER_X0 = [
    [-1.0, 1.0],
    [-1.0, -1.0],
    [1.0, 1.0],
    [1.0, -1.0],
    [-2.0, 2.0],
    [-2.0, -2.0],
    [2.0, 2.0],
    [2.0, -2.0],
]
# [C5]: the paper lists four initial velocities for eight robots; the list repeats.
PAPER_V0 = [[0.0, -2.0], [0.0, 2.0], [0.0, -2.0], [0.0, 2.0]] * 2

GRAPH_KINDS = ("ring", "path", "complete", "star", "knn", "geometric", "edges")

MODIFICATION_NUMBERS = (
    "estimator_kappa",
    "rho_min",
    "gain_min",
    "gain_max",
    "projection_width",
    "sigma",
    "region_margin",
    "repulsion_range",
)


class _Table:
    """Reads one table of a scenario, remembering which keys were used (to reject others)."""

    def __init__(self, data: Any, path: str):
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ValueError(f"{path or 'scenario'}: expected a table, got {type(data).__name__}")
        self.data, self.path, self.used = data, path, set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name, default=None):
        self.used.add(name)
        return self.data.get(name, default)

    def number(self, name, default, *, positive=False, nonnegative=False, integer=False):
        value = self.raw(name, default)
        return _number(value, self.key(name), positive=positive, nonnegative=nonnegative, integer=integer)

    def boolean(self, name, default: bool) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise ValueError(f"{self.key(name)}: expected true or false, got {value!r}")
        return value

    def string(self, name, default, choices):
        value = self.raw(name, default)
        if value not in choices:
            raise ValueError(f"{self.key(name)}: {value!r} is not one of {list(choices)}")
        return value

    def array(self, name, default, shapes, *, positive=False, nonnegative=False):
        """A numeric array whose shape is one of ``shapes`` (tuples; ``None`` entries are free)."""
        value = self.raw(name, default)
        key = self.key(name)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{key}: expected an array of numbers, got {value!r}") from None
        if not any(_shape_matches(arr.shape, s) for s in shapes):
            want = " or ".join(str(tuple("any" if d is None else d for d in s)) for s in shapes)
            raise ValueError(f"{key}: expected shape {want}, got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{key}: every entry must be a finite number, got {value!r}")
        if positive and np.any(arr <= 0):
            raise ValueError(f"{key}: every entry must be > 0, got {value!r}")
        if nonnegative and np.any(arr < 0):
            raise ValueError(f"{key}: every entry must be >= 0, got {value!r}")
        return arr.tolist()

    def table(self, name) -> _Table:
        self.used.add(name)
        return _Table(self.data.get(name), self.key(name))

    def finish(self):
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ValueError(f"{self.key(unknown[0])}: unknown key (known here: {sorted(self.used)})")


def _shape_matches(shape, pattern) -> bool:
    return len(shape) == len(pattern) and all(p is None or p == s for s, p in zip(shape, pattern))


def _number(value, key, *, positive=False, nonnegative=False, integer=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{key}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{key}: must be a finite number, got {value!r}")
    if integer and value != int(value):
        raise ValueError(f"{key}: expected an integer, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{key}: must be > 0, got {value!r}")
    if nonnegative and value < 0:
        raise ValueError(f"{key}: must be >= 0, got {value!r}")
    return int(value) if integer else float(value)


def _resolve_constraint(table: _Table, dim: int) -> dict:
    shape = table.string("shape", "circle", regions.SHAPES)
    out = {"shape": shape}
    takes = {
        "circle": "radius",
        "ball": "radius",
        "ellipse": "axes",
        "ellipsoid": "axes",
        "halfspace": "normal",
    }
    article = "an" if shape[0] in "aeiou" else "a"
    for key in ("radius", "axes", "normal"):
        if key != takes[shape] and table.has(key):
            raise ValueError(f"{table.key(key)}: {article} {shape} takes {takes[shape]}, not {key}")
    if shape in regions.ROUND:
        out["radius"] = table.number("radius", 1.0, positive=True)
    elif not table.has(takes[shape]):
        example = ", ".join(f"a{c + 1}" for c in range(dim))
        raise ValueError(f"{table.key(takes[shape])}: {article} {shape} needs {takes[shape]} = [{example}]")
    elif shape in regions.ELLIPTIC:
        out["axes"] = table.array("axes", None, [(dim,)], positive=True)
    else:
        out["normal"] = table.array("normal", None, [(dim,)])
        if not np.any(out["normal"]):
            raise ValueError(f"{table.key('normal')}: a half-space's normal must not be zero")
    if shape == "halfspace":
        out["offset"] = table.number("offset", 0.0)  # b in n̂ · (x - x_0) <= b
    else:
        out["offset"] = table.array("offset", [0.0] * dim, [(dim,)])
    table.finish()
    return out


REFERENCE_AXES = ("speed", "amplitude", "omega", "phase")


def reference_kind(reference: dict) -> str:
    """The config's reference kind: ``sine_axes`` where a sine reference gives any of its
    numbers per axis (a list), else the file's ``kind``."""
    if reference["kind"] == "sine" and any(isinstance(reference[key], list) for key in REFERENCE_AXES):
        return "sine_axes"
    return reference["kind"]


def reference_numbers(reference: dict, dim: int) -> dict:
    """A resolved ``region.reference`` as ``ReferenceParams`` holds it: numbers for the
    paper's form (``sine``, ``static``), per-axis lists of length ``dim`` for ``sine_axes``,
    where a number given beside lists is the paper's form of that one key (``speed`` on axis
    0, ``amplitude`` on axis 1, or axis 0 in 1-D; ``omega`` and ``phase`` on every axis)."""
    if reference_kind(reference) != "sine_axes":
        return {key: float(reference[key]) for key in REFERENCE_AXES} | {"offset": list(reference["offset"])}
    out = {}
    for key in REFERENCE_AXES:
        value = reference[key]
        if isinstance(value, list):
            out[key] = [float(v) for v in value]
        elif key in ("speed", "amplitude"):
            axis = 0 if key == "speed" or dim == 1 else 1
            out[key] = [float(value) if c == axis else 0.0 for c in range(dim)]
        else:
            out[key] = [float(value)] * dim
    out["offset"] = list(reference["offset"])
    return out


def _vector_or_number(table: _Table, name: str, default, dim: int):
    if isinstance(table.data.get(name, default), list):
        return table.array(name, default, [(dim,)])
    return table.number(name, default)


def resolve(data: dict) -> dict:
    """Validate a scenario dict and return it with every default filled in.

    Raises:
      ValueError: naming the offending key.
    """
    top = _Table(copy.deepcopy(data), "")
    out: dict[str, Any] = {}
    name = top.raw("name", "paper")
    if not isinstance(name, str):
        raise ValueError(f"name: expected a string, got {name!r}")
    out["name"] = name
    out["t_final"] = top.number("t_final", 30.0, positive=True)
    out["dt"] = top.number("dt", 0.001, positive=True)
    out["save_every"] = top.number("save_every", 10, positive=True, integer=True)
    steps = out["t_final"] / out["dt"]
    if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
        raise ValueError(f"t_final: {out['t_final']} is not a whole number of steps dt = {out['dt']}")

    rob = top.table("robots")
    dim = int(rob.number("dim", 2, positive=True, integer=True))
    model_name = rob.raw("model", "two_link")
    if not isinstance(model_name, str):
        raise ValueError(f"robots.model: expected a model name, got {model_name!r}")
    model = robots.get_model(model_name, dim)
    if dim != 2 and not rob.has("x0"):
        raise ValueError(
            f"robots.x0: robots.dim = {dim} needs the initial positions, [[x1, ..., x{dim}], ...]"
        )
    x0 = rob.array("x0", PAPER_X0, [(None, dim)])
    n = len(x0)
    if n < 1:
        raise ValueError("robots.x0: at least one robot is needed")
    P = model.num_params
    out["robots"] = {
        "model": model_name,
        "dim": dim,
        "theta": rob.array("theta", list(model.default_theta), [(P,), (n, P)], positive=True),
        "theta_hat0": rob.array("theta_hat0", [0.0] * P, [(P,), (n, P)]),  # [C4]
        "x0": x0,
        "v0": rob.array("v0", PAPER_V0 if n == len(PAPER_V0) and dim == 2 else None, [(n, dim)]),
    }
    rob.finish()

    gr = top.table("graph")
    kind = gr.string("kind", "ring", GRAPH_KINDS)
    g: dict[str, Any] = {"kind": kind}
    if kind == "edges":
        if not gr.has("edges"):
            raise ValueError("graph.edges: kind = 'edges' needs edges = [[i, j, a_ij], ...]")
        g["edges"] = gr.array("edges", None, [(None, 3)], nonnegative=True)
        if gr.has("weight"):
            raise ValueError("graph.weight: kind = 'edges' takes its weights from graph.edges")
    else:
        g["weight"] = gr.number("weight", 1.0, positive=True)
        if gr.has("edges"):
            raise ValueError(f"graph.edges: only used with kind = 'edges', not {kind!r}")
    if kind == "knn":
        g["k"] = int(gr.number("k", 6, positive=True, integer=True))
    elif kind == "geometric":
        if not gr.has("radius"):
            raise ValueError("graph.radius: kind = 'geometric' needs the connection radius")
        g["radius"] = gr.number("radius", None, positive=True)
    for extra in ("k", "radius"):
        if extra not in g and gr.has(extra):
            raise ValueError(f"graph.{extra}: only used with kind = {'knn' if extra == 'k' else 'geometric'}")
    pinned = gr.raw("pinned", [0])
    if not isinstance(pinned, list) or not all(
        isinstance(k, int) and not isinstance(k, bool) for k in pinned
    ):
        raise ValueError(f"graph.pinned: expected a list of robot indices, got {pinned!r}")
    if not pinned:
        raise ValueError("graph.pinned: no robot sees the region; pin at least one robot")
    if any(k < 0 or k >= n for k in pinned) or len(set(pinned)) != len(pinned):
        raise ValueError(f"graph.pinned: indices must be distinct robots in 0..{n - 1}, got {pinned}")
    g["pinned"] = pinned
    pin_weight = gr.raw("pin_weight", 1.0)
    if isinstance(pin_weight, list):
        g["pin_weight"] = gr.array("pin_weight", None, [(len(pinned),)], positive=True)
    else:
        g["pin_weight"] = gr.number("pin_weight", 1.0, positive=True)
    gr.finish()
    out["graph"] = g

    est = top.table("estimator")
    out["estimator"] = {
        "z0": est.array("z0", [0.0] * dim, [(dim,), (n, dim)]),
        "w0": est.array("w0", [0.0] * dim, [(dim,), (n, dim)]),
    }
    est.finish()

    reg = top.table("region")
    if reg.has("constraints"):
        for k in ("shape", "radius", "axes", "normal", "offset"):
            if reg.has(k):
                raise ValueError(f"region.{k}: give either region.constraints or a single shape, not both")
        items = reg.raw("constraints")
        if not isinstance(items, list) or not items:
            raise ValueError("region.constraints: expected a non-empty list of tables")
        constraints = [
            _resolve_constraint(_Table(c, f"region.constraints[{k}]"), dim) for k, c in enumerate(items)
        ]
        region: dict[str, Any] = {"constraints": constraints}
    else:
        single = _Table(
            {k: reg.raw(k) for k in ("shape", "radius", "axes", "normal", "offset") if reg.has(k)}, "region"
        )
        region = _resolve_constraint(single, dim)
        constraints = [region]
    ref = reg.table("reference")
    region["reference"] = {
        "kind": ref.string("kind", "sine", regions.REFERENCES),
        "speed": _vector_or_number(ref, "speed", 1.0, dim),
        "amplitude": _vector_or_number(ref, "amplitude", 1.0, dim),
        "omega": _vector_or_number(ref, "omega", 1.0, dim),
        "phase": _vector_or_number(ref, "phase", 0.0, dim),
        "offset": ref.array("offset", [0.0] * dim, [(dim,)]),
    }
    ref.finish()
    reg.finish()
    out["region"] = region

    gains = top.table("gains")
    num_constraints = len(constraints)
    out["gains"] = {
        "K": gains.array("K", [3.0] * dim, [(dim,)], positive=True),
        "Gamma": gains.array("Gamma", [1.0] * P, [(P,)], positive=True),  # [C3]
        "gamma": gains.number("gamma", 15.0, positive=True),
        "eta": gains.number("eta", 10.0, nonnegative=True),
        "l": gains.array("l", [0.1] if num_constraints == 1 else None, [(num_constraints,)], positive=True),
        "alpha0": gains.number("alpha0", 1.0, positive=True),
        "beta0": gains.number("beta0", 1.0, positive=True),
    }
    gains.finish()

    col = top.table("collision")
    r = col.number("r", 0.1, positive=True)
    R = col.number("R", 0.5, positive=True)
    if r >= R:
        raise ValueError(
            f"collision.r: the avoidance radius r = {r} must be below the sensing radius R = {R}"
        )
    col.finish()
    out["collision"] = {"r": r, "R": R}

    opt = top.table("options")
    out["options"] = {
        "rho_mode": opt.string("rho_mode", "neighbors", RHO_MODES),
        "divergence_threshold": opt.number("divergence_threshold", 1e8, positive=True),
        "interactions": opt.string("interactions", "auto", INTERACTIONS),
        "skin": opt.number("skin", 0.0, nonnegative=True),
        "integrator": opt.string("integrator", "rk4", tuple(SOLVERS)),
        "rk4_stages": opt.string("rk4_stages", "loop", RK4_STAGES),
        "rtol": opt.number("rtol", StepControl.rtol, positive=True),
        "atol": opt.number("atol", StepControl.atol, positive=True),
        "dt_min": opt.number("dt_min", StepControl.dt_min, positive=True),
        "dt_max": opt.number("dt_max", StepControl.dt_max, positive=True),
        "max_steps": opt.number("max_steps", StepControl.max_steps, positive=True, integer=True),
        "escape_windows": opt.number(
            "escape_windows", StepControl.escape_windows, nonnegative=True, integer=True
        ),
        "force_dt_min": opt.boolean("force_dt_min", StepControl.force_dt_min),
    }
    opt.finish()
    _check_integrator(out["options"], n)

    mod = top.table("modifications")
    mods = {
        "estimator_kappa": mod.number("estimator_kappa", 0.0, nonnegative=True),
        "coupling": mod.string("coupling", "paper", COUPLINGS),
        "rho_min": mod.number("rho_min", 1e-3, positive=True),
        "gain_law": mod.string("gain_law", "paper", GAIN_LAWS),
        "gain_min": mod.number("gain_min", 0.1, positive=True),
        "gain_max": mod.number("gain_max", 10.0, positive=True),
        "projection_width": mod.number("projection_width", 0.1, positive=True),
        "sigma": mod.number("sigma", 0.1, nonnegative=True),
        "region_margin": mod.number("region_margin", 0.0, nonnegative=True),
        "repulsion_range": mod.number("repulsion_range", 0.0, nonnegative=True),
    }
    mod.finish()
    if mods["rho_min"] > 1:
        raise ValueError(
            f"modifications.rho_min: a floor of rho = exp(-eta I) must be <= 1, got {mods['rho_min']}"
        )
    if mods["gain_max"] <= mods["gain_min"]:
        raise ValueError("modifications.gain_max: must exceed modifications.gain_min")
    if 0 < mods["repulsion_range"] < R:
        raise ValueError(
            f"modifications.repulsion_range: R_c = {mods['repulsion_range']} must be >= "
            f"collision.R = {R} (or 0: use R)"
        )
    smallest = min(_smallest_size(c) for c in constraints)
    if mods["region_margin"] >= smallest:
        raise ValueError(
            f"modifications.region_margin: {mods['region_margin']} must be below the region's "
            f"smallest size {smallest}"
        )
    out["modifications"] = mods
    top.finish()

    _check_initial_separation(np.asarray(x0), r)
    _graph_from_resolved(out)  # connectivity and pinning
    return out


def _smallest_size(constraint: dict) -> float:
    """A constraint's smallest size (the region margin must stay below it); a half-space has none."""
    if constraint["shape"] in regions.ELLIPTIC:
        return min(constraint["axes"])
    return constraint["radius"] if constraint["shape"] in regions.ROUND else math.inf


def constraint_arrays(constraint: dict, dim: int) -> tuple[list, list]:
    """``(size, c_k)`` of one resolved constraint, as ``RegionParams`` holds them."""
    shape = constraint["shape"]
    if shape == "halfspace":
        normal = np.asarray(constraint["normal"], float)
        unit = normal / np.linalg.norm(normal)
        return unit.tolist(), (constraint["offset"] * unit).tolist()
    size = [constraint["radius"]] * dim if shape in regions.ROUND else constraint["axes"]
    return size, constraint["offset"]


def _check_integrator(options: dict, num_robots: int) -> None:
    if options["dt_min"] >= options["dt_max"]:
        raise ValueError(
            f"options.dt_min: {options['dt_min']} must be below options.dt_max = {options['dt_max']}"
        )
    if SOLVERS[options["integrator"]] is None:
        return
    interactions = options["interactions"]
    if interactions == "neighbor-list" or (interactions == "auto" and num_robots >= AUTO_NEIGHBOR_LIST_FROM):
        raise ValueError(
            f"options.integrator: {options['integrator']!r} runs on all pairs; the neighbour list "
            "(options.interactions, 'auto' from "
            f"{AUTO_NEIGHBOR_LIST_FROM} robots) is rebuilt on fixed RK4 steps only: use integrator = 'rk4' "
            "or interactions = 'all-pairs'"
        )


def _check_initial_separation(x0: np.ndarray, r: float) -> None:
    """The closest pair must be farther apart than r (a k-d tree: O(N log N))."""
    from scipy.spatial import cKDTree

    if len(x0) < 2:
        return
    distance, index = cKDTree(x0).query(x0, k=2)  # each robot's nearest other robot
    i = int(np.argmin(distance[:, 1]))
    j = int(index[i, 1] if index[i, 1] != i else index[i, 0])  # coincident robots: either order
    if distance[i, 1] <= r:
        raise ValueError(
            f"robots.x0: robots {min(i, j)} and {max(i, j)} start {distance[i, 1]:.6g} apart, "
            f"not farther than the avoidance radius collision.r = {r}"
        )


def _graph_from_resolved(data: dict, dtype=None) -> graph_lib.Graph:
    g = data["graph"]
    n = len(data["robots"]["x0"])
    if g["kind"] == "edges":
        edges = np.asarray(g["edges"])
    elif g["kind"] == "knn":
        edges = graph_lib.knn_edges(data["robots"]["x0"], g["k"], g["weight"])
    elif g["kind"] == "geometric":
        edges = graph_lib.geometric_edges(data["robots"]["x0"], g["radius"], g["weight"])
    else:
        edges = graph_lib.BUILDERS[g["kind"]](n, g["weight"])
    pin = np.zeros(n)
    pin[g["pinned"]] = g["pin_weight"]
    return graph_lib.make_graph(n, edges, pin, dtype=dtype, field="graph")


def _host_array(value, dtype):
    """``value`` as a NumPy array of ``dtype``, for one transfer of the whole tree later:
    ``jnp.asarray(v, dtype)`` compiles a conversion program per shape (9 for one scenario,
    at every start), and one transfer per leaf cost 7 ms a scenario against 2 ms."""
    return np.asarray(value, dtype=np.dtype(dtype))


def _per_robot(value, n, dtype):
    arr = np.asarray(value, dtype=np.dtype(dtype))
    return _host_array(np.broadcast_to(arr, (n,) + arr.shape[-1:]) if arr.ndim == 1 else arr, dtype)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A validated scenario with every default filled in (``data``: plain nested dict)."""

    data: dict

    @classmethod
    def from_dict(cls, data: dict) -> Scenario:
        return cls(resolve(data))

    @property
    def name(self) -> str:
        return self.data["name"]

    @property
    def num_robots(self) -> int:
        return len(self.data["robots"]["x0"])

    @property
    def dim(self) -> int:
        """``n``: the robots' configuration dimension."""
        return self.data["robots"].get("dim", 2)

    def replace(self, **overrides) -> Scenario:
        """A copy with dotted keys overridden, e.g. ``replace(**{"gains.eta": 5.0})``."""
        data = copy.deepcopy(self.data)
        for key, value in overrides.items():
            set_dotted(data, key, value)
        return Scenario.from_dict(data)

    @property
    def interactions(self) -> str:
        """``options.interactions`` resolved: ``auto`` is all pairs up to
        ``AUTO_NEIGHBOR_LIST_FROM - 1`` robots, the neighbour list from there on."""
        choice = self.data["options"]["interactions"]
        if choice == "auto":
            return "neighbor-list" if self.num_robots >= AUTO_NEIGHBOR_LIST_FROM else "all-pairs"
        return choice

    def capacity(self):
        """The neighbour list's initial capacities (from ``x0``, the cutoff and the skin)."""
        from .neighbors import initial_capacity

        d = self.data
        cutoff = d["modifications"]["repulsion_range"] or d["collision"]["R"]
        skin = d["options"]["skin"] or 0.25 * cutoff
        return initial_capacity(np.asarray(d["robots"]["x0"], float), cutoff, skin)

    def config(self, capacity=None) -> Config:
        """The static configuration; ``capacity`` overrides the neighbour list's sizes (after
        an overflow)."""
        d = self.data
        constraints = d["region"].get("constraints", [d["region"]])
        interactions = self.interactions
        if interactions == "neighbor-list" and capacity is None:
            capacity = self.capacity()
        return Config(
            num_robots=self.num_robots,
            robot_model=d["robots"]["model"],
            dim=self.dim,
            shapes=tuple(c["shape"] for c in constraints),
            reference=reference_kind(d["region"]["reference"]),
            rho_mode=d["options"]["rho_mode"],
            coupling=d["modifications"]["coupling"],
            gain_law=d["modifications"]["gain_law"],
            dt=d["dt"],
            num_steps=int(round(d["t_final"] / d["dt"])),
            save_every=d["save_every"],
            interactions=interactions,
            capacity=capacity if interactions == "neighbor-list" else None,
            integrator=d["options"]["integrator"],
            control=self.step_control(),
            rk4_stages=d["options"]["rk4_stages"],
        )

    def step_control(self) -> StepControl:
        """The adaptive controller's settings (the defaults for RK4, so that tolerances
        written in an RK4 scenario never change its compile)."""
        opt = self.data["options"]
        if SOLVERS[opt["integrator"]] is None:
            return StepControl()
        keys = ("rtol", "atol", "dt_min", "dt_max", "max_steps", "escape_windows", "force_dt_min")
        return StepControl(**{k: opt[k] for k in keys})

    def params(self, dtype=None) -> Params:
        """The numeric side as arrays of ``dtype`` (default: JAX's default float)."""
        dtype = dtype or jnp.result_type(float)
        d, n = self.data, self.num_robots
        constraints = d["region"].get("constraints", [d["region"]])
        size, offset = zip(*(constraint_arrays(c, self.dim) for c in constraints))
        ref = reference_numbers(d["region"]["reference"], self.dim)
        gains = d["gains"]
        arr = lambda v: _host_array(v, dtype)  # noqa: E731
        params = Params(
            theta=_per_robot(d["robots"]["theta"], n, dtype),
            K=arr(gains["K"]),
            Gamma=arr(gains["Gamma"]),
            gamma=arr(gains["gamma"]),
            eta=arr(gains["eta"]),
            alpha0=arr(gains["alpha0"]),
            beta0=arr(gains["beta0"]),
            r=arr(d["collision"]["r"]),
            R=arr(d["collision"]["R"]),
            region=regions.RegionParams(size=arr(list(size)), offset=arr(list(offset)), l=arr(gains["l"])),
            reference=regions.ReferenceParams(
                speed=arr(ref["speed"]),
                amplitude=arr(ref["amplitude"]),
                omega=arr(ref["omega"]),
                phase=arr(ref["phase"]),
                offset=arr(ref["offset"]),
            ),
            graph=_graph_from_resolved(d, dtype),
            init=InitialConditions(
                x0=arr(d["robots"]["x0"]),
                v0=arr(d["robots"]["v0"]),
                theta_hat0=_per_robot(d["robots"]["theta_hat0"], n, dtype),
                z0=_per_robot(d["estimator"]["z0"], n, dtype),
                w0=_per_robot(d["estimator"]["w0"], n, dtype),
            ),
            divergence_threshold=arr(d["options"]["divergence_threshold"]),
            mods=Modifications(**{k: arr(d["modifications"][k]) for k in MODIFICATION_NUMBERS}),
        )
        return jax.device_put(params)

    def to_toml(self) -> str:
        return tomli_w.dumps(self.data)

    def save(self, path) -> None:
        pathlib.Path(path).write_text(self.to_toml())


def set_dotted(data: dict, key: str, value) -> None:
    """Set ``data["a"]["b"]`` for ``key = "a.b"``; ``"gains.l[0]"`` sets one entry of a list."""
    *parents, last = key.split(".")
    node = data
    for part in parents:
        if not isinstance(node.get(part), dict):
            raise ValueError(f"{key}: {part!r} is not a table of the scenario")
        node = node[part]
    index = None
    if last.endswith("]") and "[" in last:
        last, idx = last[:-1].split("[")
        index = int(idx)
    if last not in node:
        raise ValueError(f"{key}: unknown scenario key (known here: {sorted(node)})")
    if index is None:
        node[last] = value
    else:
        if not isinstance(node[last], list) or not -len(node[last]) <= index < len(node[last]):
            raise ValueError(f"{key}: index {index} is out of range for {node[last]!r}")
        node[last][index] = value


def load_scenario(path) -> Scenario:
    """Read a scenario from a ``.toml`` or ``.json`` file."""
    path = pathlib.Path(path)
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise ValueError(
            f"{path}: not a valid {path.suffix.lstrip('.').upper() or 'TOML'} file: {err}"
        ) from None
    return Scenario.from_dict(data)


def _paper_stabilized() -> dict:
    """The paper's example with the modifications it needs to meet Fig. 1's four claims
    (found and justified in docs/REPRODUCTION.md: removing any one of them fails a claim)."""
    return {
        "name": "paper-stabilized",
        "modifications": {
            "estimator_kappa": 300.0,  # position feedback: the estimator tracks an accelerating x_0
            "coupling": "none",  # no (1/rho) collision term in the estimator (it escapes)
            "gain_law": "frozen",  # alpha, beta stay at alpha0, beta0 (the paper's laws escape)
            "region_margin": 0.35,  # aim at the radius-0.65 circle so robots end inside radius 1
            "repulsion_range": 0.7,  # repel within R_c = 0.7 so final distances exceed R = 0.5
        },
        # Retuned: the paper's K = 3, Gamma = 1 leave a velocity error of about 0.2 at t = 30.
        "gains": {"K": [10.0, 10.0], "Gamma": [10.0, 10.0, 10.0, 10.0]},
    }


def _swarm(**options) -> dict:
    from .swarm import swarm_data

    return swarm_data(**options)


def _swarm3d(**options) -> dict:
    from .swarm import swarm3d_data

    return swarm3d_data(**options)


PRESETS = {"paper": dict, "paper-stabilized": _paper_stabilized, "swarm": _swarm, "swarm3d": _swarm3d}
_SWARM_OPTIONS = ("num_robots", "seed", "spacing", "jitter", "k", "pinned_fraction", "t_final")
PRESET_OPTIONS = {"swarm": _SWARM_OPTIONS, "swarm3d": _SWARM_OPTIONS}


def preset(name: str, **options) -> Scenario:
    """A built-in scenario: ``paper`` is the paper's Section 3 example, ``paper-stabilized``
    the same with the modifications that make it meet the paper's claims, ``swarm`` a large
    planar swarm and ``swarm3d`` one of 3-D damped point masses (options ``num_robots``,
    ``seed``, ...; see :mod:`regionreach_jax.swarm`)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {sorted(PRESETS)}")
    allowed = PRESET_OPTIONS.get(name, ())
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(
            f"preset {name!r} takes no option {unknown[0]!r} (it takes: {list(allowed) or 'none'})"
        )
    return Scenario.from_dict(PRESETS[name](**options))
