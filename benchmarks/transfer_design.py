"""Which policy design transfers to a body it never trained on, chosen on the source robots only.

Leave-one-source-robot-out: each source robot in turn is the pseudo-target; a small policy of each
design is trained on the other sources' train windows and scored (``window_ape``) on the
pseudo-target's test windows, beside the references (hold, the few-shot ridge on the pseudo-target's
own train windows, and the bounds that see the truth). The real targets' test windows are not read
unless ``--read-targets`` is given, once, for the design the pseudo-targets chose. Usage::

    uv run python benchmarks/transfer_design.py --data data --profile small

Needs the main job materialized for the profile (prepared data and ``frame_features``).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

INPUT_SETS = {
    "vla": ("image", "instruction", "e_vec", "e_prompt", "state", "state_mask", "ee"),  # what BC-VLA reads today
    "shared": ("instruction", "ee", "motion_in"),  # instruction, tool pose and motion: the same on every body
    "shared+scene": ("instruction", "ee", "motion_in", "scene"),  # + object / plate positions from the camera
    "scene-only": ("ee", "motion_in", "scene"),  # without the sentence embedding
    "scene-static": ("ee", "grip_in", "scene"),  # without the tool's last velocity
    "scene+pace": ("ee", "motion_in", "scene", "pace"),  # + the body's pace (log reach/s, ``body_speed``)
    "scene+phase": ("ee", "motion_in", "scene", "phase"),  # + the last rest (``keypose``): where, how long ago
}


@dataclass(frozen=True)
class Design:
    inputs: str  # key of INPUT_SETS
    space: str  # "joint": the unified normalized tensor (change from hold); "tool": tool motion + IK;
    # "tool_time": tool motion at fixed times after the start, sampled at the body's ticks, + IK;
    # "keypose": the next rests' tool positions and gripper, through the body's IK and timing law
    orientation: bool = True  # IK on position and orientation (False: position only)
    clock: str = "wall"  # tool_time only: "wall" seconds, or the body's own clock ("body", "body-clamped":
    # the pace predicted from the body's speed capability, kept inside the sources' range)
    headroom: float = 0.0  # > 0: decode time-scaled to this share of the velocity limits (``decode_trajectory``)
    learner: str = "mlp"  # "mlp", or "knn": the mean target of the k nearest training windows (standardized
    # inputs, Euclidean, at most one window per episode): what retrieval alone carries


DESIGNS = {
    "joint/vla": Design("vla", "joint"),
    "joint/shared+scene": Design("shared+scene", "joint"),
    "tool/vla": Design("vla", "tool"),
    "tool/shared": Design("shared", "tool"),
    "tool/shared+scene": Design("shared+scene", "tool"),
    "tool/scene-only": Design("scene-only", "tool"),
    "tool_time/scene-only": Design("scene-only", "tool_time"),
    "tool_time/shared+scene": Design("shared+scene", "tool_time"),
    "tool_time/scene-static": Design("scene-static", "tool_time"),
    "tool_time/scene-only/position-ik": Design("scene-only", "tool_time", orientation=False),
    "tool_time/scene-only/position-ik/scaled-0.95": Design("scene-only", "tool_time", False, headroom=0.95),
    "tool_time/scene-only/position-ik/scaled-0.6": Design("scene-only", "tool_time", False, headroom=0.6),
    "tool_time/scene+pace/position-ik": Design("scene+pace", "tool_time", orientation=False),
    "body_time/scene-only/position-ik": Design("scene-only", "tool_time", False, clock="body"),
    "body_time/scene-only/position-ik/clamped": Design("scene-only", "tool_time", False, clock="body-clamped"),
    "body_time/scene-only/position-ik/scaled-0.6": Design("scene-only", "tool_time", False, "body", 0.6),
    "knn/body_time/scene-only/position-ik": Design("scene-only", "tool_time", False, "body", learner="knn"),
    "keypose/scene-only": Design("scene-only", "keypose"),
    "keypose/scene+phase": Design("scene+phase", "keypose"),
    "knn/keypose/scene+phase": Design("scene+phase", "keypose", learner="knn"),
}


def add_keyposes(ws) -> None:
    """ws.arrays['keypose'] (each window's next ``KEYPOSES`` rests, ``models.ravla.keypose``), ['rest_tick']
    (the last rest its joint log confirms) and ['phase'] (that rest's tool offset [reach], seconds since,
    its gripper command)."""
    from assets.core.feature_keys import EE_POSE
    from models.ravla.configuration_ravla import PHASE_DIM
    from models.ravla.keypose import (
        KEYPOSE_DIM,
        KEYPOSES,
        episode_events,
        gripper_commands,
        keypose_targets,
        rest_inputs,
    )

    n = len(ws)
    kp = np.zeros((n, KEYPOSES, KEYPOSE_DIM), np.float32)
    tick, phase = np.zeros(n, np.int64), np.zeros((n, PHASE_DIM), np.float32)
    cache: dict[str, list] = {}
    for r in range(n):
        e = ws.episodes[ws.episode[r]]
        if e.uid not in cache:
            cache[e.uid] = episode_events(e)
        ev, s = cache[e.uid], int(ws.start[r])
        tool, grip = e.raw.features[EE_POSE][:, :3], gripper_commands(e.actions, int(e.action_cols[-1]))
        kp[r] = keypose_targets(ev, s, tool, grip, e.reach)
        phase[r], tick[r] = rest_inputs(ev, s, tool, grip, e.reach, e.rate_hz)
    ws.arrays["keypose"], ws.arrays["rest_tick"], ws.arrays["phase"] = kp, tick, phase


def decode_keypose_flat(ws, pred: np.ndarray, stats) -> np.ndarray:
    """``models.ravla.keypose.decode_keypose_windows`` of (N, K * 4) keypose predictions."""
    from models.ravla.keypose import KEYPOSE_DIM, decode_keypose_windows, pack

    C = ws.arrays["actions"].shape[1]
    packed = np.stack([pack(p.reshape(-1, KEYPOSE_DIM), C)[0] for p in pred]) if len(pred) else pred
    return decode_keypose_windows(ws, packed, stats)


def fit_knn(X, Y, groups: np.ndarray, k: int = 5):
    """Returns predict(X) -> the mean of Y over each query's k nearest training rows (inputs standardized
    as ``fit_mlp`` does, Euclidean), at most one row per group (episode)."""
    mu, sd = X.mean(0), X.std(0)
    sd = np.where(sd < 1e-3, 1.0, sd)
    Z = (X - mu) / sd

    def predict(Xq):
        Q = (Xq - mu) / sd
        out = np.zeros((len(Q), Y.shape[1]), np.float32)
        for a in range(0, len(Q), 256):
            d2 = ((Q[a : a + 256, None, :] - Z[None]) ** 2).sum(-1)
            for j, row in enumerate(np.argsort(d2, 1)):
                _, first = np.unique(groups[row], return_index=True)
                out[a + j] = Y[row[np.sort(first)[:k]]].mean(0)
        return out

    return predict


def add_clock(ws, model, clamped: bool) -> None:
    """ws.arrays['clock'] (each window's body clock, reference seconds per second) and ['pace'] (log of its
    body's pace) from a ``SpeedModel`` fitted on the training sources."""
    from dataclasses import replace

    m = replace(model, clamp=clamped)
    f = np.array([m.time_factor(r) for r in ws.robots], np.float32)
    ws.arrays["clock_clamped" if clamped else "clock"] = f
    if not clamped:
        ws.arrays["pace"] = np.log(f * m.reference)[:, None].astype(np.float32)


def clock_of(ws, design: Design) -> np.ndarray:
    if design.clock == "wall":
        return np.ones(len(ws), np.float32)
    return ws.arrays["clock_clamped" if design.clock == "body-clamped" else "clock"]


def add_shared_inputs(ws, keypoints: dict, info: dict) -> None:
    """ws.arrays['scene'] and ['motion_in'] for every window (``models.ravla.scene_inputs``)."""
    from models.ravla.scene_inputs import MOTION_DIM, SCENE_DIM, motion_inputs, scene_inputs
    from sim_eval.robots.descriptor import descriptor_for

    n = len(ws)
    scene = np.zeros((n, SCENE_DIM), np.float32)
    motion = np.zeros((n, MOTION_DIM), np.float32)
    for r in range(n):
        e = ws.episodes[ws.episode[r]]
        s = int(ws.start[r])
        kp = keypoints.get(e.uid, {}).get(s)
        scene[r] = scene_inputs(e, s, kp, info.get(e.uid, {}).get("calibration"))
        motion[r] = motion_inputs(e, s, descriptor_for(e.robot).control_rate_hz)
    ws.arrays["scene"], ws.arrays["motion_in"] = scene, motion
    ws.arrays["grip_in"] = motion[:, 6:]


def inputs_of(ws, design: Design) -> np.ndarray:
    parts = []
    for k in INPUT_SETS[design.inputs]:
        a = ws.arrays[k].astype(np.float32)
        parts.append(a.reshape(len(ws), -1))
    return np.concatenate(parts, 1)


def fit_mlp(X, Y, M, seed: int, epochs: int, hidden: int = 256):
    """A 2-hidden-layer MLP, inputs standardized, masked MSE, Adam. Returns predict(X) -> Y."""
    import torch

    torch.manual_seed(seed)
    mu, sd = X.mean(0), X.std(0)
    sd = np.where(sd < 1e-3, 1.0, sd)  # a constant input stays in its own units (no blow-up on a new body)
    Xt = torch.from_numpy((X - mu) / sd).float()
    Yt, Mt = torch.from_numpy(Y).float(), torch.from_numpy(M).float()
    net = torch.nn.Sequential(
        torch.nn.Linear(X.shape[1], hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, Y.shape[1]),
    )
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    for _ in range(epochs):
        order = rng.permutation(len(X))
        for b in range(0, len(X), 128):
            i = torch.from_numpy(order[b : b + 128])
            loss = (((net(Xt[i]) - Yt[i]) ** 2) * Mt[i]).sum() / Mt[i].sum().clamp_min(1)
            opt.zero_grad()
            loss.backward()
            opt.step()

    def predict(Xq):
        with torch.no_grad():
            return net(torch.from_numpy((Xq - mu) / sd).float()).numpy()

    return predict


def targets_of(ws, design: Design, stats):
    from models.baselines.references import hold_chunks
    from models.ravla.tool_space import tool_chunks

    C, W = ws.arrays["actions"].shape[1:]
    if design.space == "keypose":
        kp = ws.arrays["keypose"].reshape(len(ws), -1)
        return kp, np.ones_like(kp)
    if design.space == "joint":
        hold = hold_chunks(ws, stats)
        m = ws.arrays["action_mask"]
        return ((ws.arrays["actions"] - hold) * m).reshape(len(ws), -1), m.reshape(len(ws), -1).astype(np.float32)
    if design.space == "tool_time":
        from models.ravla.tool_space import time_grid, tool_trajectory

        g = time_grid(C)
        f = clock_of(ws, design)
        tc = np.stack(
            [tool_trajectory(ws.episodes[i], int(s), g / f[r]) for r, (i, s) in enumerate(zip(ws.episode, ws.start))]
        )
        return tc.reshape(len(ws), -1), np.ones((len(ws), tc[0].size), np.float32)
    tc = tool_chunks(ws)
    m = np.broadcast_to(ws.arrays["action_mask"].any(2, keepdims=True), tc.shape).astype(np.float32)
    return tc.reshape(len(ws), -1), m.reshape(len(ws), -1)


def decode(ws, design: Design, pred: np.ndarray, stats) -> np.ndarray:
    from models.baselines.references import hold_chunks
    from models.ravla.tool_space import TOOL_DIM, decode_tool_chunks

    C, W = ws.arrays["actions"].shape[1:]
    if design.space == "keypose":
        return decode_keypose_flat(ws, pred, stats)
    if design.space == "joint":
        return (hold_chunks(ws, stats) + pred.reshape(len(ws), C, W)) * ws.arrays["action_mask"]
    if design.space == "tool_time":
        from models.ravla.tool_space import at_ticks, decode_trajectory, episode_args, time_grid

        g = time_grid(C)
        f = clock_of(ws, design)
        if design.headroom > 0:
            out = np.zeros((len(ws), C, W), np.float32)
            for r, (p, i) in enumerate(zip(pred, ws.episode)):
                e = ws.episodes[i]
                args = (*episode_args(e, int(ws.start[r])), e.rate_hz, e.action_cols, p.reshape(C, TOOL_DIM))
                out[r] = decode_trajectory(*args, stats, W, design.orientation, float(f[r]), design.headroom)
            return out * ws.arrays["action_mask"]
        pred = np.stack(
            [
                at_ticks(p.reshape(C, TOOL_DIM), g, ws.episodes[i].rate_hz / f[r], C)
                for r, (p, i) in enumerate(zip(pred, ws.episode))
            ]
        )
    return (
        decode_tool_chunks(ws, pred.reshape(len(ws), C, TOOL_DIM), stats, design.orientation) * ws.arrays["action_mask"]
    )


def references(fit_ws, eval_ws, stats) -> dict[str, float]:
    from models.baselines.references import few_shot_ridge, hold_chunks, mean_action_chunks, tool_ik_chunks
    from models.ravla.training import window_ape

    return {
        "hold": float(window_ape(hold_chunks(eval_ws, stats), eval_ws).mean()),
        "few_shot_ridge": float(window_ape(few_shot_ridge(fit_ws, eval_ws, stats)[0], eval_ws).mean()),
        "bound/mean_action": float(window_ape(mean_action_chunks(eval_ws), eval_ws).mean()),
        "bound/tool_ik": float(window_ape(tool_ik_chunks(eval_ws, stats), eval_ws).mean()),
        "bound/keypose": float(
            window_ape(
                decode_keypose_flat(eval_ws, eval_ws.arrays["keypose"].reshape(len(eval_ws), -1), stats), eval_ws
            ).mean()  # fmt: skip
        ),
    }


def score_designs(train, fit, test, stats, designs, seeds: int, epochs: int) -> dict[str, float]:
    """The references on ``test`` (the ridge fitted on ``fit``) and the mean APE over seeds of each design
    trained on ``train``."""
    from models.ravla.training import window_ape

    row = references(fit, test, stats)
    for name in designs:
        d = DESIGNS[name]
        Y, M = targets_of(train, d, stats)
        apes, tool = [], []
        for seed in range(seeds if d.learner == "mlp" else 1):
            f = (
                fit_mlp(inputs_of(train, d), Y, M, seed, epochs)
                if d.learner == "mlp"
                else fit_knn(inputs_of(train, d), Y, np.asarray(train.episode))
            )
            pred = f(inputs_of(test, d))
            apes.append(float(window_ape(decode(test, d, pred, stats), test).mean()))
            if d.space == "tool_time":
                tool.append(tool_position_error(test, d, pred))
        row[name] = float(np.mean(apes))
        if tool:
            row[f"{name} [tool]"] = float(np.mean(tool))
    return row


def tool_position_error(ws, design: Design, pred: np.ndarray) -> float:
    """RMS [reach] of the predicted tool positions at the body's ticks against the recorded ones: the error
    before any decoding, the same quantity on every body whatever its action convention."""
    from models.ravla.tool_space import TOOL_DIM, at_ticks, time_grid, tool_chunks

    C = ws.arrays["actions"].shape[1]
    g, f = time_grid(C), clock_of(ws, design)
    at = np.stack(
        [
            at_ticks(p.reshape(C, TOOL_DIM), g, ws.episodes[i].rate_hz / f[r], C)
            for r, (p, i) in enumerate(zip(pred, ws.episode))
        ]
    )
    return float(np.sqrt(((at[..., :3] - tool_chunks(ws)[..., :3]) ** 2).sum(-1).mean()))


def pseudo_target_data(pdata, held: str):
    """The experiment's data roles with source robot ``held`` played as the target: its test episodes
    are the target test set, its train episodes the few-shot share; the other sources keep theirs (and
    the body clock's speed model is fitted on them alone)."""
    from dataclasses import replace

    from models.ravla.body_speed import BODY_CLOCK_KEY, with_body_clock
    from models.ravla.keypose import LAW_KEY, with_timing_law

    keep = lambda eps: [e for e in eps if e.robot != held]  # noqa: E731
    stats = {k: v for k, v in pdata.stats.items() if k not in (BODY_CLOCK_KEY, LAW_KEY)}
    return replace(
        pdata,
        stats=with_timing_law(with_body_clock(stats, keep(pdata.memory)), keep(pdata.memory)),
        memory=keep(pdata.memory),
        val=keep(pdata.val),
        few_shot=[e for e in pdata.memory if e.robot == held],
        targets=[e for e in pdata.source_test if e.robot == held],
        source_test=keep(pdata.source_test),
    )


FEW_SHOT = "few-shot"  # in ravla_on_pseudo_targets: the real targets' few-shot share is what is scored


def few_shot_data(pdata):
    """The experiment's data roles with the targets' few-shot share (their training windows) as the scored
    windows and nothing to fine-tune on: what a policy that never saw the target body does there."""
    from dataclasses import replace

    return replace(pdata, targets=pdata.few_shot, few_shot=[])


def ravla_on_pseudo_targets(
    pdata,
    feats,
    held_out,
    methods,
    lrs,
    epochs,
    seeds,
    stride,
    data_dir,
    clocks=("body",),
    keys=("frozen",),
    spaces=("tool",),
    items=("per_window",),
    heads=("direct",),
) -> dict:
    """Target APE of the full model's methods (``METHODS`` rows) on each pseudo-target (``FEW_SHOT``: on the
    targets' few-shot share, also per robot), per learning rate, epochs, body clock (``RAVLAConfig.clock``),
    retrieval keys, action space, item encoding (``RAVLAConfig.item_encoding``) and keypose head (``keypose_head``; a
    head other than "direct" only with keyposes)."""
    from dataclasses import replace

    from models.experiment.policy_experiment import METHODS, Budgets, prepare_experiment, run_learned
    from models.ravla.compatibility import CompatibilityOracle
    from models.ravla.configuration_ravla import RAVLAConfig
    from models.ravla.memory_bank import MemoryBank
    from models.ravla.windows import WindowSampling, episode_tensors, window_set

    out: dict = {}
    sampling = WindowSampling(feature_stride=2, train_stride=stride, memory_stride=max(stride, 4), eval_stride=8)
    grid = [
        (lr, ep, c, k, a, i, h)
        for lr in lrs
        for ep in epochs
        for c in clocks
        for k in keys
        for a in spaces
        for i in items
        for h in (heads if a == "keypose" else ("direct",))  # the head places keyposes only
    ]
    for held in held_out:
        d = few_shot_data(pdata) if held == FEW_SHOT else pseudo_target_data(pdata, held)
        for lr, ep, clock, key, space, item, head in grid:
            per = 1 if key == "shared" else 0  # the shared keys come with one item per episode
            base = replace(RAVLAConfig(), epochs=ep, lr=lr, clock=clock, retrieval_keys=key, items_per_episode=per,
                           action_space=space, item_encoding=item, keypose_head=head)  # fmt: skip
            tensors = {e.uid: episode_tensors(e, d.info, d.stats, base) for e in d.memory}
            items = window_set(
                [tensors[e.uid] for e in d.memory], sampling.memory_stride, feats, base, kinematic_map=False
            )
            oracle = CompatibilityOracle(base.chunk_size, data_dir / f"compat-pseudo-{held}.json")
            bank = MemoryBank.build(items, keys=base.retrieval_keys, action_space=base.action_space)
            p = prepare_experiment(d, feats, bank, base, sampling, oracle)
            for m in methods:
                spec = METHODS[m]
                if spec.fine_tune and held == FEW_SHOT:
                    raise SystemExit(f"{m} fine-tunes on the few-shot share, the windows it would be scored on")
                runs = [
                    run_learned(p, replace(base, **spec.overrides), s, Budgets(60, 3, 4), spec.fine_tune)
                    for s in range(seeds)
                ]
                name = f"{m} @ lr {lr:g}, {ep} epochs, {clock} clock, {key} keys, {space}, {item} items" + (
                    f", {head} keyposes" if space == "keypose" else ""
                )
                row = out.setdefault(held, {})
                row[name] = float(np.mean([r.ape_target for r in runs]))
                if held == FEW_SHOT:
                    for rb in runs[0].ape_by_robot:
                        row[f"{name} [{rb}]"] = float(np.mean([r.ape_by_robot[rb] for r in runs]))
                print(held, json.dumps({k: round(v, 3) for k, v in row.items() if k.startswith(name)}), flush=True)
    return out


def main() -> None:
    from models.ravla.configuration_ravla import RAVLAConfig

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data")
    ap.add_argument("--profile", default="small")
    ap.add_argument("--designs", nargs="*", default=list(DESIGNS))
    ap.add_argument("--pseudo-targets", nargs="*", default=[], help="source robots to hold out (default: all)")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--train-stride", type=int, default=2)
    ap.add_argument("--eval-stride", type=int, default=8)
    ap.add_argument("--read-targets", action="store_true", help="also score on the real targets' test split")
    ap.add_argument(
        "--few-shot",
        action="store_true",
        help="also score each target robot's few-shot share (its training windows, never its test split) with "
        "designs trained on every source; the ridge is fitted on those same windows (in-sample)",
    )
    ap.add_argument("--no-pseudo-targets", action="store_true", help="skip the leave-one-source-out rows")
    ap.add_argument("--out", default="", help="write the results as JSON here")
    ap.add_argument(
        "--ravla-lr",
        nargs="*",
        type=float,
        default=[],
        help="also train the full model's BC-VLA and "
        "Proposed Method on the pseudo-targets at these learning rates (the demo's budget)",
    )
    ap.add_argument("--ravla-clock", nargs="*", default=["body"], choices=["wall", "body"])
    ap.add_argument("--ravla-keys", nargs="*", default=["frozen"], choices=["frozen", "shared"])
    ap.add_argument("--ravla-methods", nargs="*", default=["BC-VLA", "Proposed Method"])
    ap.add_argument("--ravla-space", nargs="*", default=[RAVLAConfig.action_space], choices=["tool", "keypose"])
    ap.add_argument(
        "--ravla-items",
        nargs="*",
        default=["per_window"],
        choices=["per_window", "lagged"],
        help="the full model's item encodings (RAVLAConfig.item_encoding)",
    )
    ap.add_argument(
        "--ravla-heads",
        nargs="*",
        default=[RAVLAConfig.keypose_head],
        choices=["direct", "anchored"],
        help="the keypose head (RAVLAConfig.keypose_head; with --ravla-space keypose)",
    )
    ap.add_argument(
        "--ravla-epochs",
        nargs="*",
        type=int,
        default=[10],
        help="the full model's epochs (default 10; the demo preset trains 8)",
    )
    ap.add_argument(
        "--ravla-stride",
        type=int,
        default=8,
        help="the full model's training windows every N ticks (default 8, the demo's; the full preset trains on 2)",
    )
    ap.add_argument(
        "--ravla-few-shot",
        action="store_true",
        help="the full model's methods also scored on the targets' few-shot share (trained on every source)",
    )
    args = ap.parse_args()

    from assets.windows.prepared import PreparedData
    from models.encoders.scene import ColourKeypoints
    from models.experiment.policy_experiment import policy_data
    from models.ravla.body_speed import SpeedModel, body_capability, moving_speed
    from models.ravla.features import FEATURES_FILE, dataset_groups, episode_keypoints, load_features
    from models.ravla.keypose import LAW_KEY, with_timing_law
    from models.ravla.windows import episode_tensors, window_set

    data = Path(args.data).resolve()
    prepared = PreparedData(data / "prepared" / args.profile)
    pdata = policy_data(prepared)
    feats = load_features(prepared.path(FEATURES_FILE))
    cfg = RAVLAConfig()
    t0 = time.perf_counter()
    eps = pdata.all_episodes
    enc = ColourKeypoints()
    keypoints: dict[str, dict[int, np.ndarray]] = {}
    for d, mine in dataset_groups(prepared, eps):
        for e in mine:  # as the policy's features compute them now (not as the materialized ones were)
            ticks = np.array(sorted(set(range(0, e.n_ticks, 2)) | set(feats.scene.get(e.uid, {}))), int)
            out = episode_keypoints(d, e, ticks, pdata.info.get(e.uid, {}).get("calibration"), enc)
            keypoints[e.uid] = {int(t): out[j] for j, t in enumerate(ticks)}
    feats.scene.update(keypoints)  # the full model's runs (--ravla-lr) read these too
    print(f"colour keypoints of {sum(len(v) for v in keypoints.values())} frames in {time.perf_counter() - t0:.0f} s")

    tensors = {e.uid: episode_tensors(e, pdata.info, pdata.stats, cfg) for e in eps}

    def ws_of(episodes, stride):
        ws = window_set([tensors[e.uid] for e in episodes], stride, feats, cfg, kinematic_map=False)
        add_shared_inputs(ws, keypoints, pdata.info)
        add_keyposes(ws)
        return ws

    sources = sorted({e.robot for e in pdata.memory})
    pseudo = [] if args.no_pseudo_targets else args.pseudo_targets or sources
    if args.ravla_lr:
        res = ravla_on_pseudo_targets(
            pdata,
            feats,
            pseudo + ([FEW_SHOT] if args.ravla_few_shot else []),
            args.ravla_methods,
            args.ravla_lr,
            args.ravla_epochs,
            args.seeds,
            args.ravla_stride,
            data,
            args.ravla_clock,
            args.ravla_keys,
            args.ravla_space,
            args.ravla_items,
            args.ravla_heads,
        )
        if args.out:
            Path(args.out).write_text(json.dumps(res, indent=1))
        return
    results: dict = {"pseudo_targets": {}, "targets": {}}

    def with_clock(wss, sources):
        model = SpeedModel.fit(
            moving_speed([tensors[e.uid] for e in pdata.memory if e.robot in sources]),
            {r: body_capability(r) for r in sources},
        )
        print("speed model", {k: round(v, 3) for k, v in vars(model).items() if k != "measured"})
        for ws in wss:
            add_clock(ws, model, clamped=False)
            add_clock(ws, model, clamped=True)
        return wss

    for held in pseudo:
        train = ws_of([e for e in pdata.memory if e.robot != held], args.train_stride)
        fit = ws_of([e for e in pdata.memory if e.robot == held], args.train_stride)
        test = ws_of([e for e in pdata.source_test if e.robot == held], args.eval_stride)
        with_clock([train, fit, test], [r for r in sources if r != held])
        stats = with_timing_law(pdata.stats, [e.raw for e in train.episodes])
        print(held, "timing law", stats[LAW_KEY])
        print(
            held,
            "pace measured",
            round(moving_speed([tensors[e.uid] for e in pdata.memory if e.robot == held])[held], 3),
        )
        row = score_designs(train, fit, test, stats, args.designs, args.seeds, args.epochs)
        results["pseudo_targets"][held] = row
        print(held, json.dumps({k: round(v, 3) for k, v in row.items()}), flush=True)
    if results["pseudo_targets"]:
        mean = {k: float(np.mean([r[k] for r in results["pseudo_targets"].values()])) for k in row}
        results["pseudo_targets"]["mean"] = mean
        print("mean", json.dumps({k: round(v, 3) for k, v in mean.items()}))
    if args.few_shot:
        train = ws_of(pdata.memory, args.train_stride)
        stats = with_timing_law(pdata.stats, [e.raw for e in train.episodes])
        results["few_shot"] = {}
        robots = sorted({e.robot for e in pdata.few_shot})
        fews = [ws_of([e for e in pdata.few_shot if e.robot == r], args.eval_stride) for r in robots]
        with_clock([train, *fews], sources)
        for robot, few in zip(robots, fews):
            row = score_designs(train, few, few, stats, args.designs, args.seeds, args.epochs)
            results["few_shot"][robot] = row
            print("few-shot", robot, json.dumps({k: round(v, 3) for k, v in row.items()}), flush=True)
    if args.read_targets:
        train = ws_of(pdata.memory, args.train_stride)
        few = ws_of(pdata.few_shot, args.train_stride)
        test = ws_of(pdata.targets, args.eval_stride)
        with_clock([train, few, test], sources)
        stats = with_timing_law(pdata.stats, [e.raw for e in train.episodes])
        row = score_designs(train, few, test, stats, args.designs, args.seeds, args.epochs)
        results["targets"] = row
        print("targets", json.dumps({k: round(v, 3) for k, v in row.items()}))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"done in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
