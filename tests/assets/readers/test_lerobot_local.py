"""The LeRobot reader (``assets.readers.lerobot_local``): v2.1 and v3.0 folders, synthetic, written by LeRobot, real."""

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
from reader_encoders import reasons

from assets.readers.lerobot_local import read_lerobot
from assets.readers.sources import detect_format, read_source

os.environ.setdefault("HF_HUB_OFFLINE", "1")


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
    assert reasons(res) == ["unsupported_version"] and "v1.6" in res.problems[0].detail
    (root / "meta/info.json").write_text("{not json")
    assert reasons(read_source(root)) == ["bad_metadata"]
    (root / "meta/info.json").write_text(json.dumps(info))
    (root / "data/chunk-000/episode_000000.parquet").unlink()
    res = read_source(root)
    assert reasons(res) == ["missing_file"] and res.problems[0].episode_key == "episode_000000"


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
