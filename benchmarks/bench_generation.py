"""Generation throughput of the built-in dataset.

Prints, measured in this one process:
  * episodes/s and camera frames/s of the full generator (plan + IK + render + JPEG + MCAP),
  * the share of that time spent rendering,
  * the ratio of generator frames/s to a bare render loop of the same scenes (the baseline),
and, with --profile, the wall time of a whole profile with N worker processes against the
issue's 5-minute budget for `small`.

    uv run python benchmarks/bench_generation.py                # quick: 2 episodes x 5 tasks x 3 robots
    uv run python benchmarks/bench_generation.py --profile small --workers 2
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from assets.generator.build import generate_profile
from assets.generator.generator import episode_to_mcap, generate_episode
from assets.generator.profiles import Profile, get_profile
from assets.generator.scene import scene_for
from assets.generator.tasks import TASK_FAMILIES
from sim_eval.robots.plant import load_robot

SMALL_BUDGET_S = 300.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robots", nargs="*", default=["panda", "ur5", "pepper_arm"])
    ap.add_argument("--episodes", type=int, default=2, help="episodes per (robot, task)")
    ap.add_argument("--profile", default=None, help="also time a whole profile (e.g. small)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()

    prof = Profile("bench", tuple(args.robots), TASK_FAMILIES, args.episodes, seed=123)
    for r in args.robots:  # model loading and mesh conversion are one-off costs, not throughput
        load_robot(r)
        scene_for(r)
    t0 = time.perf_counter()
    frames = render_s = 0.0
    n_eps = 0
    states = []
    for r in args.robots:
        for fam in TASK_FAMILIES:
            for i in range(args.episodes):
                ep = generate_episode(r, fam, i, prof)
                episode_to_mcap(ep, prof)
                frames += len(ep.frames)
                render_s += ep.render_seconds
                n_eps += 1
                states.append((r, ep.q[np.all(np.isfinite(ep.q), axis=1)], len(ep.frames)))
    total = time.perf_counter() - t0

    # Baseline: render the same number of frames per robot, nothing else.
    t1 = time.perf_counter()
    base_frames = 0
    for r, q, n in states:
        scene = scene_for(r)
        for k in range(n):
            scene.render(q[min(k, len(q) - 1)], 1.0, {})
            base_frames += 1
    base = time.perf_counter() - t1
    gen_fps, base_fps = frames / total, base_frames / base
    print(
        f"generator: {n_eps} episodes, {int(frames)} frames in {total:.2f}s -> {n_eps / total:.2f} episodes/s, "
        f"{gen_fps:.1f} frames/s"
    )
    print(f"rendering share of generator time: {render_s / total:.1%}")
    print(f"baseline bare render loop: {base_fps:.1f} frames/s; generator/baseline ratio = {gen_fps / base_fps:.2f}")

    if args.profile:
        p = get_profile(args.profile)
        with tempfile.TemporaryDirectory() as d:
            t2 = time.perf_counter()
            res = generate_profile(p, Path(d), workers=args.workers)
            wall = time.perf_counter() - t2
        eps = sum(r.episodes for r in res)
        fr = sum(r.frames for r in res)
        print(
            f"profile {p.name}: {eps} episodes, {fr} frames in {wall:.1f}s with {args.workers} workers "
            f"({fr / wall:.1f} frames/s)"
        )
        if p.name == "small":
            print(f"small profile time / 5-minute budget = {wall / SMALL_BUDGET_S:.2f} (target <= 1.00)")


if __name__ == "__main__":
    main()
