"""The approximate memory-bank index (IVF-PQ, candidates rescored exactly) and the streamed build: recall on a
structured bank, exclusions, streamed = in-memory, the streamed exact scan, "auto", I/O and bad input."""

from __future__ import annotations

import numpy as np
import pytest

import models.retrieval.build as build_module
import models.retrieval.scoring as scoring
from models.retrieval.index import (
    AUTO_APPROX_ITEMS,
    BLOCKS,
    IVFPQParams,
    RetrievalWeights,
    WeightedCosineIndex,
    resolve_index_type,
)

DIMS = (28, 48, 16)  # the shared keys' scene key, a narrower language and embodiment block
EPISODE = 20
FAST = IVFPQParams(nbits=6, niter=6)  # small banks: 64 PQ centroids train in a fraction of the time


def structured_bank(n: int, seed: int = 0, n_robots: int = 5, n_tasks: int = 4):
    """Episodes of 20 windows: one instruction per episode (3 paraphrases per task), one embodiment per robot,
    visual features drifting from an episode centre (benchmarks/retrieval_index.py's bank, smaller)."""
    rng = np.random.default_rng(seed)
    n_ep = -(-n // EPISODE)
    ep_robot, ep_task = rng.integers(0, n_robots, n_ep), rng.integers(0, n_tasks, n_ep)
    lang = rng.standard_normal((n_tasks * 3, DIMS[1])) + 2.0 * np.repeat(rng.standard_normal((n_tasks, DIMS[1])), 3, 0)
    ep_lang = lang[ep_task * 3 + rng.integers(0, 3, n_ep)]
    emb = rng.standard_normal((n_robots, DIMS[2]))
    ep_vis = rng.standard_normal((n_tasks, DIMS[0]))[ep_task] + 0.7 * rng.standard_normal((n_ep, DIMS[0]))
    drift = rng.standard_normal((n_ep, DIMS[0]))
    episode = np.repeat(np.arange(n_ep), EPISODE)[:n]
    t = np.tile(np.arange(EPISODE), n_ep)[:n]
    visual = ep_vis[episode] + 0.05 * t[:, None] * drift[episode] + 0.3 * rng.standard_normal((n, DIMS[0]))
    blocks = {"visual": visual, "language": ep_lang[episode], "embodiment": emb[ep_robot[episode]]}
    return {b: v.astype(np.float32) for b, v in blocks.items()}, episode, ep_robot[episode]


def recall(found: np.ndarray, exact: np.ndarray) -> float:
    return float(np.mean([len(set(a) & set(b)) / exact.shape[1] for a, b in zip(found, exact)]))


def chunks_of(blocks, groups, robots, sizes):
    at = 0
    for size in sizes:
        yield {b: v[at : at + size] for b, v in blocks.items()}, groups[at : at + size], robots[at : at + size]
        at += size


@pytest.fixture(scope="module")
def bank():
    blocks, groups, robots = structured_bank(3000)
    pick = np.arange(7, 3000, 47)  # 64 queries, bank items: their own episode holds their best matches
    queries = {b: v[pick] for b, v in blocks.items()}
    flat = WeightedCosineIndex(blocks, groups=groups, robots=robots)
    ivf = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="ivfpq", ivfpq=FAST)
    return blocks, groups, robots, pick, queries, flat, ivf


def test_recall_and_exact_scores_on_a_structured_bank(bank):
    blocks, groups, robots, pick, queries, flat, ivf = bank
    assert ivf.index_type == "ivfpq" and ivf.ivfpq.nlist == 64 and ivf.ivfpq.nbits == 6
    for kw in ({"exclude_groups": groups[pick]}, {"exclude_groups": groups[pick], "exclude_robots": robots[pick]}):
        exact, approx = flat.search(queries, 5, **kw), ivf.search(queries, 5, **kw)
        assert recall(approx.indices, exact.indices) >= 0.95
        hit = approx.indices == exact.indices  # what it finds is scored exactly, bit for bit
        assert hit.mean() >= 0.9
        np.testing.assert_array_equal(approx.scores[hit], exact.scores[hit])
        np.testing.assert_array_equal(approx.components[hit], exact.components[hit])
        assert np.all(np.diff(approx.scores, axis=1) <= 0)
    # fewer candidates and lists cost recall: the settings are what trades it for time
    ivf.set_search(nprobe=1, rerank=10)
    try:
        low = recall(
            ivf.search(queries, 5, exclude_groups=groups[pick]).indices,
            flat.search(queries, 5, exclude_groups=groups[pick]).indices,
        )
    finally:
        ivf.set_search(nprobe=FAST.nprobe, rerank=FAST.rerank)
    assert low < 0.95


def test_never_own_robot_never_own_episode(bank):
    blocks, groups, robots, pick, queries, flat, ivf = bank
    res = ivf.search(queries, 10, exclude_groups=groups[pick])
    assert not np.any(groups[res.indices] == groups[pick][:, None])
    np.testing.assert_array_equal(ivf.search(queries, 1).indices[:, 0], pick)  # without exclusion: itself
    res = ivf.search(queries, 10, exclude_groups=groups[pick], exclude_robots=robots[pick])
    assert not np.any(groups[res.indices] == groups[pick][:, None])
    assert not np.any(robots[res.indices] == robots[pick][:, None])
    res = ivf.search(queries, 10, exclude_groups=groups[pick], exclude_robots={0, 3, 4})
    assert not np.isin(robots[res.indices], [0, 3, 4]).any()
    # a k beyond any first fetch (rerank 256, 64 lists) widens until it is filled, still eligible only
    two = {b: v[:2] for b, v in queries.items()}
    res = ivf.search(two, 400, exclude_robots=robots[pick[:2]])
    assert res.indices.shape == (2, 400) and not np.any(robots[res.indices] == robots[pick[:2]][:, None])
    assert all(len(set(row)) == 400 for row in res.indices)


def test_exactly_k_eligible_and_one_short():
    blocks, _, _ = structured_bank(10, seed=7)
    groups = np.array([0, 0, 1, 2, 5, 5, 5, 6, 7, 8])
    robots = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1])
    index = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="ivfpq")
    assert index.ivfpq.nlist == 1 and index.ivfpq.nbits == 3  # a tiny bank: one list, 8 PQ centroids
    query = {b: v[4:5] for b, v in blocks.items()}
    res = index.search(query, 2, exclude_groups=np.array([0]), exclude_robots=np.array([1]))
    assert sorted(res.indices[0]) == [2, 3]
    with pytest.raises(ValueError, match=r"only 2 items are eligible for query 0 \(k=3\)"):
        index.search(query, 3, exclude_groups=np.array([0]), exclude_robots=np.array([1]))


def test_streamed_build_equals_in_memory_build(tmp_path, bank):
    blocks, groups, robots, pick, queries, flat, ivf = bank
    # uneven chunks, and robots interleaved within them: the stream is sorted as the constructor sorts
    streamed = WeightedCosineIndex.from_chunks(
        chunks_of(blocks, groups, robots, [1000, 7, 993, 1000]), tmp_path / "s", ivfpq=FAST
    )
    assert isinstance(streamed._bank.X, np.memmap)  # rescoring reads the vectors from disk
    for kw in ({}, {"exclude_groups": groups[pick], "exclude_robots": robots[pick]}):
        a, b = ivf.search(queries, 7, **kw), streamed.search(queries, 7, **kw)
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.components, b.components)
    np.testing.assert_array_equal(streamed.groups, groups)
    np.testing.assert_array_equal(streamed.robots, robots)
    assert sorted(p.name.split("-")[0] for p in (tmp_path / "s").iterdir()) == ["ivfpq", "meta.npz", "vectors"]
    # flat streamed equals flat in memory, and both equal brute force
    streamed_flat = WeightedCosineIndex.from_chunks(
        chunks_of(blocks, groups, robots, [1500, 1500]), tmp_path / "f", index_type="flat"
    )
    kw = {"exclude_groups": groups[pick]}
    np.testing.assert_array_equal(streamed_flat.search(queries, 5, **kw).indices, flat.search(queries, 5, **kw).indices)


def test_streamed_exact_scan_equals_in_memory_brute_force(tmp_path, bank, monkeypatch):
    blocks, groups, robots, pick, queries, flat, ivf = bank
    streamed = WeightedCosineIndex.from_chunks(chunks_of(blocks, groups, robots, [3000]), tmp_path / "s", ivfpq=FAST)
    monkeypatch.setattr(scoring, "_SCAN_FLOATS", 250 * sum(DIMS))  # 250-row chunks: 12 of them
    for kw in ({"exclude_groups": groups[pick]}, {"exclude_groups": groups[pick], "exclude_robots": {1, 2}}):
        a, b = flat.brute_force_search(queries, 9, **kw), streamed.brute_force_search(queries, 9, **kw)
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.components, b.components)


def test_ties_in_item_order(bank):
    blocks, groups, robots, _, _, _, _ = bank
    blocks = {b: v.copy() for b, v in blocks.items()}
    best = np.array([2500, 70, 1310, 420, 1990, 30])  # identical items, spread over robots and episodes
    for b in BLOCKS:
        blocks[b][best] = blocks[b][best[0]]
    index = WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="ivfpq", ivfpq=FAST)
    res = index.search({b: v[best[:1]] for b, v in blocks.items()}, 4)
    np.testing.assert_array_equal(res.indices[0], [30, 70, 420, 1310])
    assert len(set(res.scores[0].tolist())) == 1


def test_save_load_round_trip_and_errors(tmp_path, bank):
    blocks, groups, robots, pick, queries, _, ivf = bank
    kw = {"exclude_groups": groups[pick], "exclude_robots": robots[pick]}
    before = ivf.search(queries, 6, **kw)
    path = ivf.save(tmp_path / "bank")
    loaded = WeightedCosineIndex.load(path)
    assert loaded.index_type == "ivfpq" and loaded.ivfpq == ivf.ivfpq and len(loaded) == 3000
    after = loaded.search(queries, 6, **kw)
    np.testing.assert_array_equal(after.indices, before.indices)
    np.testing.assert_array_equal(after.scores, before.scores)
    loaded.save(path)  # over itself, from its memory-mapped vectors: fresh files, the old ones gone
    assert len(list(path.glob("vectors-*.npy"))) == 1 and len(list(path.glob("ivfpq-*.faiss"))) == 1
    np.testing.assert_array_equal(WeightedCosineIndex.load(path).search(queries, 6, **kw).indices, before.indices)

    vec = next(path.glob("vectors-*.npy"))
    np.save(vec, np.zeros((10, sum(DIMS)), np.float32))
    with pytest.raises(ValueError, match=rf"{vec.name} holds \(10, 92\) float32.*expects \(3000, 92\) float32"):
        WeightedCosineIndex.load(path)
    vec.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{vec.name} is missing"):
        WeightedCosineIndex.load(path)


def test_auto_switches_at_the_item_count(monkeypatch):
    assert resolve_index_type("auto", AUTO_APPROX_ITEMS - 1) == "flat"
    assert resolve_index_type("auto", AUTO_APPROX_ITEMS) == "ivfpq"
    assert resolve_index_type("flat", 10**7) == "flat" and resolve_index_type("ivfpq", 1) == "ivfpq"
    blocks, groups, robots = structured_bank(400)
    monkeypatch.setattr(build_module, "AUTO_APPROX_ITEMS", 400)
    assert (
        WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="auto", ivfpq=FAST).index_type == "ivfpq"
    )
    small = {b: v[:399] for b, v in blocks.items()}
    assert WeightedCosineIndex(small, groups=groups[:399], robots=robots[:399], index_type="auto").index_type == "flat"


def test_bad_input_names_the_problem(tmp_path):
    blocks, groups, robots = structured_bank(200)
    with pytest.raises(ValueError, match=r"IVFPQParams.nprobe must be an integer >= 1, got 0"):
        IVFPQParams(nprobe=0)
    with pytest.raises(ValueError, match=r"IVFPQParams.nbits must be at most 8, got 9"):
        IVFPQParams(nbits=9)
    with pytest.raises(TypeError, match="ivfpq must be an IVFPQParams, got dict"):
        WeightedCosineIndex(blocks, groups=groups, robots=robots, index_type="ivfpq", ivfpq={"nprobe": 4})
    with pytest.raises(ValueError, match=r"index_type must be one of .*got 'ivf'"):
        WeightedCosineIndex.from_chunks([], tmp_path / "a", index_type="ivf")
    with pytest.raises(ValueError, match="memory bank is empty: the chunks hold 0 items"):
        WeightedCosineIndex.from_chunks([], tmp_path / "b")
    with pytest.raises(ValueError, match=r"chunk 1 must be a \(blocks, groups, robots\) tuple, got list"):
        WeightedCosineIndex.from_chunks([(blocks, groups, robots), [blocks, groups, robots]], tmp_path / "c")
    narrow = dict(blocks, language=blocks["language"][:, :40])
    with pytest.raises(ValueError, match=r"chunk 1 blocks\['language'\] has dimension 40, expected 48"):
        WeightedCosineIndex.from_chunks([(blocks, groups, robots), (narrow, groups, robots)], tmp_path / "d")
    with pytest.raises(ValueError, match=r"chunk 0 groups must be an integer array of shape \(200,\)"):
        WeightedCosineIndex.from_chunks([(blocks, groups[:5], robots)], tmp_path / "e")
    for d in ("b", "c", "d", "e"):  # a failed build leaves nothing behind
        assert list((tmp_path / d).iterdir()) == []
    with pytest.raises(ValueError, match=r"chunk 0 blocks\['visual'\] contains NaN"):
        bad = dict(blocks, visual=np.full_like(blocks["visual"], np.nan))
        WeightedCosineIndex.from_chunks([(bad, groups, robots)], tmp_path / "f", weights=RetrievalWeights())
