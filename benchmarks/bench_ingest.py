"""Ingestion throughput against a bare video encode of the same frames, and peak memory by size.

    uv run python benchmarks/bench_ingest.py --profile small [--recordings DIR]
    uv run python benchmarks/bench_ingest.py --profile tiny --memory tiny small
    uv run python benchmarks/bench_ingest.py --source ../shared/data/bridge_widowx_rlds/<file>.tfrecord-...

Prints, measured in this command (imports are warmed first, so neither side pays them):
  * ingest video frames/s (control ticks x cameras; read, gate, sync, decode, LeRobot v3 write
    incl. AV1 video),
    for the default streaming writer, for LeRobot's own writer in its fastest configuration
    (``LeRobotDataset.create(streaming_encoding=True, encoder_threads=...)`` / ``add_frame`` /
    ``save_episode``, through the same ingest path), and, with --reference, for that writer
    with LeRobot's defaults. LeRobot's other speed option, ``batch_encoding_size`` > 1, fails
    in lerobot 0.6.1 on a new dataset (huggingface/lerobot#2509, #2836), so it is not timed;
  * bare encode frames/s: the same synced frames, already decoded in memory, encoded through
    PyAV with LeRobot's codec settings (``rgb_encoder_defaults()``: libsvtav1, yuv420p, g=2,
    crf=30) in the layout the writer produces: one stream per robot camera, a keyframe at
    each episode start. For context it also times the per-episode-file layout of LeRobot's
    own writer (an encoder started per episode);
  * ingest / bare encode of the same layout (goal >= 0.7), and streaming writer / LeRobot's
    fastest configuration.
  * with --memory, the peak RSS of a fresh ingest process for each profile (it must stream:
    peak memory should not grow with the number of episodes).
Recordings are generated into --recordings (default benchmarks/results/recordings) if missing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")

import numpy as np

from assets.episodes.ingest import IngestConfig, gate_and_sync, ingest
from assets.generator.build import generate_profile
from assets.generator.profiles import get_profile
from assets.readers.sources import read_source

RESULTS = Path(__file__).resolve().parent / "results"


def recordings(profile: str, out: Path = RESULTS / "recordings") -> Path:
    generate_profile(get_profile(profile), out, workers=min(2, os.cpu_count() or 1))
    return out / profile


def _encode(streams: list[tuple[list[list[np.ndarray]], int]], d: str) -> float:
    """Encode each stream (a list of episodes' frames) into one file; returns seconds."""
    import av
    from lerobot.configs.video import rgb_encoder_defaults

    enc = rgb_encoder_defaults()
    opts = enc.get_codec_options(None, as_strings=True)
    t0 = time.perf_counter()
    for i, (episodes, fps) in enumerate(streams):
        with av.open(str(Path(d) / f"{i}.mp4"), "w") as out:
            s = out.add_stream(enc.vcodec, fps, options=opts)
            s.pix_fmt = enc.pix_fmt
            s.height, s.width = episodes[0][0].shape[:2]
            for frames in episodes:
                for j, f in enumerate(frames):
                    vf = av.VideoFrame.from_ndarray(f, format="rgb24")
                    if j == 0:
                        vf.pict_type = av.video.frame.PictureType.I
                    for pkt in s.encode(vf):
                        out.mux(pkt)
            for pkt in s.encode():
                out.mux(pkt)
    return time.perf_counter() - t0


def bare_encode(by_stream: dict[tuple[str, str], tuple[list[list[np.ndarray]], int]]) -> tuple[float, float]:
    """Seconds to encode the frames as one stream per robot camera, and as one file per episode."""
    import av

    av.logging.set_level(av.logging.ERROR)
    with tempfile.TemporaryDirectory() as d:
        t_stream = _encode(list(by_stream.values()), d)
    with tempfile.TemporaryDirectory() as d:
        t_files = _encode([([ep], fps) for eps, fps in by_stream.values() for ep in eps], d)
    return t_stream, t_files


def synced_frames(src: Path) -> dict[tuple[str, str], tuple[list[list[np.ndarray]], int]]:
    """Per (robot, camera): every kept episode's frames at control ticks, decoded, in file order."""
    from assets.episodes.frames import decode_episode_frames, tick_frames
    from assets.episodes.ingest import expand_sources

    out: dict = {}
    for p in expand_sources([src]):
        kept, _ = gate_and_sync(read_source(p).episodes, IngestConfig())
        for ep in kept:
            for cam, frames in decode_episode_frames(ep).items():
                ticks = tick_frames(ep.image_index[cam])
                eps, _ = out.setdefault((ep.raw.robot, cam), ([], int(round(ep.raw.control_rate_hz))))
                eps.append([frames[j] for j in ticks])
    return out


def warm_imports() -> None:
    import av  # noqa: F401
    import cv2  # noqa: F401
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata  # noqa: F401
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: F401


def timed_ingest(src: Path, writer: str, writer_factory=None):
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        rep = ingest([src], d, IngestConfig(writer=writer), writer_factory=writer_factory)
        return rep, time.perf_counter() - t0


def lerobot_fastest(encoder_threads: int | None):
    """A writer factory for LeRobot's own writer with streaming encoding (its fastest configuration)."""
    from assets.episodes.lerobot_writer import LeRobotApiWriter

    def factory(root: Path, robot: str) -> LeRobotApiWriter:
        return LeRobotApiWriter(root, robot, streaming_encoding=True, encoder_threads=encoder_threads)

    return factory


def peak_rss_of_ingest(src: Path) -> float:
    code = (
        "import resource, sys, tempfile; from assets.episodes.ingest import ingest; "
        f"ingest([{str(src)!r}], tempfile.mkdtemp()); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0  # MiB (ru_maxrss is KiB on Linux)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="small")
    ap.add_argument("--source", help="measure on this source (file or folder) instead of a generated profile")
    ap.add_argument(
        "--recordings",
        type=Path,
        default=RESULTS / "recordings",
        help="folder of generated recordings (<profile>/ is made there if missing)",
    )
    ap.add_argument("--reference", action="store_true", help="also time LeRobot's own writer with its default settings")
    ap.add_argument(
        "--lerobot-encoder-threads",
        type=int,
        default=None,
        help="encoder_threads for LeRobot's streaming configuration (default: the codec decides)",
    )
    ap.add_argument("--memory", nargs="*", default=[], help="profiles whose peak ingest memory to compare")
    args = ap.parse_args()

    src = Path(args.source) if args.source else recordings(args.profile, args.recordings)
    warm_imports()
    rep, t_ingest = timed_ingest(src, "stream")
    frames = synced_frames(src)
    n = sum(len(ep) for eps, _ in frames.values() for ep in eps)
    n_eps = sum(len(eps) for eps, _ in frames.values())
    t_stream, t_files = bare_encode(frames)
    # Both sides count video frames (control ticks x cameras): the same frames encoded.
    fps_ingest, fps_stream, fps_files = n / t_ingest, n / t_stream, n / t_files
    print(
        json.dumps(
            {
                "source": str(src) if args.source else args.profile,
                "episodes_in": rep.episodes_in,
                "kept": len(rep.kept),
                "frames": rep.frames,
                "cameras": len(frames),
            }
        )
    )
    print(
        f"ingest (streaming writer): {rep.frames} ticks, {n} video frames in {t_ingest:.2f}s -> "
        f"{fps_ingest:.1f} video frames/s"
    )
    print(f"bare AV1 encode, one stream per robot camera: {n} frames in {t_stream:.2f}s -> {fps_stream:.1f} frames/s")
    print(f"bare AV1 encode, one file per episode ({n_eps} files): {t_files:.2f}s -> {fps_files:.1f} frames/s")
    print(f"ingest / bare encode (same layout) = {fps_ingest / fps_stream:.2f} (goal >= 0.70)")
    print(f"ingest / bare encode (one file per episode) = {fps_ingest / fps_files:.2f}")
    fast, t_fast = timed_ingest(src, "lerobot", lerobot_fastest(args.lerobot_encoder_threads))
    assert fast.frames == rep.frames, "LeRobot's writer kept other episodes than the streaming writer"
    print(
        f"ingest (LeRobot writer, streaming_encoding=True, encoder_threads={args.lerobot_encoder_threads}): "
        f"{n} video frames in {t_fast:.2f}s -> {n / t_fast:.1f} video frames/s"
    )
    print(f"ingest / LeRobot's fastest configuration = {fps_ingest / (n / t_fast):.2f}")
    if args.reference:
        ref, t_ref = timed_ingest(src, "lerobot")
        print(
            f"ingest (LeRobot writer, default settings): {n} video frames in {t_ref:.2f}s -> "
            f"{n / t_ref:.1f} video frames/s; ingest / LeRobot's default = {t_ref / t_ingest:.2f}"
        )
    if args.memory:
        base = None
        for prof in args.memory:
            s = recordings(prof, args.recordings)
            mib = peak_rss_of_ingest(s)
            eps = len(list(s.rglob("*.mcap")))
            base = base or mib
            print(f"peak RSS ingesting '{prof}' ({eps} files): {mib:.0f} MiB (x{mib / base:.2f} of '{args.memory[0]}')")


if __name__ == "__main__":
    main()
