"""Benchmark: where the policy's colour keypoints put the instructed object, against where it was.

Run: ``uv run python benchmarks/scene_keypoints.py --data data/prepared/small/synced``

For every correctly calibrated episode with a recorded final object position (``details.final_object_xy``
in the labels), the instructed object's colour keypoint in the episode's last frame is cast onto the
table through the recorded calibration (``models.encoders.scene.table_xy``) and compared with that
position. Two ways to find the keypoint, in the same process:

* ``every pixel``: the centroid of every pixel of the hue (colour keypoints v1);
* ``policy``: what the policy reads now (``models.ravla.features.episode_keypoints``): the largest region
  of the hue on the frame with the robot's own pixels blacked out.

Prints, per robot and colour, the median error and the share of episodes off by more than 5 cm (or with
no keypoint), and the share over all episodes for each.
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a folder of ingested LeRobot datasets (with labels)")
    args = ap.parse_args()

    from assets.curation.engine import list_episodes
    from assets.windows.prepare import load_episode_info, load_episodes
    from models.encoders.scene import OBJECT_HEIGHT_M, ColourKeypoints, ground_instruction, table_xy
    from models.judge.training import episode_labels
    from models.ravla.features import episode_keypoints
    from pipelines.app.cli_curation import dataset_dirs

    dirs = dataset_dirs(Path(args.data))
    labels = episode_labels(list_episodes(dirs))
    kp = ColourKeypoints()
    err: dict[str, dict[tuple[str, str], list[float]]] = {"every pixel": defaultdict(list), "policy": defaultdict(list)}
    from assets.episodes.frame_reader import read_tick_frames

    for d in dirs:
        info = load_episode_info(d)
        for e in load_episodes(d):
            lab, cal = labels.get(e.uid), info.get(e.uid, {}).get("calibration")
            final = ((lab or {}).get("details") or {}).get("final_object_xy")
            if not lab or not cal or final is None or "miscalibration" in lab.get("defects", []):
                continue
            colour = ground_instruction(lab.get("instruction", "")).object_color
            last = np.array([e.n_ticks - 1])
            found = {
                "every pixel": every_pixel_keypoints(read_tick_frames(d, e.episode_index, last)[0]),
                "policy": episode_keypoints(d, e, last, cal, kp)[0],
            }
            for way, k in found.items():
                xy = table_xy(k, colour, cal, OBJECT_HEIGHT_M)
                err[way][(e.robot, colour)].append(np.inf if xy is None else float(np.linalg.norm(xy - final)))
    keys = sorted(err["policy"])
    print(f"{'robot':<12}{'colour':<8}{'n':>4}  " + "".join(f"{w + ' median / > 5 cm':>30}" for w in err))
    for key in keys:
        cells = []
        for way in err:
            a = np.array(err[way][key])
            fin = a[np.isfinite(a)]
            med = f"{np.median(fin):.3f} m" if fin.size else "-"
            cells.append(f"{med + ' / ' + format(float((a > FAR_M).mean()), '.2f'):>30}")
        print(f"{key[0]:<12}{str(key[1]):<8}{len(err['policy'][key]):>4}  " + "".join(cells))
    for way in err:
        a = np.concatenate([np.array(v) for v in err[way].values()])
        print(
            f"{way}: {a.size} episodes, off by more than {FAR_M * 100:.0f} cm or missing: {float((a > FAR_M).mean()):.3f}"
        )


if __name__ == "__main__":
    main()
