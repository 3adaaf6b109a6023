"""The compatibility oracle: a retrieved chunk is compatible when, retargeted onto the query's body
from the query's state (a real Drake retarget), IK reaches every target and it validates as it is;
answers are cached by the pair of windows and the chunk size, on disk between processes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
from assets.windows.prepare import EpisodeArrays, build_stats
from models.ravla.compatibility import CompatibilityOracle
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import episode_tensors
from sim_eval import retarget as rt
from sim_eval.validation import kinematics_for

T = 8
DIRECTION = {"so101": np.array([0.1, 0.4, -0.4, 0.2, 0.3]), "panda": np.array([0.1, 0.2, -0.1, 0.2, 0.1, -0.2, 0.3])}
FOLDED = [0.0, 1.5, -1.0, 0.0, 0.0]  # so101: the item's tool motion from here is out of IK's reach
COLLIDING = [1.0, 1.5, 1.5, 1.0, 0.0]  # so101: IK reaches, but the arm is in self-collision


def _arrays(robot: str, name: str, q0=None) -> EpisodeArrays:
    kin = kinematics_for(robot)
    q0 = kin.home if q0 is None else np.asarray(q0, float)
    state = q0 + (np.arange(T)[:, None] / T) * DIRECTION[robot]
    action = np.column_stack([np.vstack([state[1:], state[-1:]]), np.linspace(0.0, 1.0, T)])
    p = np.array([kin.pose(q)[0] for q in state])
    features = {
        OBS_STATE: state,
        ACTION: action,
        EE_POSE: np.column_stack([p, np.tile([1.0, 0, 0, 0], (T, 1))]),
        EE_DELTA: np.column_stack([np.vstack([np.diff(p, axis=0), np.zeros((1, 3))]), np.zeros((T, 3)), action[:, -1]]),
    }
    return EpisodeArrays(f"{robot}/{name}", robot, 0, "joint_position", features)


@pytest.fixture(scope="module")
def eps():
    arrays = {
        "item": _arrays("so101", "item"),
        "query": _arrays("so101", "query"),
        "folded": _arrays("so101", "folded", FOLDED),
        "colliding": _arrays("so101", "colliding", COLLIDING),
        "panda": _arrays("panda", "src"),
    }
    stats = build_stats(list(arrays.values()), {e.uid: {"split": "train"} for e in arrays.values()}, "v0")
    return {k: episode_tensors(e, {}, stats, RAVLAConfig(chunk_size=4)) for k, e in arrays.items()}


def test_key_names_both_windows_and_the_chunk_size(eps):
    o = CompatibilityOracle(4)
    assert o.key(eps["query"], 2, eps["item"], 5) == "so101/query@2|so101/item@5|C4"
    assert CompatibilityOracle(16).key(eps["query"], 2, eps["item"], 5) != o.key(eps["query"], 2, eps["item"], 5)
    assert o.key(eps["item"], 5, eps["query"], 2) != o.key(eps["query"], 2, eps["item"], 5)  # ordered pair


def test_compatible_only_when_ik_reaches_and_the_chunk_validates(eps):
    o = CompatibilityOracle(4)
    assert o(eps["query"], 0, eps["item"], 2) is True
    assert o(eps["folded"], 0, eps["item"], 0) is False  # IK misses the targets (the chunk itself validates)
    assert o(eps["colliding"], 0, eps["item"], 0) is False  # IK reaches, validation fails
    assert o(eps["query"], 0, eps["panda"], 0) is True  # across bodies (workspace fitted)
    assert o.calls == 4 and len(o.cache) == 4


def test_the_answer_is_the_retarget_of_the_clamped_chunk_from_the_query_state(eps, monkeypatch):
    seen = []
    real = rt.retarget

    def spy(a, robot_a, robot_b, q_a, q_b, **kw):
        seen.append((a.copy(), robot_a, robot_b, q_a.copy(), q_b.copy(), kw))
        return real(a, robot_a, robot_b, q_a, q_b, **kw)

    monkeypatch.setattr(rt, "retarget", spy)
    o = CompatibilityOracle(4)
    item, query = eps["item"], eps["query"]
    o(query, 3, item, T - 2)  # 2 ticks left of 4: the last action repeats
    a, robot_a, robot_b, q_a, q_b, kw = seen[0]
    np.testing.assert_array_equal(a, item.raw.features[ACTION][[T - 2, T - 1, T - 1, T - 1]])
    np.testing.assert_array_equal(q_a, item.raw.features[OBS_STATE][T - 2])
    np.testing.assert_array_equal(q_b, query.raw.features[OBS_STATE][3])
    assert (robot_a, robot_b, kw) == ("so101", "so101", {"fit_workspace": False})  # same body: no fit
    o(query, 0, eps["panda"], 0)
    assert seen[1][1:3] == ("panda", "so101") and seen[1][5] == {"fit_workspace": True}


def test_answers_are_cached_in_memory_and_on_disk(eps, tmp_path, monkeypatch):
    path = tmp_path / "compat.json"
    o = CompatibilityOracle(4, path)
    assert o(eps["query"], 0, eps["item"], 2) is True and o(eps["folded"], 0, eps["item"], 0) is False
    assert o(eps["query"], 0, eps["item"], 2) is True and o.calls == 2  # the repeat is a hit
    assert not path.exists()  # written on save only
    o.save()
    assert json.loads(path.read_text()) == {
        "so101/folded@0|so101/item@0|C4": False,
        "so101/query@0|so101/item@2|C4": True,
    }
    assert path.read_text() == json.dumps(o.cache, sort_keys=True)

    def no_drake(*a, **kw):
        raise AssertionError("a cached pair must not call Drake")

    monkeypatch.setattr(rt, "retarget", no_drake)
    again = CompatibilityOracle(4, path)  # a new process
    assert again(eps["query"], 0, eps["item"], 2) is True and again(eps["folded"], 0, eps["item"], 0) is False
    assert again.calls == 0
    with pytest.raises(AssertionError, match="must not call Drake"):
        CompatibilityOracle(16, path)(eps["query"], 0, eps["item"], 2)  # another chunk size: not the same answer


def test_no_cache_path_saves_nothing_and_a_bad_cache_is_named(eps, tmp_path):
    o = CompatibilityOracle(4)
    o(eps["query"], 0, eps["item"], 2)
    o.save()
    assert list(tmp_path.iterdir()) == []
    assert CompatibilityOracle(4, tmp_path / "absent.json").cache == {}
    bad = tmp_path / "compat.json"
    for text in ("{not json", "[1, 2]"):
        bad.write_text(text)
        with pytest.raises(ValueError, match=r"compat\.json: unreadable compatibility cache .*delete it to recompute"):
            CompatibilityOracle(4, bad)
    bad.write_text('{"k": 1, "j": 0}')
    assert CompatibilityOracle(4, bad).cache == {"k": True, "j": False}  # values read as booleans
