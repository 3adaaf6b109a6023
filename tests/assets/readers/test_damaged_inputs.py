"""Nothing lost on a damaged file: real Bridge RLDS and GR-1 LeRobot samples, damaged in tmp_path.

- TFRecord: a bad payload CRC quarantines that record alone and reading resumes at the next
  one; damaged framing (length CRC, truncation) ends the file, keeping the records before it.
- RLDS control rate: from the dataset, else ``control_rate_hz``, else a ``no_control_rate``
  problem naming the file (never an assumed rate).
- LeRobot: declared video keys without files and totals that disagree keep every episode,
  each flagged, with one dataset-level line per quirk.

The samples under ../shared are only read (``shared_data`` skips without them); every damaged
copy lives in ``tmp_path``.
"""

from __future__ import annotations

import json
import shutil
import stat
import struct
from pathlib import Path

import numpy as np
import pytest
from reader_encoders import encode_example

from assets.core.types import ReadResult
from assets.readers.lerobot_local import read_lerobot
from assets.readers.rlds import read_rlds
from assets.readers.tfrecord import HEADER_BYTES, TFRecordError, iter_records, iter_tfrecord, masked_crc32c

BRIDGE = ("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")
GR1 = "gr1_sim_picknplace_lerobot_v2"
N_BRIDGE = 25
VIDEO_FLAG = "declared_video_missing: declared video key observation.images.egoview has no files"


def _keys(res: ReadResult) -> list[str]:
    return [e.episode_key for e in res.episodes]


def _all_keys(n: int) -> list[str]:
    return [f"episode_{i:06d}" for i in range(n)]


def _reasons(res: ReadResult) -> list[str]:
    return [p.reason for p in res.problems]


# =============================================================================================
# Bridge RLDS, damaged copies


@pytest.fixture
def bridge(shared_data, tmp_path) -> Path:
    """A copy of the Bridge train shard with its dataset_info.json and features.json, in tmp_path."""
    src = shared_data(*BRIDGE)
    dst = tmp_path / "bridge" / src.name
    dst.parent.mkdir()
    for f in (src, src.parent / "dataset_info.json", src.parent / "features.json"):
        shutil.copyfile(f, dst.parent / f.name)
    return dst


@pytest.fixture
def offsets(bridge) -> list[tuple[int, int]]:
    """(byte offset, payload length) of every record of the Bridge shard."""
    return [(r.offset, len(r.payload)) for r in iter_records(bridge)]


def _flip(path: Path, pos: int) -> None:
    data = bytearray(path.read_bytes())
    data[pos] ^= 0x40
    path.write_bytes(bytes(data))


@pytest.mark.shared
def test_bridge_shard_frames_25_clean_records(offsets):
    assert len(offsets) == N_BRIDGE
    assert offsets[0][0] == 0
    assert all(a + HEADER_BYTES + n + 4 == b for (a, n), (b, _) in zip(offsets, offsets[1:]))


@pytest.mark.shared
@pytest.mark.parametrize("k", [0, 11, N_BRIDGE - 1])
def test_bad_payload_crc_quarantines_that_record_alone(bridge, offsets, k):
    offset, length = offsets[k]
    _flip(bridge, offset + HEADER_BYTES + length // 2)
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert _reasons(res) == ["bad_crc"]
    (p,) = res.problems
    assert p.episode_key == f"episode_{k:06d}" and p.source == bridge
    assert p.detail.startswith(f"{bridge}: record {k} at byte {offset}: bad CRC32C of the record payload")
    assert f"byte {offset + HEADER_BYTES + length + 4}" in p.detail  # where reading resumed
    # The other 24 episodes are read, under the keys they have in the undamaged file.
    assert _keys(res) == [key for key in _all_keys(N_BRIDGE) if key != p.episode_key]


@pytest.mark.shared
def test_bad_payload_crc_keeps_the_other_episodes_unchanged(bridge, offsets, shared_data):
    k = 7
    reference = {e.episode_key: e for e in read_rlds(shared_data(*BRIDGE), control_rate_hz=5.0).episodes}
    offset, length = offsets[k]
    _flip(bridge, offset + HEADER_BYTES + 100)
    res = read_rlds(bridge, control_rate_hz=5.0)
    assert _reasons(res) == ["bad_crc"] and len(res.episodes) == N_BRIDGE - 1
    for e in res.episodes:
        ref = reference[e.episode_key]
        np.testing.assert_array_equal(e.state.values, ref.state.values)
        np.testing.assert_array_equal(e.action.values, ref.action.values)
        assert e.instruction == ref.instruction and e.declared == ref.declared
    # A bad payload CRC field (not the payload) is the same damage: that record only.
    _flip(bridge, offset + HEADER_BYTES + 100)  # undo
    _flip(bridge, offset + HEADER_BYTES + length + 2)
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert _reasons(res) == ["bad_crc"] and res.problems[0].episode_key == f"episode_{k:06d}"
    assert len(res.episodes) == N_BRIDGE - 1


@pytest.mark.shared
def test_two_bad_payloads_are_two_problems(bridge, offsets):
    for k in (3, 4):
        _flip(bridge, offsets[k][0] + HEADER_BYTES + 10)
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert [(p.reason, p.episode_key) for p in res.problems] == [
        ("bad_crc", "episode_000003"),
        ("bad_crc", "episode_000004"),
    ]
    assert len(res.episodes) == N_BRIDGE - 2


@pytest.mark.shared
def test_bad_length_crc_ends_the_file_keeping_the_records_before_it(bridge, offsets):
    k = 9
    offset = offsets[k][0]
    _flip(bridge, offset + 8)  # the masked CRC32C of the length
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert _keys(res) == _all_keys(k)
    (p,) = res.problems
    assert p.reason == "bad_crc" and p.episode_key is None
    # The error's own message first, then where the file ended for the reader.
    assert p.detail.startswith(f"{bridge}: bad CRC32C of the record length at byte {offset} (record {k})")
    assert f"the {k} record(s) before it of the 25 dataset_info.json declares for this shard were read" in p.detail
    # A damaged length itself fails the same check.
    _flip(bridge, offset + 8)
    _flip(bridge, offset + 1)
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert _keys(res) == _all_keys(k) and _reasons(res) == ["bad_crc"] and "length" in res.problems[0].detail


@pytest.mark.shared
@pytest.mark.parametrize(
    ("where", "message"),
    [
        (lambda off, n: off + HEADER_BYTES + n // 2, "truncated record: length"),  # mid-payload
        (lambda off, n: off + 5, "truncated record header (5 of 12 bytes)"),  # mid-header
        (lambda off, n: off + HEADER_BYTES + n + 2, "truncated record: length"),  # inside the payload CRC
    ],
)
def test_truncated_file_keeps_the_records_before_the_cut(bridge, offsets, where, message):
    k = 15
    offset, length = offsets[k]
    cut = where(offset, length)
    bridge.write_bytes(bridge.read_bytes()[:cut])
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert _keys(res) == _all_keys(k)
    (p,) = res.problems
    assert p.reason == "truncated_tfrecord" and p.source == bridge
    assert p.detail.startswith(f"{bridge}: {message}") and f"at byte {offset} (record {k})" in p.detail
    assert "were read" in p.detail


@pytest.mark.shared
def test_cut_at_a_record_boundary_is_a_count_mismatch_not_a_framing_error(bridge, offsets):
    bridge.write_bytes(bridge.read_bytes()[: offsets[20][0]])
    res = read_rlds(bridge, control_rate_hz=5.0, check_images=False)
    assert _keys(res) == _all_keys(20) and _reasons(res) == ["count_mismatch"]
    assert "declares 25 episodes in this shard, the file holds 20 records" in res.problems[0].detail


# =============================================================================================
# A TFRecord built here: the boundary cases


def _frame(payload: bytes, bad_payload_crc: bool = False) -> bytes:
    head = struct.pack("<Q", len(payload))
    crc = masked_crc32c(payload) ^ (1 if bad_payload_crc else 0)
    return head + struct.pack("<I", masked_crc32c(head)) + payload + struct.pack("<I", crc)


def _toy_episode(n: int, seed: int, **meta) -> bytes:
    rng = np.random.default_rng(seed)
    feats = {
        "steps/observation/state": rng.normal(size=n * 7).astype(np.float32),
        "steps/action": rng.normal(size=n * 7).astype(np.float32),
        "steps/is_first": np.array([1] + [0] * (n - 1)),
    }
    feats.update({f"episode_metadata/{k}": np.asarray(v) for k, v in meta.items()})
    return encode_example(feats)


def _write(path: Path, frames: list[bytes]) -> Path:
    path.write_bytes(b"".join(frames))
    return path


def test_last_record_bad_payload_crc_is_quarantined_and_the_file_ends_cleanly(tmp_path):
    payloads = [_toy_episode(4 + i, i) for i in range(3)]
    path = _write(
        tmp_path / "toy.tfrecord-00000-of-00001",
        [_frame(payloads[0]), _frame(payloads[1]), _frame(payloads[2], bad_payload_crc=True)],
    )
    records = list(iter_records(path))
    assert [(r.index, r.error is None) for r in records] == [(0, True), (1, True), (2, False)]
    assert records[2].payload == payloads[2] and records[2].end == path.stat().st_size
    assert records[2].error.reason == "bad_crc" and records[2].error.offset == records[1].end
    assert records[2].error.index == 2
    # iter_tfrecord keeps its behaviour: it raises at the first damaged record ...
    got = []
    with pytest.raises(TFRecordError, match="bad CRC32C of the record payload"):
        for offset, _ in iter_tfrecord(path):
            got.append(offset)
    assert got == [0, records[1].offset]
    # ... and check_crc=False reads every payload as it is.
    assert [p for _, p in iter_tfrecord(path, check_crc=False)] == payloads
    res = read_rlds(path, control_rate_hz=10.0)
    assert _keys(res) == ["episode_000000", "episode_000001"]
    assert [(p.reason, p.episode_key) for p in res.problems] == [("bad_crc", "episode_000002")]
    assert f"record 2 at byte {records[2].offset}" in res.problems[0].detail


def test_first_record_bad_and_a_lone_bad_record(tmp_path):
    good, bad = _toy_episode(5, 1), _toy_episode(5, 2)
    path = _write(tmp_path / "a.tfrecord", [_frame(bad, bad_payload_crc=True), _frame(good)])
    res = read_rlds(path, control_rate_hz=10.0)
    assert _keys(res) == ["episode_000001"] and _reasons(res) == ["bad_crc"]
    path = _write(tmp_path / "b.tfrecord", [_frame(bad, bad_payload_crc=True)])
    res = read_rlds(path, control_rate_hz=10.0)
    assert res.episodes == [] and _reasons(res) == ["bad_crc"] and "record 0 at byte 0" in res.problems[0].detail


def test_trailing_garbage_after_good_records_ends_the_file_there(tmp_path):
    frames = [_frame(_toy_episode(4, i)) for i in range(2)]
    path = _write(tmp_path / "c.tfrecord", [*frames, b"\x00\x01\x02"])
    res = read_rlds(path, control_rate_hz=10.0)
    assert _keys(res) == ["episode_000000", "episode_000001"]
    assert _reasons(res) == ["truncated_tfrecord"]
    assert f"at byte {len(frames[0]) + len(frames[1])} (record 2)" in res.problems[0].detail


# =============================================================================================
# RLDS control rate


@pytest.mark.shared
def test_no_control_rate_is_one_problem_naming_the_file(shared_data):
    path = shared_data(*BRIDGE)
    res = read_rlds(path)
    assert res.episodes == [] and _reasons(res) == ["no_control_rate"]
    (p,) = res.problems
    assert p.source == path and p.episode_key is None and p.detail.startswith(f"{path}: ")
    assert "pass --control-rate HZ" in p.detail and "BridgeData V2 is published at 5 Hz" in p.detail
    assert "25 episode(s)" in p.detail


@pytest.mark.shared
def test_control_rate_from_the_caller(shared_data):
    res = read_rlds(shared_data(*BRIDGE), control_rate_hz=5.0)
    assert res.problems == [] and len(res.episodes) == N_BRIDGE
    for e in res.episodes:
        assert e.control_rate_hz == 5.0
        np.testing.assert_array_equal(e.state.t_ns, np.arange(10) * 200_000_000)  # 0, 0.2 s, ...
        np.testing.assert_array_equal(e.images["image_0"].t_ns, e.state.t_ns)
        assert any(p.startswith("control rate 5 Hz from --control-rate") for p in e.problems)
        assert not any("differs from the published" in p for p in e.problems)
        assert e.robot == "widowx_250" and e.action_convention == "ee_delta"  # still from KNOWN_DATASETS
    e = read_rlds(shared_data(*BRIDGE), control_rate_hz=10.0, check_images=False).episodes[0]
    np.testing.assert_array_equal(np.diff(e.state.t_ns), 100_000_000)
    assert any("differs from the published one: BridgeData V2 is published at 5 Hz" in p for p in e.problems)


@pytest.mark.shared
def test_a_rate_the_dataset_records_wins_over_the_caller(bridge):
    info_path = bridge.parent / "dataset_info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps({**info, "control_rate_hz": 4}))
    for given in (None, 5.0):
        res = read_rlds(bridge, control_rate_hz=given, check_images=False)
        assert res.problems == [] and len(res.episodes) == N_BRIDGE
        e = res.episodes[0]
        assert e.control_rate_hz == 4.0 and np.diff(e.state.t_ns)[0] == 250_000_000
        assert any(p.startswith("control rate 4 Hz from dataset_info.json (control_rate_hz)") for p in e.problems)
        assert any("--control-rate 5 Hz ignored" in p for p in e.problems) == (given is not None)
    info_path.write_text(json.dumps(info))
    (bridge.parent / "metadata.json").write_text(json.dumps({"control_frequency": 5}))
    e = read_rlds(bridge, check_images=False).episodes[0]
    assert e.control_rate_hz == 5.0 and any("from metadata.json (control_frequency)" in p for p in e.problems)
    (bridge.parent / "metadata.json").write_text(json.dumps({"fps": 0}))
    res = read_rlds(bridge, check_images=False)
    assert res.episodes == [] and _reasons(res) == ["bad_metadata"] and "fps=0" in res.problems[0].detail


def test_episode_metadata_rate_and_missing_rates(tmp_path):
    path = _write(
        tmp_path / "r.tfrecord",
        [_frame(_toy_episode(4, 0, control_rate_hz=[15.0])), _frame(_toy_episode(4, 1))],
    )
    res = read_rlds(path)  # episode 0 records its rate; episode 1 has none
    assert _keys(res) == ["episode_000000"] and _reasons(res) == ["no_control_rate"]
    assert "no control rate for 1 episode(s)" in res.problems[0].detail and str(path) in res.problems[0].detail
    assert "published" not in res.problems[0].detail  # not a dataset in KNOWN_DATASETS: no hint
    e = res.episodes[0]
    assert e.control_rate_hz == 15.0 and any("from episode_metadata/control_rate_hz" in p for p in e.problems)
    res = read_rlds(path, control_rate_hz=10.0)
    assert res.problems == [] and [e.control_rate_hz for e in res.episodes] == [15.0, 10.0]
    with pytest.raises(ValueError, match="control_rate_hz must be a positive number"):
        read_rlds(path, control_rate_hz=0.0)


@pytest.mark.shared
def test_no_rate_and_a_damaged_record_are_both_reported(bridge, offsets):
    _flip(bridge, offsets[2][0] + HEADER_BYTES + 10)
    res = read_rlds(bridge)
    assert res.episodes == [] and _reasons(res) == ["bad_crc", "no_control_rate"]
    assert "24 episode(s)" in res.problems[1].detail


# =============================================================================================
# LeRobot GR-1, copied and edited


@pytest.fixture
def gr1(shared_data, tmp_path) -> Path:
    """A writable copy of the GR-1 LeRobot v2.0 sample (the shared files are read-only)."""
    dst = tmp_path / "gr1"
    shutil.copytree(shared_data(GR1), dst, copy_function=shutil.copyfile)
    for p in [dst, *dst.rglob("*")]:
        p.chmod(p.stat().st_mode | stat.S_IWUSR)
    return dst


def _edit_info(root: Path, **changes) -> None:
    p = root / "meta" / "info.json"
    p.write_text(json.dumps({**json.loads(p.read_text()), **changes}, indent=2))


def _flags(res: ReadResult, kind: str) -> list[list[str]]:
    return [[p for p in e.problems if p.startswith(kind + ": ")] for e in res.episodes]


@pytest.mark.shared
def test_gr1_declared_video_without_files_keeps_every_episode(gr1):
    res = read_lerobot(gr1)
    assert res.problems == [] and _keys(res) == _all_keys(5)
    assert _flags(res, "declared_video_missing") == [[VIDEO_FLAG]] * 5  # once per episode, no per-episode echo
    for e in res.episodes:
        assert set(e.images) == {"observation.images.ego_view"}  # the camera that has files is kept
    assert f"declared_video_missing: {gr1}: declared video key observation.images.egoview has no files" in res.notes
    # The sample's own totals quirks: total_chunks 0 and total_videos 2 for 5 mp4 files.
    assert _flags(res, "declared_totals_mismatch")[0] == [
        "declared_totals_mismatch: info.json declares total_chunks=0; 5 episodes of 1000 a chunk need 1",
        "declared_totals_mismatch: info.json declares total_videos=2; the folder has 5 mp4 files",
    ]
    assert len(res.notes) == 3 and all(f": {gr1}: " in n for n in res.notes)


@pytest.mark.shared
def test_gr1_totals_that_disagree_are_flagged_not_quarantined(gr1):
    _edit_info(gr1, total_episodes=7, total_frames=3000, total_tasks=9, total_chunks=1, total_videos=5)
    res = read_lerobot(gr1)
    assert res.problems == [] and _keys(res) == _all_keys(5)
    expected = [
        "declared_totals_mismatch: info.json declares total_episodes=7; the episode index lists 5 episodes",
        "declared_totals_mismatch: info.json declares total_tasks=9; the tasks table lists 6 tasks",
        "declared_totals_mismatch: info.json declares total_frames=3000; the episodes' lengths add up to 2096 frames",
    ]
    assert _flags(res, "declared_totals_mismatch") == [expected] * 5
    totals = [n for n in res.notes if n.startswith("declared_totals_mismatch: ")]
    assert len(totals) == 3 and all(str(gr1) in n for n in totals)
    assert sum(len(e.state.values) for e in res.episodes) == 2096
    # A total that is not a number is flagged too, never a reason to drop the folder.
    _edit_info(gr1, total_episodes=5, total_frames="lots", total_tasks=6)
    res = read_lerobot(gr1)
    assert res.problems == [] and len(res.episodes) == 5
    assert _flags(res, "declared_totals_mismatch")[0] == [
        "declared_totals_mismatch: info.json declares total_frames='lots', not a count; "
        "the episodes' lengths add up to 2096 frames"
    ]
    # Totals that agree: no flag.
    _edit_info(gr1, total_frames=2096)
    assert _flags(read_lerobot(gr1), "declared_totals_mismatch") == [[]] * 5


@pytest.mark.shared
def test_gr1_one_missing_video_file_flags_that_episode_only(gr1):
    (gr1 / "videos/chunk-000/observation.images.ego_view/episode_000002.mp4").unlink()
    res = read_lerobot(gr1)
    assert res.problems == [] and _keys(res) == _all_keys(5)
    flags = _flags(res, "declared_video_missing")
    assert flags[2] == [
        VIDEO_FLAG,
        "declared_video_missing: video file for observation.images.ego_view episode 2 not found",
    ]
    assert all(f == [VIDEO_FLAG] for i, f in enumerate(flags) if i != 2)
    assert "observation.images.ego_view" not in res.episodes[2].images
    assert all("observation.images.ego_view" in e.images for i, e in enumerate(res.episodes) if i != 2)


@pytest.mark.shared
def test_gr1_without_any_video_keeps_every_episode(gr1):
    shutil.rmtree(gr1 / "videos")
    res = read_lerobot(gr1)
    assert res.problems == [] and _keys(res) == _all_keys(5)
    both = [
        "declared_video_missing: declared video key observation.images.egoview has no files",
        "declared_video_missing: declared video key observation.images.ego_view has no files",
    ]
    assert _flags(res, "declared_video_missing") == [both] * 5
    assert all(e.images == {} and e.state is not None for e in res.episodes)
    assert sum(n.startswith("declared_video_missing: ") for n in res.notes) == 2
