"""The curation evaluation's bookkeeping, with the engine's stages, the frame reader, the residual, the
judge and the image encoder stood in by tables chosen here: which episodes are scored (not the
labelled share, not the unlabelled), the thresholds (a success probability of exactly 0.5 is not a
failure; a residual equal to the threshold is not a miscalibration), the per-kind counts, the
embedding top-k baseline and the random baselines' rates; and the F1 plot drawn from a result."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from assets.curation import engine
from assets.curation.engine import EngineConfig, EpisodeRef
from assets.episodes import frame_reader
from models.encoders import frozen
from models.judge import evaluation as ev
from models.judge.training import TrainedJudge, random_baseline

EVAL = ("e1", "e2", "e3", "e4", "e5", "e6")
LABELS = {
    "e1": {"success": True},
    "e2": {"success": False, "failure": "missed_grasp"},
    "e3": {"success": False, "failure": "stall"},
    "e4": {"success": True, "defects": ["miscalibration"]},
    "e5": {"success": False, "failure": "wrong_place", "defects": ["miscalibration", "nan_state"]},
    "e6": {"success": True},
    "s1": {"success": False, "failure": "stall"},  # the labelled share: one failure, one miscalibrated
    "s2": {"success": True, "defects": ["miscalibration"]},
    "s3": {"success": True},
}
# P(success) the judge gives, by (episode, frames, layout); failure is predicted below 0.5.
PROBS = {
    (2, "tile"): {"e1": 0.9, "e2": 0.1, "e3": 0.5, "e4": 0.4, "e5": 0.2, "e6": 0.7},  # e3 at exactly 0.5: missed
    (2, "stream"): {"e1": 0.9, "e2": 0.1, "e3": 0.1, "e4": 0.9, "e5": 0.1, "e6": 0.9},
    (4, "tile"): {"e1": 0.9, "e2": 0.1, "e3": 0.1, "e4": 0.9, "e5": 0.1, "e6": 0.9},
    (4, "stream"): {"e1": 0.9, "e2": 0.1, "e3": 0.1, "e4": 0.9, "e5": 0.1, "e6": 0.9},
}
# Calibration residuals (threshold 0.05); e3's recording has no calibration.
RESIDUAL = {"e1": 0.01, "e2": 0.05, "e4": 0.2, "e5": 0.051, "e6": 0.3}
# Image features (one 2-vector for every frame of an episode).
EMB = {
    "e1": [0, 1],
    "e2": [1, 0],
    "e3": [1, 1],
    "e4": [2, 1],
    "e5": [1, 3],
    "e6": [0, 1],
    "s1": [1, 0],
    "s2": [0, 1],
    "s3": [1, 1],
    "x": [5, 5],
}
UIDS = [*EVAL, "s1", "s2", "s3", "x"]  # x has no labels
DATA = Path("dataset")


def _ref(uid: str) -> EpisodeRef:
    cal = None if uid == "e3" else {"uid": uid}
    return EpisodeRef(uid, "ur5", DATA, UIDS.index(uid), "push the cube", 20, "sha", (), cal)


class FakeJudge:
    success = "trained"

    def success_prob(self, req) -> float:
        uid, n, layout = req
        return PROBS[(n, layout)][uid]


@pytest.fixture
def stages(monkeypatch):
    """The stand-ins; returns the calls they saw."""
    calls: dict[str, list] = {"load": [], "decode": [], "frames": [], "encode": 0, "residual": []}

    def load_stage(ref, cfg):
        calls["load"].append((ref.uid, cfg))
        q, gripper = np.full((cfg.frames, 6), UIDS.index(ref.uid)), np.full(cfg.frames, 0.5)
        return SimpleNamespace(ref=ref, ticks=np.arange(cfg.frames), q=q, gripper=gripper)

    def decode_stage(item, query, cfg, raw):
        calls["decode"].append((item.ref.uid, query.name, cfg.frames, cfg.layout, len(raw)))
        return SimpleNamespace(requests=[(query.conditions[0], (item.ref.uid, cfg.frames, cfg.layout))])

    def read_tick_frames(dataset_dir, episode_index, ticks):
        assert dataset_dir == DATA, dataset_dir
        calls["frames"].append(UIDS[episode_index])
        return [np.asarray(EMB[UIDS[episode_index]], float) for _ in ticks]

    def residual(robot, frames, q, gripper, cal):
        calls["residual"].append((cal["uid"], robot, [f.tolist() for f in frames], q[0, 0], gripper.tolist()))
        return SimpleNamespace(score=RESIDUAL[cal["uid"]])

    class Encoder:
        def encode(self, frames):
            calls["encode"] += 1
            return np.stack(frames)

    monkeypatch.setattr(ev, "load_stage", load_stage)
    monkeypatch.setattr(ev, "decode_stage", decode_stage)
    monkeypatch.setattr(frame_reader, "read_tick_frames", read_tick_frames)
    monkeypatch.setattr(engine, "residual", residual)
    monkeypatch.setattr(frozen, "image_encoder", lambda *a: Encoder())
    return calls


def _trained(share=("s1", "s2", "s3"), judge=None) -> TrainedJudge:
    return TrainedJudge(judge or FakeJudge(), 0.05, list(share), 1)


def _metrics(acc, prec, rec, f1):
    return {"accuracy": pytest.approx(acc), "precision": pytest.approx(prec), "recall": pytest.approx(rec), "f1": pytest.approx(f1)}  # fmt: skip


def test_judge_and_residual_metrics_with_their_thresholds(stages):
    refs = [_ref(u) for u in UIDS]
    said = []
    out = ev.evaluate(refs, LABELS, _trained(), frames=(2, 4), layouts=("tile", "stream"), baselines=False, progress=said.append)  # fmt: skip
    assert (out["episodes"], out["share"], out["failures"], out["miscalibrated"]) == (6, 3, 3, 2)
    assert out["residual_threshold"] == 0.05
    f = out["failure"]
    # n=2 tile: failures e2 e3 e5, predicted e2 e4 e5 (e3's 0.5 is not below 0.5): tp 2, fp 1, fn 1.
    assert f["judge/tile/n2"] == _metrics(4 / 6, 2 / 3, 2 / 3, 2 / 3)
    assert f["judge/stream/n2"] == f["judge/tile/n4"] == f["judge/stream/n4"] == _metrics(1, 1, 1, 1)
    # Residual > 0.05: e4, e5 (0.051) and e6; not e2 (exactly 0.05) nor e3 (no calibration). tp 2, fp 1.
    c = out["calibration"]
    assert c["residual/n2"] == c["residual/n4"] == _metrics(5 / 6, 2 / 3, 1.0, 0.8)
    assert "vectordb/n2" not in f and "vectordb/n2" not in c
    # Per kind: the first layout only.
    assert out["by_kind"]["missed_grasp"] == {"n2": {"episodes": 1, "detected": 1, "missed": 0}, "n4": {"episodes": 1, "detected": 1, "missed": 0}}  # fmt: skip
    assert out["by_kind"]["stall"]["n2"] == {"episodes": 1, "detected": 0, "missed": 1}
    assert out["by_kind"]["stall"]["n4"] == {"episodes": 1, "detected": 1, "missed": 0}
    assert out["by_kind"]["wrong_place"]["n2"] == {"episodes": 1, "detected": 1, "missed": 0}
    assert out["by_kind"]["success"] == {"n2": {"episodes": 3, "flagged": 1}, "n4": {"episodes": 3, "flagged": 0}}
    assert said == ["n=2: failure F1 0.667, calibration F1 0.800", "n=4: failure F1 1.000, calibration F1 0.800"]
    # Only the six scored episodes are read, each once per frame count, decoded once per layout.
    assert [u for u, _ in stages["load"]] == list(EVAL) * 2
    assert [cfg for _, cfg in stages["load"]] == [EngineConfig(frames=2)] * 6 + [EngineConfig(frames=4)] * 6
    assert stages["frames"] == list(EVAL) * 2
    assert stages["decode"][:2] == [("e1", "task_success", 2, "tile", 2), ("e1", "task_success", 2, "stream", 2)]
    assert len(stages["decode"]) == 6 * 2 * 2 and stages["encode"] == 0
    # The residual of each calibrated episode: its robot, its frames, joint states and gripper.
    assert stages["residual"][:2] == [
        ("e1", "ur5", [[0.0, 1.0], [0.0, 1.0]], 0.0, [0.5, 0.5]),
        ("e2", "ur5", [[1.0, 0.0], [1.0, 0.0]], 1.0, [0.5, 0.5]),
    ]
    assert [r[0] for r in stages["residual"]] == ["e1", "e2", "e4", "e5", "e6"] * 2  # e3: no calibration


def test_baselines_are_on_by_default_and_counts_follow_the_labels(stages):
    # e1 fails too: 4 failures, 2 successes among the scored; the share: 1 failure, 2 miscalibrated of 3.
    labels = {**LABELS, "e1": {"success": False, "failure": "stall"}, "s3": {"success": True, "defects": ["miscalibration"]}}  # fmt: skip
    out = ev.evaluate([_ref(u) for u in UIDS], labels, _trained(), frames=(2,), layouts=("tile",))
    assert "vectordb/n2" in out["failure"] and "vectordb/n2" in out["calibration"]  # the default: baselines
    assert out["by_kind"]["success"] == {"n2": {"episodes": 2, "flagged": 1}}  # e4 (0.4) flagged
    assert out["by_kind"]["stall"] == {"n2": {"episodes": 2, "detected": 0, "missed": 2}}  # e1 0.9, e3 0.5
    miscal = np.array([False, False, False, True, True, False])
    assert out["calibration"]["random_known"] == random_baseline(miscal, 2 / 3)  # the share's miscalibrated rate
    failed = np.array([True, True, True, False, True, False])
    assert out["failure"]["random_known"] == random_baseline(failed, 1 / 3)  # the share's failure rate


def test_random_baselines_use_the_shares_class_ratio(stages):
    refs = [_ref(u) for u in UIDS]
    out = ev.evaluate(refs, LABELS, _trained(), frames=(), baselines=False)
    failed = np.array([False, True, True, False, True, False])
    miscal = np.array([False, False, False, True, True, False])
    # The share holds 1 failure and 1 miscalibrated episode of 3: a rate of 1/3, not the scored 1/2 and 1/3.
    assert out["failure"]["random_known"] == random_baseline(failed, 1 / 3)
    assert out["failure"]["random_known"] != random_baseline(failed, 0.5)
    assert out["failure"]["coin_flip"] == random_baseline(failed, 0.5)
    assert out["calibration"]["random_known"] == random_baseline(miscal, 1 / 3)
    assert set(out["failure"]) == {"random_known", "coin_flip"} and out["by_kind"] == {}
    assert stages["load"] == []  # no frame count: nothing is read
    no_share = ev.evaluate(refs, LABELS, _trained(share=()), frames=(), baselines=False)
    # Without a share the scored episodes' own ratio is used (9 labelled: 4 failures, 3 miscalibrated).
    assert no_share["episodes"] == 9 and no_share["failures"] == 4
    all_failed = np.array([not LABELS[u]["success"] for u in UIDS[:-1]])
    assert no_share["failure"]["random_known"] == random_baseline(all_failed, 4 / 9)


def test_embedding_top_k_baseline_ranks_by_cosine_to_the_share_positives(stages):
    refs = [_ref(u) for u in UIDS]
    out = ev.evaluate(refs, LABELS, _trained(), frames=(2,), layouts=("tile",), baselines=True)
    # Failure: cosine to s1 = [1, 0]: e2 1, e4 .89, e3 .71 | e5 .32, e1 0, e6 0. k = 3 failures:
    # e2, e4, e3 flagged; failures e2 e3 e5: tp 2, fp 1, fn 1.
    assert out["failure"]["vectordb/n2"] == _metrics(4 / 6, 2 / 3, 2 / 3, 2 / 3)
    # Calibration: cosine to s2 = [0, 1]: e1 1 and e6 1 (a tie, broken by order), e5 .95 ... k = 2:
    # e1, e6 flagged, neither miscalibrated.
    assert out["calibration"]["vectordb/n2"] == _metrics(2 / 6, 0, 0, 0)
    # Every scored episode and every share episode encoded once per frame count.
    assert stages["encode"] == 6 + 3


def test_calibration_top_k_baseline_does_not_need_failures_in_the_share(stages):
    # Fixed bug: the calibration baseline was nested under "the share holds a failure".
    labels = {**LABELS, "s1": {"success": True}}  # the share: no failure, s2 still miscalibrated
    out = ev.evaluate([_ref(u) for u in UIDS], labels, _trained(), frames=(2,), layouts=("tile",), baselines=True)
    assert "vectordb/n2" not in out["failure"]  # no positive to rank by: right
    assert out["calibration"]["vectordb/n2"] == _metrics(2 / 6, 0, 0, 0)  # ranked by cosine to s2, as above
    assert stages["encode"] == 6 + 3


def test_no_top_k_baseline_when_the_share_has_no_positive_of_either_kind(stages):
    labels = {**LABELS, "s1": {"success": True}, "s2": {"success": True}}
    out = ev.evaluate([_ref(u) for u in UIDS], labels, _trained(), frames=(2,), layouts=("tile",), baselines=True)
    assert "vectordb/n2" not in out["failure"] and "vectordb/n2" not in out["calibration"]
    assert stages["encode"] == 6  # the share is not encoded for nothing
    # The random baselines take the share's rate: 0 failures and 0 miscalibrated of 3.
    assert out["failure"]["random_known"] == random_baseline(np.array([not labels[u]["success"] for u in EVAL]), 0.0)
    assert out["failure"]["random_known"]["recall"] == 0.0


def test_an_untrained_success_head_leaves_only_the_calibration_metrics(stages):
    said = []
    untrained = SimpleNamespace(success=None)
    out = ev.evaluate([_ref(u) for u in UIDS], LABELS, _trained(judge=untrained), frames=(2,), baselines=False, progress=said.append)  # fmt: skip
    assert set(out["failure"]) == {"random_known", "coin_flip"} and out["by_kind"] == {}
    assert out["calibration"]["residual/n2"] == _metrics(5 / 6, 2 / 3, 1.0, 0.8)
    assert stages["decode"] == [] and said == ["n=2: failure F1 nan, calibration F1 0.800"]


def test_f1_plot_draws_one_line_per_method_over_frames_and_the_baselines():
    import matplotlib.pyplot as plt

    result = {
        "episodes": 6,
        "failure": {
            "judge/tile/n4": {"f1": 0.9},
            "judge/tile/n2": {"f1": 0.5},
            "vectordb/n2": {"f1": 0.3},
            "random_known": {"f1": 0.4},
            "coin_flip": {"f1": 0.45},
        },
        "calibration": {"residual/n2": {"f1": 0.8}, "residual/n10": {"f1": 0.7}},
    }
    fig = ev.f1_plot(result)
    try:
        fail, cal = fig.axes
        lines = fail.get_lines()
        assert [ln.get_label() for ln in lines[:2]] == ["judge/tile", "vectordb"]
        assert lines[0].get_xdata().tolist() == [2, 4] and lines[0].get_ydata().tolist() == [0.5, 0.9]  # by frames
        assert [list(ln.get_ydata()) for ln in lines[2:]] == [[0.4, 0.4], [0.45, 0.45]]  # the two baselines
        assert [t.get_text() for t in fail.texts] == [" random_known", " coin_flip"]
        assert fail.get_title() == "failure detection (unseen share, n = 6)" and fail.get_ylim() == (0, 1.02)
        (res,) = cal.get_lines()
        assert res.get_xdata().tolist() == [2, 10] and res.get_ydata().tolist() == [0.8, 0.7]  # 10 after 2
        assert cal.get_xlabel() == "frames per episode" and cal.get_ylabel() == "F1"
        # How it reads: one figure of two panels, points marked, the baselines dashed (the known
        # ratio black, the coin flip grey) and named at the left edge in small type.
        assert fig.get_size_inches().tolist() == [10.0, 4.0]
        assert lines[0].get_marker() == "o"
        known, coin = lines[2:]
        assert (known.get_linestyle(), known.get_linewidth(), known.get_color()) == ("--", 1.0, "k")
        assert (coin.get_linestyle(), coin.get_linewidth(), coin.get_color()) == ("--", 1.0, "grey")
        assert [t.get_position()[0] for t in fail.texts] == [fail.get_xlim()[0]] * 2
        assert [(t.get_fontsize(), t.get_va()) for t in fail.texts] == [(7.0, "bottom")] * 2
        assert fail.get_legend().get_texts()[0].get_fontsize() == 7.0
    finally:
        plt.close(fig)
