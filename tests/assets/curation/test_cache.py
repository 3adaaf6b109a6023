"""Answer keys depend on everything that determines an answer; the sqlite cache persists and is thread-safe."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from assets.curation.cache import AnswerCache, answer_key

BASE = {"content_hash": "abc", "ticks": [0, 5, 9], "prompt": "Question?", "backend": "embedded", "model": "m1"}


def test_answer_key_stable_and_hex():
    k = answer_key(**BASE)
    assert k == answer_key(**BASE)
    assert len(k) == 64 and int(k, 16) >= 0
    assert answer_key(**BASE, extra="") == k  # the default extra


def test_answer_key_ticks_as_numpy_same_key():
    assert answer_key(**{**BASE, "ticks": np.array([0, 5, 9])}) == answer_key(**BASE)


@pytest.mark.parametrize(
    "change",
    [
        {"content_hash": "abd"},
        {"ticks": [0, 5, 8]},
        {"ticks": [0, 5]},
        {"ticks": [5, 0, 9]},
        {"prompt": "Question? "},
        {"backend": "openai"},
        {"model": "m2"},
        {"extra": "tile"},
    ],
)
def test_answer_key_changes_with_each_input(change):
    assert answer_key(**{**BASE, **change}) != answer_key(**BASE)


def test_answer_key_fields_do_not_run_together():
    a = answer_key("ab", [1], "c", "d", "e")
    b = answer_key("a", [1], "bc", "d", "e")
    assert a != b
    assert answer_key("x", [1, 2], "p", "b", "m") != answer_key("x", [12], "p", "b", "m")


def test_extra_changes_key():
    assert answer_key(**BASE, extra="tile") != answer_key(**BASE, extra="stream")


# -- AnswerCache ----------------------------------------------------------------------------------


def test_memory_cache_get_put_len():
    c = AnswerCache(None)
    assert len(c) == 0
    assert c.get("k") is None
    c.put("k", 0.75, "Yes.")
    assert c.get("k") == (0.75, "Yes.")
    assert len(c) == 1
    c.put("k", 0.0, "No.")  # replace, not add
    assert c.get("k") == (0.0, "No.")
    assert len(c) == 1
    c.put("k2", 1, "")
    assert c.get("k2") == (1.0, "")
    assert isinstance(c.get("k2")[0], float)
    assert len(c) == 2


def test_memory_caches_are_separate():
    a, b = AnswerCache(None), AnswerCache(None)
    a.put("k", 0.5, "x")
    assert b.get("k") is None
    assert len(b) == 0


def test_file_cache_persists_across_instances(tmp_path):
    path = tmp_path / "sub" / "answers.sqlite"  # parent folder is created
    c = AnswerCache(path)
    assert len(c) == 0
    c.put("k1", 0.25, "Score: 2.5 / 10")
    c.put("k2", 1.0, "Yes")
    assert path.is_file()
    d = AnswerCache(path)
    assert len(d) == 2
    assert d.get("k1") == (0.25, "Score: 2.5 / 10")
    assert d.get("k2") == (1.0, "Yes")
    assert d.get("k3") is None
    d.put("k1", 0.5, "new")
    assert AnswerCache(str(path)).get("k1") == (0.5, "new")


def _hammer(cache: AnswerCache, n_threads: int = 8, per_thread: int = 25) -> list[BaseException]:
    errors: list[BaseException] = []
    barrier = threading.Barrier(n_threads)

    def work(t: int) -> None:
        try:
            barrier.wait()
            for i in range(per_thread):
                key = f"t{t}-{i}"
                cache.put(key, i / per_thread, f"text {t} {i}")
                assert cache.get(key) == (i / per_thread, f"text {t} {i}")
                cache.put("shared", float(t), "shared")
                len(cache)
        except BaseException as exc:  # reported to the main thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(n_threads)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    return errors


def test_memory_cache_from_several_threads():
    c = AnswerCache(None)
    assert _hammer(c) == []
    assert len(c) == 8 * 25 + 1
    assert c.get("t3-7") == (7 / 25, "text 3 7")
    assert c.get("shared")[1] == "shared"


def test_file_cache_from_several_threads(tmp_path):
    path = tmp_path / "answers.sqlite"
    c = AnswerCache(path)
    assert _hammer(c) == []
    assert len(c) == 8 * 25 + 1
    fresh = AnswerCache(path)
    assert len(fresh) == 8 * 25 + 1
    assert fresh.get("t7-24") == (24 / 25, "text 7 24")
