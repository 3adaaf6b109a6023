"""The curated episode mask: scores from answers, statuses, reasons, counts and provenance."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict

import pytest

from assets.curation.backend import JudgeRequest
from assets.curation.engine import EngineConfig, EpisodeAnswers
from assets.curation.mask import MASK_VERSION, build_mask, kept_uids, prompt_hash, provenance_missing, scored
from assets.curation.queries import Condition, Query, builtin_query

Q = Query("two", (Condition("a", "Is it a?", weight=3.0), Condition("b", "How b is it?", "score", weight=1.0)))
CFG = EngineConfig(frames=4, layout="tile")


def _answers() -> list[EpisodeAnswers]:
    return [
        EpisodeAnswers("panda/ep0", [0, 3, 6, 9], "h0", {"a": 1.0, "b": 0.0}),  # 0.75
        EpisodeAnswers("panda/ep1", [0, 3, 6, 9], "h1", {"a": 0.0, "b": 1.0}),  # 0.25
        EpisodeAnswers("panda/ep2", [0, 3, 6, 9], "h2", {"a": 0.5, "b": 0.5}),  # 0.5 (== tau)
        EpisodeAnswers("ur5/ep0", rejected="robot ur5 not in ['panda']"),
        EpisodeAnswers("panda/ep3", [0, 1, 2, 3], "h3", {"a": 1.0}, errors={"b": "timeout: no reply", "_engine": "x"}),
        EpisodeAnswers("panda/ep4", [0, 1, 2, 3], "h4", {}),  # nothing answered, no error either
    ]


def _mask(mode: str = "filter", tau: float = 0.5, k: int = 2, answers=None) -> dict:
    return build_mask(
        _answers() if answers is None else answers,
        Q,
        mode,
        tau,
        k,
        CFG,
        backend="embedded",
        model="xembody-judge-v1",
        prompt_hash="p" * 16,
        inputs_version="iv1",
    )


# -- scored ---------------------------------------------------------------------------------------


def test_scored_values_and_reasons():
    s = {x.uid: x for x in scored(_answers(), Q)}
    assert s["panda/ep0"].score == pytest.approx(0.75) and s["panda/ep0"].reason is None
    assert s["panda/ep1"].score == pytest.approx(0.25)
    assert s["panda/ep2"].score == pytest.approx(0.5)
    assert s["panda/ep0"].values == {"a": 1.0, "b": 0.0}

    rej = s["ur5/ep0"]
    assert rej.score is None and rej.values == {}
    assert rej.reason == "predicate: robot ur5 not in ['panda']"

    miss = s["panda/ep3"]
    assert miss.score is None
    assert miss.values == {"a": 1.0}  # the partial answers are kept
    assert miss.reason == "no answer for b (_engine: x; b: timeout: no reply)"

    none = s["panda/ep4"]
    assert none.score is None and none.reason == "no answer for a, b (no answer)"


def test_scored_keeps_input_order_and_copies_values():
    answers = _answers()
    out = scored(answers, Q)
    assert [x.uid for x in out] == [a.uid for a in answers]
    out[0].values["a"] = -1.0
    assert answers[0].values["a"] == 1.0


def test_scored_rejected_wins_over_values():
    a = EpisodeAnswers("x", values={"a": 1.0, "b": 1.0}, rejected="flags ['bad']")
    (s,) = scored([a], Q)
    assert s.score is None and s.reason == "predicate: flags ['bad']"


# -- build_mask -----------------------------------------------------------------------------------


def test_build_mask_filter_statuses_reasons_counts():
    m = _mask("filter", tau=0.5)
    e = m["episodes"]
    assert list(e) == ["panda/ep0", "panda/ep1", "panda/ep2", "ur5/ep0", "panda/ep3", "panda/ep4"]
    assert {u: x["status"] for u, x in e.items()} == {
        "panda/ep0": "kept",
        "panda/ep1": "filtered",
        "panda/ep2": "kept",  # score == tau is kept
        "ur5/ep0": "filtered",
        "panda/ep3": "filtered",
        "panda/ep4": "filtered",
    }
    assert e["panda/ep0"]["reason"] is None and e["panda/ep0"]["rank"] == 0
    assert e["panda/ep2"]["rank"] == 1
    assert e["panda/ep1"]["reason"] == "score 0.250 < tau 0.5" and e["panda/ep1"]["rank"] is None
    assert e["ur5/ep0"]["reason"] == "predicate: robot ur5 not in ['panda']"
    assert e["panda/ep3"]["reason"].startswith("no answer for b")
    assert e["panda/ep4"]["reason"] == "no answer for a, b (no answer)"
    assert e["panda/ep0"]["score"] == 0.75 and e["ur5/ep0"]["score"] is None
    assert e["panda/ep0"]["values"] == {"a": 1.0, "b": 0.0}
    assert e["panda/ep0"]["ticks"] == [0, 3, 6, 9]
    assert e["ur5/ep0"]["ticks"] == []
    assert e["panda/ep3"]["errors"] == {"b": "timeout: no reply", "_engine": "x"}
    assert m["counts"] == {"kept": 2, "filtered": 4, "errors": 1}
    assert kept_uids(m) == {"panda/ep0", "panda/ep2"}


def test_build_mask_filter_just_below_tau():
    m = _mask("filter", tau=0.5 + 1e-9)
    assert m["episodes"]["panda/ep2"]["status"] == "filtered"
    assert m["episodes"]["panda/ep2"]["reason"].startswith("score 0.500 < tau 0.5")
    assert m["counts"]["kept"] == 1


def test_build_mask_topk_ranks():
    m = _mask("topk", k=2)
    e = m["episodes"]
    assert kept_uids(m) == {"panda/ep0", "panda/ep2"}
    assert (e["panda/ep0"]["rank"], e["panda/ep2"]["rank"]) == (0, 1)
    assert e["panda/ep1"]["reason"] == "rank 3 > k 2"
    assert m["counts"] == {"kept": 2, "filtered": 4, "errors": 1}


def test_build_mask_sort_keeps_all_scored_best_first():
    m = _mask("sort")
    e = m["episodes"]
    assert kept_uids(m) == {"panda/ep0", "panda/ep1", "panda/ep2"}
    assert [e[u]["rank"] for u in ("panda/ep0", "panda/ep2", "panda/ep1")] == [0, 1, 2]
    assert m["counts"]["kept"] == 3 and m["counts"]["filtered"] == 3


def test_build_mask_provenance_fields():
    m = _mask()
    assert m["version"] == MASK_VERSION
    assert m["inputs_version"] == "iv1"
    assert m["query"] == asdict(Q)
    assert m["query_fingerprint"] == Q.fingerprint()
    assert m["prompt_hash"] == "p" * 16
    assert (m["mode"], m["tau"], m["k"]) == ("filter", 0.5, 2)
    assert m["engine"] == asdict(CFG)
    assert (m["backend"], m["model"]) == ("embedded", "xembody-judge-v1")
    assert len(m["mask_sha"]) == 16
    assert m["created"].endswith("+00:00")
    json.dumps(m)  # the document is JSON-able


def test_mask_sha_depends_on_body_not_time():
    a, b = _mask(), _mask()
    assert a["mask_sha"] == b["mask_sha"]
    assert _mask(tau=0.4)["mask_sha"] != a["mask_sha"]
    assert _mask(mode="sort")["mask_sha"] != a["mask_sha"]


def test_mask_sha_is_the_hash_of_the_sorted_body():
    m = _mask()
    body = {k: v for k, v in m.items() if k not in ("mask_sha", "created")}
    assert m["mask_sha"] == hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()[:16]
    assert json.dumps(body, sort_keys=True) != json.dumps(body)  # sorting is what pins it


def test_values_and_score_rounded_to_six_places():
    a = [EpisodeAnswers("x", [0], "h", {"a": 1 / 3, "b": 2 / 3})]
    m = _mask(answers=a, tau=0.0)
    x = m["episodes"]["x"]
    assert x["values"] == {"a": 0.333333, "b": 0.666667}
    assert x["score"] == round((3 / 3 + 2 / 3) / 4, 6)


# -- provenance_missing / kept_uids ---------------------------------------------------------------


def test_provenance_complete_mask():
    assert provenance_missing(_mask()) == []


@pytest.mark.parametrize("field", ["query", "query_fingerprint", "prompt_hash", "backend", "model", "engine", "mode"])
@pytest.mark.parametrize("blank", [None, "", {}])
def test_provenance_names_missing_field(field, blank):
    m = _mask()
    m[field] = blank
    assert provenance_missing(m) == [field]


def test_provenance_missing_created_and_absent_key():
    m = _mask()
    del m["created"]
    del m["backend"]
    assert provenance_missing(m) == ["backend", "created"]


def test_provenance_kept_episode_without_ticks():
    m = _mask()
    m["episodes"]["panda/ep0"]["ticks"] = []
    assert provenance_missing(m) == ["episodes.panda/ep0.ticks"]
    # a predicate-rejected episode has no ticks but a reason: not missing provenance
    assert m["episodes"]["ur5/ep0"]["ticks"] == []


def test_kept_uids_empty():
    assert kept_uids({"episodes": {}}) == set()
    assert kept_uids(_mask(tau=0.99)) == set()


# -- prompt_hash ----------------------------------------------------------------------------------


def test_prompt_hash_is_the_hash_of_each_conditions_prompt_with_the_layout_sentence():
    for layout, ctx, shown in (
        ("tile", {"n_frames": 4, "grid": [2, 2]}, "The image is a grid of 4 frames of one robot episode in time order"),
        ("stream", {}, "The 0 images are frames of one robot episode in time order."),
    ):
        prompts = [JudgeRequest(c.question, c.kind, "<instruction>", layout, [], ctx).prompt() for c in Q.conditions]
        assert all(p.startswith(shown) and 'instructed: "<instruction>"' in p for p in prompts)
        assert layout == "stream" or all("2 per row, 2 rows" in p for p in prompts)
        want = hashlib.sha256("\n---\n".join(prompts).encode()).hexdigest()[:16]
        assert prompt_hash(Q, EngineConfig(frames=4, layout=layout)) == want
    assert prompt_hash(Q, EngineConfig(frames=4, layout="tile")) != prompt_hash(Q, EngineConfig(frames=4, layout="stream"))  # fmt: skip


def test_prompt_hash_stable_and_sensitive():
    h = prompt_hash(Q, CFG)
    assert h == prompt_hash(Q, CFG) and len(h) == 16
    q3 = Query("two", (Condition("a", "Is it A?", weight=3.0), Condition("b", "How b is it?", "score", weight=1.0)))
    assert prompt_hash(q3, CFG) != h
    q4 = Query("two", (Condition("a", "Is it a?", "score", weight=3.0), Condition("b", "How b is it?", "score")))
    assert prompt_hash(q4, CFG) != h  # the answer instruction depends on the kind
    assert prompt_hash(builtin_query("quality"), CFG) != h
    # a weight does not change what the model reads
    q2 = Query("two", (Condition("a", "Is it a?", weight=1.0), Condition("b", "How b is it?", "score", weight=1.0)))
    assert prompt_hash(q2, CFG) == h
