"""Conditions, queries, metadata predicates and the operators over scored episodes."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict

import pytest

from assets.curation.queries import (
    LIBRARY,
    MODES,
    QUALITY_WEIGHTS,
    Condition,
    Predicate,
    Query,
    Scored,
    apply_operator,
    builtin_query,
    question_query,
)

# -- Condition / Query validation -----------------------------------------------------------------


def test_condition_defaults():
    c = Condition("x", "Is it x?")
    assert (c.kind, c.weight, c.overlay, c.deterministic) == ("yesno", 1.0, False, None)


def test_condition_unknown_kind_raises():
    with pytest.raises(ValueError, match="kind must be yesno or score"):
        Condition("x", "q", kind="rating")


def test_condition_weight_boundary():
    assert Condition("x", "q", weight=0.0).weight == 0.0  # zero is allowed
    with pytest.raises(ValueError, match="weight must be >= 0"):
        Condition("x", "q", weight=-1e-9)


def test_query_needs_a_condition_and_positive_weight_sum():
    with pytest.raises(ValueError, match="no condition"):
        Query("empty", ())
    with pytest.raises(ValueError, match="sum to 0"):
        Query("zero", (Condition("a", "q", weight=0.0), Condition("b", "q", weight=0.0)))
    Query("one_zero", (Condition("a", "q", weight=0.0), Condition("b", "q", weight=1e-6)))


# -- Query.score ----------------------------------------------------------------------------------


def test_score_weighted_mean():
    q = Query("w", (Condition("a", "qa", weight=3.0), Condition("b", "qb", weight=1.0)))
    assert q.score({"a": 1.0, "b": 0.0}) == pytest.approx(0.75)
    assert q.score({"a": 0.2, "b": 0.6}) == pytest.approx((3 * 0.2 + 0.6) / 4)


def test_score_zero_weight_condition_has_no_effect_but_is_required():
    q = Query("w", (Condition("a", "qa", weight=0.0), Condition("b", "qb", weight=2.0)))
    assert q.score({"a": 1.0, "b": 0.25}) == pytest.approx(0.25)
    assert q.score({"a": 0.0, "b": 0.25}) == pytest.approx(0.25)
    with pytest.raises(KeyError):
        q.score({"b": 0.25})


def test_score_ignores_extra_values():
    q = Query("w", (Condition("a", "qa"),))
    assert q.score({"a": 0.4, "other": 1.0}) == pytest.approx(0.4)


def test_quality_weights_sum_to_one_and_hand_computed_score():
    assert QUALITY_WEIGHTS == {
        "visual_clarity": 0.30,
        "occlusion": 0.20,
        "target_visibility": 0.20,
        "task_relevance": 0.15,
        "scene_complexity": 0.15,
    }
    assert math.isclose(sum(QUALITY_WEIGHTS.values()), 1.0)
    q = builtin_query("quality")
    values = {
        "visual_clarity": 1.0,
        "occlusion": 0.5,
        "target_visibility": 0.0,
        "task_relevance": 0.2,
        "scene_complexity": 0.6,
    }
    # .30*1 + .20*.5 + .20*0 + .15*.2 + .15*.6 = .30 + .10 + 0 + .03 + .09
    assert q.score(values) == pytest.approx(0.52)
    assert q.score(dict.fromkeys(values, 1.0)) == pytest.approx(1.0)


# -- builtin_query / question_query ---------------------------------------------------------------


def test_builtin_quality():
    q = builtin_query("quality")
    assert q.name == "quality"
    assert [c.name for c in q.conditions] == list(QUALITY_WEIGHTS)
    for c in q.conditions:
        assert c.weight == QUALITY_WEIGHTS[c.name]
        assert c.kind == "score"
        assert c.question == LIBRARY[c.name].question
    assert q.predicate == Predicate()


def test_builtin_clean():
    q = builtin_query("clean")
    assert [c.name for c in q.conditions] == ["task_success", "calibration_correct"]
    cal = q.conditions[1]
    assert cal.overlay is True and cal.deterministic == "calibration_residual"
    assert q.score({"task_success": 1.0, "calibration_correct": 0.0}) == pytest.approx(0.5)


@pytest.mark.parametrize("name", list(LIBRARY))
def test_builtin_library_names(name):
    q = builtin_query(name)
    assert q.name == name
    assert q.conditions == (LIBRARY[name],)


def test_builtin_carries_predicate():
    p = Predicate(robots=("panda",))
    assert builtin_query("quality", p).predicate is p
    assert builtin_query("task_success", p).predicate is p
    assert builtin_query("clean", p).predicate is p and builtin_query("clean", p).name == "clean"
    assert builtin_query("clean").predicate == Predicate()  # no predicate: no constraint


def test_builtin_unknown_raises_listing_names():
    with pytest.raises(ValueError, match="unknown query 'nope'") as e:
        builtin_query("nope")
    msg = str(e.value)
    for name in ["quality", "clean", *LIBRARY]:
        assert name in msg


@pytest.mark.parametrize("name", list(LIBRARY))
def test_question_query_recognises_library_name_and_text(name):
    c = LIBRARY[name]
    for text in (c.name, c.question, f"  {c.question.upper()}  "):
        q = question_query(text)
        assert q.name == name
        assert q.conditions == (c,)


def test_question_query_free_text_stable_slug():
    a = question_query("Is the gripper open at the end?")
    b = question_query("Is the gripper open at the end?")
    other = question_query("Is the gripper closed at the end?")
    assert a.name == b.name
    assert a.name.startswith("question_") and len(a.name) == len("question_") + 8
    assert other.name != a.name
    (c,) = a.conditions
    assert c.name == a.name
    assert c.question == "Is the gripper open at the end?"
    assert c.kind == "yesno"
    assert question_query("How tidy is it?", kind="score").conditions[0].kind == "score"
    assert a.fingerprint() == b.fingerprint()


def test_question_query_carries_the_predicate_or_none():
    p = Predicate(min_ticks=5)
    for text in ("task_success", "Is the gripper open at the end?"):  # a library question and free text
        assert question_query(text, predicate=p).predicate is p
        assert question_query(text).predicate == Predicate()


# -- Predicate ------------------------------------------------------------------------------------


def test_empty_predicate_accepts_everything():
    assert Predicate().reject_reason("any", "", 0, ["x"]) is None


def test_predicate_robots():
    p = Predicate(robots=("panda", "ur5"))
    assert p.reject_reason("panda", "", 10, []) is None
    assert p.reject_reason("so101", "", 10, []) == "robot so101 not in ['panda', 'ur5']"


def test_predicate_instruction_contains_any_word_case_insensitive():
    p = Predicate(instruction_contains=("Push", "pull"))
    assert p.reject_reason("r", "push the red cube", 10, []) is None
    assert p.reject_reason("r", "PULL the cube closer", 10, []) is None
    assert p.reject_reason("r", "put the cube on the plate", 10, []) == "instruction has none of ['Push', 'pull']"


def test_predicate_min_ticks_boundary():
    p = Predicate(min_ticks=10)
    assert p.reject_reason("r", "", 10, []) is None  # equal: accepted
    assert p.reject_reason("r", "", 9, []) == "9 ticks < min_ticks 10"


def test_predicate_max_ticks_boundary():
    assert Predicate(max_ticks=0).reject_reason("r", "", 10**9, []) is None  # 0: no upper bound
    p = Predicate(max_ticks=50)
    assert p.reject_reason("r", "", 50, []) is None  # equal: accepted
    assert p.reject_reason("r", "", 51, []) == "51 ticks > max_ticks 50"


def test_predicate_exclude_flags_sorted():
    p = Predicate(exclude_flags=("dropped_frames", "clock_skew"))
    assert p.reject_reason("r", "", 1, ["ok"]) is None
    assert (
        p.reject_reason("r", "", 1, ["dropped_frames", "clock_skew", "ok"]) == "flags ['clock_skew', 'dropped_frames']"
    )


def test_predicate_first_failing_check_is_reported():
    p = Predicate(robots=("panda",), min_ticks=10, exclude_flags=("bad",))
    assert p.reject_reason("ur5", "", 1, ["bad"]).startswith("robot ")
    assert p.reject_reason("panda", "", 1, ["bad"]).startswith("1 ticks")


# -- apply_operator -------------------------------------------------------------------------------


def S(uid: str, score: float | None, reason: str | None = None) -> Scored:
    return Scored(uid, score, {}, reason)


def test_modes():
    assert set(MODES) == {"filter", "score", "sort", "topk"}


def test_filter_keeps_score_equal_to_tau():
    kept, filtered = apply_operator("filter", [S("a", 0.5), S("b", 0.499), S("c", 0.9)], tau=0.5)
    assert kept == ["a", "c"]  # input order
    assert filtered == {"b": "score 0.499 < tau 0.5"}


def test_default_tau_is_one_half_and_default_k_ten():
    kept, filtered = apply_operator("filter", [S("a", 0.5), S("b", 0.4999)])
    assert kept == ["a"] and filtered == {"b": "score 0.500 < tau 0.5"}
    eps = [S(f"e{i:02d}", i / 100) for i in range(11)]
    kept, filtered = apply_operator("topk", eps)
    assert kept == [f"e{i:02d}" for i in range(10, 0, -1)] and filtered == {"e00": "rank 11 > k 10"}


def test_a_nan_score_is_named_as_such_whatever_its_reason():
    nan = float("nan")
    kept, filtered = apply_operator("sort", [S("a", nan), S("b", nan, "engine error"), S("c", None), S("d", 0.1)])
    assert kept == ["d"]
    assert filtered == {"a": "score is NaN", "b": "score is NaN", "c": "no score"}


def test_filter_tau_bounds():
    eps = [S("a", 0.0), S("b", 1.0)]
    assert apply_operator("filter", eps, tau=0.0) == (["a", "b"], {})
    kept, filtered = apply_operator("filter", eps, tau=1.0)
    assert kept == ["b"]
    assert filtered == {"a": "score 0.000 < tau 1.0"}


def test_filter_unscored_never_kept_and_reason_reported():
    eps = [S("a", None, "predicate: robot x not in ['y']"), S("b", None), S("c", 0.7)]
    kept, filtered = apply_operator("filter", eps, tau=0.0)
    assert kept == ["c"]
    assert filtered == {"a": "predicate: robot x not in ['y']", "b": "no score"}


def test_topk_k_boundary_and_reasons():
    eps = [S("a", 0.1), S("b", 0.9), S("c", 0.5), S("d", 0.7)]
    kept, filtered = apply_operator("topk", eps, k=2)
    assert kept == ["b", "d"]
    assert filtered == {"c": "rank 3 > k 2", "a": "rank 4 > k 2"}
    assert apply_operator("topk", eps, k=4) == (["b", "d", "c", "a"], {})
    assert apply_operator("topk", eps, k=5) == (["b", "d", "c", "a"], {})
    kept, filtered = apply_operator("topk", eps, k=3)
    assert kept == ["b", "d", "c"] and filtered == {"a": "rank 4 > k 3"}


def test_topk_ties_broken_by_uid():
    eps = [S("z", 0.8), S("m", 0.8), S("a", 0.8), S("q", 0.1)]
    kept, filtered = apply_operator("topk", eps, k=2)
    assert kept == ["a", "m"]
    assert filtered == {"z": "rank 3 > k 2", "q": "rank 4 > k 2"}


def test_topk_k_below_one_raises():
    with pytest.raises(ValueError, match="k >= 1"):
        apply_operator("topk", [S("a", 1.0)], k=0)
    assert apply_operator("topk", [S("a", 1.0)], k=1) == (["a"], {})


def test_topk_unscored_never_kept():
    eps = [S("a", None, "load_error: boom"), S("b", 0.2)]
    kept, filtered = apply_operator("topk", eps, k=10)
    assert kept == ["b"]
    assert filtered == {"a": "load_error: boom"}


def test_sort_best_first_ties_by_uid_all_scored_kept():
    eps = [S("b", 0.5), S("c", 0.9), S("a", 0.5), S("x", None, "why")]
    kept, filtered = apply_operator("sort", eps)
    assert kept == ["c", "a", "b"]
    assert filtered == {"x": "why"}


def test_score_mode_keeps_every_scored_in_input_order():
    eps = [S("b", 0.1), S("a", 0.9), S("x", None)]
    kept, filtered = apply_operator("score", eps, tau=0.99, k=1)
    assert kept == ["b", "a"]
    assert filtered == {"x": "no score"}


def test_unknown_mode_raises():
    with pytest.raises(ValueError, match="unknown mode 'map'"):
        apply_operator("map", [S("a", 1.0)])


def test_empty_input():
    for mode in MODES:
        assert apply_operator(mode, []) == ([], {})


# -- fingerprint ----------------------------------------------------------------------------------


def test_fingerprint_hashes_the_query_as_sorted_json():
    q = builtin_query("clean", Predicate(robots=("panda",)))
    blob = json.dumps(asdict(q), sort_keys=True)
    assert q.fingerprint() == hashlib.sha256(blob.encode()).hexdigest()[:16]
    assert blob != json.dumps(asdict(q))  # the field order is not the sorted one: sorting is what pins it


def test_fingerprint_stable_and_sensitive():
    base = builtin_query("quality")
    assert base.fingerprint() == builtin_query("quality").fingerprint()
    assert len(base.fingerprint()) == 16
    conds = list(base.conditions)
    c0 = conds[0]
    conds[0] = Condition(c0.name, c0.question, c0.kind, c0.weight + 0.01)
    changed = Query(base.name, tuple(conds), base.predicate)
    assert changed.fingerprint() != base.fingerprint()
    assert builtin_query("quality", Predicate(min_ticks=1)).fingerprint() != base.fingerprint()
    q1 = Query("q", (Condition("a", "Is it a?"),))
    q2 = Query("q", (Condition("a", "Is it A?"),))
    assert q1.fingerprint() != q2.fingerprint()
