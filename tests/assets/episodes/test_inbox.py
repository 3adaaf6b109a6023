"""The inbox's pure steps on their boundaries: what is a candidate, when it is settled, its key, the
cursor, counting and the retraining threshold; and one recording's quarantine, for real."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest

from assets.episodes.inbox import (
    QUARANTINE_DIR,
    QUARANTINE_REPORT,
    InboxCursor,
    InboxSpec,
    Observation,
    Outcome,
    RecordingNotFoundError,
    accepted_recordings,
    candidate_kind,
    content_digest,
    count_outcomes,
    find_recording,
    ingest_recording,
    key_stem,
    partition_key,
    plan_tick,
    rebuild_skip_reason,
    retrain_batch,
    scan_inbox,
    signature,
)
from assets.episodes.ingest import IngestConfig

T0 = 1_700_000_000.0
KEY_RE = re.compile(r"^[A-Za-z0-9._-]+-[0-9a-f]{16}$")


def _file(path: Path, data: bytes = b"\x89MCAP0\r\n" + b"x" * 100, mtime: float | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    if mtime is not None:
        os.utime(path, (mtime, mtime))
    return path


def _lerobot(folder: Path) -> Path:
    _file(folder / "meta" / "info.json", b"{}")
    _file(folder / "data" / "chunk-000" / "file-000.parquet", b"p" * 50)
    return folder


def _tick(cursor, folder, now, settle_s=10.0, **kw):
    return plan_tick(cursor, scan_inbox(folder), now, settle_s, **kw)


# --- candidates ----------------------------------------------------------------------------------
def test_candidates_are_recordings_directly_in_the_inbox(tmp_path):
    _file(tmp_path / "a.mcap")
    _file(tmp_path / "bridge.tfrecord-00000-of-00001")
    _lerobot(tmp_path / "my_lerobot")
    bag = tmp_path / "bag_01"
    _file(bag / "metadata.yaml", b"rosbag2_bagfile_information:\n  version: 4\n")
    _file(bag / "bag_01_0.mcap")
    # Not candidates: temporary and hidden names, other files, a folder that is no dataset (yet),
    # the quarantine folder, anything nested below a plain folder.
    _file(tmp_path / ".a.mcap.XYZ123")
    _file(tmp_path / "b.mcap.part")
    _file(tmp_path / "c.tfrecord-00000.tmp")
    _file(tmp_path / "notes.txt")
    _file(tmp_path / "copying" / "meta" / "stats.json")
    _file(tmp_path / "nested" / "d.mcap")
    _file(tmp_path / QUARANTINE_DIR / "k-0000" / "e.mcap")
    found = {c.name: c.kind for c in scan_inbox(tmp_path)}
    assert found == {
        "a.mcap": "mcap",
        "bridge.tfrecord-00000-of-00001": "rlds",
        "my_lerobot": "lerobot",
        "bag_01": "rosbag2",
    }
    assert scan_inbox(tmp_path / "missing") == []
    assert candidate_kind(tmp_path / "copying") is None


def test_folder_signature_covers_every_file_inside(tmp_path):
    ds = _lerobot(tmp_path / "ds")
    size, newest, n = signature(ds)
    assert (size, n) == (52, 2) and newest == max(p.stat().st_mtime_ns for p in ds.rglob("*") if p.is_file())
    _file(ds / "videos" / "x.mp4", b"v", mtime=T0)  # an older file still changes the size and count
    assert signature(ds)[0] == 53 and signature(ds)[2] == 3


# --- settling ------------------------------------------------------------------------------------
def test_settled_exactly_at_settle_s_and_not_a_moment_before(tmp_path):
    _file(tmp_path / "a.mcap")
    p1 = _tick(InboxCursor(), tmp_path, T0)
    assert p1.new == [] and p1.waiting == ["a.mcap"] and p1.cursor.seen["a.mcap"].since == T0
    p2 = _tick(p1.cursor, tmp_path, T0 + 9.999)
    assert p2.new == [] and p2.waiting == ["a.mcap"]
    p3 = _tick(p2.cursor, tmp_path, T0 + 10.0)
    ((key, name),) = p3.new
    assert name == "a.mcap" and key == partition_key("a.mcap", content_digest(tmp_path / "a.mcap"))
    assert p3.cursor.seen["a.mcap"].key == key and key in p3.cursor.requested
    # Requested once, never again (the same file on later ticks is known).
    p4 = _tick(p3.cursor, tmp_path, T0 + 100)
    assert p4.new == [] and p4.known == ["a.mcap"]


def test_settle_zero_still_needs_two_observations(tmp_path):
    _file(tmp_path / "a.mcap")
    p1 = _tick(InboxCursor(), tmp_path, T0, settle_s=0)
    assert p1.new == []
    assert len(_tick(p1.cursor, tmp_path, T0, settle_s=0).new) == 1


def test_a_file_still_being_written_restarts_its_settle_time(tmp_path):
    f = _file(tmp_path / "a.mcap", b"x" * 10)
    p = _tick(InboxCursor(), tmp_path, T0)
    with open(f, "ab") as fh:  # the writer appends more
        fh.write(b"y" * 10)
    p = _tick(p.cursor, tmp_path, T0 + 15)
    assert p.new == [] and p.cursor.seen["a.mcap"].since == T0 + 15
    assert _tick(p.cursor, tmp_path, T0 + 24.9).new == []
    assert len(_tick(p.cursor, tmp_path, T0 + 25).new) == 1


def test_a_folder_still_growing_is_not_settled_until_its_newest_file_is(tmp_path):
    ds = _lerobot(tmp_path / "ds")
    p = _tick(InboxCursor(), tmp_path, T0)
    _file(ds / "videos" / "chunk-000" / "file-000.mp4", b"v" * 10)  # the copy goes on
    p = _tick(p.cursor, tmp_path, T0 + 11)
    assert p.new == [] and p.waiting == ["ds"]
    # The same file rewritten with the same size: its newer mtime still counts as a change.
    v = ds / "videos" / "chunk-000" / "file-000.mp4"
    st = v.stat()
    os.utime(v, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    p = _tick(p.cursor, tmp_path, T0 + 22)
    assert p.new == [] and p.cursor.seen["ds"].since == T0 + 22
    ((key, name),) = _tick(p.cursor, tmp_path, T0 + 32).new
    assert name == "ds" and key.startswith("ds-")


def test_at_most_max_new_per_tick_the_rest_wait(tmp_path):
    for i in range(5):
        _file(tmp_path / f"r{i}.mcap", bytes([i]) * 20)
    p = _tick(InboxCursor(), tmp_path, T0)
    p = _tick(p.cursor, tmp_path, T0 + 10, max_new=2)
    assert [n for _, n in p.new] == ["r0.mcap", "r1.mcap"] and p.waiting == ["r2.mcap", "r3.mcap", "r4.mcap"]
    p = _tick(p.cursor, tmp_path, T0 + 20, max_new=2)
    assert [n for _, n in p.new] == ["r2.mcap", "r3.mcap"]


# --- keys ----------------------------------------------------------------------------------------
def test_same_name_other_content_is_a_new_key_same_content_another_name_a_duplicate(tmp_path):
    f = _file(tmp_path / "a.mcap", b"first" * 10)
    p = _tick(InboxCursor(), tmp_path, T0)
    p = _tick(p.cursor, tmp_path, T0 + 10)
    ((k1, _),) = p.new
    _file(f, b"other" * 10)  # replaced: same name and size, other content and mtime
    p = _tick(p.cursor, tmp_path, T0 + 20)
    assert p.new == []
    p = _tick(p.cursor, tmp_path, T0 + 30)
    ((k2, _),) = p.new
    assert k1 != k2 and k1.rsplit("-", 1)[0] == k2.rsplit("-", 1)[0] == "a"
    assert p.cursor.requested == {k1, k2}
    # A copy of the second content under another name is not ingested twice.
    shutil.copy(f, tmp_path / "copy_of_a.mcap")
    p = _tick(p.cursor, tmp_path, T0 + 40)
    p = _tick(p.cursor, tmp_path, T0 + 50)
    assert p.new == [] and p.duplicates == [("copy_of_a.mcap", k2)]
    # The file replaced by its first content again: that key was requested, so it is known.
    _file(f, b"first" * 10)
    p = _tick(p.cursor, tmp_path, T0 + 60)
    p = _tick(p.cursor, tmp_path, T0 + 70)
    assert p.new == [] and "a.mcap" in p.known and p.cursor.seen["a.mcap"].key == k1


def test_keys_are_dagster_valid_whatever_the_name():
    d = "0123456789abcdef" * 4
    for name in ("ep 1 (copy).mcap", "a...b.mcap", "ünïcode/name.mcap", "x" * 300 + ".mcap", "...mcap", "[a,b].mcap"):
        key = partition_key(name, d)
        assert KEY_RE.match(key) and "..." not in key and len(key) <= 64 + 17, key
    assert partition_key("pepper_arm-push-0000.mcap", d) == "pepper_arm-push-0000-0123456789abcdef"
    assert key_stem("bridge.tfrecord-00000-of-00001") == "bridge.tfrecord-00000-of-00001"
    with pytest.raises(ValueError, match="at least 16 lowercase hex digits, got 'abc'"):
        partition_key("a.mcap", "abc")


def test_vanished_entries_are_forgotten_requested_keys_never(tmp_path):
    f = _file(tmp_path / "a.mcap")
    p = _tick(InboxCursor(), tmp_path, T0)
    p = _tick(p.cursor, tmp_path, T0 + 10)
    ((key, _),) = p.new
    moved = tmp_path.parent / f"{tmp_path.name}-elsewhere.mcap"
    f.rename(moved)
    p = _tick(p.cursor, tmp_path, T0 + 20)
    assert p.cursor.seen == {} and key in p.cursor.requested
    moved.rename(f)  # dropped again, unchanged: settles, hashes to the requested key, not requested
    p = _tick(p.cursor, tmp_path, T0 + 30)
    p = _tick(p.cursor, tmp_path, T0 + 40)
    assert p.new == [] and p.known == ["a.mcap"]


# --- cursor, counting, threshold -----------------------------------------------------------------
def test_cursor_round_trips_through_json():
    c = InboxCursor(
        seen={"a.mcap": Observation((10, 123, 1), T0, "a-0123456789abcdef"), "b": Observation((5, 7, 2), T0 + 1)},
        requested=frozenset({"a-0123456789abcdef"}),
        counted=frozenset({"a-0123456789abcdef"}),
        after_storage_id=42,
        pending_episodes=3,
        pending_keys=("a-0123456789abcdef",),
        retrains=2,
    )
    text = c.to_json()
    assert InboxCursor.from_json(text) == c and json.loads(text)["version"] == 1
    assert InboxCursor.from_json(None) == InboxCursor() == InboxCursor.from_json("")
    with pytest.raises(ValueError, match="inbox cursor version 7 is not 1"):
        InboxCursor.from_json(json.dumps({"version": 7}))


def test_each_key_counts_once_and_quarantined_ones_add_nothing():
    c = count_outcomes(InboxCursor(), [Outcome(5, "a", 3), Outcome(3, "b", 0), Outcome(9, "c", 2)])
    assert (c.pending_episodes, c.pending_keys, c.after_storage_id) == (5, ("a", "c"), 9)
    assert c.counted == {"a", "b", "c"}
    c = count_outcomes(c, [Outcome(12, "a", 3)])  # "a" materialized again (e.g. from the UI)
    assert (c.pending_episodes, c.after_storage_id) == (5, 12)


def test_retraining_exactly_at_the_threshold_once_per_batch():
    c = count_outcomes(InboxCursor(), [Outcome(1, "a", 4), Outcome(2, "b", 15)])
    c, batch = retrain_batch(c, 20)
    assert batch is None and c.pending_episodes == 19
    c = count_outcomes(c, [Outcome(3, "c", 1)])
    c, batch = retrain_batch(c, 20)
    assert batch is not None and (batch.number, batch.episodes, batch.keys) == (1, 20, ("a", "b", "c"))
    assert (c.pending_episodes, c.pending_keys, c.retrains) == (0, (), 1)
    assert retrain_batch(c, 20) == (c, None)  # the batch is spent
    c, again = retrain_batch(count_outcomes(c, [Outcome(4, "d", 25)]), 20)
    assert again.number == 2 and again.run_key != batch.run_key and again.run_key.startswith("inbox-retrain-2-")
    assert retrain_batch(count_outcomes(InboxCursor(), [Outcome(1, "a", 99)]), 0)[1] is None  # 0: never


def test_spec_errors_name_the_field(tmp_path):
    with pytest.raises(ValueError, match="settle_s must be >= 0 seconds, got -1"):
        InboxSpec(tmp_path, settle_s=-1)
    with pytest.raises(ValueError, match="retrain_threshold must be >= 0 episodes"):
        InboxSpec(tmp_path, retrain_threshold=-5)


def test_rebuild_skips_unless_a_recording_arrived_since_the_last_rebuild():
    assert rebuild_skip_reason(None, None) == "no recordings have been materialized yet"
    assert rebuild_skip_reason(T0, None) == "no recordings have been materialized yet"
    assert rebuild_skip_reason(None, T0) is None  # recordings, never rebuilt
    assert rebuild_skip_reason(T0, T0) == "no recording arrived since the last rebuild"
    assert rebuild_skip_reason(T0, T0 + 0.001) is None


# --- one recording, for real ---------------------------------------------------------------------
def _key_of(folder: Path, name: str) -> str:
    return partition_key(name, content_digest(folder / name))


def test_a_bad_recording_is_quarantined_with_its_report_and_found_there_again(tmp_path, tiny_dataset):
    inbox, out = tmp_path / "inbox", tmp_path / "out"
    nan = shutil.copy(tiny_dataset / "xarm7" / "xarm7-push-0000.mcap", _dir(inbox))  # NaN state: gated
    _file(inbox / "garbage.mcap", b"not an mcap at all")
    for name, reason in (("xarm7-push-0000.mcap", "nan_state"), ("garbage.mcap", None)):
        key = _key_of(inbox, name)
        res = ingest_recording(inbox, key, out, IngestConfig())
        assert res.status == "quarantined" and res.kept == 0 and res.quarantined == 1
        assert not (inbox / name).exists() and Path(res.source) == inbox / QUARANTINE_DIR / key / name
        report = json.loads((inbox / QUARANTINE_DIR / key / QUARANTINE_REPORT).read_text())
        assert report["episodes_quarantined"] == 1
        if reason:
            assert res.reasons == {reason: 1}
        entry = json.loads((out / key / "inbox_entry.json").read_text())
        assert entry["status"] == "quarantined" and entry["source"] == res.source
        # Materialized again (e.g. from the UI): found in the quarantine, same verdict, nothing moves.
        again = ingest_recording(inbox, key, out, IngestConfig())
        assert again.status == "quarantined" and again.source == res.source and again.up_to_date
    assert Path(nan).name == "xarm7-push-0000.mcap"
    assert accepted_recordings(out) == [] and scan_inbox(inbox) == []  # the quarantine is no candidate


def test_a_recording_changed_after_the_sensor_saw_it_is_not_found_under_its_old_key(tmp_path):
    f = _file(tmp_path / "a.mcap", b"one")
    key = _key_of(tmp_path, "a.mcap")
    assert find_recording(tmp_path, key).path == f
    _file(f, b"two")
    with pytest.raises(RecordingNotFoundError, match=f"no recording has partition key '{key}'"):
        ingest_recording(tmp_path, key, tmp_path / "out", IngestConfig())


def _dir(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def test_training_reads_the_latest_accepted_content_of_a_path_and_no_missing_file(tmp_path):
    out = tmp_path / "out"

    def entry(key, source, status="accepted", at=0.0):
        (out / key).mkdir(parents=True)
        doc = {"key": key, "status": status, "source": str(source), "written_at": at}
        (out / key / "inbox_entry.json").write_text(json.dumps(doc))

    a, b = _file(tmp_path / "a.mcap"), _file(tmp_path / "b.mcap")
    entry("a-old", a, at=1.0)
    entry("a-new", a, at=2.0)  # a.mcap replaced: accepted again under its new key
    entry("b-1", b)
    entry("c-1", tmp_path / "c.mcap")  # deleted from the inbox since
    entry("d-1", tmp_path / "quarantine" / "d" / "d.mcap", status="quarantined")
    assert [(r.key, r.source) for r in accepted_recordings(out)] == [("a-new", a), ("b-1", b)]
    assert accepted_recordings(tmp_path / "missing") == []
