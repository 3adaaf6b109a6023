"""The reader of the own MCAP schema (``assets.readers.own_mcap``): a generated episode, damaged copies, error reasons."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reader_encoders import reasons

from assets.readers.own_mcap import RecordingError, read_recording
from assets.readers.ros2_mapping import MappingError, parse_mapping
from assets.readers.sources import detect_format, read_source


@pytest.fixture(scope="module")
def own_mcap(tmp_path_factory) -> Path:
    from assets.generator.generator import episode_to_mcap, generate_episode
    from assets.generator.profiles import DefectRates, Profile

    prof = Profile("readers", ("pepper_arm",), ("push",), 1, seed=3, defects=DefectRates(0, 0, 0, 0, 0, 0))
    path = tmp_path_factory.mktemp("own") / "ep.mcap"
    path.write_bytes(episode_to_mcap(generate_episode("pepper_arm", "push", 0, prof), prof))
    return path


def test_own_mcap_becomes_a_raw_episode(own_mcap):
    assert detect_format(own_mcap) == "xembody_mcap"
    res = read_source(own_mcap)
    assert res.problems == []
    (e,) = res.episodes
    assert e.robot == "pepper_arm" and e.control_rate_hz == 12.0 and e.action_convention == "joint_position"
    assert e.episode_key == "pepper_arm-push-0000" and e.instruction
    assert e.state.values.shape == (e.declared["n_ticks"], 5) and e.state.names[0] == "RShoulderPitch"
    assert e.action.values.shape[0] == e.declared["n_ticks"]
    cam = e.images["rgb"]
    assert len(cam.frames) == e.declared["n_frames"] and cam.frames[0][:2] == b"\xff\xd8" and cam.height == 96
    assert set(e.extras) == {"gripper", "ee_pose"} and e.extras["ee_pose"].values.shape[1] == 7
    assert e.embodiment["robot"] == "pepper_arm" and e.labels["success"] is True
    np.testing.assert_array_equal(e.state.t_ns, np.sort(e.state.t_ns))


def test_own_mcap_bad_inputs(own_mcap, tmp_path):
    data = own_mcap.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    res = read_source(tmp_path / "cut.mcap")
    assert reasons(res) == ["truncated_mcap"] and "cut.mcap" in res.problems[0].detail
    raw = bytearray(data)
    for k in range(len(raw) // 3, len(raw) // 3 + 64):  # damage the middle of the (zstd) data section
        raw[k] ^= 0x5A
    (tmp_path / "damaged.mcap").write_bytes(bytes(raw))
    res = read_source(tmp_path / "damaged.mcap")
    assert res.episodes == [] and reasons(res)[0] in ("bad_crc", "corrupt_mcap")
    assert "damaged.mcap" in res.problems[0].detail


def test_reader_errors_carry_their_reason(own_mcap, tmp_path):
    from mcap.writer import Writer

    def reason(path) -> str:
        with pytest.raises(RecordingError) as err:
            read_recording(path)
        assert str(err.value).startswith(f"{path}: ")
        return err.value.reason

    assert reason(tmp_path / "gone.mcap") == "missing_file"
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert reason(tmp_path / "empty.mcap") == "empty_file"
    (tmp_path / "cut.mcap").write_bytes(own_mcap.read_bytes()[:2000])
    assert reason(tmp_path / "cut.mcap") == "corrupt_mcap"  # read_source tells it is truncated_mcap
    for name, profile in (("other.mcap", "someone-else"), ("bare.mcap", "xembody")):
        with open(tmp_path / name, "wb") as f:
            w = Writer(f)
            w.start(profile=profile, library="test")
            w.finish()
    assert reason(tmp_path / "other.mcap") == "unknown_format"
    assert reason(tmp_path / "bare.mcap") == "missing_metadata"
    assert reasons(read_source(tmp_path / "bare.mcap")) == ["missing_metadata"]
    with pytest.raises(MappingError) as err:
        parse_mapping({"robots": "x"})
    assert err.value.reason == "bad_mapping"
    assert reasons(read_source(tmp_path / "cut.mcap")) == ["truncated_mcap"]
