"""Selected frames of one episode of a real synced LeRobot v3.0 dataset, where episodes share one mp4."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from assets.episodes.frame_reader import (
    FrameReadError,
    camera_keys,
    episode_row,
    frame_ids,
    read_episode_columns,
    read_tick_frames,
)
from assets.episodes.frames import decode_video_frames
from assets.episodes.ingest import IngestConfig, ingest

KEY = "observation.images.rgb"


@pytest.fixture(scope="module")
def synced(tiny_dataset, tmp_path_factory) -> Path:
    """The tiny profile's ur5 recordings ingested: one dataset, several episodes in one video file."""
    out = tmp_path_factory.mktemp("synced")
    rep = ingest([tiny_dataset / "ur5"], out)
    path = Path(rep.datasets["ur5"]["path"])
    assert rep.datasets["ur5"]["episodes"] >= 2
    return path


def _video_file(ds: Path, ep: int) -> tuple[Path, int, int]:
    """The episode's mp4, its first frame in it and its length."""
    info = json.loads((ds / "meta" / "info.json").read_text())
    row = episode_row(ds, ep)
    rel = info["video_path"].format(
        video_key=KEY, chunk_index=row[f"videos/{KEY}/chunk_index"], file_index=row[f"videos/{KEY}/file_index"]
    )
    return ds / rel, int(round(row[f"videos/{KEY}/from_timestamp"] * info["fps"])), int(row["length"])


def _mad(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return float(np.mean([np.abs(x.astype(np.int16) - y.astype(np.int16)).mean() for x, y in zip(a, b)]))


def test_camera_keys_are_the_video_features(synced):
    assert camera_keys(synced) == [KEY]


def test_ticks_of_a_later_episode_are_its_own_frames_in_the_shared_file(synced):
    ep = json.loads((synced / "meta/info.json").read_text())["total_episodes"] - 1
    path, start, n = _video_file(synced, ep)
    assert start > 0  # not the first episode in its file
    everything = decode_video_frames(path, None)
    assert len(everything) >= start + n
    ticks = np.array([n - 1, 2, 2, 0, n // 2])
    got = read_tick_frames(synced, ep, ticks)
    assert [f.shape for f in got] == [(96, 128, 3)] * 5 and all(f.dtype == np.uint8 for f in got)
    want = [everything[start + k] for k in ticks]
    assert _mad(got, want) < 0.5
    # the mapping is exact: one frame off is measurably another frame
    assert _mad(got, [everything[start + k - 1] for k in ticks]) > 2 * _mad(got, want) + 0.5
    whole = read_tick_frames(synced, ep, np.arange(n), KEY)
    assert len(whole) == n and _mad(whole, everything[start : start + n]) < 0.5


def test_frames_match_what_lerobot_itself_returns(synced):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("xembody/ur5", root=synced, video_backend="pyav")
    ep = ds.meta.total_episodes - 1
    row = episode_row(synced, ep)
    ticks = np.array([0, int(row["length"]) - 1])
    ours = read_tick_frames(synced, ep, ticks)
    for k, frame in zip(ticks, ours):
        theirs = (ds[int(row["dataset_from_index"]) + int(k)][KEY].numpy().transpose(1, 2, 0) * 255).round()
        assert np.abs(theirs - frame).mean() < 1.0


def test_only_the_requested_span_is_decoded(synced, monkeypatch):
    from assets.episodes import frame_reader

    seen = []
    real = frame_reader.decode_video_frames
    monkeypatch.setattr(frame_reader, "decode_video_frames", lambda p, idx: seen.append(np.array(idx)) or real(p, idx))
    _, start, _ = _video_file(synced, 1)
    read_tick_frames(synced, 1, np.array([3, 1]))
    assert [list(s) for s in seen] == [[start + 3, start + 1]]
    assert read_tick_frames(synced, 1, np.array([], dtype=int)) == []


def test_sparse_frames_are_reached_by_their_own_seek_and_decode_the_same(synced, monkeypatch):
    from assets.episodes import frames

    path, start, length = _video_file(synced, 1)
    ticks = [start, start + length // 2, start + length - 1]  # a judge's first / middle / last frame
    assert ticks[-1] - ticks[0] + 1 > frames.SPARSE_SPAN * len(ticks)  # sparse: each frame gets its own seek
    runs = []
    real = frames._decode_run
    monkeypatch.setattr(
        frames, "_decode_run", lambda c, s, fps, t0, run, got: runs.append(run) or real(c, s, fps, t0, run, got)
    )
    sparse = frames.decode_video_frames(path, ticks)
    assert runs == [[t] for t in ticks]
    runs.clear()
    span = frames.decode_video_frames(path, ticks, sparse=False)
    assert runs == [ticks]  # the dense way: one span from the first to the last
    assert all(np.array_equal(a, b) for a, b in zip(sparse, span))
    dense = [start + 1, start + 2, start + 4]  # close together: one span
    runs.clear()
    frames.decode_video_frames(path, dense)
    assert runs == [dense]


def test_frame_ids_name_positions_in_the_file_without_decoding(synced, monkeypatch, tmp_path):
    from assets.episodes import frame_reader

    monkeypatch.setattr(frame_reader, "decode_video_frames", None)  # must not be needed
    path, start, n = _video_file(synced, 1)
    ids = frame_ids(synced, 1, np.array([0, 2, 0]))
    assert ids[0] == ids[2] != ids[1] and ids[1].endswith(f":{KEY}:{start + 2}")
    assert frame_ids(synced, 1, np.array([0])) == ids[:1]  # stable
    assert frame_ids(synced, 0, np.array([start - 1]))[0].endswith(f":{start - 1}")  # episode 0 starts the file
    with pytest.raises(FrameReadError, match="out of range"):
        frame_ids(synced, 1, np.array([n]))
    copy = tmp_path / "ur5"
    shutil.copytree(synced, copy)
    _video_file(copy, 1)[0].write_bytes(b"rewritten")
    assert frame_ids(copy, 1, np.array([0])) != ids[:1]  # a changed file gives new ids


def test_out_of_range_ticks_name_the_episode_and_the_range(synced):
    _, _, n = _video_file(synced, 0)
    with pytest.raises(FrameReadError, match=rf"episode 0, {KEY}: tick {n} is out of range.*0\.\.{n - 1}"):
        read_tick_frames(synced, 0, np.array([0, n]))
    with pytest.raises(FrameReadError, match="tick -1"):
        read_tick_frames(synced, 0, np.array([-1]))
    with pytest.raises(FrameReadError, match="1-D integer"):
        read_tick_frames(synced, 0, np.array([0.5]))
    with pytest.raises(FrameReadError, match="no episode 99"):
        read_tick_frames(synced, 99, np.array([0]))


def test_unknown_or_absent_camera_and_missing_video_are_named(synced, tmp_path):
    with pytest.raises(FrameReadError, match=rf"{synced}: no camera key 'observation.images.wrist'.*{KEY}"):
        read_tick_frames(synced, 0, np.array([0]), "observation.images.wrist")
    copy = tmp_path / "ur5"
    shutil.copytree(synced, copy)
    path, _, _ = _video_file(copy, 1)
    path.unlink()
    with pytest.raises(FileNotFoundError, match=rf"{copy}: episode 1, {KEY}: video file videos/.*\.mp4 is missing"):
        read_tick_frames(copy, 1, np.array([0]))
    info = json.loads((copy / "meta/info.json").read_text())
    info["features"] = {k: v for k, v in info["features"].items() if v["dtype"] != "video"}
    (copy / "meta/info.json").write_text(json.dumps(info))
    assert camera_keys(copy) == []
    with pytest.raises(FrameReadError, match=rf"{copy}: meta/info.json has no camera"):
        read_tick_frames(copy, 0, np.array([0]))


def test_image_datasets_read_the_same_frames_from_the_frame_table(tiny_dataset, synced, tmp_path):
    rep = ingest([tiny_dataset / "ur5"], tmp_path, IngestConfig(use_videos=False))
    images = Path(rep.datasets["ur5"]["path"])
    assert json.loads((images / "meta/info.json").read_text())["features"][KEY]["dtype"] == "image"
    assert camera_keys(images) == [KEY]
    ticks = np.array([4, 0, 4])
    png = read_tick_frames(images, 1, ticks)
    assert np.array_equal(png[0], png[2])
    assert _mad(png, read_tick_frames(synced, 1, ticks)) < 6  # lossless PNG vs AV1 at crf 30
    with pytest.raises(FrameReadError, match="tick 999"):
        read_tick_frames(images, 1, np.array([999]))


def _columns_by_filter(ds: Path, ep: int, cols: list[str]) -> dict[str, np.ndarray]:
    """One episode's columns as a row filter on its data file gives them (what the reader did before its cache)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    info = json.loads((ds / "meta/info.json").read_text())
    row = episode_row(ds, ep)
    path = ds / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    t = pq.read_table(path).filter(pc.equal(pq.read_table(path)["episode_index"], ep))
    order = np.argsort(t["frame_index"].to_numpy())
    return {c: np.asarray([t[c].to_pylist()[i] for i in order], float).reshape(len(order), -1) for c in cols}


def test_episode_columns_are_each_episodes_own_rows_in_tick_order_read_once_per_file(synced, monkeypatch):
    import pyarrow.parquet as pq

    from assets.episodes import frame_reader

    frame_reader._file_columns.cache_clear()
    reads = []
    real = pq.read_table
    monkeypatch.setattr(pq, "read_table", lambda *a, **k: reads.append(str(a[0])) or real(*a, **k))
    n = json.loads((synced / "meta/info.json").read_text())["total_episodes"]
    cols = ["observation.state", "frame_index"]
    got = {ep: read_episode_columns(synced, ep, cols) for ep in reversed(range(n))}
    assert len([r for r in reads if "/data/" in r]) == 1  # every episode of the shared data file: one read
    monkeypatch.setattr(pq, "read_table", real)
    for ep in range(n):
        want = _columns_by_filter(synced, ep, cols)
        assert got[ep]["observation.state"].dtype == np.float64
        assert got[ep]["observation.state"].shape == (
            int(episode_row(synced, ep)["length"]),
            want["observation.state"].shape[1],
        )
        assert np.array_equal(got[ep]["observation.state"], want["observation.state"])
        assert np.array_equal(got[ep]["frame_index"][:, 0], np.arange(len(want["frame_index"])))  # tick order
    got[0]["observation.state"][:] = np.nan  # a caller's copy: the cache is not touched
    assert np.isfinite(read_episode_columns(synced, 0, cols)["observation.state"]).all()


def test_episode_columns_of_a_rewritten_file_read_afresh_and_a_missing_column_is_named(synced, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    ds = tmp_path / "ds"
    shutil.copytree(synced, ds)
    before = read_episode_columns(ds, 1, ["observation.state"])["observation.state"]
    info = json.loads((ds / "meta/info.json").read_text())
    row = episode_row(ds, 1)
    path = ds / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
    t = pq.read_table(path)
    state = t["observation.state"].to_pylist()
    col = pa.array([[v + 1.0 for v in s] for s in state], t.schema.field("observation.state").type)
    pq.write_table(t.set_column(t.schema.get_field_index("observation.state"), "observation.state", col), path)
    after = read_episode_columns(ds, 1, ["observation.state"])["observation.state"]
    assert np.allclose(after, before + 1.0)
    with pytest.raises(FrameReadError, match=r"episode 1: no column nope \(meta/info.json\)"):
        read_episode_columns(ds, 1, ["nope"])
