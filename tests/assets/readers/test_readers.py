"""Readers for RLDS, LeRobot (v2.0 / v2.1 / v3.0), ROS 2 MCAP and the own MCAP schema."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from PIL import Image
from reader_encoders import STANDARD_MSGDEFS, encode_example, write_tfrecord

from assets.core.types import ReadResult
from assets.readers import rlds
from assets.readers.lerobot_local import read_lerobot
from assets.readers.own_mcap import RecordingError, read_recording
from assets.readers.ros2_mapping import MappingError, load_mapping, parse_mapping
from assets.readers.ros2_mcap import read_ros2_mcap
from assets.readers.sources import detect_format, read_source
from assets.readers.tf_example import Example, ExampleError, parse_example
from assets.readers.tfrecord import CRC32C_IMPLEMENTATION, crc32c, iter_tfrecord, masked_crc32c

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _jpeg(value: int | np.ndarray, size: int = 16) -> bytes:
    img = value if isinstance(value, np.ndarray) else np.full((size, size, 3), value, np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def _noise(seed: int, size: int = 16) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)


def _reasons(res: ReadResult) -> list[str]:
    return [p.reason for p in res.problems]


# =============================================================================================
# RLDS


def test_crc32c_is_the_c_implementation_and_matches_the_reference_vectors():
    assert CRC32C_IMPLEMENTATION == "c"
    assert crc32c(b"") == 0
    assert crc32c(b"123456789") == 0xE3069283  # the CRC-32C check value
    # RFC 3720 (iSCSI) appendix B.4
    assert crc32c(bytes(32)) == 0x8A9136AA
    assert crc32c(b"\xff" * 32) == 0x62A8AB43
    assert crc32c(bytes(range(32))) == 0x46DD794E
    assert crc32c(bytes(range(31, -1, -1))) == 0x113FDB5C


def test_tfrecord_masking():
    # rotate right by 15 bits, add 0xA282EAD8 (mod 2**32)
    assert masked_crc32c(b"") == 0xA282EAD8
    c = 0xE3069283
    assert masked_crc32c(b"123456789") == (((c >> 15) | (c << 17)) + 0xA282EAD8) & 0xFFFFFFFF == 0xC78AB0E5
    # An empty record as TensorFlow writes it: 8 zero bytes of length, 29 03 98 07, (no payload), d8 ea 82 a2.
    assert masked_crc32c(bytes(8)) == 0x07980329


def _varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        out.append((v & 0x7F) | (0x80 if v > 0x7F else 0))
        v >>= 7
        if not v:
            return bytes(out)


def _ld(num: int, data: bytes) -> bytes:
    """A length-delimited protobuf field."""
    return _varint((num << 3) | 2) + _varint(len(data)) + data


def test_example_decoder_reads_packed_and_unpacked_lists():
    # Hand-typed wire bytes: Example{features{feature{key: "a", value{float_list{value: [1.5]}}}}}
    golden = bytes.fromhex("0a0f0a0d0a0161120812060a040000c03f")
    assert parse_example(golden) == {"a": pytest.approx(np.array([1.5], np.float32))}
    assert encode_example({"a": np.array([1.5], np.float32)}) == golden
    payload = encode_example(
        {
            "b": [b"ab", b""],
            "f": np.array([1.5, -2.0], np.float32),
            "i": np.array([-1, 7, 2**40]),
            "e": np.zeros(0, np.float32),
        }
    )
    ex = parse_example(payload)
    assert list(ex) == ["b", "e", "f", "i"]  # by key
    assert ex["b"] == [b"ab", b""]
    assert ex["f"].dtype == np.float32 and ex["i"].dtype == np.int64 and ex["e"].dtype == np.float32
    np.testing.assert_array_equal(ex["f"], [1.5, -2.0])
    np.testing.assert_array_equal(ex["i"], [-1, 7, 2**40])
    assert ex["e"].size == 0
    # Unpacked encodings: each float a fixed32 field (wire type 5), each int64 a varint field.
    floats = b"".join(b"\x0d" + np.float32(v).tobytes() for v in (0.5, 3.0))
    ints = b"".join(b"\x08" + _varint(v) for v in (-5, 9))
    entries = (
        _ld(1, _ld(1, b"uf") + _ld(2, _ld(2, floats)))
        + _ld(1, _ld(1, b"ui") + _ld(2, _ld(3, ints)))
        + _ld(1, _ld(1, b"none") + _ld(2, b""))
    )
    ex = parse_example(_ld(1, entries))
    np.testing.assert_array_equal(ex["uf"], [0.5, 3.0])
    np.testing.assert_array_equal(ex["ui"], [-5, 9])
    assert ex["none"].dtype == np.float32 and ex["none"].size == 0  # a Feature with no kind set
    with pytest.raises(ExampleError, match=r"^shard.tfrecord: not a tf.train.Example") as err:
        parse_example(payload[:-3], "shard.tfrecord")
    assert err.value.reason == "bad_protobuf"


def test_example_classes_match_tensorflows_protos():
    d = Example.DESCRIPTOR
    assert d.full_name == "tensorflow.Example" and d.file.name == "tensorflow/core/example/example.proto"
    features = d.fields_by_name["features"].message_type
    assert features.full_name == "tensorflow.Features"
    entry = features.fields_by_name["feature"].message_type
    assert entry.GetOptions().map_entry and entry.fields_by_name["key"].type == entry.fields_by_name["key"].TYPE_STRING
    feature = entry.fields_by_name["value"].message_type
    assert feature.file.name == "tensorflow/core/example/feature.proto"
    assert [f.name for f in feature.oneofs_by_name["kind"].fields] == ["bytes_list", "float_list", "int64_list"]
    assert [f.number for f in feature.fields] == [1, 2, 3]
    for name, typ, packed in (
        ("bytes_list", "TYPE_BYTES", False),
        ("float_list", "TYPE_FLOAT", True),
        ("int64_list", "TYPE_INT64", True),
    ):
        value = feature.fields_by_name[name].message_type.fields_by_name["value"]
        assert value.number == 1 and value.type == getattr(value, typ) and value.GetOptions().packed is packed


def test_bad_protobuf_record_is_a_problem_naming_the_record(tmp_path):
    path = tmp_path / "x.tfrecord-00000-of-00001"
    good = encode_example({"steps/action": np.zeros(14, np.float32), "steps/is_first": np.array([1, 0])})
    write_tfrecord(path, [good, b"\x0a\x05\x0a"])
    res = rlds.read_rlds(path, control_rate_hz=10.0)
    assert len(res.episodes) == 1 and _reasons(res) == ["bad_protobuf"]
    p = res.problems[0]
    assert p.episode_key == "episode_000001" and p.detail.startswith(f"{path}: record 1 at byte ")
    assert "not a tf.train.Example" in p.detail


FEATURES_JSON = {
    "featuresDict": {
        "features": {
            "steps": {
                "sequence": {
                    "feature": {
                        "featuresDict": {
                            "features": {
                                "action": {"tensor": {"shape": {"dimensions": ["7"]}, "dtype": "float32"}},
                                "reward": {"tensor": {"shape": {}, "dtype": "float32"}},
                                "is_first": {"tensor": {"shape": {}, "dtype": "bool"}},
                                "language_instruction": {
                                    "pythonClassName": "tensorflow_datasets.core.features.text_feature.Text"
                                },
                                "observation": {
                                    "featuresDict": {
                                        "features": {
                                            "state": {"tensor": {"shape": {"dimensions": ["7"]}, "dtype": "float32"}},
                                            "image_0": {
                                                "image": {
                                                    "shape": {"dimensions": ["16", "16", "3"]},
                                                    "dtype": "uint8",
                                                    "encodingFormat": "jpeg",
                                                }
                                            },
                                            "image_1": {
                                                "image": {
                                                    "shape": {"dimensions": ["16", "16", "3"]},
                                                    "dtype": "uint8",
                                                    "encodingFormat": "jpeg",
                                                }
                                            },
                                        }
                                    }
                                },
                            }
                        }
                    }
                }
            },
            "episode_metadata": {
                "featuresDict": {"features": {"has_image_1": {"tensor": {"shape": {}, "dtype": "bool"}}}}
            },
        }
    }
}


def _rlds_episode(n: int, seed: int, text: str, bad_frame: int | None = None) -> bytes:
    rng = np.random.default_rng(seed)
    cam0 = [_jpeg(_noise(seed * 100 + i)) for i in range(n)]
    if bad_frame is not None:
        cam0[bad_frame] = b"\xff\xd8\xff\xe0 not a jpeg"
    return encode_example(
        {
            "steps/observation/state": rng.normal(size=n * 7).astype(np.float32),
            "steps/action": rng.normal(size=n * 7).astype(np.float32),
            "steps/reward": np.zeros(n, np.float32),
            "steps/is_first": np.array([1] + [0] * (n - 1)),
            "steps/language_instruction": [text.encode()] * n,
            "steps/observation/image_0": cam0,
            "steps/observation/image_1": [_jpeg(0)] * n,  # a blank camera
            "episode_metadata/has_image_1": np.array([0]),
        }
    )


@pytest.fixture
def rlds_file(tmp_path) -> Path:
    (tmp_path / "features.json").write_text(json.dumps(FEATURES_JSON))
    (tmp_path / "dataset_info.json").write_text(
        json.dumps({"name": "toy_rlds", "splits": [{"name": "train", "shardLengths": ["3"]}]})
    )
    path = tmp_path / "toy_rlds-train.tfrecord-00000-of-00001"
    write_tfrecord(
        path,
        [
            _rlds_episode(12, 1, "push the cube"),
            _rlds_episode(11, 2, "open the drawer", 4),
            _rlds_episode(10, 3, "push the cube"),
        ],
    )
    return path


def test_rlds_synthetic_shard(rlds_file):
    res = read_rlds_checked(rlds_file, control_rate_hz=10.0)
    assert [e.episode_key for e in res.episodes] == ["episode_000000", "episode_000001", "episode_000002"]
    e0, e1 = res.episodes[0], res.episodes[1]
    assert e0.state.values.shape == (12, 7) and e0.action.values.shape == (12, 7)
    assert e0.declared == {"n_ticks": 12} and e0.instruction == "push the cube"
    np.testing.assert_array_equal(np.diff(e0.state.t_ns), 100_000_000)  # 10 Hz
    assert set(e0.images) == {"image_0", "image_1"} and e0.images["image_0"].frames[0][:2] == b"\xff\xd8"
    assert (e0.images["image_0"].height, e0.images["image_0"].width) == (16, 16)
    assert any("camera image_1 is blank" in p for p in e0.problems)
    assert any("has_image_1 says 0 but 12 image_1 frames are present" in p for p in e0.problems)
    assert any("synthesized from the step index at 10 Hz" in p for p in e0.problems)
    assert "is_first" in e0.extras and "reward" in e0.extras
    # Episode 1: the undecodable frame is dropped with its timestamp, and said so.
    cam = e1.images["image_0"]
    assert len(cam.frames) == 10 and 4 not in cam.frame_indices.tolist() and cam.t_ns.size == 10
    assert any("image_0: frame 4 undecodable" in p for p in e1.problems)


def read_rlds_checked(path, **kw):
    res = rlds.read_rlds(path, **kw)
    assert res.problems == [], res.problems
    return res


def test_rlds_without_a_rate_is_not_read_and_says_how_to_give_one(rlds_file):
    res = rlds.read_rlds(rlds_file)
    assert res.episodes == [] and _reasons(res) == ["no_control_rate"]
    assert "--control-rate HZ" in res.problems[0].detail and str(rlds_file) in res.problems[0].detail


def test_rlds_bad_crc_truncation_and_empty_file(rlds_file, tmp_path):
    data = bytearray(rlds_file.read_bytes())
    bad = tmp_path / "bad" / rlds_file.name
    bad.parent.mkdir()
    data[200] ^= 0xFF  # inside the first payload
    bad.write_bytes(bytes(data))
    res = read_source(bad, control_rate_hz=10.0)
    assert _reasons(res) == ["bad_crc"] and "payload" in res.problems[0].detail and bad.name in res.problems[0].detail
    data = bytearray(rlds_file.read_bytes())
    data[9] ^= 0x01  # the length CRC
    bad.write_bytes(bytes(data))
    assert "length" in read_source(bad).problems[0].detail
    cut = tmp_path / "bad" / "cut.tfrecord-00000-of-00001"
    cut.write_bytes(rlds_file.read_bytes()[:5000])
    res = read_source(cut)
    assert _reasons(res) == ["truncated_tfrecord"] and "cut.tfrecord" in res.problems[0].detail
    empty = tmp_path / "bad" / "empty.tfrecord"
    empty.write_bytes(b"")
    assert _reasons(read_source(empty)) == ["empty_file"]


@pytest.mark.shared
def test_bridge_rlds_real_file(shared_data):
    path = shared_data("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")
    res = read_source(path, control_rate_hz=5.0)
    assert res.problems == []
    assert len(res.episodes) == 25
    assert {e.declared["n_ticks"] for e in res.episodes} == {10}
    assert len({e.instruction for e in res.episodes}) == 4
    e = res.episodes[0]
    assert e.robot == "widowx_250" and e.control_rate_hz == 5.0 and e.action_convention == "ee_delta"
    assert e.state.values.shape == (10, 7) and e.action.values.shape == (10, 7)
    np.testing.assert_array_equal(np.diff(e.state.t_ns), 200_000_000)
    assert set(e.images) == {"image_0", "image_1", "image_2", "image_3"}
    assert all(
        len(c.frames) == 10 and c.encoding == "jpeg" and (c.height, c.width) == (64, 64) for c in e.images.values()
    )
    notes = "\n".join(e.problems)
    assert "camera image_3 is blank" in notes and "camera image_0 is blank" not in notes
    assert "has_image_0 says 0 but 10 image_0 frames are present" in notes
    assert "5 Hz" in notes and "is_last is never set" in notes and "no success label" in notes


@pytest.mark.shared
def test_bridge_records_parse_and_reencode_to_the_same_features(shared_data):
    path = shared_data("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")
    for _, payload in list(iter_tfrecord(path))[:5]:
        ex = parse_example(payload, path)
        again = parse_example(encode_example(ex))
        assert list(again) == list(ex)
        for k, v in ex.items():
            if isinstance(v, list):
                assert again[k] == v
            else:
                assert again[k].dtype == v.dtype
                np.testing.assert_array_equal(again[k], v)


@pytest.mark.shared
def test_bridge_folder_reads_both_shards_and_notes_the_duplicates(shared_data):
    folder = shared_data("bridge_widowx_rlds")
    res = read_source(folder, control_rate_hz=5.0)
    assert res.problems == [] and len(res.episodes) == 50
    val = [e for e in res.episodes if "-val." in e.source.name]
    assert len(val) == 25 and all(any("likely a duplicate episode" in p for p in e.problems) for e in val)


# =============================================================================================
# LeRobot


def _write_mp4(path: Path, n: int, fps: int = 10, size: int = 16) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=fps)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        for i in range(n):
            frame = av.VideoFrame.from_ndarray(np.full((size, size, 3), (i * 10) % 255, np.uint8), format="rgb24")
            for pkt in s.encode(frame):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def _episode_table(ep: int, n: int, fps: int, task_index: int, start_index: int, t0: float = 0.0) -> pa.Table:
    rng = np.random.default_rng(ep)
    return pa.table(
        {
            "observation.state": pa.array(rng.normal(size=(n, 3)).tolist(), pa.list_(pa.float32(), 3)),
            "action": pa.array(rng.normal(size=(n, 2)).tolist(), pa.list_(pa.float32(), 2)),
            "timestamp": pa.array((t0 + np.arange(n) / fps).astype(np.float32)),
            "frame_index": pa.array(np.arange(n), pa.int64()),
            "episode_index": pa.array([ep] * n, pa.int64()),
            "index": pa.array(start_index + np.arange(n), pa.int64()),
            "task_index": pa.array([task_index] * n, pa.int64()),
            "next.done": pa.array([False] * (n - 1) + [True]),
        }
    )


def _features(video_keys: list[str]) -> dict:
    f = {
        "observation.state": {"dtype": "float32", "shape": [3], "names": ["a", "b", "c"]},
        "action": {"dtype": "float32", "shape": [2], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
        "next.done": {"dtype": "bool", "shape": [1]},
    }
    for vk in video_keys:
        f[vk] = {
            "dtype": "video",
            "shape": [16, 16, 3],
            "names": ["height", "width", "channel"],
            "info": {"video.fps": 10},
        }
    return f


def _make_v21(root: Path, lengths=(6, 8, 5), fps: int = 10) -> Path:
    tasks = ["pick the cube", "stack the cubes"]
    info = {
        "codebase_version": "v2.1",
        "robot_type": "so101",
        "fps": fps,
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 2,
        "total_chunks": 1,
        "chunks_size": 1000,
        "total_videos": len(lengths),
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": _features(["observation.images.wrist", "observation.images.top"]),
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(
        "\n".join(json.dumps({"task_index": i, "task": t}) for i, t in enumerate(tasks))
    )
    eps, start = [], 0
    for ep, n in enumerate(lengths):
        eps.append(json.dumps({"episode_index": ep, "tasks": [tasks[ep % 2]], "length": n}))
        p = root / f"data/chunk-000/episode_{ep:06d}.parquet"
        p.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_episode_table(ep, n, fps, ep % 2, start), p)
        _write_mp4(root / f"videos/chunk-000/observation.images.wrist/episode_{ep:06d}.mp4", n, fps)
        start += n
    (root / "meta" / "episodes.jsonl").write_text("\n".join(eps))
    return root


def test_lerobot_v21_synthetic_folder(tmp_path):
    root = _make_v21(tmp_path / "ds")
    (root / "videos/chunk-000/observation.images.wrist/episode_000002.mp4").unlink()  # a missing video file
    assert detect_format(root) == "lerobot"
    res = read_source(root)
    assert res.problems == []
    assert [len(e.state.values) for e in res.episodes] == [6, 8, 5]
    e0, e2 = res.episodes[0], res.episodes[2]
    assert e0.instruction == "pick the cube" and res.episodes[1].instruction == "stack the cubes"
    assert e0.robot == "so101" and e0.control_rate_hz == 10.0 and e0.state.names == ["a", "b", "c"]
    cam = e0.images["observation.images.wrist"]
    assert cam.encoding.startswith("video:") and Path(cam.encoding[len("video:") :]).is_file()
    assert len(cam.frames) == 6 and cam.frame_indices.tolist() == list(range(6))
    np.testing.assert_allclose(cam.frames, np.arange(6) / 10, atol=1e-6)
    assert "declared_video_missing: declared video key observation.images.top has no files" in e0.problems
    assert "observation.images.wrist" not in e2.images
    assert any("video file for observation.images.wrist episode 2 not found" in p for p in e2.problems)
    assert e0.declared == {"n_ticks": 6, "n_frames": 6} and "next.done" in e0.extras


def test_lerobot_bad_metadata_is_a_source_problem(tmp_path):
    root = _make_v21(tmp_path / "ds", lengths=(4,))
    info = json.loads((root / "meta/info.json").read_text())
    (root / "meta/info.json").write_text(json.dumps({**info, "codebase_version": "v1.6"}))
    res = read_source(root)
    assert _reasons(res) == ["unsupported_version"] and "v1.6" in res.problems[0].detail
    (root / "meta/info.json").write_text("{not json")
    assert _reasons(read_source(root)) == ["bad_metadata"]
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "data/chunk-000/episode_000000.parquet").unlink()
    res = read_source(root)
    assert _reasons(res) == ["missing_file"] and res.problems[0].episode_key == "episode_000000"


def _make_v30(root: Path, lengths=(5, 7, 4), fps: int = 10) -> Path:
    """A v3.0 folder as LeRobot 0.6 writes it: one data file, one mp4, episodes back to back."""
    vk = "observation.images.cam"
    info = {
        "codebase_version": "v3.0",
        "fps": fps,
        "robot_type": None,
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 2,
        "chunks_size": 1000,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": _features([vk]),
    }
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(
        pa.table({"task_index": [0, 1], "task": ["open the drawer", "close the drawer"]}), root / "meta/tasks.parquet"
    )
    tables, rows, start, t_from = [], [], 0, 0.0
    for ep, n in enumerate(lengths):
        tables.append(_episode_table(ep, n, fps, ep % 2, start))
        rows.append(
            {
                "episode_index": ep,
                "tasks": [["open the drawer", "close the drawer"][ep % 2]],
                "length": n,
                "data/chunk_index": 0,
                "data/file_index": 0,
                "dataset_from_index": start,
                "dataset_to_index": start + n,
                f"videos/{vk}/chunk_index": 0,
                f"videos/{vk}/file_index": 0,
                f"videos/{vk}/from_timestamp": t_from,
                f"videos/{vk}/to_timestamp": t_from + n / fps,
                "meta/episodes/chunk_index": 0,
                "meta/episodes/file_index": 0,
            }
        )
        start += n
        t_from += n / fps
    (root / "data/chunk-000").mkdir(parents=True)
    pq.write_table(pa.concat_tables(tables), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(rows), root / "meta/episodes/chunk-000/file-000.parquet")
    _write_mp4(root / f"videos/{vk}/chunk-000/file-000.mp4", sum(lengths), fps)
    return root


def test_lerobot_v30_synthetic_folder(tmp_path):
    root = _make_v30(tmp_path / "ds")
    res = read_source(root)
    assert res.problems == []
    assert [len(e.action.values) for e in res.episodes] == [5, 7, 4]
    assert [e.instruction for e in res.episodes] == ["open the drawer", "close the drawer", "open the drawer"]
    cam = res.episodes[1].images["observation.images.cam"]
    assert cam.frame_indices.tolist() == list(range(5, 12))  # frames 5..11 of the shared mp4
    np.testing.assert_allclose(cam.frames, 0.5 + np.arange(7) / 10, atol=1e-6)
    assert not any("frames" in p for e in res.episodes for p in e.problems), res.episodes[0].problems


@pytest.mark.slow
def test_lerobot_v30_written_by_lerobot(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (2,), "names": None},
        "observation.images.cam": {"dtype": "image", "shape": (8, 8, 3), "names": ["height", "width", "channel"]},
    }
    ds = LeRobotDataset.create(repo_id="local/test", root=tmp_path / "lr", fps=10, features=features, use_videos=False)
    for ep, n in enumerate((6, 9)):
        for i in range(n):
            ds.add_frame(
                {
                    "observation.state": np.full(3, i, np.float32),
                    "action": np.full(2, ep, np.float32),
                    "observation.images.cam": np.full((8, 8, 3), 10 * i, np.uint8),
                    "task": f"task {ep}",
                }
            )
        ds.save_episode()
    ds.finalize()
    res = read_lerobot(tmp_path / "lr")
    assert res.problems == []
    assert [len(e.state.values) for e in res.episodes] == [6, 9]
    assert [e.instruction for e in res.episodes] == ["task 0", "task 1"]
    np.testing.assert_array_equal(res.episodes[1].state.values[:, 0], np.arange(9))
    np.testing.assert_array_equal(res.episodes[1].action.values, 1.0)
    assert res.episodes[0].declared["n_ticks"] == 6
    cam = res.episodes[1].images["observation.images.cam"]  # images embedded in the parquet
    assert cam.encoding == "png" and len(cam.frames) == 9
    assert np.asarray(Image.open(io.BytesIO(cam.frames[3])))[0, 0, 0] == 30


@pytest.mark.shared
def test_gr1_lerobot_v2_real_folder(shared_data):
    root = shared_data("gr1_sim_picknplace_lerobot_v2")
    res = read_source(root)
    assert res.problems == []
    assert len(res.episodes) == 5
    assert sum(len(e.state.values) for e in res.episodes) == 2096
    assert len({e.instruction for e in res.episodes}) == 5
    for e in res.episodes:
        assert e.robot == "GR1ArmsOnly" and e.control_rate_hz == 20.0
        assert e.state.values.shape[1] == 44 and e.action.values.shape[1] == 44
        assert "declared_video_missing: declared video key observation.images.egoview has no files" in e.problems
        assert set(e.images) == {"observation.images.ego_view"}
        cam = e.images["observation.images.ego_view"]
        assert Path(cam.encoding[len("video:") :]).is_file() and (cam.height, cam.width) == (256, 256)
        assert len(cam.frames) == len(e.state.values) == e.declared["n_ticks"]
        assert any("offset +0.0500s" in p for p in e.problems)  # rows start one frame after the video
        assert cam.frame_indices[0] == 0 and cam.frame_indices[-1] == len(cam.frames) - 1
    assert any("data_path" in p for p in res.episodes[1].problems)  # chunk-{episode_index} template


# =============================================================================================
# ROS 2 MCAP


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
                data = b"\x00garbage" if i == bad_image_at else _jpeg(_noise(i))
                w.write_message(
                    "/wrist/image/compressed",
                    sch["sensor_msgs/msg/CompressedImage"],
                    {"header": hdr, "format": "jpeg", "data": data},
                    log_time=t + 5_000_000,
                )
            if i < 3:
                img = _noise(50 + i, 8)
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


MAPPING_YAML = """
robot: xarm7
control_rate_hz: 10
action_convention: joint_position
topics:
  /joint_states: {feature: observation.state, fields: [position]}
  /joint_command: {feature: action, joints: [j1, j2, j3]}
  /wrist/image/compressed: {feature: observation.images.wrist}
  /top/image_raw: {feature: observation.images.top}
  /tf: {feature: ee_pose, child_frame: tool0}
  /ee_pose: {feature: extras.pose_topic}
  /instruction: {feature: instruction}
"""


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
    np.testing.assert_array_equal(top.frames[1], _noise(51, 8))  # bgr8 converted to rgb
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
        for i, data in enumerate([_jpeg(_noise(1)), _jpeg(_noise(2))[:40]]):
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
    assert _reasons(res) == ["truncated_mcap"] and "cut.mcap" in res.problems[0].detail
    # Flip a byte inside a message of an uncompressed chunk: the chunk CRC catches it.
    plain = _write_ros2(tmp_path / "plain.mcap", compression=CompressionType.NONE)
    raw = bytearray(plain.read_bytes())
    pos = raw.find(b"stack the red cube")
    raw[pos] ^= 0x20
    flipped = tmp_path / "flipped.mcap"
    flipped.write_bytes(bytes(raw))
    res = read_source(flipped)
    assert _reasons(res) == ["bad_crc"] and "flipped.mcap" in res.problems[0].detail
    (tmp_path / "empty.mcap").write_bytes(b"")
    assert _reasons(read_source(tmp_path / "empty.mcap")) == ["empty_file"]
    (tmp_path / "text.mcap").write_text("hello")
    assert _reasons(read_source(tmp_path / "text.mcap")) == ["not_mcap"]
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
    assert _reasons(res) == ["bad_field"] and "/joint_states" in res.problems[0].detail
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
    assert _reasons(res) == ["undecodable_schema"]
    assert "odd_schema.mcap" in res.problems[0].detail and "/odd" in res.problems[0].detail
    assert "my_pkg/msg/Odd" in res.problems[0].detail
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = McapWriter(f)
        w.start(profile="someone-else", library="test")
        w.finish()
    assert _reasons(read_source(other)) == ["unknown_format"]


def test_load_mapping_errors_name_the_file_and_the_key(tmp_path):
    p = tmp_path / "m.yaml"
    with pytest.raises(MappingError, match="m.yaml: mapping file not found"):
        load_mapping(p)
    cases = {
        "topics: [a, b": "not valid YAML at line",
        "- a\n- b\n": "must be a YAML mapping",
        "robots: x\n": r"unknown top-level key\(s\) \['robots'\]",
        "control_rate_hz: -3\n": "'control_rate_hz' must be a positive number, got -3",
        "topics: {/js: {feature: joints}}\n": "topic '/js': 'feature' must be one of",
        "topics: {/js: {feature: action, fields: [pose..x]}}\n": "field path 'pose..x' is not of the form",
        "topics: {/js: {feature: action, field: [x]}}\n": r"unknown key\(s\) \['field'\]",
        "topics: {/a: observation.state, /b: observation.state}\n": "mapped from several topics",
        "topics: {/a: {feature: action, stamp: wall}}\n": "'stamp' must be one of",
        "action_convention: torque\n": "'action_convention' must be one of",
    }
    for text, message in cases.items():
        p.write_text(text)
        with pytest.raises(MappingError, match=message):
            load_mapping(p)
    p.write_text(MAPPING_YAML)
    m = load_mapping(p)
    assert m.robot == "xarm7" and len(m.topics) == 7 and m.for_feature("ee_pose")[0].child_frame == "tool0"
    assert parse_mapping(None).topics == ()
    res = read_source(tmp_path / "missing.mcap", mapping=tmp_path / "nope.yaml")
    assert _reasons(res) == ["missing_file"]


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
    assert _reasons(res) == ["undecodable_schema"]
    detail = res.problems[0].detail
    assert "topics_and_services.mcap" in detail and "/add_two_ints/_service_event" in detail
    assert "example_interfaces/srv/AddTwoInts_Event" in detail
    (e,) = res.episodes  # the other topics are still counted
    assert e.declared["message_counts"]["/parameter_events"] == 7


# =============================================================================================
# own schema and the common entry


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
    assert _reasons(res) == ["truncated_mcap"] and "cut.mcap" in res.problems[0].detail
    raw = bytearray(data)
    for k in range(len(raw) // 3, len(raw) // 3 + 64):  # damage the middle of the (zstd) data section
        raw[k] ^= 0x5A
    (tmp_path / "damaged.mcap").write_bytes(bytes(raw))
    res = read_source(tmp_path / "damaged.mcap")
    assert res.episodes == [] and _reasons(res)[0] in ("bad_crc", "corrupt_mcap")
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
    assert _reasons(read_source(tmp_path / "bare.mcap")) == ["missing_metadata"]
    with pytest.raises(MappingError) as err:
        parse_mapping({"robots": "x"})
    assert err.value.reason == "bad_mapping"
    assert _reasons(read_source(tmp_path / "cut.mcap")) == ["truncated_mcap"]


def test_read_source_unknown_missing_and_empty(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    res = read_source(tmp_path / "notes.txt")
    assert _reasons(res) == ["unknown_format"] and "notes.txt" in res.problems[0].detail
    assert _reasons(read_source(tmp_path / "gone.mcap")) == ["missing_file"]
    (tmp_path / "zero.bin").write_bytes(b"")
    assert _reasons(read_source(tmp_path / "zero.bin")) == ["empty_file"]
    (tmp_path / "sub").mkdir()
    assert _reasons(read_source(tmp_path / "sub")) == ["unknown_format"]
