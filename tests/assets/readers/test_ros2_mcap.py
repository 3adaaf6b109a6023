"""The ROS 2 MCAP reader (``assets.readers.ros2_mcap``): a bag written here read through a mapping, bad inputs, real samples."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reader_encoders import MAPPING_YAML, STANDARD_MSGDEFS, jpeg, noise, reasons

from assets.readers.ros2_mcap import read_ros2_mcap
from assets.readers.sources import detect_format, read_source


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def _write_ros2(path: Path, n: int = 12, bad_image_at: int | None = None, compression=None) -> Path:
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, compression=compression or CompressionType.ZSTD)
        sch = {k: w.register_msgdef(k, v) for k, v in STANDARD_MSGDEFS.items()}
        t0 = 1_700_000_000_000_000_000
        joints = ["j1", "j2", "j3"]
        w.write_message("/instruction", sch["std_msgs/msg/String"], {"data": "stack the red cube"}, log_time=t0)
        for i in range(n):
            t = t0 + i * 100_000_000  # 10 Hz
            hdr = {"stamp": _stamp(t), "frame_id": "base"}
            w.write_message(
                "/joint_states",
                sch["sensor_msgs/msg/JointState"],
                {
                    "header": hdr,
                    "name": joints,
                    "position": [0.1 * i, 0.2, -0.1 * i],
                    "velocity": [1.0, 0.0, -1.0],
                    "effort": [],
                },
                log_time=t + 2_000_000,
            )
            w.write_message(
                "/joint_command",
                sch["sensor_msgs/msg/JointState"],
                {
                    "header": hdr,
                    "name": joints[::-1],
                    "position": [-0.1 * i, 0.2, 0.1 * i],
                    "velocity": [],
                    "effort": [],
                },
                log_time=t + 3_000_000,
            )
            w.write_message(
                "/ee_pose",
                sch["geometry_msgs/msg/PoseStamped"],
                {
                    "header": hdr,
                    "pose": {
                        "position": {"x": i, "y": 0.0, "z": 0.5},
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    },
                },
                log_time=t,
            )
            w.write_message(
                "/tf",
                sch["tf2_msgs/msg/TFMessage"],
                {
                    "transforms": [
                        {
                            "header": hdr,
                            "child_frame_id": "other",
                            "transform": {
                                "translation": {"x": 9.0, "y": 9.0, "z": 9.0},
                                "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                            },
                        },
                        {
                            "header": hdr,
                            "child_frame_id": "tool0",
                            "transform": {
                                "translation": {"x": 0.01 * i, "y": 0.0, "z": 0.3},
                                "rotation": {"x": 0.0, "y": 0.0, "z": 1.0, "w": 0.0},
                            },
                        },
                    ]
                },
                log_time=t,
            )
            if i % 2 == 0:  # a 5 Hz camera
                data = b"\x00garbage" if i == bad_image_at else jpeg(noise(i))
                w.write_message(
                    "/wrist/image/compressed",
                    sch["sensor_msgs/msg/CompressedImage"],
                    {"header": hdr, "format": "jpeg", "data": data},
                    log_time=t + 5_000_000,
                )
            if i < 3:
                img = noise(50 + i, 8)
                w.write_message(
                    "/top/image_raw",
                    sch["sensor_msgs/msg/Image"],
                    {
                        "header": hdr,
                        "height": 8,
                        "width": 8,
                        "encoding": "bgr8",
                        "is_bigendian": 0,
                        "step": 24,
                        "data": img[..., ::-1].tobytes(),
                    },
                    log_time=t,
                )
        w.finish()
    return path


@pytest.fixture
def ros2_file(tmp_path) -> Path:
    return _write_ros2(tmp_path / "demo.mcap", bad_image_at=6)


def test_ros2_written_bag_read_through_a_mapping(ros2_file, tmp_path):
    (tmp_path / "map.yaml").write_text(MAPPING_YAML)
    assert detect_format(ros2_file) == "ros2_mcap"
    res = read_source(ros2_file, mapping=tmp_path / "map.yaml")
    assert res.problems == []
    (e,) = res.episodes
    assert (e.episode_key, e.robot, e.control_rate_hz, e.action_convention) == ("demo", "xarm7", 10.0, "joint_position")
    assert e.instruction == "stack the red cube"
    assert e.state.values.shape == (12, 3) and e.state.names == ["j1", "j2", "j3"]
    np.testing.assert_allclose(e.state.values[:, 0], 0.1 * np.arange(12))
    np.testing.assert_array_equal(np.diff(e.state.t_ns), 100_000_000)  # header stamps, not log times
    # Action published in reverse joint order, put back in j1..j3 order by name.
    np.testing.assert_allclose(e.action.values[:, 0], 0.1 * np.arange(12))
    np.testing.assert_allclose(e.action.values[:, 2], -0.1 * np.arange(12))
    wrist = e.images["wrist"]
    assert wrist.encoding == "jpeg" and len(wrist.frames) == 5 and (wrist.height, wrist.width) == (16, 16)
    assert 3 not in wrist.frame_indices.tolist()  # message 3 of the topic (tick 6) was garbage
    assert any("1 of 6 frames undecodable and dropped" in p for p in e.problems)
    top = e.images["top"]
    assert top.encoding == "rgb8" and top.frames[0].shape == (8, 8, 3)
    np.testing.assert_array_equal(top.frames[1], noise(51, 8))  # bgr8 converted to rgb
    ee = e.extras["ee_pose"]
    assert ee.names == ["x", "y", "z", "qw", "qx", "qy", "qz"] and ee.values.shape == (12, 7)
    np.testing.assert_allclose(ee.values[3], [0.03, 0, 0.3, 0, 0, 0, 1])
    np.testing.assert_allclose(e.extras["pose_topic"].values[2], [2, 0, 0.5, 1, 0, 0, 0])
    assert e.declared["n_ticks"] == 12 and e.declared["message_counts"]["/joint_states"] == 12


def test_ros2_full_image_verification_drops_truncated_jpeg(tmp_path):
    from mcap_ros2.writer import Writer

    path = tmp_path / "cut_jpeg.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        s = w.register_msgdef("sensor_msgs/msg/CompressedImage", STANDARD_MSGDEFS["sensor_msgs/msg/CompressedImage"])
        for i, data in enumerate([jpeg(noise(1)), jpeg(noise(2))[:40]]):
            w.write_message(
                "/cam",
                s,
                {"header": {"stamp": _stamp(10**9 * (i + 1)), "frame_id": ""}, "format": "jpeg", "data": data},
                log_time=10**9 * (i + 1),
            )
        w.finish()
    mapping = {"topics": {"/cam": {"feature": "observation.images.cam"}}}
    assert len(read_ros2_mcap(path, mapping).episodes[0].images["cam"].frames) == 2  # magic bytes look fine
    e = read_ros2_mcap(path, mapping, verify_images=True).episodes[0]
    assert len(e.images["cam"].frames) == 1 and any("undecodable" in p for p in e.problems)


def test_ros2_bad_inputs_become_source_problems(ros2_file, tmp_path):
    from mcap.writer import CompressionType

    data = ros2_file.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = read_source(cut)
    assert reasons(res) == ["truncated_mcap"] and "cut.mcap" in res.problems[0].detail
    # Flip a byte inside a message of an uncompressed chunk: the chunk CRC catches it.
    plain = _write_ros2(tmp_path / "plain.mcap", compression=CompressionType.NONE)
    raw = bytearray(plain.read_bytes())
    pos = raw.find(b"stack the red cube")
    raw[pos] ^= 0x20
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(raw))
    res = read_source(flipped)
    assert reasons(res) == ["bad_crc"] and "flipped.mcap" in res.problems[0].detail
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert reasons(read_source(tmp_path / "empty.mcap")) == ["empty_file"]
    (tmp_path / "text.mcap").write_text("hello")
    assert reasons(read_source(tmp_path / "text.mcap")) == ["not_mcap"]
    # A mapped field that does not exist: reported for that topic, the rest is read.
    res = read_source(
        ros2_file,
        mapping={
            "topics": {
                "/joint_states": {"feature": "observation.state", "fields": ["positions"]},
                "/joint_command": {"feature": "action"},
            }
        },
    )
    assert reasons(res) == ["bad_field"] and "/joint_states" in res.problems[0].detail
    assert res.episodes[0].state is None and res.episodes[0].action is not None
    res = read_source(ros2_file, mapping={"topics": {"/nope": {"feature": "action"}}})
    assert res.problems == [] and "mapped topic /nope (action) is not in the file" in res.episodes[0].problems


def test_unknown_schema_and_unknown_mcap_profile(tmp_path):
    from mcap.writer import Writer as McapWriter
    from mcap_ros2.writer import Writer

    path = tmp_path / "odd_schema.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        s = w.register_msgdef("my_pkg/msg/Odd", "wibble wobble\n")  # not a ROS 2 field definition
        w._writer.add_message(
            w._writer.register_channel("/odd", "cdr", s.id), log_time=1, publish_time=1, data=b"\x00\x01\x00\x00"
        )
        w.finish()
    res = read_source(path, mapping={"topics": {"/odd": {"feature": "observation.state", "fields": ["x"]}}})
    assert reasons(res) == ["undecodable_schema"]
    assert "odd_schema.mcap" in res.problems[0].detail and "/odd" in res.problems[0].detail
    assert "my_pkg/msg/Odd" in res.problems[0].detail
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = McapWriter(f)
        w.start(profile="someone-else", library="test")
        w.finish()
    assert reasons(read_source(other)) == ["unknown_format"]


@pytest.mark.shared
def test_ros2_real_samples_open_and_report_topic_counts(shared_data):
    root = shared_data("rosbag2_mcap_samples")
    talker = read_source(root / "rosbag2_py/test/resources/mcap/talker/talker.mcap")
    assert talker.problems == []
    assert talker.episodes[0].declared["message_counts"] == {"/rosout": 10, "/topic": 10}
    split = [
        read_source(root / f"rosbag2_py/test/resources/mcap/reindex_test_bags/multiple_files/multiple_files_{i}.mcap")
        for i in range(3)
    ]
    assert [r.episodes[0].declared["message_counts"]["/chatter"] for r in split] == [1324, 1324, 529]
    wbag = read_source(root / "rosbag2_py/test/resources/mcap/wbag")  # a rosbag2 folder of 5 files: one bag
    assert wbag.problems == [] and [e.episode_key for e in wbag.episodes] == ["wbag"]
    assert sum(sum(e.declared["message_counts"].values()) for e in wbag.episodes) == 6074
    for e in talker.episodes + wbag.episodes:
        assert e.state is None
        assert "no topic mapped to observation.state; no mapping given: pass --mapping FILE" in " ".join(e.problems)


@pytest.mark.shared
def test_ros2_real_sample_through_a_generic_mapping(shared_data):
    path = shared_data("rosbag2_mcap_samples", "rosbag2_tests/resources/mcap/cdr_test/cdr_test_0.mcap")
    mapping = {
        "control_rate_hz": 20,
        "topics": {
            "/array_topic": {"feature": "observation.state", "fields": ["float64_values", "int32_values[0:2]"]},
            "/test_topic": {"feature": "action", "fields": ["int32_value", "float64_value", "bool_value"]},
        },
    }
    res = read_source(path, mapping=mapping)
    assert res.problems == []
    e = res.episodes[0]
    assert e.state.values.shape == (4, 5) and e.action.values.shape == (3, 3)
    assert e.state.names is None and e.action.names == ["int32_value", "float64_value", "bool_value"]
    np.testing.assert_array_equal(e.action.values[:, 0], 123)
    assert e.declared["n_ticks"] == 4
    talker = shared_data("rosbag2_mcap_samples", "rosbag2_py/test/resources/mcap/talker/talker.mcap")
    e = read_source(talker, {"topics": {"/topic": {"feature": "instruction"}}}).episodes[0]
    assert e.instruction == "Hello, world! 0"
    assert any("10 different instructions" in p for p in e.problems)


@pytest.mark.shared
def test_ros2_service_event_schema_is_a_source_problem_not_a_crash(shared_data):
    path = shared_data("rosbag2_mcap_samples", "rosbag2_cpp/test/rosbag2_cpp/bags/topics_and_services.mcap")
    res = read_source(path)
    assert reasons(res) == ["undecodable_schema"]
    detail = res.problems[0].detail
    assert "topics_and_services.mcap" in detail and "/add_two_ints/_service_event" in detail
    assert "example_interfaces/srv/AddTwoInts_Event" in detail
    (e,) = res.episodes  # the other topics are still counted
    assert e.declared["message_counts"]["/parameter_events"] == 7
