"""The engine on real ingested episodes, through a real local judge server that misbehaves:
every episode ends with an answer or a recorded error, and the run completes."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from assets.curation.backend import BackendError, JudgeAnswer
from assets.curation.cache import AnswerCache
from assets.curation.engine import EngineConfig, list_episodes, run_query
from assets.curation.openai_backend import OpenAIBackend, OpenAIConfig
from assets.curation.queries import Predicate, Query, builtin_query
from assets.episodes.ingest import ingest
from models.judge.server import JudgeServer


@pytest.fixture(scope="module")
def episodes(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("synced")
    rep = ingest([tiny_dataset / "ur5", tiny_dataset / "xarm7"], out)
    refs = list_episodes([Path(info["path"]) for info in rep.datasets.values()])
    assert len(refs) >= 4
    return refs


class Moody:
    """Answers by the instruction: 'push' crashes (5xx), 'pull' sleeps past the timeout; everything
    else is a yes (p 0.9). (Unparseable answers come from misbehaving apps: test_openai_backend.py.)"""

    name, model = "moody", "moody-v0"

    def answer(self, request):
        ins = request.instruction
        if any(w in ins for w in ("push", "slide", "nudge", "shove")):
            raise BackendError("the model crashed", "crash")
        if any(w in ins for w in ("pull", "drag", "closer")):
            time.sleep(1.0)
        return JudgeAnswer(0.9, "Yes, the task is completed.")


def _client(url: str) -> OpenAIBackend:
    return OpenAIBackend(OpenAIConfig(base_url=url, model="moody-v0", timeout_s=0.4, max_retries=1, backoff_s=0.01))


def test_faults_become_per_episode_errors_and_the_run_completes(episodes):
    query = builtin_query("task_success")
    with JudgeServer(Moody()) as server:
        answers, stats = run_query(episodes, query, _client(server.base_url), EngineConfig(frames=3, concurrency=2))
    assert [a.uid for a in answers] == [r.uid for r in episodes]  # input order, nobody lost
    for ref, a in zip(episodes, answers):
        assert ("task_success" in a.values) != ("task_success" in a.errors), a  # an answer or an error
        ins = ref.instruction
        if any(w in ins for w in ("push", "slide", "nudge", "shove")):
            assert a.errors["task_success"].startswith("http_5xx")
        elif any(w in ins for w in ("pull", "drag", "closer")):
            assert a.errors["task_success"].startswith("timeout")
        else:
            assert a.values["task_success"] == pytest.approx(0.9)  # the structured answer's probability
    assert stats.errors == sum(1 for a in answers if a.errors) > 0
    assert stats.episodes == len(episodes)


def test_server_down_records_an_error_for_every_episode(episodes):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once the socket closes
    answers, stats = run_query(
        episodes[:2], builtin_query("task_success"), _client(f"http://127.0.0.1:{port}/v1"), EngineConfig(frames=2)
    )
    assert all(a.errors["task_success"].startswith("server_down") for a in answers)
    assert stats.errors == 2


def test_predicates_cost_no_call_and_a_rerun_hits_the_cache(episodes, tmp_path):
    class Counting:
        name, model, calls = "counting", "c", 0

        def answer(self, request):
            Counting.calls += 1
            return JudgeAnswer(0.8, "Yes.")

    robot = episodes[0].robot
    query = Query("only_one_robot", builtin_query("task_success").conditions, Predicate(robots=(robot,)))
    cache = AnswerCache(tmp_path / "answers.sqlite")
    answers, first = run_query(episodes, query, Counting(), EngineConfig(frames=2), cache)
    mine = [a for a, r in zip(answers, episodes) if r.robot == robot]
    assert Counting.calls == first.backend_calls == len(mine)  # other robots rejected before any call
    assert all(a.rejected for a, r in zip(answers, episodes) if r.robot != robot)
    _, again = run_query(episodes, query, Counting(), EngineConfig(frames=2), AnswerCache(tmp_path / "answers.sqlite"))
    assert again.backend_calls == 0 and again.cache_hits == len(mine)
    assert np.isfinite([a.values["task_success"] for a in mine]).all()
