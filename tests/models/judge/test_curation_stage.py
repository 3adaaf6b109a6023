"""The curation stage without Dagster: which backend a setting builds, which query a text names, and
the scores document (``semantic_scores.json``) read back into the mask exactly as the run's answers
would give it, built here in ``tmp_path``."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest

from assets.curation.engine import EngineConfig, EpisodeAnswers, RunStats
from assets.curation.mask import build_mask, prompt_hash
from assets.curation.openai_backend import OpenAIBackend
from assets.curation.queries import LIBRARY, QUALITY_WEIGHTS, Predicate
from models.judge.curation_stage import (
    SCORES_FILE,
    answers_doc,
    make_backend,
    mask_from_scores,
    read_scores,
    resolve_query,
)
from models.judge.model import EmbeddedJudge

# ---------------------------------------------------------------------------------------------
# make_backend


def test_embedded_backend_is_the_judge_saved_in_the_folder(tmp_path):
    EmbeddedJudge(trained_on=["ur5/b", "ur5/a"]).save(tmp_path)
    b = make_backend("embedded", tmp_path)
    assert isinstance(b, EmbeddedJudge) and (b.name, b.model) == ("embedded", EmbeddedJudge.model)
    assert b.trained_on == ["ur5/b", "ur5/a"] and b.success is None
    with pytest.raises(ValueError, match="the embedded backend needs a trained judge folder"):
        make_backend("embedded", None)
    with pytest.raises(FileNotFoundError, match=r"empty/judge\.json: no judge checkpoint"):
        make_backend("embedded", tmp_path / "empty")


def test_openai_backend_takes_every_setting_and_needs_a_model(tmp_path):
    with pytest.raises(ValueError, match=r"the openai backend needs a model name \(--model / curation.model\)"):
        make_backend("openai", None, base_url="http://127.0.0.1:9/v1")
    b = make_backend(
        "openai",
        tmp_path,  # ignored by this kind
        base_url="http://127.0.0.1:9/v1/",
        model="qwen-vl",
        api_key_env="MY_KEY",
        timeout_s=2.5,
        max_retries=0,
        concurrency=7,
    )
    with b:
        assert isinstance(b, OpenAIBackend) and (b.name, b.model, b.base_url) == (
            "openai",
            "qwen-vl",
            "http://127.0.0.1:9/v1",
        )
        c = b.config
        assert (c.api_key_env, c.timeout_s, c.max_retries, c.max_concurrency) == ("MY_KEY", 2.5, 0, 7)
    defaults = make_backend("openai", None, model="m").config
    assert (defaults.api_key_env, defaults.timeout_s, defaults.max_retries, defaults.max_concurrency) == (
        "OPENAI_API_KEY",
        30.0,
        3,
        4,
    )
    with pytest.raises(ValueError, match="max_concurrency must be >= 1"):
        make_backend("openai", None, model="m", concurrency=0)


def test_unknown_backend_is_named():
    with pytest.raises(ValueError, match="unknown backend 'vllm'; one of embedded, openai"):
        make_backend("vllm", None)
    with pytest.raises(ValueError, match="unknown backend 'Embedded'"):
        make_backend("Embedded", None)  # names are exact


# ---------------------------------------------------------------------------------------------
# resolve_query


def test_builtin_names_resolve_to_the_builtin_queries():
    q = resolve_query("quality")
    assert q.name == "quality" and {c.name: c.weight for c in q.conditions} == QUALITY_WEIGHTS
    assert [c.name for c in resolve_query("clean").conditions] == ["task_success", "calibration_correct"]
    assert resolve_query("occlusion").conditions == (LIBRARY["occlusion"],)


def test_question_text_resolves_to_the_library_condition_or_a_new_one():
    q = resolve_query(LIBRARY["visual_clarity"].question.upper())  # a library question, by its text
    assert q.name == "visual_clarity" and q.conditions == (LIBRARY["visual_clarity"],)
    assert resolve_query(" Task_Success ").name == "task_success"  # not a builtin name as typed; found by name
    free = resolve_query("Is the drawer closed at the end?")
    (c,) = free.conditions
    assert free.name == c.name and c.name.startswith("question_") and len(c.name) == len("question_") + 8
    assert (c.question, c.kind, c.weight) == ("Is the drawer closed at the end?", "yesno", 1.0)
    assert resolve_query("Is the drawer closed at the end?") == free  # the same text, the same query
    assert resolve_query("Is the drawer open at the end?").name != free.name


def test_the_predicate_goes_with_either_kind_of_query():
    p = Predicate(robots=("ur5",), min_ticks=10)
    assert resolve_query("quality", p).predicate == p
    assert resolve_query("Is the drawer closed?", p).predicate == p
    assert resolve_query("quality").predicate == Predicate()


# ---------------------------------------------------------------------------------------------
# the scores document and the mask read back from it


class _Backend:
    name, model = "fake", "fake-v1"


ANSWERS = [
    EpisodeAnswers("ur5/a", [0, 5, 9], "h-a", {"task_success": 0.5}, {"task_success": "p = 0.50"}),
    EpisodeAnswers("ur5/b", [0, 5, 9], "h-b", {"task_success": 0.4999}),
    EpisodeAnswers("ur5/c", [0, 5, 9], "h-c", errors={"task_success": "http_5xx: boom"}),
    EpisodeAnswers("xarm7/d", rejected="robot xarm7 not in ['ur5']"),
    EpisodeAnswers("ur5/f", [0, 4, 8], "h-f", {"task_success": 0.9}, residual=0.02),
    EpisodeAnswers("ur5/e", [0, 4, 8], "h-e", {"task_success": 0.9}),
    EpisodeAnswers("ur5/g", [0, 4, 8], "h-g", {"task_success": float("nan")}),
]


def _write_scores(folder, query, cfg, answers=ANSWERS):
    stats = RunStats(episodes=len(answers), backend_calls=5, cache_hits=1, errors=1, wall_s=1.23456)
    stats.seconds.update(load=0.11111, decode=0.5, infer=2.0004)
    doc = answers_doc(answers, query, _Backend(), cfg, stats)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / SCORES_FILE).write_text(json.dumps(doc, indent=1, sort_keys=True))  # as run_scores writes it
    return doc


def test_answers_doc_records_what_produced_the_answers(tmp_path):
    query, cfg = resolve_query("task_success"), EngineConfig(frames=3, layout="stream")
    doc = _write_scores(tmp_path, query, cfg)
    assert (doc["backend"], doc["model"]) == ("fake", "fake-v1")
    assert doc["prompt_hash"] == prompt_hash(query, cfg) and doc["engine"] == asdict(cfg)
    assert doc["query"] == asdict(query) and len(doc["answers"]) == len(ANSWERS)
    assert doc["answers"][0] == asdict(ANSWERS[0])
    assert doc["stats"] == {
        "episodes": 7,
        "backend_calls": 5,
        "cache_hits": 1,
        "errors": 1,
        "wall_s": 1.235,
        "stage_s": {"load": 0.111, "decode": 0.5, "infer": 2.0},
    }
    back = read_scores(tmp_path)
    assert back["answers"][6]["values"]["task_success"] != back["answers"][6]["values"]["task_success"]  # NaN kept


def test_read_scores_names_the_missing_file_and_the_asset(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"semantic_scores\.json: missing; materialize 'semantic_scores' first"):
        read_scores(tmp_path)
    with pytest.raises(FileNotFoundError, match="materialize 'semantic_scores' first"):
        mask_from_scores(tmp_path, "filter", 0.5, 10, "v1")


def _strip(mask: dict) -> str:
    """The mask without its time, as canonical JSON (a NaN score compares equal to itself there)."""
    return json.dumps({k: v for k, v in mask.items() if k != "created"}, sort_keys=True)


@pytest.mark.parametrize("mode", ["filter", "topk", "sort", "score"])
def test_the_mask_from_the_file_is_the_mask_of_the_answers(tmp_path, mode):
    pred = Predicate(robots=("ur5",), instruction_contains=("cube", "block"), exclude_flags=("nan_state",))
    query, cfg = resolve_query("task_success", pred), EngineConfig(frames=3, residual_threshold=0.07)
    _write_scores(tmp_path, query, cfg)
    from_file = mask_from_scores(tmp_path, mode, 0.5, 2, "inputs-v1")
    direct = build_mask(ANSWERS, query, mode, 0.5, 2, cfg, "fake", "fake-v1", prompt_hash(query, cfg), "inputs-v1")
    assert _strip(from_file) == _strip(direct) and from_file["mask_sha"] == direct["mask_sha"]
    assert from_file["query"] == asdict(query) and from_file["query_fingerprint"] == query.fingerprint()
    assert from_file["engine"]["residual_threshold"] == 0.07 and from_file["inputs_version"] == "inputs-v1"


def test_filter_and_topk_numbers_from_the_file(tmp_path):
    _write_scores(tmp_path, resolve_query("task_success"), EngineConfig())
    m = mask_from_scores(tmp_path, "filter", 0.5, 10, "v1")
    e = m["episodes"]
    status = {uid: x["status"] for uid, x in e.items()}
    assert status == {
        "ur5/a": "kept",  # 0.5 >= tau 0.5: the threshold is inclusive
        "ur5/b": "filtered",
        "ur5/c": "filtered",
        "xarm7/d": "filtered",
        "ur5/f": "kept",
        "ur5/e": "kept",
        "ur5/g": "filtered",
    }
    assert [e[u]["rank"] for u in ("ur5/a", "ur5/f", "ur5/e")] == [0, 1, 2]  # filter keeps the input order
    assert e["ur5/b"]["reason"] == "score 0.500 < tau 0.5" and e["ur5/b"]["score"] == 0.4999
    assert e["ur5/c"]["reason"] == "no answer for task_success (task_success: http_5xx: boom)"
    assert e["xarm7/d"]["reason"] == "predicate: robot xarm7 not in ['ur5']"
    assert e["ur5/g"]["reason"] == "score is NaN"
    assert e["ur5/f"]["residual"] == 0.02 and e["ur5/f"]["ticks"] == [0, 4, 8]
    assert m["counts"] == {"kept": 3, "filtered": 4, "errors": 1}
    top = mask_from_scores(tmp_path, "topk", 0.5, 2, "v1")["episodes"]
    # Two 0.9s tie: broken by uid (e before f); 0.5 is third of k = 2.
    assert (top["ur5/e"]["rank"], top["ur5/f"]["rank"]) == (0, 1)
    assert top["ur5/a"]["status"] == "filtered" and top["ur5/a"]["reason"] == "rank 3 > k 2"
    with pytest.raises(ValueError, match="topk needs k >= 1, got 0"):
        mask_from_scores(tmp_path, "topk", 0.5, 0, "v1")
    with pytest.raises(ValueError, match="unknown mode 'keep'"):
        mask_from_scores(tmp_path, "keep", 0.5, 2, "v1")


def test_a_weighted_query_scores_from_the_file_and_the_sha_ignores_the_time(tmp_path):
    q = resolve_query("quality")
    values = {name: 1.0 for name in QUALITY_WEIGHTS}
    answers = [
        EpisodeAnswers("ur5/a", [0], "h", {**values, "visual_clarity": 0.0}),  # 1 - 0.30
        EpisodeAnswers("ur5/b", [0], "h", {**values, "scene_complexity": 0.5}),  # 1 - 0.15 / 2
        EpisodeAnswers("ur5/c", [0], "h", {k: v for k, v in values.items() if k != "occlusion"}),
    ]
    _write_scores(tmp_path, q, EngineConfig(), answers)
    m = mask_from_scores(tmp_path, "filter", 0.7, 10, "v1")
    e = m["episodes"]
    assert (e["ur5/a"]["score"], e["ur5/b"]["score"]) == (0.7, 0.925)
    assert e["ur5/a"]["status"] == "kept" and e["ur5/b"]["status"] == "kept"
    assert e["ur5/c"]["reason"] == "no answer for occlusion (no answer)"
    again = mask_from_scores(tmp_path, "filter", 0.7, 10, "v1")
    assert again["mask_sha"] == m["mask_sha"] and len(m["mask_sha"]) == 16
    assert mask_from_scores(tmp_path, "filter", 0.71, 10, "v1")["mask_sha"] != m["mask_sha"]
    assert mask_from_scores(tmp_path, "filter", 0.7, 10, "v2")["mask_sha"] != m["mask_sha"]
