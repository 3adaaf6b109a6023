"""The RLDS reader (``assets.readers.rlds``): synthetic TFRecord shards and the real Bridge shards."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from reader_encoders import encode_example, jpeg, noise, reasons, write_tfrecord

from assets.readers import rlds
from assets.readers.sources import read_source


def test_bad_protobuf_record_is_a_problem_naming_the_record(tmp_path):
    path = tmp_path / "x.tfrecord-00000-of-00001"
    good = encode_example({"steps/action": np.zeros(14, np.float32), "steps/is_first": np.array([1, 0])})
    write_tfrecord(path, [good, b"\x0a\x05\x0a"])
    res = rlds.read_rlds(path, control_rate_hz=10.0)
    assert len(res.episodes) == 1 and reasons(res) == ["bad_protobuf"]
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
    cam0 = [jpeg(noise(seed * 100 + i)) for i in range(n)]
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
            "steps/observation/image_1": [jpeg(0)] * n,  # a blank camera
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
    assert res.episodes == [] and reasons(res) == ["no_control_rate"]
    assert "--control-rate HZ" in res.problems[0].detail and str(rlds_file) in res.problems[0].detail


def test_rlds_bad_crc_truncation_and_empty_file(rlds_file, tmp_path):
    data = bytearray(rlds_file.read_bytes())
    bad = tmp_path / "bad" / rlds_file.name
    bad.parent.mkdir()
    data[200] ^= 0xFF  # inside the first payload
    bad.write_bytes(bytes(data))
    res = read_source(bad, control_rate_hz=10.0)
    assert reasons(res) == ["bad_crc"] and "payload" in res.problems[0].detail and bad.name in res.problems[0].detail
    data = bytearray(rlds_file.read_bytes())
    data[9] ^= 0x01  # the length CRC
    bad.write_bytes(bytes(data))
    assert "length" in read_source(bad).problems[0].detail
    cut = tmp_path / "bad" / "cut.tfrecord-00000-of-00001"
    cut.write_bytes(rlds_file.read_bytes()[:5000])
    res = read_source(cut)
    assert reasons(res) == ["truncated_tfrecord"] and "cut.tfrecord" in res.problems[0].detail
    empty = tmp_path / "bad" / "empty.tfrecord"
    empty.write_bytes(b"")
    assert reasons(read_source(empty)) == ["empty_file"]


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
def test_bridge_folder_reads_both_shards_and_notes_the_duplicates(shared_data):
    folder = shared_data("bridge_widowx_rlds")
    res = read_source(folder, control_rate_hz=5.0)
    assert res.problems == [] and len(res.episodes) == 50
    val = [e for e in res.episodes if "-val." in e.source.name]
    assert len(val) == 25 and all(any("likely a duplicate episode" in p for p in e.problems) for e in val)
