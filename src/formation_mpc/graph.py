"""Communication graphs: who hears whom in one MPC cycle, as padded neighbour arrays.

A graph over N agents is stored as ``nbr`` (N, K_max) int64, row i listing agent i's neighbours N_i in
ascending id order and padded with −1, and ``deg`` (N,) int64, the number of valid entries per row. The
shapes stay fixed for the whole cycle, so batched (numba) code can loop ``for k in range(deg[i])`` without
Python lists. Agent ids are row indices and never change: an agent that has left or died keeps its row,
with ``deg = 0``, and appears in nobody's row (the ``alive`` mask), so arrays indexed by agent id (poses,
θ^i, z^i) stay aligned across rebuilds and joins.

Kinds (``GraphSpec.kind``):

* ``"range"``: i ~ j when ‖q_i − q_j‖ ≤ range [m] (time-varying as agents move). Built with a k-d tree
  (scipy ``cKDTree.query_pairs``): memory is O(N + E), never N×N.
* ``"knn"``: i ~ j when j is among i's k nearest agents *or* i is among j's (symmetrized, so the graph is
  undirected and every agent has at least min(k, N_alive − 1) neighbours; some have more).
* ``"complete"``: every alive pair. Its padded array is N × (N_alive − 1) by nature: fine for small teams,
  quadratic in memory for large ones (use ``range`` or ``knn`` there).
* ``"file"``: a fixed edge list read from a file (see `load_edge_list`); edges are undirected.

Every kind gives a symmetric graph (j ∈ N_i ⇔ i ∈ N_j). Message drops are the only asymmetry: with
``drop_probability`` p, `round_mask` draws, per communication round and per *directed* message j → i,
whether i hears j (probability 1 − p, independently, from a seeded ``numpy.random.Generator``). The mask
(N, K_max) is then the in-neighbour set of that round and may be asymmetric (i hears j while j does not
hear i); the PI optimizer uses it as such, i.e. agent i's consensus term is Σ over the j it heard of
(θ^i − θ^j) (`laplacian_apply_masked`). Caveat for the PI integral (docs/math.md §4): Σ_i z^i ≡ 0 relies
on the Laplacian's columns summing to zero, which holds for symmetric masks only; with one-sided drops
Σ_i z^i drifts while the agents disagree, which shifts the agreed point off the team optimum by an amount
that shrinks with the disagreement. ``round_mask(..., symmetric=True)`` drops both directions of a link
together (one draw per undirected edge), which keeps Σ_i z^i ≡ 0 exactly.

The graph is rebuilt by callers once per MPC cycle (or when agents join or leave), never per round.
"""

from __future__ import annotations

import functools
import json
import math
import numbers
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from formation_mpc.errors import UsageError
from formation_mpc.inputs import check_yaml_limits, read_user_file
from formation_mpc.jit import kernel

KINDS = ("range", "knn", "complete", "file")

IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
FloatArray = NDArray[np.float64]


def _is_real(x: object) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


@dataclass(frozen=True)
class GraphSpec:
    """How the communication graph is built each cycle (the scenario's ``graph`` section).

    kind: one of ``KINDS``; range: link radius [m] (kind "range"); k: neighbours per agent before
    symmetrization (kind "knn"); file: edge-list path (kind "file"); drop_probability: chance in [0, 1)
    that one directed message is lost in one round. Fields a kind does not use are ignored.
    """

    kind: str
    range: float = 0.0
    k: int = 0
    file: str | None = None
    drop_probability: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"graph.kind {self.kind!r} is unknown; choose one of {', '.join(KINDS)}")
        if self.kind == "range" and not (_is_real(self.range) and math.isfinite(self.range)):
            raise ValueError(f"graph.range must be a finite number of metres > 0 for kind 'range', got {self.range!r}")
        if self.kind == "range" and self.range <= 0.0:
            raise ValueError(f"graph.range must be > 0 [m] for kind 'range', got {self.range!r}")
        if self.kind == "knn" and (isinstance(self.k, bool) or not isinstance(self.k, numbers.Integral) or self.k < 1):
            raise ValueError(f"graph.k must be an integer ≥ 1 for kind 'knn', got {self.k!r}")
        if self.kind == "file" and not self.file:
            raise ValueError("graph.file must name an edge-list file (.txt/.csv/.json/.yaml) for kind 'file'")
        p = self.drop_probability
        if not (_is_real(p) and 0.0 <= p < 1.0):
            raise ValueError(f"graph.drop_probability must be a number in [0, 1), got {p!r}")


@dataclass(frozen=True, eq=False)
class Graph:
    """One cycle's communication graph over N agents (ids 0..N−1), symmetric.

    nbr: (N, K_max) int64, row i = ids of i's neighbours ascending, padded with −1; deg: (N,) int64;
    alive: (N,) bool, dead agents have deg 0 and appear in no row; kind: the GraphSpec kind it came from;
    drop_probability: per-message loss used by `round_mask`. Arrays are read-only.
    """

    nbr: IntArray
    deg: IntArray
    alive: BoolArray
    kind: str = "edges"
    drop_probability: float = 0.0

    @property
    def n_agents(self) -> int:
        """Number of agent rows N (dead agents included)."""
        return int(self.deg.shape[0])

    @property
    def k_max(self) -> int:
        """Padded row width K_max (≥ 1)."""
        return int(self.nbr.shape[1])

    @property
    def valid(self) -> BoolArray:
        """(N, K_max) bool: True where ``nbr`` holds a neighbour (not padding)."""
        return self.nbr >= 0

    @functools.cached_property
    def reverse_slot(self) -> IntArray:
        """(N, K_max) int64: for slot (i, k) with j = nbr[i, k], the column of i in row j; −1 on padding."""
        return _reverse_slots(self.nbr, self.deg)

    @functools.cached_property
    def edge_slots(self) -> tuple[IntArray, IntArray]:
        """Flat slot indices into (N, K_max) of each undirected edge (i < j): (slot of j in row i, of i in row j).

        Both (E,) int64, edges in the order of `edges`.
        """
        i, k = np.nonzero((self.nbr >= 0) & (self.nbr > np.arange(self.n_agents)[:, None]))
        j = self.nbr[i, k]
        width = self.k_max
        return _readonly(i * width + k), _readonly(j * width + self.reverse_slot[i, k])


# --------------------------------------------------------------------------------------------- building


def _as_alive(alive: ArrayLike | None, n: int) -> BoolArray:
    if alive is None:
        return np.ones(n, dtype=bool)
    a = np.asarray(alive)
    if a.shape != (n,):
        raise ValueError(f"alive must be a boolean mask of shape ({n},), one entry per agent, got shape {a.shape}")
    if a.dtype != np.bool_:
        raise ValueError(f"alive must be a boolean mask (dtype bool), got dtype {a.dtype}")
    return a.copy()


def _readonly(a: NDArray) -> NDArray:
    a.setflags(write=False)
    return a


def graph_from_edges(
    n_agents: int,
    edges: ArrayLike,
    alive: ArrayLike | None = None,
    *,
    kind: str = "edges",
    drop_probability: float = 0.0,
    pad_to: int | None = None,
) -> Graph:
    """The symmetric Graph over n_agents with the undirected edges (E, 2) of agent ids.

    Duplicates and both orientations of an edge are merged; edges touching a dead agent (alive False) are
    left out. pad_to: minimum row width K_max (rows are padded to max(pad_to, max degree, 1)), so a caller
    can keep one shape across rebuilds. Raises ValueError on ids outside 0..n_agents−1 or self-loops.
    """
    n = int(n_agents)
    if n < 0:
        raise ValueError(f"n_agents must be ≥ 0, got {n_agents}")
    alive_mask = _as_alive(alive, n)
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    if e.size and (e.min() < 0 or e.max() >= n):
        bad = e[(e < 0) | (e >= n)][0]
        raise ValueError(f"edge id {bad} is out of range; agent ids must be integers 0..{n - 1} for {n} agents")
    if np.any(e[:, 0] == e[:, 1]):
        i = e[e[:, 0] == e[:, 1]][0, 0]
        raise ValueError(f"edge ({i}, {i}) is a self-loop; an agent is not its own neighbour")
    e = e[alive_mask[e[:, 0]] & alive_mask[e[:, 1]]]
    # Both directions, then one sorted key per directed edge: row-major order (i, then j) and dedup at once.
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    key = np.sort(src * n + dst)
    key = key[np.concatenate([[True], key[1:] != key[:-1]])] if key.size else key  # np.unique is slower here
    src, dst = key // max(n, 1), key % max(n, 1)
    deg = np.bincount(src, minlength=n).astype(np.int64)
    width = max(int(deg.max()) if n else 0, pad_to or 0, 1)
    start = np.concatenate([[0], np.cumsum(deg)[:-1]]) if n else np.zeros(0, dtype=np.int64)
    col = np.arange(key.size, dtype=np.int64) - start[src]
    nbr = np.full((n, width), -1, dtype=np.int64)
    nbr[src, col] = dst
    return Graph(
        nbr=_readonly(nbr),
        deg=_readonly(deg),
        alive=_readonly(alive_mask),
        kind=kind,
        drop_probability=float(drop_probability),
    )


def _alive_positions(positions: ArrayLike, alive: BoolArray) -> tuple[FloatArray, IntArray]:
    ids = np.flatnonzero(alive).astype(np.int64)
    pts = np.asarray(positions, dtype=np.float64)[ids]
    if not np.all(np.isfinite(pts)):
        bad = ids[~np.all(np.isfinite(pts), axis=1)][0]
        raise ValueError(f"positions of alive agents must be finite; agent {bad} has {pts[ids == bad][0].tolist()}")
    return pts, ids


def _range_edges(pts: FloatArray, ids: IntArray, radius: float) -> IntArray:
    if ids.size < 2:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    return ids[pairs.astype(np.int64)]


def _knn_edges(pts: FloatArray, ids: IntArray, k: int) -> IntArray:
    m = ids.size
    if m < 2:
        return np.zeros((0, 2), dtype=np.int64)
    kk = min(k, m - 1)
    _, idx = cKDTree(pts).query(pts, k=kk + 1)
    idx = np.asarray(idx, dtype=np.int64).reshape(m, kk + 1)
    # Drop each row's own index; with coincident points the self entry need not be first, and it can be
    # missing when more than kk + 1 points coincide, then the last (farthest) entry goes.
    is_self = idx == np.arange(m)[:, None]
    is_self[~is_self.any(axis=1), -1] = True
    others = idx[~is_self].reshape(m, kk)
    src = np.repeat(np.arange(m, dtype=np.int64), kk)
    return np.stack([ids[src], ids[others.ravel()]], axis=1)


def _complete_edges(ids: IntArray) -> IntArray:
    i, j = np.triu_indices(ids.size, k=1)
    return np.stack([ids[i], ids[j]], axis=1)


def build_graph(
    spec: GraphSpec, positions: ArrayLike, alive: ArrayLike | None = None, *, pad_to: int | None = None
) -> Graph:
    """The Graph of this cycle for N agents at ``positions`` (N, 2) [m], world frame.

    alive: (N,) bool, default all True; dead agents get no neighbours and are nobody's neighbour (their
    positions are ignored and may be NaN). pad_to: minimum row width, see `graph_from_edges`.
    """
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions must have shape (n_agents, 2) [m], got {pos.shape}")
    n = pos.shape[0]
    alive_mask = _as_alive(alive, n)
    pts, ids = _alive_positions(pos, alive_mask)
    if spec.kind == "range":
        e = _range_edges(pts, ids, float(spec.range))
    elif spec.kind == "knn":
        e = _knn_edges(pts, ids, int(spec.k))
    elif spec.kind == "complete":
        e = _complete_edges(ids)
    else:
        assert spec.file is not None  # GraphSpec checked it
        e = load_edge_list(spec.file, n)
    return graph_from_edges(n, e, alive_mask, kind=spec.kind, drop_probability=spec.drop_probability, pad_to=pad_to)


# ------------------------------------------------------------------------------------------- edge files

_INT = re.compile(r"[+]?\d+\Z")


def load_edge_list(path: str | os.PathLike[str], n_agents: int) -> IntArray:
    """The undirected edges (E, 2) int64 listed in an edge-list file, checked against n_agents.

    Formats by suffix: ``.json``, ``.yaml``/``.yml``: a list of [i, j] pairs, or a mapping with key
    ``edges`` holding one; anything else (``.txt``, ``.csv``, ...): one pair "i j" or "i,j" per line,
    ``#`` starts a comment, blank lines are skipped, and a first line of two non-numeric column names
    (e.g. "i,j") is a header. Raises ValueError naming the file and the line (text, YAML) or entry (JSON)
    of a malformed pair, an id outside 0..n_agents−1 or a self-loop. Parsing is cached per file version.
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise UsageError(
            f"graph.file {str(path)!r} cannot be read ({exc.strerror}); give an existing edge-list file"
        ) from None
    pairs, where = _parse_edge_file(str(p.resolve()), st.st_mtime_ns, st.st_size)
    n = int(n_agents)
    bad = np.flatnonzero(np.any((pairs < 0) | (pairs >= n), axis=1))
    if bad.size:
        b = int(bad[0])
        raise UsageError(
            f"{path}: {where[b]}: edge {pairs[b].tolist()} names an agent outside 0..{n - 1} ({n} agents); fix the id"
        )
    return pairs.copy()


@functools.lru_cache(maxsize=16)
def _parse_edge_file(path: str, mtime_ns: int, size: int) -> tuple[IntArray, tuple[str, ...]]:
    del mtime_ns, size  # cache key only: a changed file is parsed again
    text = read_user_file(path, "graph.file")
    suffix = Path(path).suffix.lower()
    if suffix in (".json", ".yaml", ".yml"):
        items, where = _structured_items(path, text, suffix)
        rows = [_pair_from_items(path, w, item) for item, w in zip(items, where, strict=True)]
    else:
        rows, where = _text_pairs(path, text)
    for (i, j), w in zip(rows, where, strict=True):
        if i == j:
            raise UsageError(f"{path}: {w}: edge [{i}, {j}] is a self-loop; an agent is not its own neighbour")
    arr = np.array(rows, dtype=np.int64).reshape(-1, 2)
    arr.setflags(write=False)
    return arr, tuple(where)


def _text_pairs(path: str, text: str) -> tuple[list[tuple[int, int]], list[str]]:
    rows: list[tuple[int, int]] = []
    where: list[str] = []
    seen_content = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = [t for t in re.split(r"[,\s;]+", line) if t]
        first = not seen_content
        seen_content = True
        if first and len(tokens) == 2 and not any(_INT.match(t) or t.lstrip("+-").isdigit() for t in tokens):
            continue  # header such as "i,j" or "source target"
        if len(tokens) != 2:
            raise UsageError(f"{path}: line {lineno}: expected two agent ids 'i j', got {line!r}")
        for t in tokens:
            if not _INT.match(t):
                raise UsageError(f"{path}: line {lineno}: agent id {t!r} is not a non-negative integer")
        rows.append((int(tokens[0]), int(tokens[1])))
        where.append(f"line {lineno}")
    return rows, where


def _structured_items(path: str, text: str, suffix: str) -> tuple[list[object], list[str]]:
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
        lines: list[str] | None = None
    else:
        check_yaml_limits(text, path)
        try:
            data = yaml.safe_load(text)
            node = yaml.compose(text, Loader=yaml.SafeLoader)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            at = f"line {mark.line + 1}" if mark is not None else "parse"
            raise UsageError(f"{path}: {at}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
        if isinstance(node, yaml.MappingNode):
            node = next((v for k, v in node.value if k.value == "edges"), None)
        lines = [f"line {it.start_mark.line + 1}" for it in node.value] if isinstance(node, yaml.SequenceNode) else None
    if isinstance(data, dict):
        if set(data) != {"edges"}:
            raise UsageError(f"{path}: expected a list of [i, j] pairs or a mapping with the single key 'edges'")
        data = data["edges"]
    if data is None:
        data = []
    if not isinstance(data, list):
        raise UsageError(f"{path}: expected a list of [i, j] pairs, got {type(data).__name__}")
    where = lines if lines is not None and len(lines) == len(data) else [f"entry {k}" for k in range(len(data))]
    return data, where


def _pair_from_items(path: str, where: str, item: object) -> tuple[int, int]:
    ok = (
        isinstance(item, list | tuple)
        and len(item) == 2
        and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in item)
    )
    if not ok:
        raise UsageError(f"{path}: {where}: expected a pair [i, j] of non-negative integer agent ids, got {item!r}")
    assert isinstance(item, list | tuple)
    return int(item[0]), int(item[1])


# ------------------------------------------------------------------------------------------------ drops


def round_mask(graph: Graph, rng: np.random.Generator, *, symmetric: bool = False) -> BoolArray:
    """The (N, K_max) bool mask of messages heard in one communication round.

    mask[i, k] is True when agent i hears its neighbour nbr[i, k] this round; padding is always False.
    Each directed message is lost independently with probability graph.drop_probability (one uniform draw
    per slot from rng), so the mask can be asymmetric: use it as the in-neighbour set. symmetric=True loses
    both directions of a link together (one draw per undirected edge). With probability 0 the mask is
    `Graph.valid` and rng is not advanced.
    """
    valid = graph.nbr >= 0
    p = graph.drop_probability
    if p <= 0.0:
        return valid
    if not symmetric:
        return valid & (rng.random(graph.nbr.shape) >= p)
    # One draw per undirected edge, written to its slot (i, k) with i < j and to the reverse slot.
    upper, mirror = graph.edge_slots
    heard = rng.random(upper.size) >= p
    keep = np.zeros(graph.nbr.shape, dtype=bool)
    flat = keep.reshape(-1)
    flat[upper] = heard
    flat[mirror] = heard
    return keep


def _reverse_slots(nbr: IntArray, deg: IntArray) -> IntArray:
    n, width = nbr.shape
    i, k = np.nonzero(nbr >= 0)
    j = nbr[i, k]
    key = i * n + j  # row-major, already sorted because rows are ascending
    pos = np.searchsorted(key, j * n + i)
    rev = np.full((n, width), -1, dtype=np.int64)
    rev[i, k] = k[pos]
    rev.setflags(write=False)
    return rev


# ------------------------------------------------------------------------------------------- Laplacian


@kernel
def _laplacian_kernel(nbr, deg, values, out):
    n, d = values.shape
    for i in range(n):
        for c in range(d):
            out[i, c] = 0.0
        for k in range(deg[i]):
            j = nbr[i, k]
            for c in range(d):
                out[i, c] += values[i, c] - values[j, c]
    return out


@kernel
def _laplacian_masked_kernel(nbr, deg, mask, values, out):
    n, d = values.shape
    for i in range(n):
        for c in range(d):
            out[i, c] = 0.0
        for k in range(deg[i]):
            if mask[i, k]:
                j = nbr[i, k]
                for c in range(d):
                    out[i, c] += values[i, c] - values[j, c]
    return out


def _check_laplacian_args(nbr: IntArray, deg: IntArray, values: FloatArray, out: FloatArray | None) -> FloatArray:
    if values.ndim != 2 or values.shape[0] != nbr.shape[0] or deg.shape != (nbr.shape[0],):
        raise ValueError(
            f"values must have shape (N, d) with N = {nbr.shape[0]} rows of nbr and deg, got values {values.shape}, "
            f"deg {deg.shape}"
        )
    if out is None:
        return np.empty(values.shape, dtype=np.float64)
    if out.shape != values.shape or np.shares_memory(out, values):
        raise ValueError(f"out must be a separate array of shape {values.shape}, not overlapping values")
    return out


def laplacian_apply(nbr: IntArray, deg: IntArray, values: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """L X: row i is Σ_{j ∈ N_i} (x_i − x_j), shape (N, d), for values X (N, d) and the graph (nbr, deg).

    The PI consensus term. out: optional (N, d) float64 buffer written in place and returned (must not
    overlap values); without it one array is allocated. Rows with deg 0 (dead agents) are zero.
    """
    return _laplacian_kernel(nbr, deg, values, _check_laplacian_args(nbr, deg, values, out))


def laplacian_apply_masked(
    nbr: IntArray, deg: IntArray, mask: BoolArray, values: FloatArray, out: FloatArray | None = None
) -> FloatArray:
    """Row i = Σ over the j = nbr[i, k] with mask[i, k] of (x_i − x_j), shape (N, d): one round with drops.

    mask: (N, K_max) bool from `round_mask` (the in-neighbours heard this round); otherwise as
    `laplacian_apply`.
    """
    if mask.shape != nbr.shape:
        raise ValueError(f"mask must have the shape of nbr {nbr.shape}, got {mask.shape}")
    return _laplacian_masked_kernel(nbr, deg, mask, values, _check_laplacian_args(nbr, deg, values, out))


# ------------------------------------------------------------------------------------------ structure


def edges(graph: Graph) -> IntArray:
    """The undirected edges (E, 2) int64 of graph, each once as (i, j) with i < j, in lexicographic order."""
    i, k = np.nonzero(graph.nbr >= 0)
    j = graph.nbr[i, k]
    keep = i < j
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def _alive_connected(n: int, e: IntArray, alive: BoolArray) -> bool:
    ids = np.flatnonzero(alive)
    if ids.size <= 1:
        return True
    e = e[alive[e[:, 0]] & alive[e[:, 1]]]
    adj = csr_matrix((np.ones(e.shape[0], dtype=np.int8), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(adj, directed=False)
    return bool(np.unique(labels[ids]).size == 1)


def is_connected(graph: Graph) -> bool:
    """True when the alive agents form one connected component (vacuously True for ≤ 1 alive agent).

    Dead agents are ignored. Sparse (scipy csgraph), O(N + E) memory.
    """
    return _alive_connected(graph.n_agents, edges(graph), graph.alive)


def union_connected(graphs: Iterable[Graph]) -> bool:
    """True when the union of the graphs' edge sets connects every agent alive in any of them.

    Joint connectivity of a switching sequence (each graph may be disconnected on its own). All graphs
    must have the same number of agents N.
    """
    seq: Sequence[Graph] = list(graphs)
    if not seq:
        raise ValueError("union_connected needs at least one graph")
    n = seq[0].n_agents
    if any(g.n_agents != n for g in seq):
        raise ValueError(f"all graphs must have the same number of agents, got {sorted({g.n_agents for g in seq})}")
    alive = np.logical_or.reduce([g.alive for g in seq])
    return _alive_connected(n, np.concatenate([edges(g) for g in seq]), alive)
