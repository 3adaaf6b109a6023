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
    return MemoryBank.build(window_set(mem, 4, synthetic["features"], CFG))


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
