"""Communication graphs: kinds against brute force, edge files, drops, alive mask, Laplacian, connectivity."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from formation_mpc.graph import (
    Graph,
    GraphSpec,
    build_graph,
    edges,
    graph_from_edges,
    is_connected,
    laplacian_apply,
    laplacian_apply_masked,
    load_edge_list,
    round_mask,
    union_connected,
)

# ----------------------------------------------------------------------------------------------- helpers


def neighbour_sets(g: Graph) -> list[set[int]]:
    return [set(g.nbr[i, : g.deg[i]].tolist()) for i in range(g.n_agents)]


def dense_adjacency(g: Graph) -> np.ndarray:
    """Test-only N×N adjacency from the padded arrays."""
    a = np.zeros((g.n_agents, g.n_agents))
    for i in range(g.n_agents):
        a[i, g.nbr[i, : g.deg[i]]] = 1.0
    return a


def brute_range(pos: np.ndarray, radius: float, alive: np.ndarray) -> np.ndarray:
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    a = (d <= radius) & alive[:, None] & alive[None, :]
    np.fill_diagonal(a, False)
    return a


def brute_knn(pos: np.ndarray, k: int) -> np.ndarray:
    n = pos.shape[0]
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    a = np.zeros((n, n), dtype=bool)
    nearest = np.argsort(d, axis=1)[:, : min(k, n - 1)]
    a[np.repeat(np.arange(n), nearest.shape[1]), nearest.ravel()] = True
    return a | a.T


def check_layout(g: Graph) -> None:
    """Structural invariants every Graph must satisfy."""
    n = g.n_agents
    assert g.nbr.dtype == np.int64
    assert g.deg.dtype == np.int64
    assert g.nbr.shape[0] == n
    for i in range(n):
        row = g.nbr[i]
        assert np.all(row[g.deg[i] :] == -1)
        valid = row[: g.deg[i]]
        assert np.all(valid >= 0)
        assert np.all(np.diff(valid) > 0)  # ascending, no duplicates
        assert i not in valid
    a = dense_adjacency(g)
    np.testing.assert_array_equal(a, a.T)  # symmetric


def path_graph(n: int, alive: np.ndarray | None = None) -> Graph:
    return graph_from_edges(n, np.stack([np.arange(n - 1), np.arange(1, n)], axis=1), alive)


# ----------------------------------------------------------------------------------------------- kinds


@pytest.mark.parametrize(("seed", "radius"), [(0, 0.15), (1, 0.3), (2, 0.05), (3, 2.0)])
def test_range_graph_equals_brute_force(seed: int, radius: float) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.random((80, 2))
    alive = rng.random(80) > 0.2
    g = build_graph(GraphSpec("range", range=radius), pos, alive)
    check_layout(g)
    np.testing.assert_array_equal(dense_adjacency(g).astype(bool), brute_range(pos, radius, alive))
    assert g.k_max == max(int(g.deg.max()), 1)


def test_range_graph_changes_as_agents_move() -> None:
    spec = GraphSpec("range", range=1.0)
    near = build_graph(spec, np.array([[0.0, 0.0], [0.9, 0.0], [5.0, 0.0]]))
    far = build_graph(spec, np.array([[0.0, 0.0], [1.1, 0.0], [5.0, 0.0]]))
    assert edges(near).tolist() == [[0, 1]]
    assert edges(far).shape == (0, 2)


@pytest.mark.parametrize(("seed", "n", "k"), [(0, 50, 1), (1, 50, 3), (2, 40, 6), (3, 5, 10)])
def test_knn_symmetric_min_degree_and_brute_force(seed: int, n: int, k: int) -> None:
    pos = np.random.default_rng(seed).random((n, 2))
    g = build_graph(GraphSpec("knn", k=k), pos)
    check_layout(g)
    assert np.all(g.deg >= min(k, n - 1))
    np.testing.assert_array_equal(dense_adjacency(g).astype(bool), brute_knn(pos, k))


def test_knn_is_symmetrized_by_union() -> None:
    # Agent 2 is far out: its nearest is 1, but 2 is nobody's nearest, so only the union links 1 ~ 2.
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]])
    g = build_graph(GraphSpec("knn", k=1), pos)
    assert neighbour_sets(g) == [{1}, {0, 2}, {1}]


def test_knn_with_coincident_points_excludes_self() -> None:
    pos = np.zeros((6, 2))
    g = build_graph(GraphSpec("knn", k=2), pos)
    check_layout(g)
    assert np.all(g.deg >= 2)


def test_complete_graph_degrees() -> None:
    pos = np.random.default_rng(0).random((9, 2))
    g = build_graph(GraphSpec("complete"), pos)
    check_layout(g)
    assert np.all(g.deg == 8)
    assert edges(g).shape == (9 * 8 // 2, 2)
    alive = np.ones(9, dtype=bool)
    alive[[2, 5]] = False
    g2 = build_graph(GraphSpec("complete"), pos, alive)
    np.testing.assert_array_equal(g2.deg, np.where(alive, 6, 0))


# ------------------------------------------------------------------------------------------- edge files


def test_file_graph_text_csv_json_yaml(tmp_path: Path) -> None:
    want = [[0, 1], [1, 2], [2, 3]]
    (tmp_path / "e.txt").write_text("# ring piece\n0 1\n\n1 2  # comment\n2\t3\n")
    (tmp_path / "e.csv").write_text("i,j\n0,1\n1,2\n2,3\n")
    (tmp_path / "e.json").write_text(json.dumps(want))
    (tmp_path / "e.yaml").write_text("edges:\n  - [0, 1]\n  - [1, 2]\n  - [2, 3]\n")
    pos = np.zeros((5, 2))
    for name in ("e.txt", "e.csv", "e.json", "e.yaml"):
        g = build_graph(GraphSpec("file", file=str(tmp_path / name)), pos)
        check_layout(g)
        assert edges(g).tolist() == want, name
        assert g.deg[4] == 0


def test_file_graph_drops_dead_agents(tmp_path: Path) -> None:
    f = tmp_path / "e.txt"
    f.write_text("0 1\n1 2\n2 0\n")
    alive = np.array([True, False, True])
    g = build_graph(GraphSpec("file", file=str(f)), np.zeros((3, 2)), alive)
    assert edges(g).tolist() == [[0, 2]]


@pytest.mark.parametrize(
    ("name", "text", "n", "message"),
    [
        ("bad.txt", "0 1\n1 2\n2 7\n", 4, r"bad\.txt: line 3: edge \[2, 7\] names an agent outside 0\.\.3"),
        ("bad.txt", "0 1\n1 -2\n", 4, r"line 2: agent id '-2' is not a non-negative integer"),
        ("bad.txt", "0 1\n1 2 3\n", 4, r"line 2: expected two agent ids"),
        ("bad.txt", "0 1\n\n# c\n1 x\n", 4, r"line 4: agent id 'x' is not a non-negative integer"),
        ("bad.csv", "0,1\n3,3\n", 4, r"line 2: edge \[3, 3\] is a self-loop"),
        ("bad.csv", "0,1\n1.5,2\n", 4, r"line 2: agent id '1\.5'"),
        ("bad.json", "[[0, 1], [1, 9]]", 4, r"entry 1: edge \[1, 9\] names an agent outside"),
        ("bad.json", "[[0, 1], [1, true]]", 4, r"entry 1: expected a pair \[i, j\] of non-negative integer"),
        ("bad.json", "[[0, 1],", 4, r"line 1: not valid JSON"),
        ("bad.yaml", "- [0, 1]\n- [1, 2]\n- [2, 5]\n", 4, r"line 3: edge \[2, 5\] names an agent outside"),
        ("bad.yaml", "- [0, 1]\n- [1]\n", 4, r"line 2: expected a pair"),
        ("bad.yaml", "links: [[0, 1]]\n", 4, r"single key 'edges'"),
    ],
)
def test_file_graph_rejects_bad_entries(tmp_path: Path, name: str, text: str, n: int, message: str) -> None:
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        build_graph(GraphSpec("file", file=str(f)), np.zeros((n, 2)))
    assert "\n" not in str(info.value)


def test_file_graph_missing_file_and_reparse_on_change(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"graph\.file .* cannot be read"):
        load_edge_list(tmp_path / "nope.txt", 3)
    f = tmp_path / "e.txt"
    f.write_text("0 1\n")
    assert load_edge_list(f, 3).tolist() == [[0, 1]]
    f.write_text("0 1\n1 2\n")  # different size: the cache must not return the old parse
    assert load_edge_list(f, 3).tolist() == [[0, 1], [1, 2]]


# ----------------------------------------------------------------------------------------------- specs


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"kind": "ring"}, r"graph\.kind 'ring' is unknown; choose one of range, knn, complete, file"),
        ({"kind": "range", "range": -1.0}, r"graph\.range must be > 0"),
        ({"kind": "range", "range": math.nan}, r"graph\.range must be a finite number"),
        ({"kind": "knn", "k": 0}, r"graph\.k must be an integer ≥ 1"),
        ({"kind": "knn", "k": 2.5}, r"graph\.k must be an integer ≥ 1"),
        ({"kind": "range", "range": True}, r"graph\.range must be a finite number"),
        ({"kind": "range", "range": "2"}, r"graph\.range must be a finite number"),
        ({"kind": "file"}, r"graph\.file must name an edge-list file"),
        ({"kind": "complete", "drop_probability": 1.0}, r"graph\.drop_probability must be a number in \[0, 1\)"),
        ({"kind": "complete", "drop_probability": -0.1}, r"graph\.drop_probability"),
    ],
)
def test_graph_spec_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        GraphSpec(**kwargs)


def test_graph_spec_accepts_numpy_scalars() -> None:
    spec = GraphSpec("knn", range=np.float32(1.0), k=np.int64(3), drop_probability=np.float32(0.2))
    assert build_graph(spec, np.random.default_rng(0).random((10, 2))).deg.min() >= 3


def test_bad_positions_and_alive_are_rejected() -> None:
    spec = GraphSpec("range", range=1.0)
    with pytest.raises(ValueError, match=r"positions must have shape \(n_agents, 2\)"):
        build_graph(spec, np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"alive must be a boolean mask of shape \(4,\)"):
        build_graph(spec, np.zeros((4, 2)), np.ones(3, dtype=bool))
    with pytest.raises(ValueError, match=r"agent 1 has"):
        build_graph(spec, np.array([[0.0, 0.0], [np.nan, 0.0], [1.0, 1.0], [2.0, 2.0]]))
    # A dead agent's position is ignored, NaN included.
    alive = np.array([True, False, True, True])
    g = build_graph(spec, np.array([[0.0, 0.0], [np.nan, 0.0], [0.5, 0.0], [5.0, 5.0]]), alive)
    assert edges(g).tolist() == [[0, 2]]


# ----------------------------------------------------------------------------------------------- alive


@pytest.mark.parametrize("spec", [GraphSpec("range", range=0.3), GraphSpec("knn", k=3), GraphSpec("complete")])
def test_alive_mask_excludes_dead_agents_and_keeps_ids(spec: GraphSpec) -> None:
    rng = np.random.default_rng(7)
    pos = rng.random((30, 2))
    alive = np.ones(30, dtype=bool)
    alive[[0, 4, 17, 29]] = False
    g = build_graph(spec, pos, alive)
    check_layout(g)
    assert np.all(g.deg[~alive] == 0)
    listed = g.nbr[g.nbr >= 0]
    assert not np.isin(listed, np.flatnonzero(~alive)).any()
    # Ids are stable: the graph of the survivors alone, relabelled back to the original ids, is the same.
    ids = np.flatnonzero(alive)
    sub = build_graph(spec, pos[ids])
    relabelled = {(int(ids[i]), int(ids[j])) for i, j in edges(sub)}
    assert {(int(i), int(j)) for i, j in edges(g)} == relabelled
    np.testing.assert_array_equal(g.alive, alive)


def test_pad_to_keeps_shape_across_rebuilds() -> None:
    spec = GraphSpec("range", range=0.2)
    rng = np.random.default_rng(3)
    widths = {build_graph(spec, rng.random((40, 2)), pad_to=32).k_max for _ in range(3)}
    assert widths == {32}


def test_graph_arrays_are_read_only() -> None:
    g = path_graph(4)
    with pytest.raises(ValueError, match="read-only"):
        g.nbr[0, 0] = 3


# ----------------------------------------------------------------------------------------------- drops


def test_drop_rate_within_binomial_tolerance_and_deterministic() -> None:
    p = 0.3
    pos = np.random.default_rng(0).random((200, 2))
    g = build_graph(GraphSpec("knn", k=4, drop_probability=p), pos)
    rounds = 50
    rng = np.random.default_rng(123)
    masks = np.stack([round_mask(g, rng) for _ in range(rounds)])
    valid = g.nbr >= 0
    assert not masks[:, ~valid].any()  # padding is never heard
    m = rounds * int(valid.sum())
    dropped = m - int(masks.sum())
    sd = math.sqrt(m * p * (1 - p))
    assert abs(dropped - p * m) < 4.0 * sd, (dropped, p * m, sd)
    # Same seed, same masks; another seed, other masks.
    rng2 = np.random.default_rng(123)
    np.testing.assert_array_equal(masks, np.stack([round_mask(g, rng2) for _ in range(rounds)]))
    rng3 = np.random.default_rng(124)
    assert not np.array_equal(masks, np.stack([round_mask(g, rng3) for _ in range(rounds)]))


def test_drops_are_per_directed_message() -> None:
    g = build_graph(GraphSpec("complete", drop_probability=0.5), np.zeros((10, 2)))
    mask = round_mask(g, np.random.default_rng(5))
    heard = np.zeros((10, 10), dtype=bool)
    i, k = np.nonzero(mask)
    heard[i, g.nbr[i, k]] = True
    assert not np.array_equal(heard, heard.T)  # some i hears j while j does not hear i


def test_symmetric_drops_mirror_links_and_keep_rate() -> None:
    p = 0.4
    g = build_graph(GraphSpec("knn", k=3, drop_probability=p), np.random.default_rng(1).random((150, 2)))
    rng = np.random.default_rng(9)
    valid = g.nbr >= 0
    kept = 0
    rounds = 40
    for _ in range(rounds):
        mask = round_mask(g, rng, symmetric=True)
        i, k = np.nonzero(valid)
        np.testing.assert_array_equal(mask[i, k], mask[g.nbr[i, k], g.reverse_slot[i, k]])
        kept += int(mask.sum()) // 2
    m = rounds * int(valid.sum()) // 2
    sd = math.sqrt(m * p * (1 - p))
    assert abs((m - kept) - p * m) < 4.0 * sd


def test_zero_drop_probability_hears_everyone_without_drawing() -> None:
    g = build_graph(GraphSpec("knn", k=2), np.random.default_rng(0).random((12, 2)))
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    np.testing.assert_array_equal(round_mask(g, rng), g.nbr >= 0)
    assert rng.bit_generator.state == state


def test_reverse_slot_points_back() -> None:
    g = build_graph(GraphSpec("range", range=0.25), np.random.default_rng(4).random((60, 2)))
    i, k = np.nonzero(g.nbr >= 0)
    j = g.nbr[i, k]
    np.testing.assert_array_equal(g.nbr[j, g.reverse_slot[i, k]], i)
    assert np.all(g.reverse_slot[g.nbr < 0] == -1)
    upper, mirror = g.edge_slots
    flat = g.nbr.reshape(-1)
    e = edges(g)
    np.testing.assert_array_equal(flat[upper], e[:, 1])  # slot in row i holds j
    np.testing.assert_array_equal(flat[mirror], e[:, 0])  # reverse slot in row j holds i
    np.testing.assert_array_equal(upper // g.k_max, e[:, 0])


# ------------------------------------------------------------------------------------------- Laplacian


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_laplacian_apply_equals_dense_and_sums_to_zero(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 70
    alive = rng.random(n) > 0.1
    g = build_graph(GraphSpec("range", range=0.2), rng.random((n, 2)), alive)
    x = rng.normal(size=(n, 4))
    a = dense_adjacency(g)
    lap = np.diag(a.sum(axis=1)) - a
    got = laplacian_apply(g.nbr, g.deg, x)
    np.testing.assert_allclose(got, lap @ x, rtol=0, atol=1e-12)
    # Symmetric graph: columns of L sum to zero, so Σ_i (L X)_i = 0 (Σ_i z^i stays 0 in the PI integral).
    np.testing.assert_allclose(got.sum(axis=0), 0.0, atol=1e-11)
    assert np.all(got[~alive] == 0.0)
    out = np.full_like(x, np.nan)
    assert laplacian_apply(g.nbr, g.deg, x, out) is out
    np.testing.assert_array_equal(out, got)


def test_laplacian_apply_masked_equals_dense_masked() -> None:
    rng = np.random.default_rng(11)
    n = 50
    g = build_graph(GraphSpec("knn", k=4, drop_probability=0.35), rng.random((n, 2)))
    x = rng.normal(size=(n, 3))
    mask = round_mask(g, rng)
    a = np.zeros((n, n))
    i, k = np.nonzero(mask)
    a[i, g.nbr[i, k]] = 1.0  # in-neighbours heard: generally asymmetric
    np.testing.assert_allclose(
        laplacian_apply_masked(g.nbr, g.deg, mask, x), np.diag(a.sum(axis=1)) @ x - a @ x, atol=1e-12
    )
    # An all-valid mask gives the plain Laplacian; a symmetric mask still sums to zero over nodes.
    np.testing.assert_allclose(
        laplacian_apply_masked(g.nbr, g.deg, g.nbr >= 0, x), laplacian_apply(g.nbr, g.deg, x), atol=0
    )
    sym = round_mask(g, rng, symmetric=True)
    np.testing.assert_allclose(laplacian_apply_masked(g.nbr, g.deg, sym, x).sum(axis=0), 0.0, atol=1e-11)


def test_laplacian_rejects_mismatched_shapes_and_aliasing() -> None:
    g = path_graph(5)
    x = np.ones((5, 2))
    with pytest.raises(ValueError, match=r"values must have shape \(N, d\) with N = 5"):
        laplacian_apply(g.nbr, g.deg, np.ones((4, 2)))
    with pytest.raises(ValueError, match=r"out must be a separate array"):
        laplacian_apply(g.nbr, g.deg, x, x)
    with pytest.raises(ValueError, match=r"mask must have the shape of nbr"):
        laplacian_apply_masked(g.nbr, g.deg, np.ones((5, 7), dtype=bool), x)


# -------------------------------------------------------------------------------------------- structure


def test_edges_round_trip() -> None:
    e = np.array([[3, 1], [0, 2], [1, 3], [4, 0]])
    g = graph_from_edges(5, e)
    check_layout(g)
    assert edges(g).tolist() == [[0, 2], [0, 4], [1, 3]]
    with pytest.raises(ValueError, match=r"edge id 5 is out of range"):
        graph_from_edges(5, [[0, 5]])
    with pytest.raises(ValueError, match=r"self-loop"):
        graph_from_edges(5, [[2, 2]])


def test_is_connected_known_graphs() -> None:
    assert is_connected(path_graph(6))
    assert not is_connected(graph_from_edges(6, [[0, 1], [1, 2], [3, 4], [4, 5]]))
    # A dead agent in the middle of a path cuts it; a dead agent off to the side does not matter.
    assert not is_connected(path_graph(6, np.array([True, True, False, True, True, True])))
    assert is_connected(graph_from_edges(4, [[0, 1], [1, 2]], np.array([True, True, True, False])))
    assert not is_connected(graph_from_edges(4, [[0, 1], [1, 2]]))  # agent 3 alive and isolated
    assert is_connected(graph_from_edges(1, np.zeros((0, 2))))


def test_union_connected_switching_pair() -> None:
    n = 6
    evens = graph_from_edges(n, [[0, 1], [2, 3], [4, 5]])
    odds = graph_from_edges(n, [[1, 2], [3, 4]])
    assert not is_connected(evens)
    assert not is_connected(odds)
    assert union_connected([evens, odds])
    assert union_connected(iter([odds, evens, odds]))
    assert not union_connected([evens, graph_from_edges(n, [[1, 2]])])
    with pytest.raises(ValueError, match="at least one graph"):
        union_connected([])
