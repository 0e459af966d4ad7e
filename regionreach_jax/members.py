"""Ensemble members built as arrays: a batch of scenario values laid into the base's ``Params``.

A sweep chunk, a recheck batch and a tuner population all need ``Params`` for B members that
differ from one base scenario in a few numbers (gains, radii, modification settings,
initial conditions). Resolving a whole :class:`~regionreach_jax.scenario.Scenario` per member
(validation, graph builders, one host-to-device transfer per leaf) cost about 15-35 ms a
member; here the base is resolved once and each swept key is written into its leaf for all
members at once, then each leaf is transferred once.

Only keys whose value is a number (or a short vector) copied straight into one ``Params``
leaf are laid in this way (:data:`DIRECT`); :func:`build` returns ``None`` for anything else
(a graph, a region's shape, the robots' positions as a whole), and callers then resolve
member scenarios one by one as before. Every value is checked, vectorised, with the
scenario's own rules and messages, including the checks that tie several keys together
(``r < R``, ``gain_min < gain_max``, ``R_c >= R``, the region margin below the region's size,
the start farther apart than ``r``); an error names the member.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np

from .controller import Params
from .scenario import MODIFICATION_NUMBERS, Scenario, _number, reference_kind

_NONNEGATIVE_MODS = ("estimator_kappa", "sigma", "region_margin", "repulsion_range")

DIRECT: dict[str, tuple[tuple[str, ...], str | None]] = {
    "gains.K": (("K",), "positive"),
    "gains.Gamma": (("Gamma",), "positive"),
    "gains.gamma": (("gamma",), "positive"),
    "gains.eta": (("eta",), "nonnegative"),
    "gains.alpha0": (("alpha0",), "positive"),
    "gains.beta0": (("beta0",), "positive"),
    "gains.l": (("region", "l"), "positive"),
    "collision.r": (("r",), "positive"),
    "collision.R": (("R",), "positive"),
    "region.reference.speed": (("reference", "speed"), None),
    "region.reference.amplitude": (("reference", "amplitude"), None),
    "region.reference.omega": (("reference", "omega"), None),
    "region.reference.phase": (("reference", "phase"), None),
    "options.divergence_threshold": (("divergence_threshold",), "positive"),
} | {
    f"modifications.{name}": (("mods", name), "nonnegative" if name in _NONNEGATIVE_MODS else "positive")
    for name in MODIFICATION_NUMBERS
}
"""Dotted scenario key -> (path of the ``Params`` leaf it sets, its sign rule). A key may
index a vector entry (``gains.K[0]``); ``region.radius`` (a single ball) sets every entry
of the region's size; a reference number beside per-axis lists (``scenario.reference_numbers``)
sets the axis it moves (``speed``: 0, ``amplitude``: 1) or every axis (``omega``, ``phase``)."""

_VECTOR_KEYS = ("gains.K", "gains.Gamma", "gains.l") + tuple(
    f"region.reference.{name}" for name in ("speed", "amplitude", "omega", "phase")
)

_INDEXED = re.compile(r"^(?P<key>[\w.]+)\[(?P<index>-?\d+)\]$")


def _leaf_path(base: Scenario, key: str):
    """``(path, index, rule)`` of a key :func:`build` can lay in, or ``None``."""
    match = _INDEXED.match(key)
    name, index = (match["key"], int(match["index"])) if match else (key, None)
    if name == "region.radius" and index is None:
        region = base.data["region"]
        if "constraints" in region or region["shape"] not in ("circle", "ball"):
            return None
        return ("region", "size"), "radius", "positive"
    if name not in DIRECT or (index is not None and name not in _VECTOR_KEYS):
        return None
    path, rule = DIRECT[name]
    if name.startswith("region.reference."):
        reference = base.data["region"]["reference"]
        given = reference[path[1]]
        if isinstance(given, list) or index is not None:
            return (path, index, rule) if isinstance(given, list) else None
        if reference_kind(reference) == "sine_axes":  # a number beside lists: its paper-form axis
            if path[1] in ("speed", "amplitude"):
                return path, 0 if path[1] == "speed" or base.dim == 1 else 1, rule
            return path, "every", rule
    return path, index, rule


def _get(tree, path):
    for part in path:
        tree = getattr(tree, part)
    return tree


def _column_message(key: str, values: np.ndarray, rule: str | None, members) -> str | None:
    """The scenario's message for the first bad value of a column, or ``None``."""
    flat = values.reshape(len(values), -1)
    bad = ~np.isfinite(flat)
    if rule == "positive":
        bad |= flat <= 0
    elif rule == "nonnegative":
        bad |= flat < 0
    rows = np.flatnonzero(bad.any(axis=1))
    if not len(rows):
        return None
    row = rows[0]
    value = flat[row][bad[row]][0]
    try:
        _number(float(value), key, positive=rule == "positive", nonnegative=rule == "nonnegative")
    except ValueError as err:
        return f"member {members[row]}: {err}"
    return f"member {members[row]}: {key}: invalid value {value!r}"  # pragma: no cover


def _min_separation(x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per member ``[B]``: the smallest pairwise distance of ``x0 [B, N, n]`` and its pair."""
    n = x0.shape[1]
    d = np.linalg.norm(x0[:, :, None] - x0[:, None], axis=-1) + np.diag(np.full(n, np.inf))
    flat = d.reshape(len(x0), -1).argmin(axis=1)
    return d.reshape(len(x0), -1)[np.arange(len(x0)), flat], flat // n, flat % n


def _joint_checks(base: Scenario, leaves: dict, members, x0: np.ndarray | None, swept) -> None:
    """The scenario's checks that tie several numbers together, for every member at once
    (the messages of :func:`~regionreach_jax.scenario.resolve`, naming the member)."""
    r, R = leaves[("r",)], leaves[("R",)]
    mods = {name: leaves[("mods", name)] for name in MODIFICATION_NUMBERS}
    size = leaves[("region", "size")]  # [K, n, B]
    shapes = [c["shape"] for c in base.data["region"].get("constraints", [base.data["region"]])]
    sizes = [
        np.full(size.shape[-1], np.inf) if shape == "halfspace" else size[k].min(axis=0)
        for k, shape in enumerate(shapes)
    ]
    smallest = np.min(np.stack(sizes), axis=0)
    r_c, margin = mods["repulsion_range"], mods["region_margin"]
    checks = [
        (
            r >= R,
            lambda i: (
                f"collision.r: the avoidance radius r = {r[i]} must be below the sensing radius R = {R[i]}"
            ),
        ),
        (
            mods["rho_min"] > 1,
            lambda i: (
                f"modifications.rho_min: a floor of rho = exp(-eta I) must be <= 1, got {mods['rho_min'][i]}"
            ),
        ),
        (
            mods["gain_max"] <= mods["gain_min"],
            lambda i: "modifications.gain_max: must exceed modifications.gain_min",
        ),
        (
            (r_c > 0) & (r_c < R),
            lambda i: (
                f"modifications.repulsion_range: R_c = {r_c[i]} must be >= collision.R = {R[i]} (or 0: use R)"
            ),
        ),
        (
            margin >= smallest,
            lambda i: (
                f"modifications.region_margin: {margin[i]} must be below the region's "
                f"smallest size {smallest[i]}"
            ),
        ),
    ]
    if x0 is None and "collision.r" in swept:
        x0 = np.broadcast_to(
            np.asarray(base.data["robots"]["x0"], float), (len(r), base.num_robots, base.dim)
        )
    if x0 is not None and x0.shape[1] >= 2:
        gap, first, second = _min_separation(np.asarray(x0, float))

        def too_close(i):
            pair = f"{min(first[i], second[i])} and {max(first[i], second[i])}"
            return (
                f"robots.x0: robots {pair} start {gap[i]:.6g} apart, "
                f"not farther than the avoidance radius collision.r = {r[i]}"
            )

        checks.append((gap <= r, too_close))
    for bad, message in checks:
        rows = np.flatnonzero(bad)
        if len(rows):
            raise ValueError(f"member {members[rows[0]]}: {message(rows[0])}")


def build(
    base: Scenario,
    columns: dict,
    dtype,
    *,
    x0=None,
    v0=None,
    members=None,
) -> Params | None:
    """Member-minor ``Params`` of B members of ``base`` (every float leaf ``[..., B]``).

    Args:
      base: the scenario the members vary.
      columns: dotted key -> B values (numbers, or equal-length lists for vector keys).
      dtype: float dtype of the result.
      x0, v0: ``[B, N, n]`` initial positions and velocities per member (``None``: the base's).
      members: the member indices named in errors (default ``0..B-1``).

    Returns:
      ``Params``, equal leaf for leaf to stacking each member's own ``scenario.params``; or
      ``None`` where a key is not one :func:`build` lays in (the caller resolves members one by one).

    Raises:
      ValueError: naming the member, the key and the rule, as resolving its scenario would.
    """
    located = {key: _leaf_path(base, key) for key in columns}
    if any(place is None for place in located.values()):
        return None
    sizes = {len(v) for v in columns.values()} | ({len(x0)} if x0 is not None else set())
    if len(sizes) != 1:
        raise ValueError(f"members: every column needs the same number of members, got sizes {sorted(sizes)}")
    count = sizes.pop()
    members = list(range(count)) if members is None else list(members)
    dtype = np.dtype(dtype or jnp.result_type(float))
    host = jax.tree.map(np.asarray, base.params(dtype))
    float_paths = {}

    def widen(path, leaf):
        if np.issubdtype(leaf.dtype, np.integer):
            return leaf
        wide = np.repeat(np.asarray(leaf, np.float64)[..., None], count, axis=-1)
        float_paths[tuple(getattr(p, "name", None) for p in path)] = wide
        return wide

    wide = jax.tree_util.tree_map_with_path(widen, host)
    leaves = float_paths
    for key, (path, index, rule) in located.items():
        values = np.asarray(columns[key], dtype=np.float64)
        message = _column_message(key, values, rule, members)
        if message:
            raise ValueError(message)
        target = leaves[path]
        if index == "radius":
            target[:, :, :] = values[None, None, :]
        elif index == "every":
            target[...] = values
        elif index is not None:
            if not -target.shape[0] <= index < target.shape[0]:
                raise ValueError(f"{key}: index {index} is out of range for {target.shape[0]} entries")
            target[index] = values
        else:
            shape = target.shape[:-1]
            if values.ndim == 1 and shape:
                raise ValueError(f"{key}: expected {shape[0]} numbers per member, got one")
            values = np.moveaxis(values, 0, -1)
            if path == ("theta",) and values.ndim == 2:  # [P] per member: every robot
                values = values[None]
            target[...] = np.broadcast_to(values, target.shape)
    if x0 is not None:
        leaves[("init", "x0")][...] = np.moveaxis(np.asarray(x0, np.float64), 0, -1)
        leaves[("init", "v0")][...] = np.moveaxis(np.asarray(v0, np.float64), 0, -1)
    _joint_checks(base, leaves, members, None if x0 is None else np.asarray(x0), set(columns))

    def transfer(leaf):  # one host-to-device transfer per leaf, converted on the host
        return jnp.asarray(leaf if np.issubdtype(leaf.dtype, np.integer) else leaf.astype(dtype))

    return jax.tree.map(transfer, wide)
