"""The communication graph: an undirected weighted graph over robots plus pinning weights.

Paper symbols (docs/MODEL.md "Graph"):

* ``a_ij = a_ji >= 0``: edge weights between robots ``i`` and ``j`` (``a_ii = 0``).
* ``a_i0 >= 0``: pinning weight; ``a_i0 > 0`` means robot ``i`` measures the region itself.
* ``L + Λ``: the graph Laplacian plus ``diag(a_i0)``; its smallest eigenvalue enters the
  theorem's sufficient condition ``η >= δ0 / λ_min(L + Λ)``.

The graph is stored as a *directed* edge list holding each undirected edge twice, so sums
over neighbours are sums over edges (no dense ``N x N`` matrix):
``Σ_j a_ij (q_i - q_j) = Σ_{e: receiver(e) = i} a_e (q[receivers[e]] - q[senders[e]])``.

Both ways between robots and edges are gathers, never scatters: the edges of each robot sit in
fixed-width slot tables (``receiver_slots``, ``sender_slots``), and the two linear operations
:func:`to_edges` (robots -> edges) and :func:`from_edges` (edges -> robots, a sum over slots)
are JAX primitives that are each other's transpose. A scatter would stop XLA:CPU from
compiling a whole time-stepping loop into one kernel (its small-loop hoisting pass skips loops
that hold one), which is most of a step's cost on a CPU; a plain gather's reverse pass is a
scatter, hence the primitives.

Builders and validation run on the host in NumPy/SciPy (they are structure, not physics).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Graph:
    """Edge list of an undirected graph (each edge in both directions) plus pinning weights.

    Attributes:
      senders: ``[E]`` int32, the ``j`` of each directed edge ``i <- j``.
      receivers: ``[E]`` int32, the ``i`` of each directed edge.
      weights: ``[E, *B]`` float, ``a_ij`` (the same value on both directions of an edge).
      pin: ``[N, *B]`` float, ``a_i0``.
      receiver_slots: ``[N, D]`` int32, the edges whose receiver is robot ``i``, in edge
        order, padded with ``E`` (``D``: the largest degree, at least 1).
      sender_slots: ``[N, D]`` int32, the same for senders.

    The integer fields are structure: members of an ensemble share them, while the weights
    may carry trailing member axes ``*B``.
    """

    senders: jax.Array
    receivers: jax.Array
    weights: jax.Array
    pin: jax.Array
    receiver_slots: jax.Array
    sender_slots: jax.Array

    @property
    def num_robots(self) -> int:
        return self.pin.shape[0]


def neighbor_sum(graph: Graph, values: jax.Array, fn=lambda own, other: own - other) -> jax.Array:
    """``Σ_j a_ij fn(q_i, q_j)`` for every robot ``i``, as one sum over edges.

    Args:
      graph: the communication graph.
      values: ``[N, n, *B]`` or ``[N, *B]`` per-robot quantity ``q`` (``*B``: members).
      fn: pairwise term; the default gives the Laplacian action ``Σ_j a_ij (q_i - q_j)``.

    Returns:
      ``[N, ...]`` array of neighbour sums.
    """
    own = to_edges(values, graph.receivers, graph.receiver_slots)
    other = to_edges(values, graph.senders, graph.sender_slots)
    term = fn(own, other)
    weights = graph.weights  # [E, *B]: a component axis of the term sits between E and *B
    if term.ndim > weights.ndim:
        weights = jnp.expand_dims(weights, 1)
    return from_edges(weights * term, graph.receivers, graph.receiver_slots)


def to_edges(values: jax.Array, index: jax.Array, slots: jax.Array) -> jax.Array:
    """``values[index]``: ``[N, ...]`` per robot to ``[E, ...]`` per edge (``slots``: the
    slot table of ``index``, for the transpose)."""
    return _to_edges_p.bind(values, index, slots)


def from_edges(edge_values: jax.Array, index: jax.Array, slots: jax.Array) -> jax.Array:
    """``Σ_{e: index[e] = i} edge_values[e]`` for every robot ``i`` (``[E, ...]`` to
    ``[N, ...]``), summed in edge order over the slot table ``slots`` of ``index``."""
    return _from_edges_p.bind(edge_values, index, slots)


def take_rows(values: jax.Array, index: np.ndarray) -> jax.Array:
    """``values[index]`` along axis 0 for a static NumPy ``index`` of any shape, through
    :func:`to_edges`, so that its reverse pass is a gather too (no scatter)."""
    index = np.asarray(index)
    flat = index.reshape(-1)
    rows = to_edges(values, jnp.asarray(flat, jnp.int32), jnp.asarray(slot_table(flat, values.shape[0])))
    return rows.reshape(index.shape + values.shape[1:])


def _gather_edges(values, index, slots):
    return jnp.take(values, index, axis=0, mode="clip")


def _sum_slots(edge_values, index, slots):
    padded = jnp.concatenate([edge_values, jnp.zeros_like(edge_values[:1])], axis=0)
    picked = jnp.take(padded, slots, axis=0, mode="clip")  # [N, D, ...]
    if slots.shape[1] > _UNROLLED_SLOTS:
        return jnp.sum(picked, axis=1)
    # Added slot by slot in edge order, as a segment sum over sorted indices adds them.
    total = picked[:, 0]
    for slot in range(1, slots.shape[1]):
        total = total + picked[:, slot]
    return total


_UNROLLED_SLOTS = 8  # wider tables (a hub's edges) are one reduction, not a chain of adds


def _linear_primitive(name, impl, out_rows):
    primitive = Primitive(name)
    primitive.def_impl(impl)
    primitive.def_abstract_eval(
        lambda x, index, slots: jax.core.ShapedArray((out_rows(index, slots),) + x.shape[1:], x.dtype)
    )
    mlir.register_lowering(primitive, mlir.lower_fun(impl, multiple_results=False))
    return primitive


_to_edges_p = _linear_primitive("regionreach_to_edges", _gather_edges, lambda index, slots: index.shape[0])
_from_edges_p = _linear_primitive("regionreach_from_edges", _sum_slots, lambda index, slots: slots.shape[0])
_TRANSPOSE = {_to_edges_p: _from_edges_p, _from_edges_p: _to_edges_p}


def _linear_jvp(primitive):
    def jvp(primals, tangents):
        x, index, slots = primals
        out = primitive.bind(x, index, slots)
        if type(tangents[0]) is ad.Zero:
            return out, ad.Zero(jax.core.get_aval(out).to_tangent_aval())
        return out, primitive.bind(tangents[0], index, slots)

    return jvp


def _linear_transpose(primitive):
    def transpose(cotangent, x, index, slots):
        if type(cotangent) is ad.Zero:
            return ad.Zero(x.aval), None, None
        return _TRANSPOSE[primitive].bind(cotangent, index, slots), None, None

    return transpose


def _linear_batch(primitive, impl):
    def batch(args, dims):
        x, index, slots = args
        x_dim, index_dim, slots_dim = dims
        if index_dim is not None or slots_dim is not None:  # per-member structure: plain gathers
            return jax.vmap(impl, in_axes=dims)(x, index, slots), 0
        # The per-robot axis stays first; the batch axis goes last, as members do.
        x = jnp.moveaxis(x, x_dim, -1)
        out = primitive.bind(x, index, slots)
        return out, out.ndim - 1

    return batch


for _primitive, _impl in ((_to_edges_p, _gather_edges), (_from_edges_p, _sum_slots)):
    ad.primitive_jvps[_primitive] = _linear_jvp(_primitive)
    ad.primitive_transposes[_primitive] = _linear_transpose(_primitive)
    batching.primitive_batchers[_primitive] = _linear_batch(_primitive, _impl)


def slot_table(index: np.ndarray, num_robots: int) -> np.ndarray:
    """``[N, D]`` the edges ``e`` with ``index[e] = i`` for each robot ``i``, in edge order,
    padded with ``E`` (host side; ``D`` the largest count, at least 1)."""
    index = np.asarray(index, dtype=np.int64)
    counts = np.bincount(index, minlength=num_robots)
    table = np.full((num_robots, max(int(counts.max(initial=0)), 1)), index.size, dtype=np.int32)
    order = np.argsort(index, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    table[index[order], np.arange(index.size) - starts[index[order]]] = order
    return table


# ----------------------------------------------------------------------------- builders
# Each builder returns an undirected edge array ``[M, 3]`` of rows ``(i, j, a_ij)`` with i < j.


def ring_edges(num_robots: int, weight: float = 1.0) -> np.ndarray:
    """Cycle 0-1-...-(N-1)-0 (for N = 2 a single edge; N = 1 has no edges)."""
    if num_robots < 3:
        return path_edges(num_robots, weight)
    i = np.arange(num_robots)
    j = (i + 1) % num_robots
    return _as_edges(np.minimum(i, j), np.maximum(i, j), weight)


def path_edges(num_robots: int, weight: float = 1.0) -> np.ndarray:
    """Path 0-1-...-(N-1)."""
    i = np.arange(num_robots - 1)
    return _as_edges(i, i + 1, weight)


def complete_edges(num_robots: int, weight: float = 1.0) -> np.ndarray:
    """Every pair connected."""
    i, j = np.triu_indices(num_robots, k=1)
    return _as_edges(i, j, weight)


def star_edges(num_robots: int, weight: float = 1.0, center: int = 0) -> np.ndarray:
    """Robot ``center`` connected to every other robot."""
    others = np.array([k for k in range(num_robots) if k != center], dtype=np.int64)
    hub = np.full_like(others, center)
    return _as_edges(np.minimum(hub, others), np.maximum(hub, others), weight)


def _as_edges(i, j, weight) -> np.ndarray:
    i = np.asarray(i, dtype=np.float64)
    return np.stack([i, np.asarray(j, dtype=np.float64), np.broadcast_to(weight, i.shape)], axis=1)


def knn_edges(positions, k: int, weight: float = 1.0) -> np.ndarray:
    """Each robot joined to its ``k`` nearest robots at ``positions [N, n]``, symmetrised (an
    edge if either end picks the other); ``O(N log N)`` with a k-d tree."""
    from scipy.spatial import cKDTree

    positions = np.asarray(positions, float)
    n = len(positions)
    k = min(int(k), n - 1)
    if k < 1:
        return _as_edges([], [], weight)
    _, nearest = cKDTree(positions).query(positions, k=k + 1)
    i = np.repeat(np.arange(n), k)
    j = nearest[:, 1:].reshape(-1)
    pairs = np.unique(np.stack([np.minimum(i, j), np.maximum(i, j)], axis=1), axis=0)
    return _as_edges(pairs[:, 0], pairs[:, 1], weight)


def geometric_edges(positions, radius: float, weight: float = 1.0) -> np.ndarray:
    """Every pair of robots closer than ``radius`` at ``positions [N, n]`` (random geometric
    graph); ``O(N log N + E)`` with a k-d tree."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(np.asarray(positions, float)).query_pairs(radius, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else pairs.reshape(0, 2)
    return _as_edges(pairs[:, 0], pairs[:, 1], weight)


BUILDERS = {"ring": ring_edges, "path": path_edges, "complete": complete_edges, "star": star_edges}
POSITION_BUILDERS = {"knn": knn_edges, "geometric": geometric_edges}  # built from x0 at t = 0


# ----------------------------------------------------------------------------- validation


def make_graph(num_robots: int, edges, pin, *, dtype=None, field: str = "graph") -> Graph:
    """Validate an undirected edge list and pinning weights and build a :class:`Graph`.

    Args:
      num_robots: N.
      edges: ``[M, 3]`` rows ``(i, j, a_ij)``, undirected, each pair at most once.
      pin: ``[N]`` pinning weights ``a_i0``.
      dtype: float dtype of the weights (default: JAX's default float).
      field: name used in error messages.

    Raises:
      ValueError: naming the problem (self-loop, index out of range, negative or duplicate
        edge, negative pin weight, no pinned robot, disconnected graph).
    """
    edges = np.asarray(edges, dtype=np.float64).reshape(-1, 3)
    pin = np.asarray(pin, dtype=np.float64)
    if pin.shape != (num_robots,):
        raise ValueError(f"{field}: pinning weights must have shape ({num_robots},), got {pin.shape}")
    if not np.all(np.isfinite(edges)) or not np.all(np.isfinite(pin)):
        raise ValueError(f"{field}: edge and pinning weights must be finite numbers")
    i, j, w = edges[:, 0], edges[:, 1], edges[:, 2]
    if np.any(i != np.round(i)) or np.any(j != np.round(j)):
        raise ValueError(f"{field}.edges: robot indices must be integers")
    i, j = i.astype(np.int64), j.astype(np.int64)
    bad = (i < 0) | (i >= num_robots) | (j < 0) | (j >= num_robots)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise ValueError(f"{field}.edges: edge ({i[k]}, {j[k]}) names a robot outside 0..{num_robots - 1}")
    if np.any(i == j):
        k = int(np.argmax(i == j))
        raise ValueError(f"{field}.edges: self-loop at robot {i[k]} (a_ii must be 0)")
    if np.any(w < 0):
        k = int(np.argmax(w < 0))
        raise ValueError(f"{field}.edges: edge ({i[k]}, {j[k]}) has negative weight {w[k]}")
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    keys = lo * num_robots + hi
    uniq, counts = np.unique(keys, return_counts=True)
    if np.any(counts > 1):
        key = int(uniq[np.argmax(counts > 1)])
        raise ValueError(f"{field}.edges: edge ({key // num_robots}, {key % num_robots}) is listed twice")
    if np.any(pin < 0):
        raise ValueError(f"{field}: pinning weights a_i0 must be >= 0, got {pin.tolist()}")
    if not np.any(pin > 0):
        raise ValueError(f"{field}: no robot sees the region (every a_i0 is 0); pin at least one robot")
    positive = w > 0
    components = connected_components(num_robots, lo[positive], hi[positive])
    if components.max() > 0:
        lonely = np.flatnonzero(components != components[0])[:10].tolist()
        raise ValueError(
            f"{field}: the graph is disconnected ({components.max() + 1} components); "
            f"robots {lonely} cannot reach robot 0"
        )
    # Directed edge list sorted by receiver, so segment sums can use sorted indices.
    receivers = np.concatenate([lo, hi])
    senders = np.concatenate([hi, lo])
    weights = np.concatenate([w, w])
    order = np.lexsort((senders, receivers))
    float_dtype = np.dtype(dtype or jnp.result_type(float))
    # Converted on the host: a device-side conversion compiles a program per shape.
    senders, receivers = senders[order], receivers[order]
    return Graph(
        senders=jnp.asarray(senders.astype(np.int32)),
        receivers=jnp.asarray(receivers.astype(np.int32)),
        weights=jnp.asarray(weights[order].astype(float_dtype), dtype=float_dtype),
        pin=jnp.asarray(np.asarray(pin, dtype=float_dtype), dtype=float_dtype),
        receiver_slots=jnp.asarray(slot_table(receivers, num_robots)),
        sender_slots=jnp.asarray(slot_table(senders, num_robots)),
    )


def connected_components(num_robots: int, i, j) -> np.ndarray:
    """Component label of every robot (``O(N + E)``, SciPy's csgraph)."""
    adjacency = scipy.sparse.coo_matrix(
        (np.ones(len(i)), (np.asarray(i), np.asarray(j))), shape=(num_robots, num_robots)
    )
    _, labels = scipy.sparse.csgraph.connected_components(adjacency, directed=False)
    return labels


def laplacian_plus_pinning(graph: Graph) -> scipy.sparse.csr_matrix:
    """``L + Λ`` as a sparse matrix (host side)."""
    n = graph.num_robots
    rows = np.asarray(graph.receivers)
    cols = np.asarray(graph.senders)
    w = np.asarray(graph.weights, dtype=np.float64)
    adjacency = scipy.sparse.coo_matrix((w, (rows, cols)), shape=(n, n)).tocsr()
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    return (scipy.sparse.diags(degree + np.asarray(graph.pin, np.float64)) - adjacency).tocsr()


def lambda_min(graph: Graph) -> float:
    """Smallest eigenvalue of ``L + Λ`` (positive for a connected graph with a pinned robot)."""
    matrix = laplacian_plus_pinning(graph)
    if graph.num_robots <= 2000:
        return float(np.linalg.eigvalsh(matrix.toarray())[0])
    value = scipy.sparse.linalg.eigsh(matrix, k=1, sigma=0.0, which="LM", return_eigenvectors=False)
    return float(value[0])
