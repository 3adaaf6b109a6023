"""ROS 2 bags as a new user has them: rosbag2 folders of split MCAP files (one episode), bags
without a command topic (action derived from the next state), mappings that must name the robot,
and robots outside the registry (kept and flagged, never quarantined)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from reader_encoders import STANDARD_MSGDEFS

from assets.readers.ros2_mapping import MappingError, load_mapping, parse_mapping
from assets.readers.sources import detect_format, folder_sources, read_source

T0 = 1_700_000_000_000_000_000
PERIOD = 10_000_000  # 100 Hz
PANDA = [f"panda_joint{i}" for i in range(1, 8)]


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def _q(i: int, n_joints: int) -> list[float]:
    """Joint positions of tick i: smooth, distinct per joint, inside the Panda's limits."""
    return [0.3 * np.sin(0.05 * i + j) - (1.2 if j == 3 else 0.0) + (1.0 if j == 5 else 0.0) for j in range(n_joints)]


def _write_part(path: Path, ticks: range, joints: list[str], command: bool = False, gripper_every: int = 0) -> Path:
    """One ROS 2 MCAP file: /joint_states (sensor_msgs/JointState, 100 Hz) for ``ticks``; optionally
    a /arm/command JointState and a /gripper/state Float64 every ``gripper_every`` ticks."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        js = w.register_msgdef("sensor_msgs/msg/JointState", STANDARD_MSGDEFS["sensor_msgs/msg/JointState"])
        f64 = w.register_msgdef("std_msgs/msg/Float64", "float64 data\n")
        for i in ticks:
            t = T0 + i * PERIOD
            hdr = {"stamp": _stamp(t), "frame_id": ""}
            q = _q(i, len(joints))
            w.write_message(
                "/joint_states",
                js,
                {"header": hdr, "name": joints, "position": q, "velocity": [], "effort": []},
                log_time=t,
            )
            if command:
                w.write_message(
                    "/arm/command",
                    js,
                    {"header": hdr, "name": joints, "position": _q(i + 1, len(joints)), "velocity": [], "effort": []},
                    log_time=t + 1_000_000,
                )
            if gripper_every and i % gripper_every == 0:
                w.write_message("/gripper/state", f64, {"data": 0.001 * i}, log_time=t + 500_000)
        w.finish()
    return path


def _metadata(files: list[Path], counts: dict[str, tuple[str, int]], version: int = 4) -> str:
    """A rosbag2 metadata.yaml with the structure of rosbag2's own (wbag/metadata.yaml)."""
    info = {
        "rosbag2_bagfile_information": {
            "compression_format": "",
            "compression_mode": "",
            "duration": {"nanoseconds": 1_000_000_000},
            "message_count": sum(n for _, n in counts.values()),
            "relative_file_paths": [f.name for f in files],
            "starting_time": {"nanoseconds_since_epoch": T0},
            "storage_identifier": "mcap",
            "topics_with_message_count": [
                {
                    "message_count": n,
                    "topic_metadata": {
                        "name": topic,
                        "offered_qos_profiles": "",
                        "serialization_format": "cdr",
                        "type": msg_type,
                    },
                }
                for topic, (msg_type, n) in counts.items()
            ],
            "version": version,
        }
    }
    return yaml.safe_dump(info, sort_keys=True)


def write_split_bag(
    folder: Path, sizes=(40, 40, 25), joints=PANDA, command=False, gripper_every=0, declare_ticks=None
) -> Path:
    """A rosbag2 folder ``<folder>/`` of len(sizes) files ``<name>_<k>.mcap`` plus metadata.yaml."""
    folder.mkdir(parents=True)
    files, start = [], 0
    for k, n in enumerate(sizes):
        files.append(
            _write_part(folder / f"{folder.name}_{k}.mcap", range(start, start + n), joints, command, gripper_every)
        )
        start += n
    counts = {"/joint_states": ("sensor_msgs/msg/JointState", declare_ticks or start)}
    if command:
        counts["/arm/command"] = ("sensor_msgs/msg/JointState", start)
    if gripper_every:
        counts["/gripper/state"] = ("std_msgs/msg/Float64", len(range(0, start, gripper_every)))
    (folder / "metadata.yaml").write_text(_metadata(files, counts))
    return folder


def derived_mapping(robot: str | None = "panda", joints=PANDA, **extra) -> dict:
    m = {
        "control_rate_hz": 100,
        "action_from": "next_state",
        "topics": {"/joint_states": {"feature": "observation.state", "joints": list(joints)}},
        **extra,
    }
    if robot is not None:
        m["robot"] = robot
    return m


# --- rosbag2 folders: one episode --------------------------------------------------------------
def test_split_rosbag2_folder_is_one_episode_merged_in_time_order(tmp_path):
    bag = write_split_bag(tmp_path / "pick_01")
    assert detect_format(bag) == "rosbag2"
    res = read_source(bag, mapping=derived_mapping())
    assert res.problems == []
    (e,) = res.episodes
    assert e.episode_key == "pick_01" and e.source == bag and e.robot == "panda"
    # 105 JointState messages over three files; the derived action drops the last tick.
    assert e.declared["message_counts"] == {"/joint_states": 105} and e.declared["n_ticks"] == 104
    assert e.state.values.shape == (104, 7) and e.state.names == PANDA
    np.testing.assert_array_equal(e.state.t_ns, T0 + np.arange(104) * PERIOD)
    expected = np.array([_q(i, 7) for i in range(105)])
    np.testing.assert_allclose(e.state.values, expected[:-1])
    np.testing.assert_allclose(e.action.values, expected[1:])  # action[t] == state[t+1]
    np.testing.assert_array_equal(e.action.t_ns, e.state.t_ns)
    assert e.action.names == PANDA and e.action_convention == "joint_position"
    assert any("action derived from observation.state" in p and "last of 105 ticks" in p for p in e.problems)
    assert "no topic mapped to action" not in e.problems
    assert len(e.source_sha256) == 64


def test_a_folder_of_bags_lists_each_bag_once(tmp_path):
    root = tmp_path / "logs"
    write_split_bag(root / "a_bag", sizes=(12, 12))
    write_split_bag(root / "nested" / "b_bag", sizes=(15,))
    _write_part(root / "loose.mcap", range(12), PANDA)
    assert folder_sources(root) == [root / "a_bag", root / "loose.mcap", root / "nested" / "b_bag"]
    res = read_source(root, mapping=derived_mapping())
    assert [e.episode_key for e in res.episodes] == ["a_bag", "loose", "b_bag"]
    assert [e.state.values.shape[0] for e in res.episodes] == [23, 11, 14]


def test_a_missing_or_cut_listed_file_makes_the_bag_one_problem_naming_it(tmp_path):
    bag = write_split_bag(tmp_path / "gone")
    (bag / "gone_1.mcap").unlink()
    res = read_source(bag, mapping=derived_mapping())
    assert res.episodes == [] and [p.reason for p in res.problems] == ["missing_file"]
    (prob,) = res.problems
    assert prob.episode_key == "gone" and "gone_1.mcap: file not found" in prob.detail
    assert "rosbag2 bag 'gone' is incomplete" in prob.detail
    cut = write_split_bag(tmp_path / "cut")
    data = (cut / "cut_2.mcap").read_bytes()
    (cut / "cut_2.mcap").write_bytes(data[: len(data) // 2])
    (cut / "cut_0.mcap").write_bytes(b"")
    res = read_source(cut, mapping=derived_mapping())
    assert res.episodes == [] and [p.reason for p in res.problems] == ["empty_file"]  # one problem, both files
    assert "cut_0.mcap: empty file" in res.problems[0].detail and "cut_2.mcap: truncated MCAP" in res.problems[0].detail


def test_rosbag2_metadata_problems_and_unlisted_files(tmp_path):
    bag = write_split_bag(tmp_path / "meta", sizes=(12, 12))
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())
    _write_part(bag / "stray.mcap", range(3), PANDA)
    res = read_source(bag, mapping=derived_mapping())
    assert res.problems == [] and "metadata.yaml does not list ['stray.mcap']; not read" in res.episodes[0].problems
    info = meta["rosbag2_bagfile_information"]
    for change, reason, text in [
        ({"relative_file_paths": []}, "bad_metadata", "'relative_file_paths' must list the bag's files"),
        ({"storage_identifier": "sqlite3"}, "unknown_format", "storage 'sqlite3' is not supported"),
        ({"compression_format": "zstd", "compression_mode": "FILE"}, "unknown_format", "compression (zstd"),
    ]:
        (bag / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": {**info, **change}}))
        res = read_source(bag, mapping=derived_mapping())
        assert [p.reason for p in res.problems] == [reason] and text in res.problems[0].detail
        assert "metadata.yaml" in res.problems[0].detail
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    assert [p.reason for p in read_source(bag).problems] == ["bad_metadata"]


def test_metadata_counts_are_the_declared_ones(tmp_path):
    bag = write_split_bag(tmp_path / "short", sizes=(12, 12), declare_ticks=30)
    (e,) = read_source(bag, mapping=derived_mapping()).episodes
    assert e.declared["n_ticks"] == 29 and e.state.values.shape[0] == 23  # the gate's count_mismatch
    assert "metadata.yaml declares 30 messages on /joint_states, the bag's files hold 24" in e.problems


def test_indexed_files_without_metadata_are_one_bag_with_a_note(tmp_path):
    bag = write_split_bag(tmp_path / "crashed", sizes=(12, 12, 12))
    (bag / "metadata.yaml").unlink()
    (e,) = read_source(bag, mapping=derived_mapping()).episodes
    assert e.state.values.shape[0] == 35 and e.declared["n_ticks"] == 35
    assert any("without metadata.yaml" in p and "index order" in p for p in e.problems)
    (bag / "crashed_2.mcap").rename(bag / "crashed_7.mcap")  # not 0..n-1: a plain folder of files
    assert detect_format(bag) == "folder"
    assert [x.episode_key for x in read_source(bag, mapping=derived_mapping()).episodes] == [
        "crashed_0",
        "crashed_1",
        "crashed_7",
    ]


# --- the derived action -------------------------------------------------------------------------
def test_derived_action_appends_the_next_gripper_value(tmp_path):
    path = _write_part(tmp_path / "grip.mcap", range(30), PANDA, gripper_every=2)  # a 50 Hz gripper
    mapping = derived_mapping(topics={})
    mapping["topics"] = {
        "/joint_states": {"feature": "observation.state", "joints": PANDA},
        "/gripper/state": {"feature": "gripper"},
    }
    res = read_source(path, mapping=mapping)
    assert res.problems == []
    (e,) = res.episodes
    assert e.action.values.shape == (29, 8) and e.action.names == PANDA + ["gripper"]
    np.testing.assert_allclose(e.action.values[:, :7], e.state.values[1:].tolist() + [_q(29, 7)])
    # Tick t+1's nearest gripper sample (samples at even ticks + 0.5 ms; ties go to the earlier).
    nearest = [0.001 * (2 * ((t + 1) // 2)) for t in range(29)]
    np.testing.assert_allclose(e.action.values[:, 7], nearest)
    assert e.declared["n_ticks"] == 29 and e.extras["gripper"].values.shape == (15, 1)


def test_derived_action_on_too_short_a_state_is_noted(tmp_path):
    path = _write_part(tmp_path / "one.mcap", range(1), PANDA)
    (e,) = read_source(path, mapping=derived_mapping()).episodes
    assert e.action is None and e.state.values.shape == (1, 7)
    assert any("too few to derive an action" in p for p in e.problems)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"action_from": "previous_state"}, "'action_from' must be one of ['next_state']"),
        ({"action_from": "next_state", "action_convention": "ee_delta"}, "gives joint-position actions"),
        (
            {"topics": {"/joint_states": "observation.state", "/arm/command": "action"}},
            "topic '/arm/command' is mapped to action too",
        ),
        ({"topics": {"/joint_states": "extras.q"}}, "needs a topic mapped to observation.state"),
    ],
)
def test_bad_action_from_names_the_file_and_key(tmp_path, change, message):
    p = tmp_path / "map.yaml"
    p.write_text(yaml.safe_dump({**derived_mapping(), **change}))
    with pytest.raises(MappingError) as exc:
        load_mapping(p)
    assert str(exc.value).startswith(f"{p}: ") and "action_from" in str(exc.value) and message in str(exc.value)


def test_a_mapping_must_name_its_robot_when_ingesting(tmp_path):
    p = tmp_path / "map.yaml"
    p.write_text(yaml.safe_dump(derived_mapping(robot=None)))
    assert load_mapping(p).robot is None  # the readers may inspect a bag without it
    with pytest.raises(MappingError) as exc:
        load_mapping(p, require_robot=True)
    assert str(exc.value).startswith(f"{p}: key 'robot' is missing") and exc.value.reason == "bad_mapping"
    p.write_text("")
    with pytest.raises(MappingError, match="mapping is empty"):
        load_mapping(p, require_robot=True)
    with pytest.raises(MappingError, match="'robot' must be a non-empty string"):
        parse_mapping({"robot": " "}, origin="m.yaml", require_robot=True)


# --- real split bags (read-only) ----------------------------------------------------------------
@pytest.mark.shared
def test_real_split_bags_read_as_one_episode(shared_data):
    from mcap.reader import make_reader

    wbag = shared_data("rosbag2_mcap_samples", "rosbag2_py/test/resources/mcap/wbag")
    res = read_source(wbag, mapping={"topics": {"AAA": {"feature": "extras.aaa", "fields": ["data"]}}})
    # std_msgs/String is not numeric: a bad_field problem for the mapped topic, the bag is one episode.
    (e,) = res.episodes
    assert e.episode_key == "wbag" and sum(e.declared["message_counts"].values()) == 6074
    assert e.declared["message_counts"]["AAA"] == 804 and [p.reason for p in res.problems] == ["bad_field"]
    assert not any("overlap in time" in n for n in e.problems)  # the files follow each other
    # The instruction is the first AAA message by log time over the five files, in metadata order.
    first = []
    for f in yaml.safe_load((wbag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]["relative_file_paths"]:
        with open(wbag / f, "rb") as fh:
            first += [(m.log_time, m.data) for _, _, m in make_reader(fh).iter_messages(topics=["AAA"])][:1]
    assert [t for t, _ in first] == sorted(t for t, _ in first)
    (e,) = read_source(wbag, mapping={"topics": {"AAA": "instruction"}}).episodes
    assert e.instruction == "Hello, world! 1 - 1" and e.instruction.encode() in first[0][1]
    assert any("804 different instructions" in p for p in e.problems)
    split = shared_data("rosbag2_mcap_samples", "rosbag2_py/test/resources/mcap/reindex_test_bags/multiple_files")
    (e,) = read_source(split).episodes  # no metadata.yaml: the indexed files are one bag
    assert e.episode_key == "multiple_files" and e.declared["message_counts"] == {"/chatter": 1324 + 1324 + 529}


# --- end to end: a split bag of a registered robot without a command topic ---------------------
def test_split_panda_bag_without_commands_ingests_with_the_derived_action(tmp_path):
    import pyarrow.parquet as pq

    from assets.episodes.ingest import IngestConfig, ingest
    from sim_eval.robots.registry import get_spec

    joints = list(get_spec("panda").arm_joints)
    assert joints == PANDA
    bag = write_split_bag(tmp_path / "in" / "panda_pick", sizes=(40, 40, 25), joints=joints)
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(derived_mapping("panda", joints)))
    rep = ingest([tmp_path / "in"], tmp_path / "out", IngestConfig(mapping=str(tmp_path / "map.yaml")))
    assert rep.inputs == [str(bag)] and rep.episodes_in == 1 and rep.conserved
    assert rep.quarantined == [] and len(rep.kept) == 1 and rep.frames == 104
    (k,) = rep.kept
    assert (k["episode"], k["robot"], k["frames"], k["flags"]) == ("panda_pick", "panda", 104, [])
    d = rep.to_dict()
    assert d["flag_counts"] == {} and d["unregistered_robots"] == {} and d["episodes_kept"] == 1
    root = Path(rep.datasets["panda"]["path"])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["fps"] == 100 and info["total_frames"] == 104 and info["features"]["action"]["shape"] == [7]
    table = pq.read_table(sorted((root / "data").rglob("*.parquet"))[0]).to_pandas()
    state = np.stack(table["observation.state"].to_numpy())
    action = np.stack(table["action"].to_numpy())
    assert state.shape == action.shape == (104, 7)
    np.testing.assert_allclose(action[:-1], state[1:], atol=1e-6)  # action[t] == state[t+1]
    np.testing.assert_allclose(action[-1], np.float32(_q(104, 7)), atol=1e-6)  # the dropped tick's state
    (meta,) = [json.loads(x) for x in (root / "meta/xembody_episodes.jsonl").read_text().splitlines()]
    assert meta["action_convention"] == "joint_position" and meta["source"] == str(bag)
    assert any("action derived from observation.state" in n for n in meta["reader_notes"])
