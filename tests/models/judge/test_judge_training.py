"""The labelled share, the residual threshold, and the metrics and baselines the judge is measured by."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from assets.curation.engine import EpisodeRef
from models.judge.training import (
    DEFAULT_SHARE,
    binary_metrics,
    judge_share,
    random_baseline,
    residual_threshold,
    topk_baseline,
)

# -- residual_threshold ---------------------------------------------------------------------------


def test_threshold_separable_lies_between_classes():
    good = [0.5, 1.0, 1.5]
    bad = [4.0, 6.0]
    r = np.array([6.0, 0.5, 4.0, 1.5, 1.0])  # unsorted on purpose
    y = np.array([True, False, True, False, False])
    t = residual_threshold(r, y)
    assert max(good) < t < min(bad)
    assert t == pytest.approx(2.75)  # midpoint of 1.5 and 4.0
    assert ((r > t) == y).all()


def test_threshold_tie_in_errors_picks_widest_gap():
    # Sorted residuals 1, 2, 3, 10, 11 with classes F T F T T: the cuts at 1.5 (gap 1) and 6.5 (gap 7)
    # both make one error (2.5 and 10.5 make two); 6.5 sits in the wider gap.
    r = np.array([1.0, 2.0, 3.0, 10.0, 11.0])
    y = np.array([False, True, False, True, True])
    t = residual_threshold(r, y)
    assert t == pytest.approx(6.5)
    assert int(((r > t) != y).sum()) == int(((r > 1.5) != y).sum()) == 1


def test_threshold_overlap_fewest_errors_beats_widest_gap():
    # Sorted 1, 2, 10, 11, 12, 13 with classes F T F F T T: the widest gap (2 -> 10, cut 6) makes three
    # errors; the cut at 11.5 makes one.
    r = np.array([1.0, 2.0, 10.0, 11.0, 12.0, 13.0])
    y = np.array([False, True, False, False, True, True])
    t = residual_threshold(r, y)
    assert t == pytest.approx(11.5)
    assert int(((r > t) != y).sum()) == 1


def test_threshold_equal_gaps_equal_errors_keeps_lowest():
    r = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([False, True, False, True])  # cuts 0.5 and 2.5 both make one error, gaps both 1
    assert residual_threshold(r, y) == pytest.approx(0.5)


def test_threshold_accepts_lists_and_ints():
    assert residual_threshold([1, 3], [0, 1]) == pytest.approx(2.0)


# -- judge_share ----------------------------------------------------------------------------------


def _refs_and_splits(n: int = 50) -> tuple[list[EpisodeRef], dict[str, dict]]:
    refs, splits = [], {}
    for i in range(n):
        uid = f"panda/ep{i:03d}"
        refs.append(EpisodeRef(uid, "panda", Path("data"), i, "push the red cube", 40, f"sha{i}"))
        splits[uid] = {"split": ("train", "val", "test", "test")[i % 4], "robot": "panda"}
    return refs, splits


def test_share_never_picks_a_test_uid_and_has_round_size():
    refs, splits = _refs_and_splits(50)
    share = judge_share(refs, splits, share=0.2, seed=0)
    assert len(share) == 10  # round(0.2 * 50)
    assert len(set(share)) == 10
    assert share == sorted(share)
    assert all(splits[u]["split"] != "test" for u in share)
    assert DEFAULT_SHARE == 0.2
    assert judge_share(refs, splits) == share  # defaults: share 0.2, seed 0


@pytest.mark.parametrize("share, size", [(0.2, 10), (0.1, 5), (0.05, 2), (0.01, 0), (0.03, 2)])
def test_share_size_is_rounded_share_of_all_refs(share, size):
    refs, splits = _refs_and_splits(50)  # 0.05 * 50 = 2.5 -> 2 (round half even); 0.03 * 50 = 1.5 -> 2
    assert len(judge_share(refs, splits, share=share)) == size


def test_share_capped_by_eligible():
    refs, splits = _refs_and_splits(50)
    for i, r in enumerate(refs):
        splits[r.uid]["split"] = "train" if i < 3 else "test"
    share = judge_share(refs, splits, share=0.2)
    assert share == ["panda/ep000", "panda/ep001", "panda/ep002"]


def test_share_skips_refs_without_a_split():
    refs, splits = _refs_and_splits(50)
    eligible = [u for u, s in splits.items() if s["split"] != "test"]
    for u in eligible[:20]:
        del splits[u]  # no longer kept by ingestion: not eligible
    share = judge_share(refs, splits, share=0.2)
    assert len(eligible) == 26
    assert len(share) == 6  # the 6 remaining eligible, below round(0.2 * 50) = 10
    assert set(share) == set(eligible[20:])


@pytest.mark.parametrize("bad", [0.0, -0.1, 0.21, 0.2 + 1e-6, 1.0])
def test_share_out_of_range_raises(bad):
    refs, splits = _refs_and_splits(10)
    with pytest.raises(ValueError, match=r"\(0, 0.2\]"):
        judge_share(refs, splits, share=bad)


def test_share_deterministic_per_seed():
    refs, splits = _refs_and_splits(50)
    a = judge_share(refs, splits, seed=1)
    assert judge_share(refs, splits, seed=1) == a
    assert judge_share(list(reversed(refs)), splits, seed=1) == a  # order of refs does not matter
    b = judge_share(refs, splits, seed=2)
    assert b != a
    assert len(b) == len(a)


# -- binary_metrics -------------------------------------------------------------------------------


def test_binary_metrics_hand_computed():
    t = np.array([1, 1, 1, 0, 0, 0, 0, 1], bool)
    p = np.array([1, 1, 0, 1, 0, 0, 0, 0], bool)
    # tp = 2, fp = 1, fn = 2, tn = 3
    m = binary_metrics(t, p)
    assert m["accuracy"] == pytest.approx(5 / 8)
    assert m["precision"] == pytest.approx(2 / 3)
    assert m["recall"] == pytest.approx(2 / 4)
    assert m["f1"] == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))  # 4/7
    assert m["f1"] == pytest.approx(4 / 7)


def test_binary_metrics_no_positive_predicted():
    m = binary_metrics(np.array([1, 0, 1, 0]), np.zeros(4, bool))
    assert m == {"accuracy": 0.5, "precision": 0.0, "recall": 0.0, "f1": 0.0}


def test_binary_metrics_no_true_positive_class():
    m = binary_metrics(np.zeros(3, bool), np.array([1, 0, 0], bool))
    assert m["recall"] == 0.0 and m["precision"] == 0.0 and m["f1"] == 0.0
    assert m["accuracy"] == pytest.approx(2 / 3)


def test_binary_metrics_perfect_and_empty():
    y = np.array([1, 0, 1], bool)
    assert binary_metrics(y, y) == {"accuracy": 1.0, "precision": 1.0, "recall": 1.0, "f1": 1.0}
    assert binary_metrics(np.array([], bool), np.array([], bool))["accuracy"] == 0.0


# -- baselines ------------------------------------------------------------------------------------


def test_random_baseline_rate_zero():
    y = np.array([1, 0, 0, 1, 0], bool)
    m = random_baseline(y, 0.0, trials=20)
    assert m["recall"] == 0.0 and m["precision"] == 0.0 and m["f1"] == 0.0
    assert m["accuracy"] == pytest.approx(3 / 5)


def test_random_baseline_rate_one():
    y = np.array([1, 0, 0, 1, 0], bool)
    m = random_baseline(y, 1.0, trials=20)
    assert m["recall"] == 1.0
    assert m["precision"] == pytest.approx(2 / 5)  # the class ratio
    assert m["accuracy"] == pytest.approx(2 / 5)


def test_random_baseline_seeded_and_near_rate():
    y = np.r_[np.ones(30, bool), np.zeros(70, bool)]
    a = random_baseline(y, 0.3, trials=200, seed=3)
    assert random_baseline(y, 0.3, trials=200, seed=3) == a
    assert a["recall"] == pytest.approx(0.3, abs=0.03)
    assert a["precision"] == pytest.approx(0.3, abs=0.03)


def test_topk_baseline_positives_nearest_the_query():
    emb_pos = np.array([[1.0, 0.0, 0.0], [0.9, 0.1, 0.0]])
    emb_eval = np.array(
        [
            [0.0, 1.0, 0.0],  # far
            [2.0, 0.1, 0.0],  # near (scale does not matter: cosine)
            [0.0, 0.0, 1.0],  # far
            [1.0, 0.05, 0.0],  # near
            [0.1, 1.0, 1.0],  # far
        ]
    )
    y = np.array([0, 1, 0, 1, 0], bool)
    m = topk_baseline(emb_eval, emb_pos, y)
    assert m == {"accuracy": 1.0, "precision": 1.0, "recall": 1.0, "f1": 1.0}


def test_topk_baseline_k_is_number_of_true_positives():
    emb_pos = np.array([[1.0, 0.0]])
    emb_eval = np.array([[1.0, 0.0], [0.9, 0.1], [0.5, 0.5], [0.0, 1.0]])  # similarity falls with index
    y = np.array([0, 0, 1, 1], bool)  # k = 2: predicts rows 0 and 1, both wrong
    m = topk_baseline(emb_eval, emb_pos, y)
    assert m["precision"] == 0.0 and m["recall"] == 0.0
    assert m["accuracy"] == 0.0
    y3 = np.array([1, 0, 1, 1], bool)  # k = 3: predicts rows 0, 1, 2 -> tp 2, fp 1, fn 1
    m3 = topk_baseline(emb_eval, emb_pos, y3)
    assert m3["precision"] == pytest.approx(2 / 3)
    assert m3["recall"] == pytest.approx(2 / 3)


def test_topk_baseline_no_positive_predicts_none():
    m = topk_baseline(np.eye(3), np.array([[1.0, 0.0, 0.0]]), np.zeros(3, bool))
    assert m == {"accuracy": 1.0, "precision": 0.0, "recall": 0.0, "f1": 0.0}


# -- boundaries the mutation run found unpinned ----------------------------------------------------


def test_threshold_of_one_residual_lies_above_it():
    # No gap to choose from: everything at or below the one residual is called calibrated.
    assert residual_threshold([0.3], [True]) == pytest.approx(1.3)


def test_threshold_counts_errors_with_residual_strictly_above():
    # The candidate between the two equal residuals is t = 1: with ``r > t`` it calls both calibrated
    # (2 errors), no better than t = 1.5 (2 errors, wider gap), which wins.
    assert residual_threshold([1.0, 1.0, 2.0], [True, True, True]) == pytest.approx(1.5)


def test_share_upper_bound_is_inclusive():
    refs, splits = _refs_and_splits(50)
    assert len(judge_share(refs, splits, share=0.2 + 1e-9)) == 10
    with pytest.raises(ValueError, match=r"must lie in \(0, 0.2\]"):
        judge_share(refs, splits, share=0.2 + 2e-9)


def test_binary_metrics_of_integer_labels_and_equal_tp_fp():
    # 0/1 integers are read as booleans; tp = fp = 1 gives a precision of 1/2, not "undefined".
    m = binary_metrics([1, 0, 1, 0], [1, 1, 0, 0])
    assert m == {"accuracy": 0.5, "precision": 0.5, "recall": 0.5, "f1": 0.5}
    assert binary_metrics(np.array([1, 0, 1, 0]), np.array([1, 1, 0, 0])) == m


def test_random_baseline_defaults_and_a_single_trial():
    y = np.r_[np.ones(3, bool), np.zeros(7, bool)]
    assert random_baseline(y, 0.4) == random_baseline(y, 0.4, trials=200, seed=0)
    assert random_baseline(y, 0.4) != random_baseline(y, 0.4, trials=201, seed=0)
    assert random_baseline(y, 0.4) != random_baseline(y, 0.4, trials=200, seed=1)
    one = random_baseline(y, 0.4, trials=1, seed=5)
    guess = np.random.default_rng(5).random(10) < 0.4
    assert one == binary_metrics(y, guess)


def test_topk_baseline_breaks_ties_by_input_order():
    # 64 episodes, every one either exactly like the positive or orthogonal to it: the like ones
    # tie, and the k = 10 flagged are the first 10 of them in input order.
    like = np.random.default_rng(1).random(64) < 0.5
    emb_eval = np.where(like[:, None], [1.0, 0.0], [0.0, 1.0])
    y = np.zeros(64, bool)
    y[np.flatnonzero(like)[:10]] = True
    assert topk_baseline(emb_eval, np.array([[3.0, 0.0]]), y) == {"accuracy": 1.0, "precision": 1.0, "recall": 1.0, "f1": 1.0}  # fmt: skip


# -- episode_labels / train_judge (the engine's stages, the frames and the residual stood in) ------------


def test_episode_labels_reads_each_dataset_once_and_only_labelled_episodes(monkeypatch):
    from models.judge import training

    files = {Path("a"): {0: {"success": True}, 2: {"success": False}}, Path("b"): {1: {"success": True}}}
    read = []
    monkeypatch.setattr(training, "read_episode_labels", lambda d: read.append(d) or files[d])
    refs = [
        EpisodeRef("panda/0", "panda", Path("a"), 0, "", 5, "s"),
        EpisodeRef("panda/1", "panda", Path("a"), 1, "", 5, "s"),  # no labels
        EpisodeRef("panda/2", "panda", Path("a"), 2, "", 5, "s"),
        EpisodeRef("ur5/1", "ur5", Path("b"), 1, "", 5, "s"),
        EpisodeRef("ur5/0", "ur5", Path("b"), 0, "", 5, "s"),  # index 0 is labelled in a, not in b
    ]
    assert training.episode_labels(refs) == {
        "panda/0": {"success": True},
        "panda/2": {"success": False},
        "ur5/1": {"success": True},
    }
    assert read == [Path("a"), Path("b")]


class _FakeJudge:
    def __init__(self, trained_on):
        self.trained_on, self.fitted = trained_on, None

    def fit(self, reqs, success, share):
        if not any(success):
            raise ValueError("the labelled share holds no directional success whose object was seen")
        self.fitted = (list(reqs), list(success), list(share))


@pytest.fixture
def train_stages(monkeypatch):
    """train_judge's stand-ins; returns the calls they saw."""
    from types import SimpleNamespace

    from assets.curation import engine
    from assets.episodes import frame_reader
    from models.judge import training

    calls: dict[str, list] = {"load": [], "frames": [], "decode": [], "residual": []}
    residuals = {"s0": 0.01, "s1": 0.02, "s2": 0.3, "s3": 0.5}

    def load_stage(ref, cfg):
        calls["load"].append((ref.uid, cfg.frames))
        return SimpleNamespace(ref=ref, ticks=[0, 4], q=f"q-{ref.uid}", gripper=f"g-{ref.uid}")

    def read_tick_frames(dataset_dir, episode_index, ticks):
        calls["frames"].append((dataset_dir, episode_index, list(ticks)))
        return f"frames-{episode_index}"

    def decode_stage(item, query, cfg, raw):
        calls["decode"].append((item.ref.uid, query.name, raw))
        return SimpleNamespace(requests=[("task_success", f"req-{item.ref.uid}")])

    def residual(robot, frames, q, gripper, cal):
        calls["residual"].append((robot, frames, q, gripper, cal["uid"]))
        return SimpleNamespace(score=residuals[cal["uid"]])

    monkeypatch.setattr(training, "load_stage", load_stage)
    monkeypatch.setattr(training, "decode_stage", decode_stage)
    monkeypatch.setattr(frame_reader, "read_tick_frames", read_tick_frames)
    monkeypatch.setattr(engine, "residual", residual)
    monkeypatch.setattr(training, "EmbeddedJudge", _FakeJudge)
    return calls


def _share_refs():
    cal = lambda u: {"uid": u}  # noqa: E731
    return [
        EpisodeRef("s0", "so101", Path("d"), 0, "", 9, "h", calibration=cal("s0")),
        EpisodeRef("s1", "so101", Path("d"), 1, "", 9, "h", calibration=cal("s1")),
        EpisodeRef("s2", "so101", Path("d"), 2, "", 9, "h", calibration=cal("s2")),
        EpisodeRef("s3", "so101", Path("d"), 3, "", 9, "h", calibration=cal("s3")),
        EpisodeRef("s4", "so101", Path("d"), 4, "", 9, "h"),  # no calibration: no residual
        EpisodeRef("x", "so101", Path("d"), 5, "", 9, "h"),  # not in the share: never read
    ]


def test_train_judge_fits_the_head_and_picks_the_threshold_on_the_share(train_stages):
    from assets.curation.engine import EngineConfig
    from models.judge.training import train_judge

    labels = {
        "s0": {"success": True},
        "s1": {"success": False},
        "s2": {"success": True, "defects": ["miscalibration"]},
        "s3": {"success": False, "defects": ["miscalibration"]},
        "s4": {"success": False},
    }
    share = ["s3", "s0", "s1", "s2", "s4"]
    t = train_judge(_share_refs(), labels, share, EngineConfig(frames=2))
    assert t.residual_threshold == pytest.approx(0.16)  # midpoint of 0.02 and 0.3
    assert (t.share, t.positives, t.notes) == (share, 3, [])
    assert t.judge.trained_on == ["s0", "s1", "s2", "s3", "s4"]
    assert t.judge.fitted == ([f"req-{u}" for u in share], [False, True, False, True, False], share)
    assert train_stages["load"] == [(u, 2) for u in share]
    assert train_stages["frames"] == [(Path("d"), int(u[1]), [0, 4]) for u in share]
    assert train_stages["decode"] == [(u, "task_success", f"frames-{u[1]}") for u in share]
    assert train_stages["residual"] == [("so101", f"frames-{u[1]}", f"q-{u}", f"g-{u}", u) for u in share[:4]]


def test_train_judge_with_successes_only_learns_the_criteria(train_stages):
    from assets.curation.engine import EngineConfig
    from models.judge.training import train_judge

    labels = {u: {"success": True} for u in ("s0", "s1", "s4")}
    t = train_judge(_share_refs(), labels, ["s0", "s1", "s4"], EngineConfig())
    assert t.judge.fitted == (["req-s0", "req-s1", "req-s4"], [True] * 3, ["s0", "s1", "s4"]) and t.positives == 0
    assert t.residual_threshold == EngineConfig().residual_threshold == 0.05
    assert t.notes == ["residual threshold 0.05 is the default: the share holds one calibration class only"]


def test_train_judge_says_what_it_could_not_learn(train_stages):
    from assets.curation.engine import EngineConfig
    from models.judge.training import train_judge

    labels = {u: {"success": False} for u in ("s0", "s1", "s4")}
    t = train_judge(_share_refs(), labels, ["s0", "s1", "s4"], EngineConfig())
    assert t.judge.fitted is None and t.positives == 3
    assert t.notes == [
        "success criteria not learned from the share's 3 episodes: the labelled share holds no directional "
        "success whose object was seen",
        "residual threshold 0.05 is the default: the share holds one calibration class only",
    ]
