"""Benchmark: closed-loop rollout speed in control ticks per second, and where a policy's time goes.

Run: ``uv run python benchmarks/closed_loop.py [--robots so101 pepper_arm] [--scenes 10]
[--model-uri models:/xembody-policy@champion --tracking-uri sqlite:///data/mlflow/mlflow.db]``

On the same unseen scenes (``assets.generator.closed_loop.eval_scenes``), in this one process:

* the scripted expert without a camera: the simulator's own cost (execution through the validator's
  clipping and rate limits, forward kinematics, the contact rules in 5 mm sub-steps);
* the expert reading the camera every tick: the same plus a Drake render per tick;
* hold;
* with ``--model-uri``: the policy through its LeRobot-style face (a chunk predicted when its queue runs
  out), with its prediction time split into the encoders and the policy (decoding included).

Each line prints ticks per second and the ratio of its seconds per tick to the camera-free expert's.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from assets.generator.closed_loop import ExpertController, HoldController, eval_scenes, sim_task
from sim_eval.closed_loop import rollout


class CameraReadingExpert(ExpertController):
    needs_camera = True

    def select_action(self, observation):
        _ = observation["observation.images.rgb"]  # renders the frame
        return super().select_action(observation)


def run(scenes, make, camera: bool):
    ticks = secs = succ = 0
    for s in scenes:
        task = sim_task(s, render=camera)
        t = time.perf_counter()
        r = rollout(task, make(s))
        secs += time.perf_counter() - t
        ticks += r.ticks
        succ += r.success
    return ticks, secs, succ


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["so101", "pepper_arm"])
    ap.add_argument("--scenes", type=int, default=10, help="scenes per robot")
    ap.add_argument("--model-uri", default=None, help="a logged policy model (folder, runs:/ or models:/ URI)")
    ap.add_argument("--tracking-uri", default=None, help="MLflow tracking URI for a models:/ or runs:/ URI")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    scenes = {r: eval_scenes(r, args.scenes) for r in args.robots}
    for ss in scenes.values():  # warm-up: plants, kinematics and render scenes built once per robot
        rollout(sim_task(ss[0], render=True), CameraReadingExpert(ss[0]))
    faces = {}
    if args.model_uri:
        import mlflow

        from models.deploy.lerobot_policy import XembodyPolicy

        if args.tracking_uri:
            mlflow.set_tracking_uri(args.tracking_uri)
        for r in args.robots:
            faces[r] = XembodyPolicy.from_pretrained(args.model_uri, robot=r)
    print(f"{args.scenes} unseen scenes per robot; ticks/s in this process (2-core machine, CPU)")
    for robot, ss in scenes.items():
        rows = []
        base = run(ss, ExpertController, camera=False)
        rows.append(("expert, no camera", *base, None))
        rows.append(("expert, camera every tick", *run(ss, CameraReadingExpert, camera=True), None))
        rows.append(("hold", *run(ss, lambda s: HoldController(s.robot), camera=False), None))
        if robot in faces:
            face = faces[robot]
            timing = {"encoders": 0.0, "policy": 0.0, "total": 0.0}
            n_pred = [0]

            class Timed:
                def reset(self):
                    face.reset()

                def select_action(self, obs):
                    before = face.predictions
                    a = face.select_action(obs)
                    if face.predictions > before:
                        n_pred[0] += 1
                        for k in timing:
                            timing[k] += float(face.last_timing.get(k, 0.0))
                    return a

            rows.append(("policy (LeRobot face)", *run(ss, lambda s: Timed(), camera=True), (timing, n_pred[0])))
        base_spt = base[1] / base[0]
        print(f"\n[{robot}]")
        for label, ticks, secs, succ, extra in rows:
            line = (
                f"  {label:28s} {ticks / secs:9.1f} ticks/s   {secs / ticks / base_spt:6.1f}x the expert's "
                f"s/tick   success {succ}/{len(ss)}"
            )
            if extra:
                t, n = extra
                share = t["encoders"] / t["total"] if t["total"] else np.nan
                line += (
                    f"\n  {'':28s} {n} chunks, {1e3 * t['total'] / max(n, 1):.1f} ms each: encoders {share:.0%}, "
                    f"policy + decode {t['policy'] / t['total'] if t['total'] else np.nan:.0%}; prediction "
                    f"{t['total'] / secs:.0%} of the rollout"
                )
            print(line)


if __name__ == "__main__":
    main()
