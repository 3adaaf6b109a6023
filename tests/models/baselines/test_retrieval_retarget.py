"""The training-free retrieval + Drake retargeting baseline: the bag-of-words vocabulary, the score
``w_language cos(q, q_i) - w_position |x - x_i| + w_embodiment cos(b, b_i)``, the items, the decode
(a real Drake retarget), APE, and ``evaluate``'s gate and RCS with a stand-in decode whose answers are chosen here."""

from __future__ import annotations

import numpy as np
import pytest

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, build_stats, normalizer
from assets.windows.windowing import WindowConfig
from models.baselines import retrieval_retarget as rr
from models.baselines.retrieval_retarget import (
    Decoded,
    Item,
    RetrievalConfig,
    Vocabulary,
    ape,
    decode,
    evaluate,
    make_items,
    scores,
)
from sim_eval.retarget import retarget
from sim_eval.robots.descriptor import descriptor_for
from sim_eval.validation import kinematics_for

T = 8
WCFG = WindowConfig(n_obs_steps=1, chunk_size=4)
# A small joint motion every joint takes part in (so no action column is constant: no zero span).
DIRECTION = {
    "so101": np.array([0.1, 0.4, -0.4, 0.2, 0.3]),
    "panda": np.array([0.1, 0.2, -0.1, 0.2, 0.1, -0.2, 0.3]),
}


def episode(robot: str, name: str, q0: np.ndarray | None = None, ee: bool = True) -> EpisodeArrays:
    """A joint-position episode of ``T`` ticks from ``q0`` (default: home); the action is the next state."""
    kin = kinematics_for(robot)
    q0 = kin.home if q0 is None else np.asarray(q0, float)
    state = q0 + (np.arange(T)[:, None] / T) * DIRECTION[robot]
    action = np.column_stack([np.vstack([state[1:], state[-1:]]), np.linspace(0.0, 1.0, T)])
    features = {OBS_STATE: state, ACTION: action}
    if ee:
        p = np.array([kin.pose(q)[0] for q in state])
        features[EE_POSE] = np.column_stack([p, np.tile([1.0, 0, 0, 0], (T, 1))])
        features[EE_DELTA] = np.column_stack(
            [np.vstack([np.diff(p, axis=0), np.zeros((1, 3))]), np.zeros((T, 3)), action[:, -1]]
        )
    return EpisodeArrays(
        uid=f"{robot}/{name}", robot=robot, episode_index=0, convention="joint_position", features=features
    )


def stats_of(eps: list[EpisodeArrays]) -> dict:
    return build_stats(eps, {e.uid: {"split": "train"} for e in eps}, "v0")


def item(robot: str, text, pos, emb, uid: str = "x", task: str | None = None) -> Item:
    return Item(robot, uid, 0, np.asarray(text, float), np.asarray(pos, float), np.asarray(emb, float), None, task)


# ---------------------------------------------------------------------------------------------
# vocabulary, scores, items


def test_vocabulary_counts_lowercased_words_and_pools_unknown_ones_in_one_slot():
    v = Vocabulary(["Push the red cube", "pick the cube!"])
    assert v.index == {"cube": 0, "pick": 1, "push": 2, "red": 3, "the": 4}  # sorted, lowercased, no punctuation
    np.testing.assert_allclose(v.vector("push THE cube, cube"), np.array([2, 0, 1, 0, 1, 0]) / np.sqrt(6))
    np.testing.assert_allclose(v.vector("juggle 3 balls"), [0, 0, 0, 0, 0, 1])  # unknown words: the last slot
    np.testing.assert_array_equal(v.vector(""), np.zeros(6))  # no words: a zero vector, not NaN
    assert v.vector("push the red cube") @ v.vector("pick the cube") == pytest.approx(2 / (2 * np.sqrt(3)))


def test_score_is_language_cos_minus_position_distance_plus_embodiment_cos():
    q = item("so101", [1, 0], [0, 0, 0], [1, 0])
    m1 = item("so101", [1, 0], [0.3, 0.4, 0], [0, 1])  # same words, 0.5 reach away, other body
    m2 = item("so101", [0.6, 0.8], [0, 0, 0], [1, 0])  # other words, same place, same body
    np.testing.assert_allclose(scores(q, [m1, m2], RetrievalConfig()), [1 - 0.5 * 0.5 + 0, 0.6 - 0 + 0.5])
    # Each weight alone: the ranking is the one of that term.
    np.testing.assert_allclose(
        scores(q, [m1, m2], RetrievalConfig(w_language=1, w_position=0, w_embodiment=0)), [1.0, 0.6]
    )
    np.testing.assert_allclose(
        scores(q, [m1, m2], RetrievalConfig(w_language=0, w_position=2, w_embodiment=0)), [-1.0, 0.0]
    )
    np.testing.assert_allclose(
        scores(q, [m1, m2], RetrievalConfig(w_language=0, w_position=0, w_embodiment=1)), [0.0, 1.0]
    )
    np.testing.assert_array_equal(
        scores(q, [m1, m2], RetrievalConfig(w_language=0, w_position=0, w_embodiment=0)), [0.0, 0.0]
    )


def test_items_are_the_strided_starts_with_tool_position_in_units_of_reach():
    a, b = episode("so101", "a"), episode("panda", "b")
    bare = episode("so101", "bare", ee=False)  # no end-effector poses: not an item
    meta = {a.uid: {"instruction": "push the cube", "task": "push"}, b.uid: {"instruction": "pick it"}}
    vocab = Vocabulary([m["instruction"] for m in meta.values()])
    items = make_items([a, bare, b], {**meta, bare.uid: {"instruction": ""}}, vocab, stride=3)
    assert [(i.uid, i.start) for i in items] == [(a.uid, 0), (a.uid, 3), (a.uid, 6), (b.uid, 0), (b.uid, 3), (b.uid, 6)]
    reach = descriptor_for("so101").workspace["p95_reach"]
    np.testing.assert_allclose(items[1].pos, a.features[EE_POSE][3, :3] / reach)
    assert items[0].task == "push" and items[3].task is None
    np.testing.assert_allclose(items[0].text, vocab.vector("push the cube"))
    assert np.linalg.norm(items[0].emb) == pytest.approx(1.0) and items[0].emb is items[2].emb  # one per robot
    assert items[0].emb @ items[3].emb < 1.0 - 1e-6  # two bodies, two descriptors
    custom = make_items([a], meta, vocab, stride=3, starts_of=lambda e: [5, 1])
    assert [i.start for i in custom] == [5, 1]


# ---------------------------------------------------------------------------------------------
# APE


def test_ape_is_the_unclipped_rms_of_normalized_errors_over_valid_ticks():
    e = episode("so101", "a")
    stats = stats_of([e])
    span = normalizer(stats, "so101", "joint_position", ACTION).span
    assert np.all(span > 1e-6)
    truth = e.features[ACTION][:4]
    mask = np.array([True, True, True, False])
    pred = truth.copy()
    pred[3] += 1e6  # an invalid tick (past the episode's end) never counts
    assert ape(pred, truth, mask, stats, "so101", "joint_position") == pytest.approx(0.0, abs=1e-12)
    half = pred.copy()
    half[:3] += span / 2  # half the q01..q99 span: exactly 1 in normalized units, every dimension
    assert ape(half, truth, mask, stats, "so101", "joint_position") == pytest.approx(1.0)
    one = pred.copy()
    one[:3, 2] += span[2]  # 2 normalized units in one of 6 dimensions: sqrt(4 / 6)
    assert ape(one, truth, mask, stats, "so101", "joint_position") == pytest.approx(np.sqrt(4 / 6))
    far = pred.copy()
    far[:3] += 5 * span  # far outside the range: not clipped to 2, counted in full
    assert ape(far, truth, mask, stats, "so101", "joint_position") == pytest.approx(10.0)
    with pytest.raises(KeyError, match="no normalization stats for robot 'panda'"):
        ape(pred, truth, mask, stats, "panda", "joint_position")


# ---------------------------------------------------------------------------------------------
# decode: a real Drake retarget from the query's state


def _items(q_ep: EpisodeArrays, q_start: int, m_ep: EpisodeArrays, m_start: int) -> tuple[Item, Item]:
    meta = {q_ep.uid: {"instruction": "push"}, m_ep.uid: {"instruction": "push"}}
    vocab = Vocabulary(["push"])
    (q,) = make_items([q_ep], meta, vocab, 1, starts_of=lambda e: [q_start])
    (m,) = make_items([m_ep], meta, vocab, 1, starts_of=lambda e: [m_start])
    return q, m


def test_decode_retargets_the_retrieved_chunk_from_the_querys_state():
    q_ep, m_ep = episode("so101", "q"), episode("so101", "m")
    q, m = _items(q_ep, 0, m_ep, 2)
    d = decode(q, m, WCFG)
    res = retarget(
        m_ep.features[ACTION][2:6], "so101", "so101", m_ep.features[OBS_STATE][2], q_ep.features[OBS_STATE][0],
        fit_workspace=False,
    )  # fmt: skip
    np.testing.assert_array_equal(d.actions, res.actions)
    np.testing.assert_array_equal(d.repaired, res.validation.repaired)
    assert d.reached and d.raw_executable and d.actions.shape == (4, 6)
    # Near the end the chunk repeats the last action (the window's clamped indices).
    _, m_end = _items(q_ep, 0, m_ep, T - 2)
    d_end = decode(q, m_end, WCFG)
    a = m_ep.features[ACTION][[T - 2, T - 1, T - 1, T - 1]]
    expected = retarget(
        a, "so101", "so101", m_ep.features[OBS_STATE][T - 2], q_ep.features[OBS_STATE][0], fit_workspace=False
    )
    np.testing.assert_array_equal(d_end.actions, expected.actions)


def test_decode_across_bodies_fits_the_workspace_and_reports_reach_and_validation_apart():
    q_ep, src = episode("so101", "q"), episode("panda", "m")
    q, m = _items(q_ep, 0, src, 0)
    d = decode(q, m, WCFG)
    res = retarget(
        src.features[ACTION][0:4], "panda", "so101", src.features[OBS_STATE][0], q_ep.features[OBS_STATE][0],
        fit_workspace=True,
    )  # fmt: skip
    np.testing.assert_array_equal(d.actions, res.actions)
    assert d.actions.shape == (4, 6)  # the target's action layout (5 joints + gripper)
    # From a folded start IK misses the targets while the chunk it did produce still validates ...
    folded = episode("so101", "folded", q0=[0.0, 1.5, -1.0, 0.0, 0.0])
    q, m = _items(folded, 0, q_ep, 0)
    d = decode(q, m, WCFG)
    assert not d.reached and d.raw_executable
    # ... and from a self-colliding start IK reaches but the chunk is not executable.
    colliding = episode("so101", "colliding", q0=[1.0, 1.5, 1.5, 1.0, 0.0])
    q, m = _items(colliding, 0, q_ep, 0)
    d = decode(q, m, WCFG)
    assert d.reached and not d.raw_executable


# ---------------------------------------------------------------------------------------------
# evaluate: the gate, APE per platform, CEG and RCS, with a stand-in decode


@pytest.fixture
def world():
    """Target so101 episode; memory: two panda episodes on the same path, one with the target's words
    and task (m1), one with other words and another task (m2); a panda source-test episode."""
    target, m1, m2, src = episode("so101", "t"), episode("panda", "m1"), episode("panda", "m2"), episode("panda", "s")
    meta = {
        target.uid: {"instruction": "push the red cube", "task": "push"},
        m1.uid: {"instruction": "push the red cube", "task": "push"},
        m2.uid: {"instruction": "stack the blue block", "task": "stack"},
        src.uid: {"instruction": "push the red cube", "task": "push"},
    }
    return {"target": target, "m1": m1, "m2": m2, "src": src, "meta": meta, "stats": stats_of([target, m1, m2, src])}


def fake_decode(monkeypatch, stats, executable: set[str], reached: bool = True) -> list[tuple]:
    """decode -> the query's own true chunk, offset by half the action span unless the item is m1
    (so APE is 0 for m1 and exactly 1 for m2); executable if the item's uid is in ``executable``."""
    calls = []

    def dec(q, best, wcfg):
        calls.append((q.uid, q.start, best.uid, best.start))
        truth, _ = rr._chunk(q.episode, q.start, wcfg)
        span = normalizer(stats, q.robot, q.episode.convention, ACTION).span
        actions = truth if best.uid.endswith("m1") else truth + span / 2
        return Decoded(actions, actions, reached, best.uid in executable)

    monkeypatch.setattr(rr, "decode", dec)
    return calls


def _evaluate(w, **cfg) -> rr.PolicyEval:
    c = RetrievalConfig(**{"top_k": 3, "memory_stride": 4, "memory_fraction": 1.0, "rcs_queries": 2, **cfg})
    return evaluate([w["m1"], w["m2"]], [w["target"]], [w["src"]], w["meta"], w["stats"], c, WCFG, seed=0)


def test_gate_takes_the_best_scoring_item_that_executes(world, monkeypatch):
    calls = fake_decode(monkeypatch, world["stats"], executable={"panda/m2"})
    ev = _evaluate(world)
    # 4 target queries (starts 0, 2, 4, 6: stride chunk/2); m1's two items outrank m2's, neither executes,
    # so the third candidate (m2) is taken: APE exactly 1 on the target, likewise on the source test.
    target_calls = [c for c in calls if c[0] == "so101/t"][:12]
    assert [c[1] for c in target_calls] == [0, 0, 0, 2, 2, 2, 4, 4, 4, 6, 6, 6]
    assert [c[2] for c in target_calls[:3]] == ["panda/m1", "panda/m1", "panda/m2"]
    assert ev.ape_target == pytest.approx(1.0) and ev.ape_source == pytest.approx(1.0)
    assert ev.ceg == pytest.approx(0.0) and ev.ape_by_robot == {"so101": pytest.approx(1.0)}
    assert len(ev.decoded["so101"]) == 4 and ev.decoded["so101"][0].shape == (4, 6)
    np.testing.assert_array_equal(ev.q_starts["so101"][1], world["target"].features[OBS_STATE][2])
    assert set(ev.decoded) == {"so101"}  # the source test split is scored, not collected
    # RCS over 2 queries x top 3: m2 is another task (no Drake call), m1 the same task but not executable.
    assert ev.rcs == 0.0


def test_without_an_executable_candidate_the_best_scoring_one_is_kept(world, monkeypatch):
    fake_decode(monkeypatch, world["stats"], executable=set())
    assert _evaluate(world).ape_target == pytest.approx(0.0, abs=1e-12)  # m1, tried first, is kept
    fake_decode(monkeypatch, world["stats"], executable={"panda/m2"})
    assert _evaluate(world, top_k=2).ape_target == pytest.approx(0.0, abs=1e-12)  # m2 is outside the top 2


def test_gate_off_decodes_only_the_top_item(world, monkeypatch):
    calls = fake_decode(monkeypatch, world["stats"], executable={"panda/m2"})
    ev = _evaluate(world, gate=False)
    target = [c for c in calls if c[0] == "so101/t"]
    assert ev.ape_target == pytest.approx(0.0, abs=1e-12)
    assert [c[2] for c in target[:4]] == ["panda/m1"] * 4  # one decode per query, then RCS's
    assert len(calls) == 4 + 4 + 2 * 2  # target queries, source queries, RCS: 2 queries x 2 same-task items


def test_rcs_counts_same_task_items_that_reach_and_execute(world, monkeypatch):
    fake_decode(monkeypatch, world["stats"], executable={"panda/m1", "panda/m2"})
    ev = _evaluate(world)
    assert ev.rcs == pytest.approx(4 / 6)  # per query: m1, m1 compatible; m2 another task
    assert ev.ape_target == pytest.approx(0.0, abs=1e-12)
    fake_decode(monkeypatch, world["stats"], executable={"panda/m1", "panda/m2"}, reached=False)
    assert _evaluate(world).rcs == 0.0  # executable but IK missed a target: not compatible
    fake_decode(monkeypatch, world["stats"], executable={"panda/m1"})
    no_task = {**world, "meta": {**world["meta"], "panda/m1": {"instruction": "push the red cube"}}}
    assert _evaluate(no_task).rcs == 0.0  # an item without a task label is never compatible


def test_query_subsampling_is_seeded_and_an_empty_memory_is_an_error(world, monkeypatch):
    fake_decode(monkeypatch, world["stats"], executable={"panda/m1"})
    a, b = _evaluate(world, max_queries=2), _evaluate(world, max_queries=2)
    assert len(a.decoded["so101"]) == 2
    assert [s.tolist() for s in a.q_starts["so101"]] == [s.tolist() for s in b.q_starts["so101"]]
    # A memory fraction that keeps nothing falls back to the whole bank rather than an empty one.
    assert _evaluate(world, memory_fraction=0.0).ape_target == pytest.approx(0.0, abs=1e-12)
    bare = episode("panda", "bare", ee=False)
    with pytest.raises(ValueError, match="the memory bank is empty"):
        evaluate([bare], [world["target"]], [], world["meta"], world["stats"], RetrievalConfig(), WCFG, 0)
    nothing = evaluate([world["m1"]], [], [], world["meta"], world["stats"], RetrievalConfig(), WCFG, 0)
    assert np.isnan(nothing.ape_target) and np.isnan(nothing.ape_source) and np.isnan(nothing.rcs)


# ---------------------------------------------------------------------------------------------
# the same baseline in closed loop


@pytest.mark.parametrize("gate", [True, False])
def test_closed_loop_controller_retargets_what_evaluate_would_for_the_window(world, gate):
    from models.baselines.retarget_controller import RetargetController

    cfg = RetrievalConfig(top_k=3, memory_stride=4, gate=gate)
    ctl = RetargetController.of([world["m1"], world["m2"]], world["meta"], "so101", cfg, WCFG)
    vocab = Vocabulary([m["instruction"] for m in world["meta"].values()])
    memory = make_items([world["m1"], world["m2"]], world["meta"], vocab, 4)
    t = world["target"]
    for s in (0, 3):
        q = make_items([t], world["meta"], vocab, 1)[s]
        order = np.argsort(-scores(q, memory, cfg))[: 3 if gate else 1]
        want = None
        for i in order:  # evaluate's gate, with the real Drake decode
            d = decode(q, memory[int(i)], WCFG)
            want = d.actions if want is None else want
            if not gate or d.raw_executable:
                want = d.actions
                break
        got = ctl.chunk(t.features[OBS_STATE][s], t.features[EE_POSE][s, :3], world["meta"][t.uid]["instruction"])
        np.testing.assert_allclose(got, want, atol=1e-9)
    obs = {"observation.state": t.features[OBS_STATE][0], "observation.ee_pose": t.features[EE_POSE][0],
           "task": "push the red cube"}  # fmt: skip
    ctl.reset()
    rows = [ctl.select_action(obs) for _ in range(WCFG.chunk_size)]
    np.testing.assert_allclose(
        np.stack(rows), ctl.chunk(obs["observation.state"], obs["observation.ee_pose"][:3], obs["task"])
    )
