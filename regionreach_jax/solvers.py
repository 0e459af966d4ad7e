"""Solvers and step-size control over pytrees (no model inside: any ``f(t, y, args)``).

* :func:`rk4`: classic fourth-order Runge-Kutta with a fixed step; :func:`rk4_adjoint` the
  same step with a hand-written, non-finite-guarded reverse pass (:func:`nonfinite_safe`
  guards any step by recomputing it).
* :data:`TSIT5`, :data:`DOPRI5`: explicit FSAL 5(4) pairs with an embedded error estimate,
  stepped by :func:`embedded_step`.
* :class:`StepControl`, :func:`error_ratio`, :func:`next_step_size`: the PI step-size
  controller, kept apart from the solvers (as diffrax keeps its step-size controllers).

:data:`SOLVERS` maps ``options.integrator`` to a tableau (``None``: fixed-step RK4); it is the
one place that names them. Arrays may carry trailing ensemble axes ``*B``: the step size,
the error ratio and the controller are then per member.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from numpy.polynomial import Polynomial


def rk4(vector_field, dt, *, unrolled: bool = False):
    """Classic fourth-order Runge-Kutta step over pytrees.

    Args:
      vector_field: ``f(t, y, args) -> (dy/dt, aux)`` with ``dy/dt`` shaped like ``y``.
      dt: step size.
      unrolled: the four stages written out (four copies of the field in the program: twice
        the compile, and 1.2-1.3x the member-steps/s of a large ensemble on XLA:CPU, where
        the loop's carried rates cost copies) instead of one ``lax.scan`` over them.

    Returns:
      ``step(t, y, args) -> (y_next, aux)``, ``aux`` from the first stage (at ``(t, y)``).
    """

    def written_out(t, y, args):
        def axpy(a, x, y):
            return jax.tree.map(lambda xi, yi: yi + a * xi, x, y)

        k1, aux = vector_field(t, y, args)
        k2, _ = vector_field(t + 0.5 * dt, axpy(0.5 * dt, k1, y), args)
        k3, _ = vector_field(t + 0.5 * dt, axpy(0.5 * dt, k2, y), args)
        k4, _ = vector_field(t + dt, axpy(dt, k3, y), args)
        y_next = jax.tree.map(
            lambda yi, a, b, c, d: yi + (dt / 6.0) * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4
        )
        return y_next, aux

    def step(t, y, args):
        return _rk4_stages(lambda t_i, y_i: (*vector_field(t_i, y_i, args), None), dt, t, y)[0]

    return written_out if unrolled else step


_RK4_NODES = (0.0, 0.5, 0.5, 1.0)  # stage i is at t + c_i dt, from y + c_i dt k_{i-1}
_RK4_WEIGHTS = (1.0, 2.0, 2.0, 1.0)


def _rk4_stages(stage_fn, dt, t, y):
    """``((y_next, aux), kept)``: RK4's stages as one ``lax.scan``; ``stage_fn(t_i, y_i) ->
    (k_i, aux_i, keep_i)``, each stage's ``keep_i`` (what a reverse pass needs, or ``None``)
    stacked on a leading axis."""

    def stage(carry, xs):
        acc, k_prev = carry
        node, weight = xs
        y_stage = jax.tree.map(lambda yi, k: yi + (node * dt) * k, y, k_prev)
        k, aux, keep = stage_fn(t + node * dt, y_stage)
        acc = jax.tree.map(lambda total, ki: total + weight * ki, acc, k)
        return (acc, k), (keep, aux)

    # Each stage's input needs only the stage before it (RK4's tableau is diagonal), so
    # the scan carries that rate and the running sum k1 + 2 k2 + 2 k3 + k4, in that order.
    zeros = jax.tree.map(jnp.zeros_like, y)
    dtype = jnp.result_type(jax.tree.leaves(y)[0])
    xs = (jnp.asarray(_RK4_NODES, dtype), jnp.asarray(_RK4_WEIGHTS, dtype))
    (acc, _), (kept, aux) = jax.lax.scan(stage, (zeros, zeros), xs)
    y_next = jax.tree.map(lambda yi, total: yi + (dt / 6.0) * total, y, acc)
    return (y_next, jax.tree.map(lambda a: a[0], aux)), kept


# ----------------------------------------------------------------------------- reverse passes


def finite_members(tree, batch: tuple) -> jax.Array:
    """``[*B]``: whether every entry of a member is finite (``batch``: the trailing ensemble
    axes; ``()`` for one run, where any leaf's non-finite entry counts)."""
    nb = len(batch)

    def per_member(leaf):
        if nb and leaf.shape[leaf.ndim - nb :] == batch:
            return jnp.all(jnp.isfinite(leaf), axis=tuple(range(leaf.ndim - nb)))
        return jnp.all(jnp.isfinite(leaf))

    return functools.reduce(jnp.logical_and, map(per_member, jax.tree.leaves(tree)), jnp.ones(batch, bool))


def _zero_where_not(finite, grads):
    """Cotangents with the members whose step was not finite zeroed (float0 left alone)."""
    nb = finite.ndim

    def mask(g):
        if g.dtype == jax.dtypes.float0:
            return g
        ok = finite if nb and g.shape[g.ndim - nb :] == finite.shape else jnp.all(finite)
        return jnp.where(ok, g, jnp.zeros_like(g))

    return jax.tree.map(mask, grads)


def nonfinite_safe(step):
    """``step(t, ...)`` whose reverse pass is autodiff of the step recomputed from its inputs,
    zeroed for the members whose output is non-finite (so a diverging, frozen step cannot
    turn 0·inf into NaN; one member's blow-up leaves the others alone). ``t [*B]`` gives
    the members. The adaptive pairs' guard; RK4 has :func:`rk4_adjoint`."""

    @jax.custom_vjp
    def safe(*args):
        return step(*args)

    def fwd(*args):
        out = step(*args)
        # Keep the step's inputs, not its linearisation: storing every intermediate of every
        # step cost more in residual traffic than the recompute (measured: 29x the forward).
        return out, (args, finite_members(out, jnp.shape(args[0])))

    def bwd(res, cotangent):
        args, finite = res
        return _zero_where_not(finite, jax.vjp(step, *args)[1](cotangent))

    safe.defvjp(fwd, bwd)
    return safe


def _differentiable(tree):
    """``(leaves, rebuild, cotangent)``: the inexact leaves of ``tree``; ``rebuild(leaves)``
    puts them back; ``cotangent(grads)`` is the whole tree's cotangent (float0 elsewhere)."""
    leaves, treedef = jax.tree.flatten(tree)
    where = [i for i, leaf in enumerate(leaves) if jnp.issubdtype(jnp.result_type(leaf), jnp.inexact)]

    def put(values, rest):
        out = list(rest)
        for i, value in zip(where, values):
            out[i] = value
        return treedef.unflatten(out)

    zeros = [np.zeros(np.shape(leaf), jax.dtypes.float0) for leaf in leaves]
    return [leaves[i] for i in where], (lambda values: put(values, leaves)), (lambda grads: put(grads, zeros))


def rk4_adjoint(vector_field, dt):
    """:func:`rk4`'s step with its reverse pass written by hand and guarded like
    :func:`nonfinite_safe`.

    The forward pass keeps each stage's input ``y_i`` (four states, packed into one array:
    the step's only residuals). The reverse pass walks the stages backwards in one
    ``lax.scan``: with ``ȳ`` the cotangent of ``y_next = y + dt/6 Σ w_i k_i`` and ``ŷ_{i+1}``
    that of stage ``i+1``'s input ``y + c_{i+1} dt k_i``, ``k̄_i = (dt/6) w_i ȳ + c_{i+1} dt ŷ_{i+1}``, and
    ``ŷ_i, ā_i = vjp(f at (t + c_i dt, y_i))(k̄_i)``; ``ȳ_y = ȳ + Σ ŷ_i``, ``ā = Σ ā_i``.
    Only one stage's linearisation is alive at a time: autodiff of the stage scan stacks
    every stage's intermediates and reads them back (measured: 2.6x the instructions of this
    reverse pass in the tuner's compiled loop). ``aux`` comes from the first stage, as in
    :func:`rk4`; ``t`` gets a zero cotangent (fixed steps: the times are the step count's).
    """
    plain = rk4(vector_field, dt)
    nodes, weights = np.asarray(_RK4_NODES), np.asarray(_RK4_WEIGHTS)

    @jax.custom_vjp
    def step(t, y, args):
        return plain(t, y, args)

    def fwd(t, y, args):
        # One store and one read per stage, not one per state leaf (each an instruction).
        pack = _packing_or_identity(y, jnp.shape(t))[0]

        def stage(t_i, y_i):
            k, aux = vector_field(t_i, y_i, args)
            return k, aux, pack(y_i)

        out, kept = _rk4_stages(stage, dt, t, y)
        return out, (t, args, kept, finite_members(out, jnp.shape(t)))

    def bwd(res, cotangent):
        t, args, kept, finite = res
        y_bar, aux_bar = cotangent
        dtype = jnp.result_type(t)
        # Cotangents for every inexact leaf of args: XLA drops the loop-carried sums of those
        # the loss never reads (checked: restricting them to the tuned gains by symbolic zeros
        # left the compiled reverse pass unchanged).
        leaves, rebuild, args_cotangent = _differentiable(args)
        unpack = _packing_or_identity(y_bar, jnp.shape(t))[1]

        def stage(carry, xs):
            y_acc, next_input_bar, leaves_acc = carry
            kept_i, node, weight, next_node, first = xs
            k_bar = jax.tree.map(
                lambda a, b: ((dt / 6.0) * weight) * a + (next_node * dt) * b, y_bar, next_input_bar
            )
            y_i = unpack(kept_i)
            _, pull = jax.vjp(lambda yy, ll: vector_field(t + node * dt, yy, rebuild(ll)), y_i, leaves)
            input_bar, leaves_bar = pull((k_bar, jax.tree.map(lambda a: first * a, aux_bar)))
            add = functools.partial(jax.tree.map, jnp.add)
            return (add(y_acc, input_bar), input_bar, add(leaves_acc, leaves_bar)), None

        xs = (
            kept,
            jnp.asarray(nodes, dtype),
            jnp.asarray(weights, dtype),
            jnp.asarray(np.append(nodes[1:], 0.0), dtype),  # c_{i+1}; none after the last stage
            jnp.asarray([1.0, 0.0, 0.0, 0.0], dtype),  # aux is the first stage's
        )
        init = (y_bar, jax.tree.map(jnp.zeros_like, y_bar), jax.tree.map(jnp.zeros_like, leaves))
        (y_total, _, leaves_total), _ = jax.lax.scan(stage, init, xs, reverse=True)
        grads = (jnp.zeros_like(t), y_total, args_cotangent(leaves_total))
        return _zero_where_not(finite, grads)

    step.defvjp(fwd, bwd)
    return step


def _packing(tree, batch: tuple):
    """``(pack, unpack)`` between pytrees shaped like ``tree`` and one array ``[D, *batch]``
    (each leaf raveled over its own axes, the leaves concatenated), or ``None`` where the
    leaves do not share one dtype and the trailing ``batch`` axes.

    A stage loop then does its weighted sums, its stage update and its carry in one array
    each, not one per state leaf: on XLA:CPU each of those is an instruction of the loop body
    with a fixed cost (a Tsit5 attempt: 424 instructions per-leaf, 295 packed). The vector
    field still sees the pytree; its slices fuse into the kernels that read them. ``lead``
    prefixes axes (a stage axis) to both."""
    leaves, treedef = jax.tree.flatten(tree)
    batch = tuple(batch)
    nb = len(batch)
    shapes = [tuple(jnp.shape(leaf)) for leaf in leaves]
    if len({jnp.result_type(leaf) for leaf in leaves}) != 1 or any(
        len(shape) < nb or shape[len(shape) - nb :] != batch for shape in shapes
    ):
        return None
    sizes = [math.prod(shape[: len(shape) - nb]) for shape in shapes]
    starts = [int(start) for start in np.cumsum([0] + sizes[:-1])]

    def pack(tree, lead=()):
        parts = [jnp.reshape(leaf, lead + (-1,) + batch) for leaf in jax.tree.leaves(tree)]
        return jnp.concatenate(parts, axis=len(lead))

    def unpack(flat, lead=()):
        def piece(start, size, shape):
            return jax.lax.slice_in_dim(flat, start, start + size, axis=len(lead)).reshape(lead + shape)

        return treedef.unflatten([piece(*entry) for entry in zip(starts, sizes, shapes)])

    return pack, unpack


def _packing_or_identity(tree, batch: tuple):
    """:func:`_packing`'s ``(pack, unpack)``, or identities where the leaves cannot share one
    array (several dtypes or batch shapes: one array per leaf)."""
    packing = _packing(tree, batch)
    if packing is None:
        return (lambda tree, lead=(): tree), (lambda tree, lead=(): tree)
    return packing


def _empty_stages(y, count):
    """Every leaf of ``y`` with a leading stage axis of ``count`` zeros."""
    return jax.tree.map(lambda leaf: jnp.zeros((count,) + jnp.shape(leaf), jnp.result_type(leaf)), y)


def _weighted(row, ks):
    """``Σ_j row_j k_j`` over the leading stage axis of ``ks`` (``row`` ``[s]``)."""
    row = row.astype(ks.dtype).reshape(row.shape + (1,) * (ks.ndim - 1))
    return jnp.sum(row * ks, axis=0)


def _stages(vector_field, t, y, h, args, nodes, rows, ks, *, first):
    """Stages ``first..`` as one ``lax.scan``: ``y_i = y + h Σ_j a_ij k_j``, ``k_i = f(t + c_i h, y_i)``.

    The vector field is traced once, not once per stage: a step's program (and its
    gradient's) is then about a stage's size instead of ``s`` of them, which is what sets
    the compile time. ``ks`` holds the stages (stacked on a leading axis; those not yet
    computed are zeros, and zero weights skip nothing: ``0 · k`` adds exactly 0).

    Returns ``(ks, y_last, aux_last)``: every stage, the last stage's input and its aux.
    The loop carries only the newest aux, and ``y_last`` is formed again after it from the
    stages: stacking every stage's aux and carrying each stage's input cost 30 loop
    instructions (454 against 424 for a tsit5 attempt) and 8-11 % of an attempt's time.
    The stages are held packed (:func:`_packing`): 295 instructions, not 424.
    """
    count = jax.tree.leaves(ks)[0].shape[0]
    a = np.zeros((len(nodes), count))
    for i, row in enumerate(rows):
        a[i, : len(row)] = row
    nodes, a = np.asarray(nodes)[first:], a[first:]
    index = np.arange(first, first + len(nodes))
    pack, unpack = _packing_or_identity(y, jnp.shape(h))
    y_flat = pack(y)

    def combine(row, ks):  # y + h Σ_j row_j k_j
        return jax.tree.map(lambda yl, kl: yl + h * _weighted(row, kl), y_flat, ks)

    def body(carry, xs):
        ks, _ = carry
        i, c, row = xs
        ki, aux = vector_field(t + c * h, unpack(combine(row, ks)), args)
        ks = jax.tree.map(lambda kl, new: jax.lax.dynamic_update_index_in_dim(kl, new, i, 0), ks, pack(ki))
        return (ks, aux), None

    dtype = jnp.result_type(jax.tree.leaves(y)[0])
    xs = (jnp.asarray(index), jnp.asarray(nodes, dtype), jnp.asarray(a, dtype))
    aux_shape = jax.eval_shape(lambda: vector_field(t, y, args)[1])
    aux0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux_shape)
    (ks, aux_last), _ = jax.lax.scan(body, (pack(ks, (count,)), aux0), xs)
    # The last row's weight on the last stage is 0: leave that stage out (were it NaN, 0 · NaN
    # would spoil y_last).
    last_row = jnp.asarray(a[-1, : count - 1], dtype)
    y_last = unpack(combine(last_row, jax.tree.map(lambda kl: kl[: count - 1], ks)))
    return unpack(ks, (count,)), y_last, aux_last


# ----------------------------------------------------------------------------- embedded pairs


@dataclasses.dataclass(frozen=True)
class Tableau:
    """An explicit FSAL Runge-Kutta pair: stages 1..s-1 from ``a``, the solution from ``b``,
    and stage ``s`` at ``(t + h, y_new)`` (the next step's first stage).

    Attributes:
      name: registry name.
      c: ``[s]`` stage times.   a: rows 2..s-1 of the lower-triangular matrix.
      b: ``[s-1]`` solution weights.   b_error: ``[s]`` ``b - b_hat`` (the error estimate).
      order: order of the error estimate plus one (5 for a 5(4) pair; the controller's ``q``).
      dense: ``[s][4]`` the pair's continuous extension: ``y(t + θh) = y + h Σ_i b_i(θ) k_i``
        with ``b_i(θ) = Σ_p dense[i][p - 1] θ^p`` (``b_i(1) = b_i``); see :func:`interpolate`.
    """

    name: str
    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    b_error: tuple[float, ...]
    order: int
    dense: tuple[tuple[float, ...], ...] = ()


# Tsitouras, "Runge-Kutta pairs of order 5(4) satisfying only the first column simplifying
# assumption", Comput. Math. Appl. 62 (2011), Table 1.
_TSIT5_B = (
    0.09646076681806523,
    0.01,
    0.4798896504144996,
    1.379008574103742,
    -3.290069515436081,
    2.324710524099774,
)
_TSIT5_B_HAT = (
    0.09468075576583946,
    0.009183565540343254,
    0.4877705284247616,
    1.234297566930479,
    -2.707712349983525,
    1.866628418170587,
    1.0 / 66.0,
)


def _tsit5_dense() -> tuple[tuple[float, ...], ...]:
    """The free 4th-order interpolant of Tsitouras (2011), his ``b_i(θ)`` in the paper's
    factored form, expanded to powers ``θ^1..θ^4``."""
    theta = Polynomial((0.0, 1.0))
    quadratic = lambda c0, c1: Polynomial((c0, c1, 1.0))  # noqa: E731
    root = lambda x: theta - x  # noqa: E731
    polys = [
        -1.0530884977290216
        * theta
        * root(1.3299890189751412)
        * quadratic(0.7139816917074209, -1.4364028541716351),
        0.1017 * theta**2 * quadratic(1.2949852507374631, -2.1966568338249754),
        2.490627285651252793 * theta**2 * quadratic(1.57803468208092486, -2.38535645472061657),
        -16.54810288924490272 * theta**2 * root(1.21712927295533244) * root(0.61620406037800089),
        47.37952196281928122 * theta**2 * root(1.203071208372362603) * root(0.658047292653547382),
        -34.87065786149660974 * theta**2 * root(1.2) * root(2.0 / 3.0),
        2.5 * theta**2 * root(1.0) * root(0.6),
    ]
    rows = [np.pad(p.coef, (0, 5 - len(p.coef)))[1:5] for p in polys]
    rows[0][0] = 1.0  # b_1'(0) = 1 exactly (the product of the rounded factors gives 1 - 4e-17)
    return tuple(tuple(float(c) for c in row) for row in rows)


TSIT5 = Tableau(
    name="tsit5",
    c=(0.0, 0.161, 0.327, 0.9, 0.9800255409045097, 1.0, 1.0),
    a=(
        (0.161,),
        (-0.008480655492356989, 0.335480655492357),
        (2.897153057105493, -6.359448489975075, 4.3622954328695815),
        (5.325864828439257, -11.748883564062828, 7.4955393428898365, -0.09249506636175525),
        (
            5.86145544294642,
            -12.92096931784711,
            8.159367898576159,
            -0.071584973281401,
            -0.028269050394068383,
        ),
    ),
    b=_TSIT5_B,
    b_error=tuple(b - bh for b, bh in zip(_TSIT5_B + (0.0,), _TSIT5_B_HAT)),
    order=5,
    dense=_tsit5_dense(),
)

# Dormand & Prince, "A family of embedded Runge-Kutta formulae", J. Comput. Appl. Math. 6 (1980).
_DOPRI5_B = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)
_DOPRI5_B_HAT = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)
# Shampine's (1986) continuous extension of DOPRI5, as in Hairer, Nørsett & Wanner I, II.6
# (dense output of DOPRI5): y(θ) = y0 + θ r2 + θ(1-θ) r3 + θ²(1-θ) r4 + θ²(1-θ)² r5 with
# r2 = y1 - y0, r3 = h k1 - r2, r4 = 2 r2 - h k1 - h k7 and r5 = h Σ d_i k_i.
_DOPRI5_D = (
    -12715105075 / 11282082432,
    0.0,
    87487479700 / 32700410799,
    -10690763975 / 1880347072,
    701980252875 / 199316789632,
    -1453857185 / 822651844,
    69997945 / 29380423,
)


def _dopri5_dense() -> tuple[tuple[float, ...], ...]:
    theta = Polynomial((0.0, 1.0))
    rows = []
    for i, (b, d) in enumerate(zip(_DOPRI5_B + (0.0,), _DOPRI5_D)):
        first, last = float(i == 0), float(i == 6)
        poly = (
            b * theta
            + (first - b) * theta * (1 - theta)
            + (2 * b - first - last) * theta**2 * (1 - theta)
            + d * theta**2 * (1 - theta) ** 2
        )
        rows.append(tuple(float(c) for c in np.pad(poly.coef, (0, 5 - len(poly.coef)))[1:5]))
    return tuple(rows)


DOPRI5 = Tableau(
    name="dopri5",
    c=(0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0),
    a=(
        (1 / 5,),
        (3 / 40, 9 / 40),
        (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    ),
    b=_DOPRI5_B,
    b_error=tuple(b - bh for b, bh in zip(_DOPRI5_B + (0.0,), _DOPRI5_B_HAT)),
    order=5,
    dense=_dopri5_dense(),
)

SOLVERS = {"rk4": None, "tsit5": TSIT5, "dopri5": DOPRI5}
"""``options.integrator`` -> its tableau (``None``: fixed-step RK4)."""
ADAPTIVE = tuple(name for name, tableau in SOLVERS.items() if tableau is not None)


def embedded_step(tableau: Tableau, vector_field):
    """One step of an FSAL pair.

    Returns:
      ``step(t, y, h, args, k1) -> (y_new, error, k_last, aux_last, ks)``: the solution, the
      error estimate (a :class:`State`-shaped pytree), the last stage's rate and aux at
      ``(t + h, y_new)``, which are the next step's ``k1`` once it is accepted, and every
      stage's rate stacked on a leading axis (for :func:`interpolate`).
    """
    count = len(tableau.c)
    rows = ((),) + tableau.a + (tableau.b,)

    def step(t, y, h, args, k1):
        ks = jax.tree.map(lambda buf, k: buf.at[0].set(k), _empty_stages(y, count), k1)
        ks, y_new, aux_last = _stages(vector_field, t, y, h, args, tableau.c, rows, ks, first=1)
        error = jax.tree.map(lambda k: h * _weighted(jnp.asarray(tableau.b_error), k), ks)
        k_last = jax.tree.map(lambda k: k[-1], ks)
        return y_new, error, k_last, aux_last, ks

    return step


def interpolate(tableau: Tableau, y, h, ks, theta):
    """The pair's continuous extension inside a step: the state at ``t + θ h`` (``θ`` in
    ``[0, 1]``, ``[*B]`` like ``h``) from the step's start ``y`` and stages ``ks`` (stacked on
    a leading axis, as :func:`embedded_step` returns them); 4th order for both pairs, equal
    to the step's ``y_new`` at ``θ = 1``."""
    powers = [theta, theta * theta, theta * theta * theta, theta * theta * theta * theta]
    weights = [sum(c * p for c, p in zip(row, powers)) for row in tableau.dense]

    def leaf(yi, ki):
        return yi + h * sum(w * ki[i] for i, w in enumerate(weights))

    return jax.tree.map(leaf, y, ks)


# ----------------------------------------------------------------------------- step-size control


@dataclasses.dataclass(frozen=True)
class StepControl:
    """Settings of the PI controller (static: part of :class:`~regionreach_jax.controller.Config`).

    A step is accepted when ``|error| / (atol + rtol max(|y|, |y_new|))`` is at most 1 in every
    state entry of its run (or member). Then
    ``h_next = h * clip(safety ratio^-k_I prev^k_P, factor_min, factor_max)`` with
    ``k_P = 0.2 / q``, ``k_I = 1 / q - 0.75 k_P`` (Hairer's DOPRI5 choice, ``q`` the pair's
    order); after a rejection ``h_next = h * clip(safety ratio^(-1/q), factor_min, 1)``.

    ``escape_windows > 0`` also stops a run as stalled once that many doubling windows of
    accepted steps in a row each covered less time than the one before (a finite-time escape,
    recognised long before its steps reach ``dt_min``; see
    :class:`~regionreach_jax.integrate.EscapeWatch`), and as ``max_steps`` once that many
    windows in a row crawled at a pace needing over 10 times the attempts left to reach
    ``t_final`` (:func:`~regionreach_jax.integrate.out_of_pace`). 0: only ``dt_min`` and
    ``max_steps`` stop a run short.

    ``force_dt_min``: a step tried at ``dt_min`` is accepted whatever its error (counted in
    :attr:`~regionreach_jax.integrate.Clock.forced`), and steps never go below ``dt_min``, so a
    jump in the vector field (measured: one robot's torque jumping by about 100 in a stabilised
    sweep member) is stepped over instead of stalling the run. Eight
    forced steps in a row (:data:`~regionreach_jax.integrate.FORCED_IN_A_ROW`) stop it as
    stalled: an escape, or stiffness the pair cannot pass. diffrax's ``force_dtmin`` makes
    the same choice, without that stop.
    """

    rtol: float = 1e-6
    atol: float = 1e-9
    dt_min: float = 1e-10
    dt_max: float = 0.1
    max_steps: int = 1_000_000
    escape_windows: int = 0
    force_dt_min: bool = False
    safety: float = 0.9
    factor_min: float = 0.2
    factor_max: float = 10.0


def error_ratio(error, y, y_new, control: StepControl, num_batch: int):
    """Largest scaled error ``|e| / (atol + rtol max(|y|, |y_new|))`` over every state entry of
    a run, ``[*B]`` (``inf`` where it is not finite).

    The max norm, not the RMS norm of scipy and diffrax: an RMS over all robots dilutes one
    robot's error by ``sqrt(entries)``, so the same ``rtol`` would control a 10,000-robot swarm
    100 times more loosely than the 8-robot example.
    """
    worst = None
    for e, a, b in zip(jax.tree.leaves(error), jax.tree.leaves(y), jax.tree.leaves(y_new)):
        scale = control.atol + control.rtol * jnp.maximum(jnp.abs(a), jnp.abs(b))
        leaf = jnp.max(jnp.abs(e) / scale, axis=tuple(range(e.ndim - num_batch)))
        worst = leaf if worst is None else jnp.maximum(worst, leaf)
    return jnp.where(jnp.isfinite(worst), worst, jnp.inf)


def next_step_size(control: StepControl, order: int, h, ratio, prev_ratio, accepted):
    """The PI controller: ``(h_next, prev_ratio_next)``."""
    k_p = 0.2 / order
    k_i = 1.0 / order - 0.75 * k_p
    tiny = jnp.finfo(h.dtype).tiny
    safe_ratio = jnp.maximum(ratio, tiny)
    grow = control.safety * safe_ratio ** (-k_i) * prev_ratio**k_p
    shrink = control.safety * safe_ratio ** (-1.0 / order)
    factor = jnp.where(
        accepted,
        jnp.clip(grow, control.factor_min, control.factor_max),
        jnp.clip(shrink, control.factor_min, 1.0),
    )
    factor = jnp.where(jnp.isfinite(factor), factor, control.factor_min)
    h_next = jnp.minimum(h * factor, control.dt_max)
    prev_next = jnp.where(accepted, jnp.maximum(ratio, 1e-4), prev_ratio)
    return h_next, prev_next
