"""A re-run of an unchanged query answers from the cache: zero backend calls, counted."""

import numpy as np

from assets.curation.backend import JudgeAnswer, JudgeRequest
from assets.curation.cache import AnswerCache
from assets.curation.engine import DecodedEpisode, EngineConfig, EpisodeAnswers, LoadedEpisode, RunStats, infer_stage
from assets.curation.queries import LIBRARY


class CountingBackend:
    name = "counting"
    model = "m"

    def __init__(self):
        self.calls = 0

    def answer(self, request):
        self.calls += 1
        return JudgeAnswer(0.75, "Yes.")


def _item():
    cond = LIBRARY["task_success"]
    req = JudgeRequest(cond.question, "yesno", "push the red cube", "stream", [np.zeros((4, 4, 3), np.uint8)], {})
    loaded = LoadedEpisode(
        None, np.array([0, 3]), np.zeros((2, 1)), np.zeros(2), "h", EpisodeAnswers("r/e", [0, 3], "h")
    )
    return DecodedEpisode(loaded, [(cond, req)])


def test_second_run_makes_no_backend_call_with_a_fresh_empty_file_cache(tmp_path):
    backend = CountingBackend()
    cache = AnswerCache(tmp_path / "answers.sqlite")
    assert len(cache) == 0  # empty: falsy, yet it must be the cache the engine uses
    first, again = RunStats(), RunStats()
    infer_stage(_item(), backend, cache, first)
    infer_stage(_item(), backend, AnswerCache(tmp_path / "answers.sqlite"), again)
    assert (first.backend_calls, first.cache_hits) == (1, 0)
    assert (again.backend_calls, again.cache_hits) == (0, 1)
    assert backend.calls == 1


def test_run_query_uses_the_given_empty_cache(tmp_path):
    from assets.curation.engine import run_query
    from assets.curation.queries import Query

    cache = AnswerCache(tmp_path / "a.sqlite")
    answers, stats = run_query([], Query("q", (LIBRARY["task_success"],)), CountingBackend(), EngineConfig(), cache)
    assert answers == [] and stats.episodes == 0
