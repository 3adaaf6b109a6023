"""The served policy model: latency per request over HTTP, and the share of a prediction spent in the encoders.

    uv run python benchmarks/serving.py [--requests 50] [--robot so101]
    uv run python benchmarks/serving.py --model-uri models:/xembody-policy@champion --tracking-uri sqlite:///mlflow.db

Without ``--model-uri`` it trains a tiny policy on synthetic episodes (panda and ur5 the sources, so101
the target; random features, made-up motion) and logs it with ``log_policy_model`` into a temporary
sqlite MLflow; the model's size is then not a real one's, but the encoders and the raw-input path are
(the encoders dominate either way). It then

* serves the model with ``mlflow models serve --env-manager local`` on a free localhost port and POSTs
  ``--requests`` requests one at a time, each one row: a real frame of the robot's camera (Drake render
  at the next configuration of a slow joint-space sine, base64 PNG), the instruction, the joint state,
  the previous tick's tool pose and the gripper command (``--warmup`` untimed requests first: the first
  loads the robot's descriptor and Drake plant); client-side wall time per request, p50 / p99;
* loads the same model in this process (``models.deploy.robot_model.RobotPolicy``) and predicts the same
  rows one at a time: the median seconds of each stage (``last_timing``: checking the row and decoding
  the frame, the encoders, the scene and motion vectors, the policy with its decoding) and the
  encoders' share of the total (instruction features are cached per text, as served).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from models.deploy.serving import post_json, served_model

os.environ.setdefault("HF_HUB_OFFLINE", "1")

INSTRUCTION = "put the red cube on the blue plate"
SYNTHETIC_ROBOTS = {"panda": ("joint_position", 7, 8), "ur5": ("ee_delta", 6, 7), "so101": ("joint_position", 5, 6)}


def _synthetic_episode(robot: str, n: int, T: int = 20):
    from assets.core.feature_keys import ACTION, EE_DELTA, EE_POSE, OBS_STATE
    from assets.windows.prepare import EpisodeArrays

    conv, dof, adim = SYNTHETIC_ROBOTS[robot]
    rng = np.random.default_rng(hash((robot, n)) % 1000)
    state = np.cumsum(rng.normal(0, 0.05, (T, dof)), 0)
    if conv == "joint_position":
        action = np.column_stack([np.vstack([state[1:], state[-1:]]), rng.random(T)])
    else:
        action = rng.normal(0, 0.01, (T, adim))
    pose = np.column_stack([0.4 + 0.01 * np.arange(T)[:, None] * np.ones((T, 3)), np.tile([1, 0, 0, 0], (T, 1))])
    delta = np.column_stack(
        [np.vstack([np.diff(pose[:, :3], axis=0), np.zeros((1, 3))]), np.zeros((T, 3)), rng.random(T)]
    )
    feats = {OBS_STATE: state, ACTION: action, EE_POSE: pose, EE_DELTA: delta}
    return EpisodeArrays(uid=f"{robot}/ep{n}", robot=robot, episode_index=n, convention=conv, features=feats)


def log_tiny_policy(root: Path, image_px: int) -> tuple[str, str]:
    """Train a tiny policy on synthetic episodes and log it to a sqlite MLflow under ``root``: (tracking
    URI, model URI)."""
    from assets.windows.prepare import build_stats
    from models.experiment import tracking as T
    from models.experiment.policy_experiment import policy_input_example
    from models.ravla.configuration_ravla import RAVLAConfig
    from models.ravla.memory_bank import MemoryBank
    from models.ravla.pyfunc import log_policy_model
    from models.ravla.training import retrieve, train
    from models.ravla.windows import Features, episode_tensors, texts_needed, window_set
    from sim_eval.robots.descriptor import descriptor_for

    cfg = RAVLAConfig(chunk_size=8, d_model=64, d_item=64, top_k=4, epochs=1, dropout=0.0)
    eps, splits, info = [], {}, {}
    for robot in SYNTHETIC_ROBOTS:
        for n in range(4):
            e = _synthetic_episode(robot, n)
            eps.append(e)
            target = robot == "so101"
            split = ("train" if n == 0 else "test") if target else ("train" if n < 3 else "test")
            splits[e.uid] = {"split": split, "platform": "target" if target else "source", "robot": robot}
            info[e.uid] = {"instruction": INSTRUCTION}
    stats = build_stats(eps, splits, "bench")
    rng = np.random.default_rng(0)
    visual = {e.uid: {t: rng.normal(size=1280).astype(np.float32) for t in range(0, e.n_ticks, 2)} for e in eps}
    feats = Features(visual, {t: rng.normal(size=384).astype(np.float32) for t in texts_needed(eps, info)})
    tensors = [episode_tensors(e, info, stats, cfg) for e in eps]
    source = [t for t in tensors if splits[t.uid] == {**splits[t.uid], "platform": "source", "split": "train"}]
    bank = MemoryBank.build(window_set(source, 4, feats, cfg))
    ws = window_set(source, 2, feats, cfg)
    model, _ = train(cfg, ws, retrieve(ws, bank, cfg), bank, seed=0)
    targets = window_set([t for t in tensors if t.robot == "so101" and splits[t.uid]["split"] == "test"], 8, feats, cfg)
    prompts = {r: feats.t(descriptor_for(r).to_prompt()) for r in SYNTHETIC_ROBOTS}
    tcfg = T.TrackingConfig(root / "mlflow")
    cl = T.client(tcfg)
    with T.tracked_run(cl, T.experiment_id(cl, "policies", tcfg), "bench policy", {T.POLICY_TAG: "policy"}) as rid:
        uri = log_policy_model(
            cl, rid, model, cfg, stats, bank, prompts, policy_input_example(targets), image_px=image_px
        )
    return cl.tracking_uri, uri


def request_rows(robot: str, n: int) -> list[dict]:
    """``n`` raw rows of consecutive control ticks: a slow sine around the robot's home configuration,
    each with its rendered frame, the previous tick's tool pose and the gripper command."""
    from pydrake.math import RigidTransform

    from assets.generator.scene import scene_for
    from models.deploy.observation import encode_image, tool_pose
    from sim_eval.kinematics import kinematics_for
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for(robot)
    reach = float(d.workspace["p95_reach"])
    lo, hi = np.asarray(d.joint_lower), np.asarray(d.joint_upper)
    home = np.clip(kinematics_for(robot).home, lo + 0.1, hi - 0.1)
    t = np.arange(n + 1) / max(n, 1)
    phase = np.linspace(0, np.pi, len(home))
    q = np.clip(home + 0.1 * np.sin(2 * np.pi * t[:, None] + phase), lo, hi)
    grip = 0.5 + 0.5 * np.cos(np.pi * t)
    poses = {
        "cube_red": RigidTransform([0.55 * reach, 0.15 * reach, 0.02]),
        "target_blue": RigidTransform([0.55 * reach, -0.2 * reach, 0.002]),
    }
    scene = scene_for(robot)
    rows = []
    for k in range(1, n + 1):
        rows.append(
            {
                "robot": robot,
                "image": encode_image(scene.render(q[k], float(grip[k]), poses)),
                "instruction": INSTRUCTION,
                "state": q[k].tolist(),
                "previous_ee_pose": tool_pose(robot, q[k - 1]).tolist(),
                "gripper_command": float(grip[k - 1]),
            }
        )
    return rows


def _post(url: str, row: dict) -> dict:
    cols = list(row)
    status, body = post_json(url, {"dataframe_split": {"columns": cols, "data": [[row[c] for c in cols]]}})
    if status != 200:
        raise RuntimeError(f"the server answered {status}: {str(body)[:2000]}")
    return body


def served_latencies(model_uri: str, tracking_uri: str | None, rows: list[dict], warmup: int, log: Path) -> list[float]:
    """Seconds per request of ``rows[warmup:]`` POSTed one at a time to ``mlflow models serve``, after the
    first ``warmup`` rows untimed."""
    with served_model(model_uri, log, tracking_uri) as (base, up_s):
        print(f"server up in {up_s:.1f} s")
        for row in rows[:warmup]:
            _post(base + "/invocations", row)
        times = []
        for row in rows[warmup:]:
            t = time.perf_counter()
            answer = _post(base + "/invocations", row)
            times.append(time.perf_counter() - t)
            chunk = np.asarray(answer["predictions"][0]["actions_clipped"], float)
            if not np.isfinite(chunk).all():
                raise RuntimeError("the server answered a non-finite chunk")
        return times


def in_process_stages(model_dir: str, rows: list[dict], warmup: int) -> dict[str, list[float]]:
    """Each ``last_timing`` stage's seconds over ``rows[warmup:]`` predicted one at a time in this process
    (the first ``warmup`` rows untimed)."""
    from models.deploy.robot_model import RobotPolicy

    rp = RobotPolicy.from_model_dir(Path(model_dir))
    for row in rows[:warmup]:
        rp.predict_chunks([row])
    stages: dict[str, list[float]] = {}
    for row in rows[warmup:]:
        rp.predict_chunks([row])
        for k, v in rp.last_timing.items():
            stages.setdefault(k, []).append(v)
    return stages


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model-uri", help="a logged policy model (default: train and log a tiny one)")
    ap.add_argument("--tracking-uri", help="the MLflow tracking URI the model URI resolves against")
    ap.add_argument("--robot", default="so101", help="the robot whose frames are sent (the model must know it)")
    ap.add_argument("--requests", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--image-px", type=int, default=96, help="the tiny model's image encoder resolution")
    args = ap.parse_args(argv)
    if args.requests < 1:
        ap.error("--requests must be >= 1")

    import mlflow

    with tempfile.TemporaryDirectory(prefix="xembody-serving-", ignore_cleanup_errors=True) as d:
        tmp = Path(d)
        tracking, uri = args.tracking_uri, args.model_uri
        if uri is None:
            t = time.perf_counter()
            tracking, uri = log_tiny_policy(tmp, args.image_px)
            print(f"logged a tiny synthetic-data policy in {time.perf_counter() - t:.1f} s: {uri}")
        if tracking:
            mlflow.set_tracking_uri(tracking)
        model_dir = mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(tmp / "model"))
        rows = request_rows(args.robot, args.warmup + args.requests)
        served = served_latencies(uri, tracking, rows, args.warmup, tmp / "serve.log")
        stages = in_process_stages(model_dir, rows, args.warmup)
    timed = rows[args.warmup :]
    total = sum(stages["total"])
    share = sum(stages["encoders"]) / total
    print()
    print(f"policy model {uri}, robot {args.robot}, {len(timed)} requests of one row, one at a time")
    print(f"| {'measure':<44} | {'ms':>9} |")
    print(f"|{'-' * 46}|{'-' * 11}|")
    print(f"| {'served: latency per request, p50':<44} | {1e3 * _pct(served, 50):>9.1f} |")
    print(f"| {'served: latency per request, p99':<44} | {1e3 * _pct(served, 99):>9.1f} |")
    print(f"| {'served: latency per request, mean':<44} | {1e3 * statistics.fmean(served):>9.1f} |")
    for key, what in (
        ("total", "in-process prediction, median"),
        ("inputs", "  rows checked, frame decoded, FK (median)"),
        ("encoders", "  encoders: image, text, keypoints (median)"),
        ("features", "  scene and motion vectors (median)"),
        ("policy", "  policy incl. decoding (median)"),
    ):
        print(f"| {what:<44} | {1e3 * statistics.median(stages[key]):>9.1f} |")
    print(f"| {'encoders share of in-process prediction':<44} | {100 * share:>8.1f}% |")
    print(
        f"| {'in-process share of served p50':<44} | {100 * statistics.median(stages['total']) / _pct(served, 50):>8.1f}% |"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
