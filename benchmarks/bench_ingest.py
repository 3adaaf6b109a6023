"""Ingestion throughput against a bare video encode of the same frames, and peak memory by size.

    uv run python benchmarks/bench_ingest.py --profile small
    uv run python benchmarks/bench_ingest.py --profile tiny --memory tiny small

Prints, measured in this command:
  * ingest frames/s (read MCAP, gate, sync, decode JPEG, LeRobot v3 write incl. AV1 video),
  * bare encode frames/s: the same synced frames, already decoded in memory, encoded with the
    same codec settings as LeRobot (libsvtav1, yuv420p, g=2, crf=30) through PyAV,
  * their ratio (goal >= 0.7),
  * with --memory, the peak RSS of a fresh ingest process for each profile (it must stream:
    peak memory should not grow with the number of episodes).
Recordings are generated into benchmarks/results/recordings if missing.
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

import numpy as np  # noqa: E402

from assets.episodes.ingest import IngestConfig, gate_and_sync, ingest  # noqa: E402
from assets.episodes.lerobot_writer import _decode_frames  # noqa: E402
from assets.recordings.build import generate_profile  # noqa: E402
from assets.recordings.profiles import get_profile  # noqa: E402
from assets.recordings.readers import read_source  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"


def recordings(profile: str) -> Path:
    out = RESULTS / "recordings"
    generate_profile(get_profile(profile), out, workers=min(2, os.cpu_count() or 1))
    return out / profile


def bare_encode(frames_per_episode: list[tuple[list[np.ndarray], int]]) -> float:
    import av
    from lerobot.configs.video import LIBSVTAV1_DEFAULT_PRESET

    av.logging.set_level(av.logging.ERROR)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        for i, (frames, fps) in enumerate(frames_per_episode):
            with av.open(str(Path(d) / f"{i}.mp4"), "w") as out:
                s = out.add_stream("libsvtav1", rate=fps)
                s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
                s.options = {"g": "2", "crf": "30", "preset": str(LIBSVTAV1_DEFAULT_PRESET)}
                for f in frames:
                    for pkt in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                        out.mux(pkt)
                for pkt in s.encode():
                    out.mux(pkt)
    return time.perf_counter() - t0


def synced_frames(src: Path) -> list[tuple[list[np.ndarray], int]]:
    out = []
    for p in sorted(src.rglob("*.mcap")):
        kept, _ = gate_and_sync(read_source(p).episodes, IngestConfig())
        for ep in kept:
            for cam, idx in ep.image_index.items():
                dec = _decode_frames(ep.raw.images[cam], str(p))
                held, frames = dec[0], []
                for j in idx:
                    held = dec[j] if j >= 0 else held
                    frames.append(held)
                out.append((frames, int(round(ep.raw.control_rate_hz))))
    return out


def peak_rss_of_ingest(src: Path) -> float:
    code = (
        "import resource, sys, tempfile; from assets.episodes.ingest import ingest; "
        f"ingest([{str(src)!r}], tempfile.mkdtemp()); "
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    return int(res.stdout.strip().splitlines()[-1]) / 1024.0  # MiB (ru_maxrss is KiB on Linux)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="small")
    ap.add_argument("--memory", nargs="*", default=[], help="profiles whose peak ingest memory to compare")
    args = ap.parse_args()

    src = recordings(args.profile)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        rep = ingest([src], d)
        t_ingest = time.perf_counter() - t0
    frames = synced_frames(src)
    n = sum(len(f) for f, _ in frames)
    t_enc = bare_encode(frames)
    fps_ingest, fps_enc = rep.frames / t_ingest, n / t_enc
    print(json.dumps({"profile": args.profile, "episodes_in": rep.episodes_in, "kept": len(rep.kept),
                      "frames": rep.frames}))
    print(f"ingest: {rep.frames} frames in {t_ingest:.1f}s -> {fps_ingest:.1f} frames/s")
    print(f"bare AV1 encode of the same {n} frames: {t_enc:.1f}s -> {fps_enc:.1f} frames/s")
    print(f"ingest / bare encode throughput ratio = {fps_ingest / fps_enc:.2f} (goal >= 0.70)")
    if args.memory:
        base = None
        for prof in args.memory:
            s = recordings(prof)
            mib = peak_rss_of_ingest(s)
            eps = len(list(s.rglob("*.mcap")))
            base = base or mib
            print(f"peak RSS ingesting '{prof}' ({eps} files): {mib:.0f} MiB (x{mib / base:.2f} of '{args.memory[0]}')")


if __name__ == "__main__":
    main()
