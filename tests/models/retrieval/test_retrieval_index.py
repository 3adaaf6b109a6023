"""The memory-bank index: faiss top-k equals numpy brute force and a float64 reference, exclusions, ties, I/O."""

from __future__ import annotations

import numpy as np
import pytest

from models.retrieval.index import (
    BLOCKS,
    RetrievalWeights,
    WeightedCosineIndex,
    brute_force_search,
)

DIMS = (24, 12, 6)


def random_bank(n: int, seed: int = 0, n_robots: int = 4, n_groups: int = 40):
    rng = np.random.default_rng(seed)
    blocks = {b: rng.standard_normal((n, d)).astype(np.float32) for b, d in zip(BLOCKS, DIMS)}
    return blocks, rng.integers(0, n_groups, n), rng.integers(0, n_robots, n)


def random_queries(q: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    return {b: rng.standard_normal((q, d)).astype(np.float32) for b, d in zip(BLOCKS, DIMS)}


def reference(blocks, queries, k, weights, groups, robots, exclude_groups=None, exclude_robots=None):
    """Float64 full scan, exclusions masked, stable sort: score descending, then item index."""
    S = 0.0
    for b, w in zip(BLOCKS, weights.as_array()):
        x = blocks[b].astype(np.float64)
        x = x / np.linalg.norm(x, axis=1, keepdims=True)
        q = queries[b].astype(np.float64)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        S = S + w * (q @ x.T)
    if exclude_groups is not None:
        S[groups[None, :] == exclude_groups[:, None]] = -np.inf
    if exclude_robots is not None:
        S[robots[None, :] == exclude_robots[:, None]] = -np.inf
    idx = np.argsort(-S, axis=1, kind="stable")[:, :k]
    return idx, np.take_along_axis(S, idx, 1)


WEIGHTINGS = [
    RetrievalWeights(),
    RetrievalWeights(alpha=1.0, beta=0.5, gamma=0.0),  # not embodiment-aware
    RetrievalWeights(alpha=0.2, beta=1.0, gamma=2.0),
    RetrievalWeights(alpha=0.0, beta=1.0, gamma=0.0),
]


@pytest.mark.parametrize("weights", WEIGHTINGS, ids=lambda w: f"a{w.alpha}-b{w.beta}-g{w.gamma}")
@pytest.mark.parametrize("exclude", ["none", "groups", "groups+robots"])
def test_flat_search_equals_brute_force_and_float64_reference(weights, exclude):
    blocks, groups, robots = random_bank(600)
    queries = random_queries(40)
    kw = {}
    if exclude != "none":
        kw["exclude_groups"] = groups[:40]
    if exclude == "groups+robots":
        kw["exclude_robots"] = robots[:40]
    index = WeightedCosineIndex(blocks, weights, groups=groups, robots=robots)
    got = index.search(queries, 7, **kw)
    brute = brute_force_search(blocks, queries, 7, weights=weights, groups=groups, robots=robots, **kw)
    own = index.brute_force_search(queries, 7, **kw)
    for other in (brute, own):
        np.testing.assert_array_equal(got.indices, other.indices)
        np.testing.assert_array_equal(got.scores, other.scores)
        np.testing.assert_array_equal(got.components, other.components)
    ref_idx, ref_scores = reference(blocks, queries, 7, weights, groups, robots, **kw)
    np.testing.assert_array_equal(got.indices, ref_idx)
    np.testing.assert_allclose(got.scores, ref_scores, atol=2e-6)
    assert got.indices.dtype == np.int64 and got.scores.dtype == np.float32
    assert got.components.shape == (40, 7, 3) and got.components.dtype == np.float32
    np.testing.assert_allclose(got.components @ weights.as_array(), got.scores, atol=1e-6)
    assert np.all(np.diff(got.scores, axis=1) <= 0)


def test_hand_computed_three_items():
    # visual, language, embodiment of three items; the query is (1, 0) in every block
    blocks = {
        "visual": np.array([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0]], np.float32),  # cos 1, 0, -1
        "language": np.array([[0.0, 1.0], [3.0, 0.0], [1.0, 1.0]], np.float32),  # cos 0, 1, 1/sqrt2
        "embodiment": np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 0.0]], np.float32),  # cos 1/sqrt2, 1, 0 (zero vector)
    }
    query = {b: np.array([[1.0, 0.0]], np.float32) for b in BLOCKS}
    groups, robots = np.array([0, 1, 2]), np.array([0, 0, 1])
    r2 = 1 / np.sqrt(2)
    components = np.array([[1.0, 0.0, r2], [0.0, 1.0, 1.0], [-1.0, r2, 0.0]])

    w = RetrievalWeights(alpha=2.0, beta=1.0, gamma=0.5)  # S = 2 + r2/2, 1.5, -2 + r2
    res = WeightedCosineIndex(blocks, w, groups=groups, robots=robots).search(query, 3)
    np.testing.assert_array_equal(res.indices, [[0, 1, 2]])
    np.testing.assert_allclose(res.scores, [[2 + r2 / 2, 1.5, -2 + r2]], atol=1e-6)
    np.testing.assert_allclose(res.components[0], components, atol=1e-6)

    w = RetrievalWeights(alpha=0.5, beta=1.0, gamma=1.0)  # S = 0.5 + r2, 2, -0.5 + r2
    res = WeightedCosineIndex(blocks, w, groups=groups, robots=robots).search(query, 3)
    np.testing.assert_array_equal(res.indices, [[1, 0, 2]])
    np.testing.assert_allclose(res.scores, [[2.0, 0.5 + r2, -0.5 + r2]], atol=1e-6)
    np.testing.assert_allclose(res.components[0], components[[1, 0, 2]], atol=1e-6)


def test_zero_vectors_stay_zero_without_nan():
    blocks, groups, robots = random_bank(50)
    blocks["visual"][3] = 0.0
    queries = {b: blocks[b][3:4].copy() for b in BLOCKS}  # the query's visual block is zero too
    res = WeightedCosineIndex(blocks, groups=groups, robots=robots).search(queries, 50)
    assert np.isfinite(res.scores).all() and np.isfinite(res.components).all()
    np.testing.assert_array_equal(res.components[..., 0], 0.0)
    assert res.indices[0, 0] == 3  # language and embodiment still match exactly
    np.testing.assert_allclose(res.scores[0, 0], 2.0, atol=1e-6)


@pytest.mark.parametrize("index_type", ["flat", "hnsw"])
def test_own_episode_and_excluded_robots_never_returned(index_type):
    blocks, groups, robots = random_bank(800, n_robots=5)
    pick = np.arange(0, 800, 20)  # queries are bank items: their own episode holds the best match (themselves)
    queries = {b: blocks[b][pick] for b in BLOCKS}
    index = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type=index_type)
    k = 10

    res = index.search(queries, k, exclude_groups=groups[pick])
    assert not np.any(groups[res.indices] == groups[pick][:, None])
    np.testing.assert_array_equal(index.search(queries, k).indices[:, 0], pick)  # without exclusion: itself

    res = index.search(queries, k, exclude_groups=groups[pick], exclude_robots=robots[pick])
    assert not np.any(groups[res.indices] == groups[pick][:, None])
    assert not np.any(robots[res.indices] == robots[pick][:, None])

    res = index.search(queries, k, exclude_groups=groups[pick], exclude_robots={0, 3})
    assert not np.isin(robots[res.indices], [0, 3]).any()
    assert not np.any(groups[res.indices] == groups[pick][:, None])
    if index_type == "flat":
        allowed = ~np.isin(robots, [0, 3])
        masked = {b: blocks[b][allowed] for b in BLOCKS}
        ref_idx, _ = reference(masked, queries, k, RetrievalWeights(), groups[allowed], robots[allowed], groups[pick])
        np.testing.assert_array_equal(res.indices, np.flatnonzero(allowed)[ref_idx])


def test_hnsw_recall_on_a_small_bank():
    blocks, groups, robots = random_bank(2000, seed=3)
    queries = random_queries(64, seed=4)
    exact = WeightedCosineIndex(blocks, groups=groups, robots=robots).search(queries, 5, exclude_groups=groups[:64])
    approx = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="hnsw").search(
        queries, 5, exclude_groups=groups[:64]
    )
    recall = np.mean([len(set(a) & set(b)) / 5 for a, b in zip(approx.indices, exact.indices)])
    assert recall >= 0.9
    # whatever HNSW finds is scored exactly: equal items get equal scores
    hit = approx.indices == exact.indices
    np.testing.assert_array_equal(approx.scores[hit], exact.scores[hit])


def boundary_bank():
    """Ten items: robot 0 holds items 0-3 (episode 0: items 0, 1), robot 1 items 4-9 (episode 5: 4-6)."""
    blocks, _, _ = random_bank(10, seed=7)
    groups = np.array([0, 0, 1, 2, 5, 5, 5, 6, 7, 8])
    robots = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    return blocks, groups, robots


@pytest.mark.parametrize("index_type", ["flat", "hnsw"])
def test_exactly_k_eligible_returns_them_all_and_k_minus_1_raises(index_type):
    blocks, groups, robots = boundary_bank()
    query = random_queries(1, seed=8)
    index = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type=index_type)
    # excluding robot 1 and episode 0 leaves items 2 and 3
    res = index.search(query, 2, exclude_groups=np.array([0]), exclude_robots=np.array([1]))
    assert sorted(res.indices[0]) == [2, 3]
    with pytest.raises(ValueError, match=r"only 2 items are eligible for query 0 \(k=3\)"):
        index.search(query, 3, exclude_groups=np.array([0]), exclude_robots=np.array([1]))
    with pytest.raises(ValueError, match=r"only 2 items are eligible"):
        brute_force_search(
            blocks, query, 3, groups=groups, robots=robots, exclude_groups=np.array([0]), exclude_robots={1}
        )
    # excluding episode 5 leaves 7 of 10: k=7 returns exactly those, k=8 raises
    res = index.search(query, 7, exclude_groups=np.array([5]))
    assert sorted(res.indices[0]) == [0, 1, 2, 3, 7, 8, 9]
    with pytest.raises(
        ValueError, match=r"only 7 items are eligible for query 0 \(k=8\).*3 of the query's own episode"
    ):
        index.search(query, 8, exclude_groups=np.array([5]))
    assert len(index.search(query, 10).indices[0]) == 10
    with pytest.raises(ValueError, match=r"only 10 items are eligible"):
        index.search(query, 11)


@pytest.mark.parametrize("index_type", ["flat", "hnsw"])
def test_ties_are_ordered_by_lower_item_index(index_type):
    blocks, groups, robots = random_bank(300, seed=11)
    best = np.array([250, 7, 131, 42, 199, 3])  # identical items, spread over robots and episodes
    for b in BLOCKS:
        blocks[b][best] = blocks[b][best[0]]
    query = {b: blocks[b][best[:1]] + 0.05 for b in BLOCKS}
    index = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type=index_type)
    res = index.search(query, 4)
    np.testing.assert_array_equal(res.indices[0], [3, 7, 42, 131])  # k falls inside the tie
    assert len(set(res.scores[0].tolist())) == 1
    np.testing.assert_array_equal(
        res.indices, brute_force_search(blocks, query, 4, groups=groups, robots=robots).indices
    )
    res = index.search(query, 8)
    np.testing.assert_array_equal(res.indices[0, :6], np.sort(best))


def test_ties_across_a_wide_fetch_boundary():
    # 150 equal best items: more than any first fetch, so the search must widen to order them
    blocks, groups, robots = random_bank(400, seed=12)
    rng = np.random.default_rng(13)
    tied = np.sort(rng.choice(400, size=150, replace=False))
    for b in BLOCKS:
        blocks[b][tied] = blocks[b][tied[0]]
    query = {b: blocks[b][tied[:1]] for b in BLOCKS}
    for index_type in ("flat", "hnsw"):
        res = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type=index_type).search(query, 5)
        np.testing.assert_array_equal(res.indices[0], tied[:5])
    ex = np.array([groups[tied[0]]])
    res = WeightedCosineIndex(blocks, groups=groups, robots=robots).search(query, 5, exclude_groups=ex)
    np.testing.assert_array_equal(res.indices[0], tied[groups[tied] != ex[0]][:5])


@pytest.mark.parametrize("index_type", ["flat", "hnsw"])
def test_save_load_round_trip(tmp_path, index_type):
    blocks, groups, robots = random_bank(500)
    queries = random_queries(20)
    w = RetrievalWeights(alpha=0.7, beta=1.3, gamma=0.0)
    index = WeightedCosineIndex(blocks, w, groups=groups, robots=robots, index_type=index_type)
    kw = {"exclude_groups": groups[:20], "exclude_robots": robots[:20]}
    before = index.search(queries, 6, **kw)
    index.save(tmp_path / "bank")
    loaded = WeightedCosineIndex.load(tmp_path / "bank")
    assert loaded.weights == w and loaded.index_type == index_type and len(loaded) == 500
    assert loaded.dims == dict(zip(BLOCKS, DIMS))
    np.testing.assert_array_equal(loaded.groups, groups)
    np.testing.assert_array_equal(loaded.robots, robots)
    after = loaded.search(queries, 6, **kw)
    np.testing.assert_array_equal(after.indices, before.indices)
    np.testing.assert_array_equal(after.scores, before.scores)
    np.testing.assert_array_equal(loaded.brute_force_search(queries, 6, **kw).indices, before.indices)

    # saving again over it replaces the files and leaves no stale or temporary ones behind
    first = sorted(p.name for p in (tmp_path / "bank").iterdir())
    index.save(tmp_path / "bank")
    second = sorted(p.name for p in (tmp_path / "bank").iterdir())
    assert len(first) == len(second) and first != second and "meta.npz" in second
    assert not any(name.startswith(".") for name in second)


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="meta.npz is missing"):
        WeightedCosineIndex.load(tmp_path / "nothing")
    blocks, groups, robots = random_bank(100)
    path = WeightedCosineIndex(blocks, groups=groups, robots=robots).save(tmp_path / "bank")
    faiss_file = next(path.glob("*.faiss"))

    faiss_file.write_bytes(faiss_file.read_bytes()[:100])  # truncated
    with pytest.raises(ValueError, match=rf"{faiss_file.name} is not a readable faiss index"):
        WeightedCosineIndex.load(path)
    faiss_file.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{faiss_file.name} is missing"):
        WeightedCosineIndex.load(path)
    (path / "meta.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="meta.npz is not a readable memory-bank index file"):
        WeightedCosineIndex.load(path)


def test_load_rejects_a_faiss_file_of_another_bank(tmp_path):
    blocks, groups, robots = random_bank(100)
    a = WeightedCosineIndex(blocks, groups=groups, robots=robots).save(tmp_path / "a")
    small = {b: v[:60] for b, v in blocks.items()}
    b = WeightedCosineIndex(small, groups=groups[:60], robots=robots[:60]).save(tmp_path / "b")
    next(a.glob("*.faiss")).write_bytes(next(b.glob("*.faiss")).read_bytes())
    with pytest.raises(ValueError, match=r"faiss files hold \[60\] items.*expects \[100\]"):
        WeightedCosineIndex.load(a)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alpha": -0.1}, r"RetrievalWeights.alpha must be a finite number >= 0, got -0.1"),
        ({"gamma": float("nan")}, r"RetrievalWeights.gamma must be a finite number >= 0"),
        ({"beta": float("inf")}, r"RetrievalWeights.beta must be a finite number >= 0"),
        ({"alpha": 0, "beta": 0.0, "gamma": 0}, r"all 0"),
        ({"alpha": "1"}, r"RetrievalWeights.alpha must be a number"),
    ],
)
def test_bad_weights(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RetrievalWeights(**kwargs)


def test_empty_bank_and_bad_inputs():
    empty = {b: np.zeros((0, d), np.float32) for b, d in zip(BLOCKS, DIMS)}
    no_ids = np.zeros(0, np.int64)
    with pytest.raises(ValueError, match="memory bank is empty"):
        WeightedCosineIndex(empty, groups=no_ids, robots=no_ids)
    with pytest.raises(ValueError, match="memory bank is empty"):
        brute_force_search(empty, random_queries(1), 1, groups=no_ids, robots=no_ids)

    blocks, groups, robots = random_bank(30)
    with pytest.raises(ValueError, match=r"blocks must be a dict with keys \['visual', 'language', 'embodiment'\]"):
        WeightedCosineIndex({"visual": blocks["visual"]}, groups=groups, robots=robots)
    bad = dict(blocks, language=blocks["language"][:10])
    with pytest.raises(ValueError, match=r"blocks\['language'\] has 10 rows but blocks\['visual'\] has 30"):
        WeightedCosineIndex(bad, groups=groups, robots=robots)
    nan = dict(blocks, visual=blocks["visual"].copy())
    nan["visual"][2, 1] = np.nan
    with pytest.raises(ValueError, match=r"blocks\['visual'\] contains NaN"):
        WeightedCosineIndex(nan, groups=groups, robots=robots)
    with pytest.raises(ValueError, match=r"groups must be an integer array of shape \(30,\)"):
        WeightedCosineIndex(blocks, groups=groups.astype(float), robots=robots)
    with pytest.raises(ValueError, match=r"index_type must be one of \['flat', 'hnsw', 'ivfpq', 'auto'\], got 'ivf'"):
        WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="ivf")

    index = WeightedCosineIndex(blocks, groups=groups, robots=robots)
    queries = random_queries(3)
    with pytest.raises(ValueError, match=r"queries\['embodiment'\] has dimension 5, expected 6"):
        index.search(dict(queries, embodiment=queries["embodiment"][:, :5]), 2)
    with pytest.raises(ValueError, match="k must be an integer >= 1, got 0"):
        index.search(queries, 0)
    with pytest.raises(ValueError, match=r"exclude_groups must be an integer array of shape \(3,\)"):
        index.search(queries, 2, exclude_groups=np.array([1, 2]))
    with pytest.raises(TypeError, match="exclude_robots must be None, an int array"):
        index.search(queries, 2, exclude_robots=[1, 2, 3])
