"""Robots outside the embodiment registry are ingested alike from every reader (kept, flagged
``unregistered_robot``, counted in the report); a ROS 2 mapping must name its robot; the report
carries the readers' dataset-level notes; the RLDS control rate comes from the config."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from assets.core.types import RawEpisode, ReadResult, TimedArray
from assets.episodes.ingest import IngestConfig, IngestReport, flag_kind, gate_and_sync, ingest, registry_flags

T0 = 1_700_000_000_000_000_000
FLAG_ATLAS = (
    "unregistered_robot: robot 'atlas' is not in the embodiment registry (register it in a robots YAML: docs/robots.md)"
)
JOINT_STATE_DEF = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
    + "=" * 80
    + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    + "=" * 80
    + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
)
WIDOWX = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper"]


def _raw(robot: str | None, n: int = 20, source: str = "x.mcap") -> RawEpisode:
    t = np.arange(n, dtype=np.int64) * 100_000_000
    q = np.column_stack([np.sin(np.arange(n) * 0.1), np.cos(np.arange(n) * 0.1)])
    return RawEpisode(Path(source), "0" * 64, "ep0", robot, 10.0, "push", TimedArray(t, q), TimedArray(t, q + 0.1))


def write_widowx_bag(path: Path, n: int = 100) -> Path:
    """A real ROS 2 MCAP of an Interbotix WidowX: /joint_states (sensor_msgs/JointState) at 100 Hz, no commands."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        js = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE_DEF)
        for i in range(n):
            t = T0 + i * 10_000_000
            q = [0.2 * np.sin(0.03 * i + j) for j in range(len(WIDOWX))]
            w.write_message(
                "/wx250s/joint_states",
                js,
                {
                    "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": ""},
                    "name": WIDOWX,
                    "position": q,
                    "velocity": [],
                    "effort": [],
                },
                log_time=t,
            )
        w.finish()
    return path


def _mapping(path: Path, robot: str | None = "wx250s") -> Path:
    m = {"control_rate_hz": 100, "action_from": "next_state", "topics": {"/wx250s/joint_states": "observation.state"}}
    if robot is not None:
        m["robot"] = robot
    path.write_text(yaml.safe_dump(m))
    return path


# --- the gate -----------------------------------------------------------------------------------
def test_gate_keeps_unregistered_robots_with_a_flag():
    kept, quarantined = gate_and_sync([_raw("atlas"), _raw("ur5"), _raw(None)], IngestConfig())
    assert quarantined == [] and len(kept) == 3
    assert kept[0].flags == [FLAG_ATLAS]
    assert kept[1].flags == []  # registered (joint limits are checked where a descriptor is recorded)
    assert kept[2].flags == ["unregistered_robot: the source names no robot (its episodes go to the 'unknown' dataset)"]
    assert registry_flags(_raw("atlas"), {"atlas"}) == []
    # The quality gate still quarantines a broken episode of an unregistered robot, for its defect.
    broken = _raw("atlas")
    broken.state.values[3, 0] = np.nan
    kept, quarantined = gate_and_sync([broken], IngestConfig())
    assert kept == [] and [q.reason for q in quarantined] == ["nan_state"]


def test_flag_kinds_and_report_counts():
    assert flag_kind(FLAG_ATLAS) == "unregistered_robot"
    assert flag_kind("joint_limit: 3 samples outside limits") == "joint_limit"
    assert flag_kind("no colon here") == "no colon here"
    rep = IngestReport(inputs=["a"], episodes_in=3)
    rep.kept = [
        {"robot": "atlas", "flags": [FLAG_ATLAS, "joint_limit: 1", "joint_limit: 2"]},
        {"robot": "atlas", "flags": [FLAG_ATLAS]},
        {"robot": "ur5", "flags": []},
    ]
    d = rep.to_dict()
    assert d["flag_counts"] == {"unregistered_robot": 2, "joint_limit": 1}  # episodes per kind
    assert d["unregistered_robots"] == {"atlas": 2}


# --- end to end ---------------------------------------------------------------------------------
def test_a_widowx_ros2_bag_is_kept_and_flagged_not_quarantined(tmp_path):
    bag = write_widowx_bag(tmp_path / "bag.mcap")
    mapping = _mapping(tmp_path / "map.yaml")
    rep = ingest([bag], tmp_path / "out", IngestConfig(mapping=str(mapping)))
    assert rep.episodes_in == 1 and rep.quarantined == [] and rep.conserved
    (k,) = rep.kept
    assert (k["robot"], k["episode"], k["frames"]) == ("wx250s", "bag", 99)
    assert k["flags"] == [
        "unregistered_robot: robot 'wx250s' is not in the embodiment registry "
        "(register it in a robots YAML: docs/robots.md)"
    ]
    report = json.loads((tmp_path / "out" / "ingest_report.json").read_text())
    assert report["flag_counts"] == {"unregistered_robot": 1} and report["unregistered_robots"] == {"wx250s": 1}
    assert report["episodes_kept"] + report["episodes_quarantined"] == report["episodes_in"] == 1
    root = Path(rep.datasets["wx250s"]["path"])
    (meta,) = [json.loads(x) for x in (root / "meta/xembody_episodes.jsonl").read_text().splitlines()]
    assert meta["flags"] == k["flags"] and meta["embodiment"] is None
    # Editing the mapping is a new ingest (its content is in the fingerprint), not a skipped one.
    again = ingest([bag], tmp_path / "out", IngestConfig(mapping=str(mapping)))
    assert again.skipped and again.to_dict()["flag_counts"] == {"unregistered_robot": 1}
    _mapping(mapping, robot="widowx_250s")
    edited = ingest([bag], tmp_path / "out", IngestConfig(mapping=str(mapping)))
    assert not edited.skipped and edited.kept[0]["robot"] == "widowx_250s"


def test_a_mapping_without_robot_fails_before_any_bag_is_read(tmp_path, monkeypatch):
    from assets.readers import sources
    from assets.readers.ros2_mapping import MappingError

    bag = write_widowx_bag(tmp_path / "bag.mcap")
    mapping = _mapping(tmp_path / "map.yaml", robot=None)

    def no_read(*a, **k):
        raise AssertionError("a source was read")

    monkeypatch.setattr(sources, "read_source", no_read)
    with pytest.raises(MappingError) as exc:
        ingest([bag], tmp_path / "out", IngestConfig(mapping=str(mapping)))
    message = str(exc.value)
    assert message.startswith(f"{mapping}: key 'robot' is missing") and "'robot: panda'" in message
    assert not (tmp_path / "out").exists()  # nothing written, not even the lock
    (tmp_path / "bad.yaml").write_text("robot: x\naction_from: the_future\n")
    with pytest.raises(MappingError, match=r"bad\.yaml: 'action_from' must be one of \['next_state'\]"):
        ingest([bag], tmp_path / "out", IngestConfig(mapping=str(tmp_path / "bad.yaml")))


def _rewrite_robot(src: Path, dst: Path, robot: str) -> Path:
    """Copy an xembody MCAP record by record, naming another robot in its episode metadata and /embodiment."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    from assets.core import mcap_schema as S

    with open(src, "rb") as f, open(dst, "wb") as out:
        reader = make_reader(f)
        w = Writer(out)
        w.start(profile=reader.get_header().profile, library="test")
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(
                    channel.topic, channel.message_encoding, schemas[schema.id], channel.metadata
                )
            data = message.data
            if channel.topic == S.TOPIC_EMBODIMENT:
                data = S.encode_json({**json.loads(data), "robot": robot})
            w.add_message(channels[channel.id], message.log_time, data, message.publish_time, message.sequence)
        for m in reader.iter_metadata():
            md = dict(m.metadata)
            if m.name == S.METADATA_EPISODE:
                md["robot"] = robot
            w.add_metadata(m.name, md)
        w.finish()
    return dst


def test_own_mcap_of_an_unregistered_robot_is_kept_and_flagged(tmp_path):
    from assets.generator.generator import episode_to_mcap, generate_episode
    from assets.generator.profiles import DefectRates, Profile

    prof = Profile("unreg", ("xarm7",), ("push",), 1, seed=2, defects=DefectRates(0, 0, 0, 0, 0, 0))
    src = tmp_path / "xarm7.mcap"
    src.write_bytes(episode_to_mcap(generate_episode("xarm7", "push", 0, prof), prof))
    (tmp_path / "in").mkdir()
    own = _rewrite_robot(src, tmp_path / "in" / "atlas.mcap", "atlas")
    rep = ingest([tmp_path / "in"], tmp_path / "out", IngestConfig(use_videos=False))
    assert rep.episodes_in == 1 and rep.quarantined == [] and rep.conserved
    (k,) = rep.kept
    assert k["robot"] == "atlas" and k["source"] == str(own) and k["flags"] == [FLAG_ATLAS]
    assert rep.to_dict()["flag_counts"] == {"unregistered_robot": 1} and set(rep.datasets) == {"atlas"}


# --- reader notes and the RLDS control rate -----------------------------------------------------
def test_dataset_level_reader_notes_are_copied_into_the_report(tmp_path, monkeypatch):
    from assets.readers import sources

    src = tmp_path / "ds"
    src.mkdir()

    def fake_read(path, mapping=None, **kw):
        return ReadResult(
            episodes=[_raw("ur5", source=str(path))], notes=["info.json declares video key observation.images.x"]
        )

    monkeypatch.setattr(sources, "read_source", fake_read)
    rep = ingest([src / "a.mcap"], tmp_path / "out", IngestConfig(use_videos=False))
    assert rep.notes == [{"source": str(src / "a.mcap"), "note": "info.json declares video key observation.images.x"}]
    report = json.loads((tmp_path / "out" / "ingest_report.json").read_text())
    assert report["notes"] == rep.notes and report["episodes_kept"] == 1
    assert ingest([src / "a.mcap"], tmp_path / "out", IngestConfig(use_videos=False)).notes == rep.notes  # skipped
    merged = ReadResult(notes=["a"])
    merged.extend(ReadResult(notes=["b"]))
    assert merged.notes == ["a", "b"]


def test_control_rate_reaches_the_rlds_reader_only_when_set(tmp_path, monkeypatch):
    from assets.readers import sources

    calls = []
    monkeypatch.setattr(sources, "read_rlds", lambda path, **kw: calls.append(kw) or ReadResult())
    shard = tmp_path / "d.tfrecord-00000-of-00001"
    shard.write_bytes(b"\x00" * 16)
    sources.read_source(shard)
    sources.read_source(shard, control_rate_hz=5.0)
    sources.read_source(tmp_path, control_rate_hz=3.0)  # a folder passes it on to its shards
    assert calls == [{}, {"control_rate_hz": 5.0}, {"control_rate_hz": 3.0}]
    assert IngestConfig(control_rate_hz=5).key()["control_rate_hz"] == 5
    for bad in (0, -1.0, True, "5"):
        with pytest.raises(ValueError, match="control_rate_hz must be a positive number"):
            IngestConfig(control_rate_hz=bad)
    monkeypatch.setattr(sources, "read_source", lambda path, mapping=None, **kw: calls.append(kw) or ReadResult())
    ingest([shard], tmp_path / "o1", IngestConfig(control_rate_hz=7.5))
    ingest([shard], tmp_path / "o2")
    assert calls[-2:] == [{"control_rate_hz": 7.5}, {"control_rate_hz": None}]
    from assets.episodes.ingest import fingerprint_inputs

    assert fingerprint_inputs([shard], IngestConfig(control_rate_hz=7.5)) != fingerprint_inputs([shard], IngestConfig())
