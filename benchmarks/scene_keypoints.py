"""Benchmark: where the policy's colour keypoints put the instructed object, against where it was.

Run: ``uv run python benchmarks/scene_keypoints.py --data data/prepared/small/synced``

For every correctly calibrated episode, the instructed object's colour keypoint is cast onto the table
through the recorded calibration (``models.encoders.scene.table_xy``) and compared with where the object
was, in two frames:

* ``last``: the episode's last frame, against the recorded final object position
  (``details.final_object_xy`` in the labels);
* ``grasp``: the frame of the tick where the gripper first closes, in a successful pick-and-place or move
  episode, against the tool's position then (the object lies between the fingers): the moment a policy
  must see the object under its own gripper.

Three ways to find the keypoint, in the same process:

* ``every pixel``: the centroid of every pixel of the hue (colour keypoints v1, the baseline);
* ``robot out``: the largest region of the hue on the frame with every pixel of the rendered robot
  blacked out (v2);
* ``policy``: what the policy reads now (``models.ravla.features.episode_keypoints``, v3): the largest
  region, with only the robot's own paint left out (``models.encoders.scene.without_robot``).

Prints, per frame, robot and colour, the median error and the share of episodes off by more than 5 cm
(or with no keypoint), and the share over all episodes for each way.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np

FAR_M = 0.05  # an object position off by more than this (or missing) counts as wrong


def every_pixel_keypoints(frame: np.ndarray) -> np.ndarray:
    """Colour keypoints v1: per colour, the centroid of every pixel of its hue (no region, no robot mask)."""
    from models.encoders.scene import COLOURS, KEYPOINT_DIM, MIN_SHARE, color_mask

    h, w = frame.shape[:2]
    out = np.zeros(len(COLOURS) * KEYPOINT_DIM, np.float32)
    for j, c in enumerate(COLOURS):
        m = color_mask(frame, c)
        if m.mean() < MIN_SHARE:
            out[3 * j : 3 * j + 2] = 0.5
            continue
        v, u = np.nonzero(m)
        out[3 * j : 3 * j + 3] = ((u.mean() + 0.5) / w, (v.mean() + 0.5) / h, m.mean())
    return out


def robot_out_keypoints(frame: np.ndarray, robot: str, q: np.ndarray, calibration: dict) -> np.ndarray:
    """Colour keypoints v2: the largest region of each hue, every pixel of the rendered robot blacked out."""
    from models.encoders.scene import ColourKeypoints
    from sim_eval.render import RenderError, robot_silhouette

    f = np.array(frame, copy=True)
    h, w = f.shape[:2]
    try:
        f[robot_silhouette(robot, q, 1.0, calibration["X_BC"], w, h, calibration["K"])] = 0
    except RenderError:
        pass
    return ColourKeypoints().encode([f])[0]


def grasp_tick(e) -> int | None:
    """The first tick where the gripper command (the action's last column: 1 open, 0 closed) falls below
    half after being open, or None."""
    from assets.core.feature_keys import ACTION

    g = np.asarray(e.features[ACTION], float)[:, -1]
    opened = np.flatnonzero(g >= 0.5)
    if not opened.size:
        return None
    closed = np.flatnonzero((g < 0.5) & (np.arange(len(g)) > opened[0]))
    return int(closed[0]) if closed.size else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a folder of ingested LeRobot datasets (with labels)")
    args = ap.parse_args()

    from assets.core.feature_keys import EE_POSE, OBS_STATE
    from assets.curation.engine import list_episodes
    from assets.episodes.frame_reader import read_tick_frames
    from assets.windows.prepare import load_episode_info, load_episodes
    from models.encoders.scene import OBJECT_HEIGHT_M, ColourKeypoints, ground_instruction, table_xy, task_kind
    from models.judge.training import episode_labels
    from models.ravla.features import episode_keypoints
    from pipelines.app.cli_curation import dataset_dirs

    dirs = dataset_dirs(Path(args.data))
    labels = episode_labels(list_episodes(dirs))
    kp = ColourKeypoints()
    ways = ("every pixel", "robot out", "policy")
    err = {(frame, way): defaultdict(list) for frame in ("last", "grasp") for way in ways}
    for d in dirs:
        info = load_episode_info(d)
        for e in load_episodes(d):
            lab, cal = labels.get(e.uid), info.get(e.uid, {}).get("calibration")
            if not lab or not cal or "miscalibration" in lab.get("defects", []):
                continue
            colour = ground_instruction(lab.get("instruction", "")).object_color
            truths = {}
            final = (lab.get("details") or {}).get("final_object_xy")
            if final is not None:
                truths["last"] = (e.n_ticks - 1, np.asarray(final, float))
            tick = grasp_tick(e)
            if lab.get("success") and task_kind(lab.get("instruction", "")) in ("place", "move") and tick is not None:
                truths["grasp"] = (tick, np.asarray(e.features[EE_POSE][tick, :2], float))
            for frame, (t, truth) in truths.items():
                image = read_tick_frames(d, e.episode_index, np.array([t]))[0]
                q = np.asarray(e.features[OBS_STATE][t], float)
                found = {
                    "every pixel": every_pixel_keypoints(image),
                    "robot out": robot_out_keypoints(image, e.robot, q, cal),
                    "policy": episode_keypoints(d, e, np.array([t]), cal, kp)[0],
                }
                for way, k in found.items():
                    xy = table_xy(k, colour, cal, OBJECT_HEIGHT_M)
                    off = np.inf if xy is None else float(np.linalg.norm(xy - truth))
                    err[(frame, way)][(e.robot, colour)].append(off)
    for frame in ("last", "grasp"):
        keys = sorted(err[(frame, "policy")])
        print(f"\n{frame} frame")
        print(f"{'robot':<12}{'colour':<8}{'n':>4}  " + "".join(f"{w + ' median / > 5 cm':>30}" for w in ways))
        for key in keys:
            cells = []
            for way in ways:
                a = np.array(err[(frame, way)][key])
                fin = a[np.isfinite(a)]
                med = f"{np.median(fin):.3f} m" if fin.size else "-"
                cells.append(f"{med + ' / ' + format(float((a > FAR_M).mean()), '.2f'):>30}")
            print(f"{key[0]:<12}{str(key[1]):<8}{len(err[(frame, 'policy')][key]):>4}  " + "".join(cells))
        for way in ways:
            a = np.concatenate([np.array(v) for v in err[(frame, way)].values()] or [np.zeros(0)])
            share = float((a > FAR_M).mean()) if a.size else float("nan")
            print(f"{frame} / {way}: {a.size} episodes, off by more than {FAR_M * 100:.0f} cm or missing: {share:.3f}")


if __name__ == "__main__":
    main()
