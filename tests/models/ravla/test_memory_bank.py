"""The memory bank: only source training experience, retrieval that never returns the query's own episode
or robot, storage that round-trips, and a leakage check that fails on the boundary."""

import numpy as np
import pyarrow as pa
import pytest

from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.memory_bank import EmptyMemoryBankError, MemoryBank, leakage
from models.ravla.windows import episode_tensors, window_set
from models.retrieval.index import RetrievalWeights

CFG = RAVLAConfig(chunk_size=4, top_k=3)


def _tensors(synthetic, pred):
    return [
        episode_tensors(e, synthetic["info"], synthetic["stats"], CFG)
        for e in synthetic["episodes"]
        if pred(synthetic["splits"][e.uid])
    ]


@pytest.fixture(scope="module")
def bank(synthetic):
    mem = _tensors(synthetic, lambda s: s["platform"] == "source" and s["split"] == "train")
    return MemoryBank.build(window_set(mem, 4, synthetic["features"], CFG), keys="frozen")


def test_bank_holds_source_train_windows_only(synthetic, bank):
    assert sorted(set(bank.uids)) == ["panda/ep0", "panda/ep1", "ur5/ep0", "ur5/ep1"]
    assert len(bank) == 4 * 5  # 20 ticks at stride 4
    assert leakage(pa.table({"uid": bank.uids}), synthetic["splits"]) == []


def test_retrieval_excludes_own_episode_and_own_robot(synthetic, bank):
    queries = window_set(_tensors(synthetic, lambda s: s["split"] == "train"), 4, synthetic["features"], CFG)
    idx, scores = bank.retrieve(queries, RetrievalWeights(1, 1, 1), k=3)
    for r in range(len(queries)):
        q_uid, q_robot = queries.episodes[queries.episode[r]].uid, queries.robots[r]
        got = [bank.uids[i] for i in idx[r]]
        assert q_uid not in got
        assert all(bank.robots[i] != q_robot for i in idx[r])
        assert np.all(np.diff(scores[r]) <= 1e-6)  # best first
    # with the robot allowed, a panda query may retrieve panda items, but never its own episode
    idx2, _ = bank.retrieve(queries, RetrievalWeights(1, 1, 1), k=3, exclude_own_robot=False)
    own = [r for r in range(len(queries)) if queries.episodes[queries.episode[r]].uid == "panda/ep0"]
    assert all("panda/ep0" not in [bank.uids[i] for i in idx2[r]] for r in own)


def test_gamma_changes_the_ranking_only_through_the_embodiment_block(synthetic, bank):
    q = window_set(_tensors(synthetic, lambda s: s["platform"] == "target"), 8, synthetic["features"], CFG)
    _, s0 = bank.retrieve(q, RetrievalWeights(1, 1, 0), k=3)
    _, s1 = bank.retrieve(q, RetrievalWeights(1, 1, 1), k=3)
    assert not np.allclose(s0, s1)


def test_save_load_round_trip(tmp_path, synthetic, bank):
    manifest = bank.save(tmp_path / "mb", synthetic["splits"], RetrievalWeights(1, 1, 1))
    assert manifest["items"] == 20 and manifest["robots"] == ["panda", "ur5"]
    back = MemoryBank.load(tmp_path / "mb", None)
    assert back.uids == bank.uids and back.robots == bank.robots
    for k, v in bank.items.arrays.items():
        assert np.array_equal(back.items.arrays[k], v), k
    assert leakage(tmp_path / "mb", synthetic["splits"]) == []
    assert back.action_space == bank.action_space == RAVLAConfig.action_space
    kp = MemoryBank.build(bank.items, keys="frozen", action_space="keypose")
    kp.save(tmp_path / "kp", synthetic["splits"], RetrievalWeights(1, 1, 1))
    assert MemoryBank.load(tmp_path / "kp", None).action_space == "keypose"  # what its items' targets are
    with pytest.raises(FileNotFoundError, match="materialize 'memory_bank' first"):
        MemoryBank.load(tmp_path / "nothing", None)


def test_leakage_names_each_problem(synthetic):
    splits = dict(synthetic["splits"])
    table = pa.table({"uid": ["panda/ep0", "panda/ep2", "so101/ep0", "ghost/ep9"]})
    problems = leakage(table, splits)
    assert problems == [
        "ghost/ep9: not in splits.json",
        "panda/ep2: in the val split",
        "so101/ep0: a target-platform episode",
    ]


def test_an_empty_bank_is_a_clear_error(synthetic):
    empty = window_set([], 4, synthetic["features"], CFG)
    with pytest.raises(EmptyMemoryBankError, match="the memory bank is empty"):
        MemoryBank.build(empty)


@pytest.fixture(scope="module")
def shared_bank(synthetic):
    mem = _tensors(synthetic, lambda s: s["platform"] == "source" and s["split"] == "train")
    return MemoryBank.build(window_set(mem, 4, synthetic["features"], CFG), keys="shared")


def test_shared_keys_are_the_standardized_scene_key(synthetic, shared_bank):
    from models.ravla.memory_bank import scene_key

    key = scene_key(shared_bank.items)
    blocks = shared_bank.blocks(shared_bank.items)
    assert blocks["visual"].shape == key.shape == (20, 18 + 3 + 7)
    np.testing.assert_allclose(blocks["visual"].mean(0), 0.0, atol=1e-5)
    varying = key.std(0) > 1e-6
    np.testing.assert_allclose(blocks["visual"][:, varying].std(0), 1.0, rtol=1e-4)
    np.testing.assert_array_equal(blocks["visual"][:, ~varying], 0.0)  # a constant entry stays 0, not NaN
    # the other blocks are as with frozen keys: centred, not scaled
    np.testing.assert_allclose(
        blocks["language"], shared_bank.items.arrays["instruction"] - shared_bank.center["language"]
    )
    with pytest.raises(ValueError, match="'frozen' or 'shared'"):
        MemoryBank.build(shared_bank.items, keys="pixels")


def test_shared_keys_round_trip_through_storage(tmp_path, synthetic, shared_bank):
    shared_bank.save(tmp_path / "mb", synthetic["splits"], RetrievalWeights(1, 1, 1))
    back = MemoryBank.load(tmp_path / "mb", None)
    assert back.keys == "shared"
    np.testing.assert_array_equal(back.scale["visual"], shared_bank.scale["visual"])
    q = window_set(_tensors(synthetic, lambda s: s["platform"] == "target"), 8, synthetic["features"], CFG)
    a = shared_bank.retrieve(q, RetrievalWeights(1, 1, 1), k=3)
    b = back.retrieve(q, RetrievalWeights(1, 1, 1), k=3)
    np.testing.assert_array_equal(a[0], b[0])


def test_one_item_per_episode(synthetic, bank):
    from models.ravla.memory_bank import diverse

    q = window_set(_tensors(synthetic, lambda s: s["platform"] == "target"), 8, synthetic["features"], CFG)
    w = RetrievalWeights(1, 1, 1)
    # so101 queries see the 4 source episodes: k = 4 can take one of each, best first
    res = bank.search(q, w, k=4, per_episode=1)
    for r in range(len(q)):
        assert sorted(bank.uids[i] for i in res.indices[r]) == ["panda/ep0", "panda/ep1", "ur5/ep0", "ur5/ep1"]
        assert np.all(np.diff(res.scores[r]) <= 1e-6)
    full = bank.search(q, w, k=20)  # every eligible item, best first
    for r in range(len(q)):
        firsts, seen = [], set()
        for i in full.indices[r]:
            if bank.uids[i] not in seen:
                seen.add(bank.uids[i])
                firsts.append(i)
        np.testing.assert_array_equal(res.indices[r], firsts)  # the best item of each episode, in order
    # on the boundary: k = 5 > 4 episodes, so one row gets its best remaining (second) item last
    res5 = bank.search(q, w, k=5, per_episode=1)
    np.testing.assert_array_equal(res5.indices[:, :4], res.indices)
    two = bank.search(q, w, k=5, per_episode=2)
    for r in range(len(q)):
        counts = np.unique([bank.uids[i] for i in two.indices[r]], return_counts=True)[1]
        assert counts.max() <= 2
    # diverse() on a hand-made result: groups 0 0 1 0 2, k = 3, one per episode
    from models.retrieval.scoring import SearchResult

    r0 = SearchResult(np.array([[10, 11, 12, 13, 14]]), np.array([[5.0, 4, 3, 2, 1]]), np.zeros((1, 5, 3)))
    g = np.zeros(15, np.int64)
    g[[12]], g[[14]] = 1, 2
    out, short = diverse(r0, g, 3, 1)
    np.testing.assert_array_equal(out.indices, [[10, 12, 14]])
    np.testing.assert_array_equal(out.scores, [[5.0, 3, 1]])
    assert not short.any()
    out, short = diverse(r0, g, 4, 1)  # only 3 episodes: completed with the best duplicate
    np.testing.assert_array_equal(out.indices, [[10, 12, 14, 11]])
    assert short.all()


def test_an_approximate_index_serves_the_same_top_k_and_round_trips(tmp_path, synthetic, shared_bank):
    """``index_type="ivfpq"`` (``RAVLAConfig.index_type``) on a small bank: the same top-k as the exact
    index, with or without one item per episode; saved, the loaded bank serves from the saved index."""
    from models.retrieval.index import WeightedCosineIndex

    ivf = MemoryBank.build(shared_bank.items, keys="shared", index_type="ivfpq")
    assert shared_bank.index_type == RAVLAConfig.index_type == "auto"
    w = RetrievalWeights(1, 1, 1)
    assert shared_bank.index(w).index_type == "flat"  # "auto" keeps small banks exact
    assert ivf.index(w).index_type == "ivfpq" and ivf.index(w) is ivf.index(w)  # built once per weights
    q = window_set(_tensors(synthetic, lambda s: s["split"] == "train"), 4, synthetic["features"], CFG)
    for per_episode in (0, 1):
        exact = shared_bank.search(q, w, k=3, per_episode=per_episode)
        approx = ivf.search(q, w, k=3, per_episode=per_episode)
        np.testing.assert_array_equal(approx.indices, exact.indices)
        np.testing.assert_array_equal(approx.scores, exact.scores)

    manifest = ivf.save(tmp_path / "mb", synthetic["splits"], w)
    assert manifest["index_type"] == "ivfpq"
    back = MemoryBank.load(tmp_path / "mb", None)
    assert back.index_type == "ivfpq"
    served = back.index(w)
    assert served.index_type == "ivfpq" and isinstance(served._bank.X, np.memmap)  # the saved index, mapped
    np.testing.assert_array_equal(back.retrieve(q, w, k=3)[0], shared_bank.retrieve(q, w, k=3)[0])
    other = RetrievalWeights(1, 1, 0)  # weights it was not saved for: built from the items
    assert not isinstance(back.index(other)._bank.X, np.memmap)
    assert isinstance(WeightedCosineIndex.load(tmp_path / "mb" / "index"), WeightedCosineIndex)
    with pytest.raises(ValueError, match=r"index_type must be one of \['flat', 'hnsw', 'ivfpq', 'auto'\]"):
        MemoryBank.build(shared_bank.items, index_type="exact")
    with pytest.raises(ValueError, match="index_type must be 'flat', 'hnsw', 'ivfpq' or 'auto'; got 'exact'"):
        RAVLAConfig(index_type="exact")
