"""Benchmark: how well the calibration residual separates miscalibrated episodes from the others.

Run (either source or both)::

    uv run python benchmarks/calibration_residual.py --recordings REC/small --lerobot OUT/lerobot

* ``--recordings``: a folder of built-in MCAP recordings (``xembody generate``), read directly
  (``own_mcap.read_recording``): JPEG frames, the joint state of the nearest tick (by log time)
  for each sampled frame, the recorded ``/camera/calibration``; ground truth from
  ``labels.jsonl`` beside the files (or the file's labels record). Unreadable (truncated,
  corrupt) files are counted and left out.
* ``--lerobot``: the ingested datasets (one folder per robot): AV1-decoded frames at sampled
  ticks (``frame_reader``), ``observation.state`` / ``observation.gripper``, the calibration of
  ``meta/xembody_episodes.jsonl`` (or, for datasets written before it was carried, of the
  source MCAP), ground truth from ``meta/xembody_labels.jsonl``. This is what curation sees.

``--frames`` frames per episode are sampled evenly (the first and last excluded). The table
gives, per source and class, the count and min / median / p95 / max of the score, the AUC, and
the threshold with the best F1 on these episodes (reported to show the separation, not chosen
here: pick it on a labelled share). ``--json`` writes the per-episode rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from itertools import product
from pathlib import Path

import numpy as np

from assets.core import mcap_schema as S
from assets.curation.calibration import calibration_residual
from assets.curation.overlay import Calibration

MISCALIBRATION = "miscalibration"


def sample_positions(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over 0..n-1, the first and last excluded when n allows."""
    if n <= 0:
        return np.zeros(0, dtype=int)
    if n <= k + 2:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k + 2)[1:-1].round().astype(int))


def _labels_next_to(folder: Path) -> dict[str, dict]:
    out = {}
    for f in folder.rglob("labels.jsonl"):
        for line in f.read_text().splitlines():
            if line.strip():
                d = json.loads(line)
                out[d["episode_id"]] = d
    return out


def rows_from_recordings(folder: Path, k: int, progress) -> tuple[list[dict], int]:
    from assets.readers.own_mcap import RecordingError, read_recording

    labels = _labels_next_to(folder)
    rows, unreadable = [], 0
    files = sorted(folder.rglob("*.mcap"))
    for i, path in enumerate(files):
        try:
            rec = read_recording(path, decode_images=True)
        except RecordingError:
            unreadable += 1
            continue
        cam = rec.stream(S.TOPIC_CAMERA)
        js = rec.stream(S.TOPIC_JOINT_STATE)
        pick = sample_positions(len(cam.messages), k)
        tick = np.clip(np.searchsorted(js.log_time_ns, cam.log_time_ns[pick]), 0, len(js.messages) - 1)
        prev = np.clip(tick - 1, 0, None)
        nearer = np.abs(js.log_time_ns[prev] - cam.log_time_ns[pick]) < np.abs(
            js.log_time_ns[tick] - cam.log_time_ns[pick]
        )
        tick = np.where(nearer, prev, tick)
        q = rec.array(S.TOPIC_JOINT_STATE, "position")[tick]
        g = np.array([js.messages[t].get("gripper", np.nan) for t in tick], dtype=float)
        frames = [cam.messages[j][1] for j in pick]
        lab = labels.get(rec.episode.get("episode_id", path.stem)) or rec.labels
        res = calibration_residual(rec.episode["robot"], frames, q, g, Calibration.from_record(rec.calibration))
        rows.append(_row("recordings", rec.episode["robot"], path.stem, lab, res))
        progress(i + 1, len(files))
    return rows, unreadable


def rows_from_lerobot(root: Path, k: int, progress) -> list[dict]:
    from assets.episodes.frame_reader import read_episode_columns, read_tick_frames
    from assets.episodes.sidecars import read_episode_labels, read_episode_meta
    from assets.readers.own_mcap import read_recording

    rows = []
    datasets = sorted(d for d in root.iterdir() if (d / "meta" / "info.json").is_file())
    total = sum(len(read_episode_meta(d)) for d in datasets)
    done = 0
    for ds in datasets:
        info = json.loads((ds / "meta" / "info.json").read_text())
        labels = read_episode_labels(ds)
        for meta in read_episode_meta(ds):
            ei = meta["episode_index"]
            cal = (meta.get("calibration") or {}).get("observation.images.rgb")
            if cal is None:  # written before the sidecar carried it: the source's recorded one
                cal = read_recording(meta["source"]).calibration
            cols = ["observation.state", "observation.gripper"]
            valid = "observation.frame_valid.rgb"
            cols += [valid] if valid in info["features"] else []
            c = read_episode_columns(ds, ei, cols)
            ticks = np.arange(c["observation.state"].shape[0])
            if valid in c:
                ticks = ticks[c[valid][:, 0] > 0.5]
            ticks = ticks[sample_positions(ticks.size, k)]
            frames = read_tick_frames(ds, ei, ticks, "observation.images.rgb")
            q, g = c["observation.state"][ticks], c["observation.gripper"][ticks, 0]
            res = calibration_residual(meta["robot"], frames, q, g, Calibration.from_record(cal))
            rows.append(_row("lerobot (AV1)", meta["robot"], meta["episode_key"], labels.get(ei), res))
            done += 1
            progress(done, total)
    return rows


def _row(source: str, robot: str, key: str, labels: dict | None, res) -> dict:
    defects = (labels or {}).get("defects", [])
    return {
        "source": source,
        "robot": robot,
        "episode": key,
        "miscalibrated": MISCALIBRATION in defects,
        "score": res.score,
        "mean_distance_px": res.mean_distance_px,
        "frames_used": int(np.isfinite(res.per_frame).sum()),
        "detail": res.detail,
    }


def separation(rows: list[dict], key: str = "score") -> dict:
    """Per-class statistics, AUC and the best-F1 threshold of ``key`` (NaN values left out)."""
    pos = np.array([r[key] for r in rows if r["miscalibrated"] and np.isfinite(r[key])])
    neg = np.array([r[key] for r in rows if not r["miscalibrated"] and np.isfinite(r[key])])
    out = {"n_nan": sum(1 for r in rows if not np.isfinite(r[key]))}
    for name, v in (("miscalibrated", pos), ("correct", neg)):
        out[name] = (
            {"n": int(v.size), "min": v.min(), "median": np.median(v), "p95": np.percentile(v, 95), "max": v.max()}
            if v.size
            else {"n": 0}
        )
    if pos.size and neg.size:
        out["auc"] = float(np.mean([(a > b) + 0.5 * (a == b) for a, b in product(pos, neg)]))
        scores = np.concatenate([pos, neg])
        y = np.r_[np.ones(pos.size, bool), np.zeros(neg.size, bool)]
        best = (0.0, float("nan"))
        for t in np.unique(scores):
            p = scores >= t
            tp, fp, fn = int((p & y).sum()), int((p & ~y).sum()), int((~p & y).sum())
            f1 = 2 * tp / (2 * tp + fp + fn) if tp else 0.0
            if f1 > best[0]:
                best = (f1, float(t))
        out["best_f1"], out["best_threshold"] = best
        out["gap"] = float(pos.min() - neg.max())  # > 0: a threshold separates the classes perfectly
    return out


def print_table(source: str, rows: list[dict], seconds: float, unreadable: int = 0) -> None:
    print(f"\n{source}: {len(rows)} episodes scored in {seconds:.0f} s", end="")
    print(f" ({unreadable} unreadable files left out)" if unreadable else "")
    for key, what in (
        ("score", "score: share of the outline off the edges"),
        ("mean_distance_px", "mean distance, px"),
    ):
        s = separation(rows, key)
        print(f"{key:<17}{'n':>5}{'min':>9}{'median':>9}{'p95':>9}{'max':>9}   ({what})")
        for name in ("correct", "miscalibrated"):
            c = s[name]
            if c["n"]:
                print(f"  {name:<15}{c['n']:>5}{c['min']:>9.3f}{c['median']:>9.3f}{c['p95']:>9.3f}{c['max']:>9.3f}")
        if "auc" in s:
            print(
                f"  AUC {s['auc']:.3f}; best F1 {s['best_f1']:.3f} at >= {s['best_threshold']:.3f}; "
                f"gap (min miscalibrated - max correct) {s['gap']:+.3f}"
                + (f"; {s['n_nan']} episodes without a usable frame" if s["n_nan"] else "")
            )
    ranked = sorted((r for r in rows if np.isfinite(r["score"])), key=lambda r: r["score"])
    lows = [r for r in ranked if r["miscalibrated"]][:3]
    highs = [r for r in ranked if not r["miscalibrated"]][-3:]
    print("  lowest miscalibrated: " + ", ".join(f"{r['episode']} {r['score']:.3f}" for r in lows))
    print("  highest correct:      " + ", ".join(f"{r['episode']} {r['score']:.3f}" for r in highs))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--recordings", type=Path, help="folder of built-in MCAP recordings (with labels.jsonl)")
    ap.add_argument("--lerobot", type=Path, help="folder of ingested LeRobot datasets (one per robot)")
    ap.add_argument("--frames", type=int, default=6, help="frames sampled per episode")
    ap.add_argument("--json", type=Path, help="write the per-episode rows here")
    args = ap.parse_args(argv)
    if not args.recordings and not args.lerobot:
        ap.error("give --recordings and/or --lerobot")

    def progress(i: int, n: int) -> None:
        if i % 20 == 0 or i == n:
            print(f"  {i}/{n}", file=sys.stderr, flush=True)

    all_rows = []
    if args.recordings:
        t0 = time.perf_counter()
        rows, unreadable = rows_from_recordings(args.recordings, args.frames, progress)
        print_table(f"recordings {args.recordings.name} (JPEG)", rows, time.perf_counter() - t0, unreadable)
        all_rows += rows
    if args.lerobot:
        t0 = time.perf_counter()
        rows = rows_from_lerobot(args.lerobot, args.frames, progress)
        print_table(f"lerobot {args.lerobot.name} (AV1)", rows, time.perf_counter() - t0)
        all_rows += rows
    if args.json:
        args.json.write_text(json.dumps(all_rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
