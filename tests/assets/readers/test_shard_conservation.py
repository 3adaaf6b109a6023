"""Conservation counts episodes: a quarantined multi-episode RLDS shard counts each of its episodes.

A reader problem that keeps several episodes of one TFRecord file out is an ``rlds.ShardProblem``
naming their keys, the records counted from the framing alone (``tfrecord.count_records``); the
ingest report has one quarantined entry per episode (file, episode, reason, detail,
``problem_episodes``). Where the records cannot be counted the file is one input and its entry
says so. The shards here are built in ``tmp_path``; the real Bridge shard under ../shared is
only read (``shared_data`` skips without it).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from reader_encoders import encode_example, write_tfrecord

from assets.core.types import SourceProblem
from assets.episodes.ingest import UNCOUNTED_NOTE, IngestConfig, ingest, problem_entries
from assets.readers import sources
from assets.readers.rlds import ShardProblem, read_rlds, shard_episode_keys
from assets.readers.sources import read_source
from assets.readers.tfrecord import HEADER_BYTES, TFRecordError, count_records, iter_records, masked_crc32c

N = 4
BRIDGE = ("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")
N_BRIDGE = 25


def _keys(n: int) -> tuple[str, ...]:
    return tuple(f"episode_{i:06d}" for i in range(n))


def _episode(n_steps: int, seed: int, **meta) -> bytes:
    rng = np.random.default_rng(seed)
    feats = {
        "steps/observation/state": rng.normal(size=n_steps * 7).astype(np.float32),
        "steps/action": rng.normal(size=n_steps * 7).astype(np.float32),
        "steps/is_first": np.array([1] + [0] * (n_steps - 1)),
    }
    feats.update({f"episode_metadata/{k}": np.asarray(v) for k, v in meta.items()})
    return encode_example(feats)


@pytest.fixture
def shard(tmp_path) -> Path:
    """A shard of ``N`` episodes of 12 steps, no control rate recorded anywhere."""
    path = tmp_path / "in" / "toy-train.tfrecord-00000-of-00001"
    path.parent.mkdir()
    write_tfrecord(path, [_episode(12, i) for i in range(N)])
    return path


def _entries(rep, reason: str) -> list[dict]:
    return [q for q in rep.quarantined if q["reason"] == reason]


# --- counting records without parsing them ---------------------------------------------------------
def test_count_records_reads_the_framing_only(shard, tmp_path):
    assert count_records(shard) == N == len(list(iter_records(shard)))
    # A damaged payload is not read, so it is still counted.
    data = bytearray(shard.read_bytes())
    data[HEADER_BYTES + 5] ^= 0xFF
    bad = tmp_path / "bad.tfrecord"
    bad.write_bytes(bytes(data))
    assert count_records(bad) == N
    # Damaged framing raises where iter_records would, naming the file, the offset and the record.
    cut = tmp_path / "cut.tfrecord"
    cut.write_bytes(shard.read_bytes()[:-3])
    with pytest.raises(TFRecordError, match="runs past the end of the file") as err:
        count_records(cut)
    assert err.value.path == cut and err.value.index == N - 1 and err.value.reason == "truncated_tfrecord"
    head = struct.pack("<Q", 10)
    garbage = tmp_path / "g.tfrecord"
    garbage.write_bytes(head + struct.pack("<I", masked_crc32c(head) ^ 1) + b"x" * 14)
    with pytest.raises(TFRecordError, match="bad CRC32C of the record length"):
        count_records(garbage)
    assert shard_episode_keys(shard) == _keys(N)
    assert shard_episode_keys(cut) is None and shard_episode_keys(tmp_path / "nowhere.tfrecord") is None


# --- the reader names the episodes a problem keeps out -------------------------------------------
def test_no_control_rate_names_every_episode_it_keeps_out(shard):
    res = read_rlds(shard)
    (p,) = res.problems
    assert isinstance(p, ShardProblem) and p.reason == "no_control_rate" and p.episode_key is None
    assert p.episode_keys == _keys(N) and f"no control rate for {N} episode(s)" in p.detail
    assert p.detail.startswith(f"{shard}: ")


def test_only_the_episodes_without_a_rate_are_named(tmp_path):
    path = tmp_path / "r.tfrecord"
    write_tfrecord(path, [_episode(12, 0, control_rate_hz=[15.0]), _episode(12, 1), _episode(12, 2)])
    res = read_rlds(path)
    assert [e.episode_key for e in res.episodes] == ["episode_000000"]
    (p,) = res.problems
    assert p.reason == "no_control_rate" and p.episode_keys == ("episode_000001", "episode_000002")


def test_bad_metadata_names_every_record_counted_from_the_framing(shard):
    (shard.parent / "features.json").write_text("{not json")
    (p,) = read_rlds(shard).problems
    assert isinstance(p, ShardProblem) and p.reason == "bad_metadata" and p.episode_keys == _keys(N)
    assert "features.json" in p.detail and p.detail.startswith(f"{shard}: ")


def test_a_reader_failure_on_a_shard_names_every_record(shard, monkeypatch):
    def boom(path, **kw):
        raise RuntimeError("decoder exploded")

    monkeypatch.setattr(sources, "read_rlds", boom)
    (p,) = read_source(shard).problems
    assert isinstance(p, ShardProblem) and p.reason == "reader_error" and p.episode_keys == _keys(N)
    assert p.detail == f"{shard}: reader failed (RuntimeError: decoder exploded)"


# --- the report: one entry per episode ---------------------------------------------------------------
def test_problem_entries():
    plain = SourceProblem(Path("a.mcap"), None, "truncated_mcap", "a.mcap: cut")
    assert problem_entries(plain) == [
        {"source": "a.mcap", "episode": None, "reason": "truncated_mcap", "detail": "a.mcap: cut"}
    ]
    two = ShardProblem(Path("s.tfrecord"), None, "no_control_rate", "s.tfrecord: no rate", ("episode_000001", "e2"))
    assert problem_entries(two) == [
        {
            "source": "s.tfrecord",
            "episode": "episode_000001",
            "reason": "no_control_rate",
            "detail": "s.tfrecord: no rate",
            "problem_episodes": 2,
        },
        {
            "source": "s.tfrecord",
            "episode": "e2",
            "reason": "no_control_rate",
            "detail": "s.tfrecord: no rate",
            "problem_episodes": 2,
        },
    ]
    uncounted = ShardProblem(Path("s.tfrecord"), None, "bad_metadata", "s.tfrecord: bad", None)
    assert problem_entries(uncounted) == [
        {
            "source": "s.tfrecord",
            "episode": None,
            "reason": "bad_metadata",
            "detail": f"s.tfrecord: bad ({UNCOUNTED_NOTE})",
            "problem_episodes": None,
        }
    ]


def test_a_shard_without_a_rate_counts_each_episode_in_the_report(shard, tmp_path):
    rep = ingest([shard], tmp_path / "out")
    assert rep.episodes_in == N and rep.kept == [] and rep.conserved
    assert [q["episode"] for q in rep.quarantined] == list(_keys(N))
    for q in rep.quarantined:
        assert q["source"] == str(shard) and q["reason"] == "no_control_rate" and q["problem_episodes"] == N
        assert q["detail"].startswith(f"{shard}: no control rate for {N} episode(s)")
    report = json.loads((tmp_path / "out" / "ingest_report.json").read_text())
    assert report["episodes_in"] == report["episodes_quarantined"] == N
    assert report["quarantine_reasons"] == {"no_control_rate": N}
    # The unchanged re-run reads the same counts back from the report.
    again = ingest([shard], tmp_path / "out")
    assert again.skipped and again.episodes_in == N and len(again.quarantined) == N and again.conserved


def test_a_damaged_record_and_no_rate_still_add_up(shard, tmp_path):
    first = next(iter_records(shard))
    data = bytearray(shard.read_bytes())
    data[first.offset + HEADER_BYTES + 10] ^= 0x40  # record 0's payload
    shard.write_bytes(bytes(data))
    rep = ingest([shard], tmp_path / "out")
    assert rep.episodes_in == N and rep.conserved
    assert [(q["episode"], q["reason"]) for q in rep.quarantined] == [("episode_000000", "bad_crc")] + [
        (k, "no_control_rate") for k in _keys(N)[1:]
    ]


def test_bad_metadata_counts_each_record_and_uncountable_framing_counts_one(shard, tmp_path):
    (shard.parent / "features.json").write_text("{not json")
    rep = ingest([shard], tmp_path / "out")
    assert rep.episodes_in == N and rep.conserved and {q["reason"] for q in rep.quarantined} == {"bad_metadata"}
    assert [q["episode"] for q in rep.quarantined] == list(_keys(N))
    # Cut inside the last record: the framing cannot be counted to the end, so the file is one input, said so.
    shard.write_bytes(shard.read_bytes()[:-3])
    rep = ingest([shard], tmp_path / "out2")
    assert rep.episodes_in == 1 and rep.conserved
    (q,) = rep.quarantined
    assert q["source"] == str(shard) and q["reason"] == "bad_metadata" and q["episode"] is None
    assert q["problem_episodes"] is None and q["detail"].endswith(f"({UNCOUNTED_NOTE})")


@pytest.mark.slow  # writes a LeRobot dataset
def test_episodes_kept_from_a_shard_add_up_with_those_quarantined(tmp_path):
    path = tmp_path / "in" / "r.tfrecord"
    path.parent.mkdir()
    write_tfrecord(path, [_episode(12, 0, control_rate_hz=[10.0]), _episode(12, 1), _episode(12, 2)])
    rep = ingest([path], tmp_path / "out", IngestConfig(use_videos=False))
    assert rep.episodes_in == 3 and len(rep.kept) == 1 and len(rep.quarantined) == 2 and rep.conserved
    assert rep.kept[0]["episode"] == "episode_000000"
    assert [q["episode"] for q in rep.quarantined] == ["episode_000001", "episode_000002"]


# --- the real Bridge shard (25 episodes, no rate recorded) ---------------------------------------------
@pytest.mark.shared
def test_real_bridge_shard_without_a_rate_counts_25_episodes(shared_data, tmp_path):
    src = shared_data(*BRIDGE)
    assert count_records(src) == N_BRIDGE
    rep = ingest([src], tmp_path / "out")
    assert rep.episodes_in == N_BRIDGE and rep.kept == [] and len(rep.quarantined) == N_BRIDGE and rep.conserved
    assert [q["episode"] for q in rep.quarantined] == list(_keys(N_BRIDGE))
    for q in rep.quarantined:
        assert q["source"] == str(src) and q["reason"] == "no_control_rate" and q["problem_episodes"] == N_BRIDGE
        assert "pass --control-rate HZ" in q["detail"] and "BridgeData V2 is published at 5 Hz" in q["detail"]
    assert rep.to_dict()["quarantine_reasons"] == {"no_control_rate": N_BRIDGE}
