"""EfficientNet-Lite0 features by input resolution: time per frame, and whether the resolution is enough.

    uv run python benchmarks/image_encoder.py [--data DIR] [--profile small] [--ticks 6] [--px 64 96 128 224]

Reads the synced datasets of ``<data>/prepared/<profile>`` (``--data`` defaults to
$XEMBODY_DATA, else ./data); without them it generates the tiny profile and ingests it into a
temporary folder. From every episode it takes ``--ticks`` evenly spaced control ticks of the
first camera (decoded once), then, at each resolution in this one process:

* ms/frame: ``ImageEncoder(px, batch_size=64).encode`` of ``--time-frames`` of those frames
  (no cache; after each encoder's first full pass, which loads it), the median of
  ``--rounds`` rounds with the resolutions interleaved, and its ratio to the 224 px time (the
  model's native resolution);
* probes on the features (cosine k-nearest neighbours, k=5), cross-validated in 3 folds by
  episode (each robot x task family's episodes dealt round-robin, so no episode is on both
  sides): a held-out frame predicts its episode's task family (majority vote; neighbours from
  any robot, and from the same robot only) and the end-effector position
  ``observation.ee_pose[:3]`` at that tick (mean of same-robot neighbours; R^2 against that
  robot's train mean, and RMSE in metres). Family accuracies carry their standard error over
  episodes.

A raw-pixel row (frames area-averaged to 16 x 12, the same probe) shows what the encoder adds.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from assets.core.feature_keys import EE_POSE
from assets.episodes.frame_reader import read_tick_frames
from assets.windows.prepare import load_episode_info, load_episodes
from benchmarks.timing import time_rounds
from models.encoders.frozen import ImageEncoder

os.environ.setdefault("HF_HUB_OFFLINE", "1")

K = 5


def dataset_dirs(data: Path, profile: str) -> tuple[list[Path], str]:
    """The synced datasets to read, and where they came from."""
    synced = data / "prepared" / profile / "synced" / "lerobot"
    dirs = sorted(p for p in synced.glob("*") if (p / "meta" / "info.json").is_file())
    if dirs:
        return dirs, f"prepared/{profile}"
    from assets.episodes.ingest import ingest
    from assets.generator.build import generate_profile
    from assets.generator.profiles import get_profile

    tmp = Path(tempfile.mkdtemp(prefix="xembody-bench-"))
    print(f"no prepared/{profile} under {data}: generating and ingesting the tiny profile in {tmp}")
    generate_profile(get_profile("tiny"), tmp / "rec", workers=1)
    rep = ingest([tmp / "rec" / "tiny"], tmp / "synced")
    return [Path(d["path"]) for d in rep.datasets.values()], "tiny (generated)"


def sample(dirs: list[Path], ticks_per_episode: int):
    """Frames, task family, ee position, group (robot/family) and episode uid per sampled tick."""
    frames, family, ee, group, uid = [], [], [], [], []
    for d in dirs:
        info = load_episode_info(d)
        for ep in load_episodes(d):
            if EE_POSE not in ep.features:
                continue
            n = ep.n_ticks
            ticks = np.unique(np.linspace(0, n - 1, min(ticks_per_episode, n)).round().astype(int))
            fam = info[ep.uid]["task"] or "unknown"
            frames += read_tick_frames(d, ep.episode_index, ticks)
            family += [fam] * len(ticks)
            ee += list(ep.features[EE_POSE][ticks, :3])
            group += [f"{ep.robot}/{fam}"] * len(ticks)
            uid += [ep.uid] * len(ticks)
    return frames, np.array(family), np.array(ee), np.array(group), np.array(uid)


def folds(group: np.ndarray, uid: np.ndarray, n_folds: int = 3) -> np.ndarray:
    """Fold of each frame: episodes of each robot x family group, sorted by uid, dealt round-robin,
    so an episode's frames are all in one fold."""
    fold = np.zeros(len(uid), int)
    for g in np.unique(group):
        for i, e in enumerate(sorted(set(uid[group == g]))):
            fold[uid == e] = i % n_folds
    return fold


def knn(z: np.ndarray, tr: np.ndarray, te: np.ndarray, robot: np.ndarray, same_robot: bool) -> np.ndarray:
    """Indices (into ``tr``) of the K nearest train frames of each test frame, by cosine."""
    sim = z[te] @ z[tr].T
    if same_robot:
        sim[robot[te][:, None] != robot[tr][None, :]] = -np.inf
    return np.argsort(-sim, axis=1)[:, :K]


def _mean_se(hits: list[tuple[str, bool]]) -> tuple[float, float]:
    """Accuracy over frames, and its standard error over episodes (frames of one episode are not independent)."""
    by_ep: dict[str, list[bool]] = {}
    for u, h in hits:
        by_ep.setdefault(u, []).append(h)
    per = np.array([np.mean(v) for v in by_ep.values()])
    return float(np.mean([h for _, h in hits])), float(per.std(ddof=1) / np.sqrt(len(per)))


def probe(
    x: np.ndarray, family: np.ndarray, ee: np.ndarray, robot: np.ndarray, uid: np.ndarray, fold: np.ndarray
) -> dict:
    """Cross-validated (by episode) k-NN probes: family accuracy with neighbours from any robot and
    from the same robot; ee-position R^2 (vs the train mean of the same robot) and RMSE (m), same robot."""
    z = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
    hit_any, hit_same, err, base = [], [], [], []
    for f in np.unique(fold):
        tr, te = np.flatnonzero(fold != f), np.flatnonzero(fold == f)
        for same, hits in ((False, hit_any), (True, hit_same)):
            nn = knn(z, tr, te, robot, same)
            votes = family[tr][nn]
            hits += [(u, max(set(v), key=list(v).count) == t) for u, v, t in zip(uid[te], votes, family[te])]
            if same:
                err.append(ee[tr][nn].mean(1) - ee[te])
                means = {r: ee[tr][robot[tr] == r].mean(0) for r in np.unique(robot[te])}
                base.append(ee[te] - np.stack([means[r] for r in robot[te]]))
    err, base = np.concatenate(err), np.concatenate(base)
    return {
        "family_any": _mean_se(hit_any),
        "family_same": _mean_se(hit_same),
        "ee_r2": 1.0 - float((err**2).sum() / (base**2).sum()),
        "ee_rmse": float(np.sqrt((err**2).sum(1).mean())),
    }


def time_encoders(encoders: list[ImageEncoder], frames: list[np.ndarray], rounds: int) -> list[float]:
    """Median ms/frame of each encoder over ``rounds`` rounds, the encoders interleaved in each
    round so that load from other work on the machine falls on all of them alike."""
    timings = time_rounds({i: (lambda enc=enc: enc.encode(frames)) for i, enc in enumerate(encoders)}, rounds)
    return [float(np.median([s * 1e3 / len(frames) for s in timings[i].times_s])) for i in range(len(encoders))]


def _pm(v: tuple[float, float]) -> str:
    return f"{v[0]:.2f}±{v[1]:.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=Path(os.environ.get("XEMBODY_DATA") or "data"))
    ap.add_argument("--profile", default="small")
    ap.add_argument("--ticks", type=int, default=6, help="ticks sampled per episode")
    ap.add_argument("--px", type=int, nargs="+", default=[64, 96, 128, 224])
    ap.add_argument("--time-frames", type=int, default=128, help="frames per timing round (two batches of 64)")
    ap.add_argument("--rounds", type=int, default=3, help="timing rounds (median)")
    args = ap.parse_args()

    import cv2
    import torch

    dirs, source = dataset_dirs(args.data, args.profile)
    t0 = time.perf_counter()
    frames, family, ee, group, uid = sample(dirs, args.ticks)
    robot = np.array([u.split("/")[0] for u in uid])
    fold = folds(group, uid)
    print(
        f"{source}: {len(dirs)} robots, {len(set(uid))} episodes, {len(frames)} frames, {len(set(family))} families; "
        f"decoded in {time.perf_counter() - t0:.1f} s; torch threads {torch.get_num_threads()}"
    )
    chance = max((family == f).mean() for f in set(family))
    rows = []
    raw = np.stack([cv2.resize(f, (16, 12), interpolation=cv2.INTER_AREA).ravel() for f in frames]).astype(np.float32)
    rows.append(("raw pixels 16x12", None, probe(raw - raw.mean(0), family, ee, robot, uid, fold)))
    encoders = [ImageEncoder(px, batch_size=64) for px in sorted(set(args.px) | {224})]
    feats = [enc.encode(frames) for enc in encoders]  # also the warm-up of each
    rng = np.random.default_rng(0)
    subset = [frames[i] for i in rng.choice(len(frames), min(args.time_frames, len(frames)), replace=False)]
    for enc, x, ms in zip(encoders, feats, time_encoders(encoders, subset, args.rounds)):
        rows.append((enc.name, ms, probe(x, family, ee, robot, uid, fold)))
    base = next(r[1] for r in rows if r[0].endswith("@224px"))
    print(
        f"\nk-NN probes (k={K}), 3-fold cross-validation by episode; family chance (majority) {chance:.2f}; "
        "ee: neighbours and baseline mean from the same robot"
    )
    print(
        f"{'features':<26}{'ms/frame':>9}{'vs 224px':>9}{'family any':>13}{'family same':>13}{'ee R^2':>8}{'ee RMSE m':>10}"
    )
    for name, ms, p in rows:
        t = f"{ms:9.1f}{ms / base:9.2f}" if ms is not None else f"{'-':>9}{'-':>9}"
        print(
            f"{name:<26}{t}{_pm(p['family_any']):>13}{_pm(p['family_same']):>13}{p['ee_r2']:8.2f}{p['ee_rmse']:10.3f}"
        )


if __name__ == "__main__":
    main()
