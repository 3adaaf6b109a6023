"""A trained retrieval-augmented VLA as an MLflow model that ``mlflow.pyfunc.load_model`` reloads.

The model folder carries everything a prediction needs: the weights, the configuration, the
normalization statistics, the memory bank (items and index) and the embodiment-prompt
features of every registered robot. Its input is one row per window: the robot's name, the
frozen-encoder features of the frame (``models.encoders.frozen``, 1280) and of the instruction (384),
the raw joint state and the tool pose, and for a policy on the shared inputs the scene vector
(object and plate positions, ``models.ravla.scene_inputs.scene_inputs``) and the tool's last motion
(``motion_inputs``); its output is the action chunk in the robot's own units, as decoded
(``actions``; a tool-space policy's chunk decoded through the robot's Drake kinematics), and
clipped to the robot's joint limits (``actions_clipped``).
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from models.ravla.configuration_ravla import EE_DELTA_DIM, MOTION_DIM, SCENE_DIM, TOOL_DIM, RAVLAConfig

WEIGHTS = "weights.pt"
CONFIG = "config.json"
STATS = "normalization_stats.json"
PROMPTS = "embodiment_prompts.npz"
BANK = "memory_bank"
INPUT_COLUMNS = ("robot", "image_features", "instruction_features", "state", "ee_pose")
SHARED_COLUMNS = ("scene_features", "motion_features")  # also required when ``RAVLAConfig.inputs == "shared"``
MODEL_URI_TAG = "xembody.model_uri"  # run tag: the URI of the policy model logged with it


@dataclass
class PolicyFolder:
    """Everything a prediction needs, as one folder holds it (the save/load pair of the trained policy):
    the module, its configuration, the normalization statistics, the embodiment-prompt features and the
    memory bank (None without retrieval)."""

    model: Any
    cfg: RAVLAConfig
    stats: dict
    prompts: dict[str, np.ndarray]
    bank: Any = None

    def save(self, folder: Path) -> None:
        import torch

        folder.mkdir(parents=True, exist_ok=True)
        torch.save(self.model.state_dict(), folder / WEIGHTS)
        (folder / CONFIG).write_text(json.dumps(self.cfg.to_dict(), sort_keys=True))
        (folder / STATS).write_text(json.dumps({"groups": self.stats["groups"], "version": self.stats.get("version")}))
        np.savez(folder / PROMPTS, **self.prompts)
        if self.bank is not None:
            from models.retrieval.index import RetrievalWeights

            splits = {u: {"split": "train", "platform": "source"} for u in self.bank.uids}
            self.bank.save(folder / BANK, splits, RetrievalWeights(self.cfg.alpha, self.cfg.beta, self.cfg.gamma))

    @classmethod
    def load(cls, folder: Path) -> PolicyFolder:
        """The policy of a folder ``save`` wrote, its module in eval mode."""
        import torch

        from models.ravla.memory_bank import MemoryBank
        from models.ravla.modeling_ravla import RAVLAPolicy

        folder = Path(folder)
        cfg = RAVLAConfig.from_dict(json.loads((folder / CONFIG).read_text()))
        stats = json.loads((folder / STATS).read_text())
        with np.load(folder / PROMPTS) as z:
            prompts = {k: z[k] for k in z.files}
        model = RAVLAPolicy(cfg)
        model.load_state_dict(torch.load(folder / WEIGHTS, weights_only=True))
        model.eval()
        bank = MemoryBank.load(folder / BANK, None) if cfg.use_retrieval else None
        return cls(model, cfg, stats, prompts, bank)

    def predict(self, df) -> dict[str, list]:
        return predict_frame(self.model, self.cfg, self.stats, self.prompts, self.bank, df)


def _policy_inputs(df, cfg: RAVLAConfig, stats: dict, prompts: dict[str, np.ndarray]):
    """The model's input arrays for rows of ``df`` (see ``INPUT_COLUMNS``)."""
    from assets.core.feature_keys import ACTION, OBS_STATE
    from assets.windows.prepare import normalizer
    from models.ravla.windows import PolicyInputError, kinematic_map
    from sim_eval.robots.descriptor import descriptor_for

    needed = INPUT_COLUMNS + (SHARED_COLUMNS if cfg.inputs == "shared" else ())
    missing = [c for c in needed if c not in df.columns]
    if missing:
        raise PolicyInputError(f"policy input: missing column(s) {missing}; expected {list(needed)}")
    n = len(df)
    C, W, Ws = cfg.chunk_size, cfg.action_width, cfg.state_width
    a = {
        "image": np.stack([np.asarray(x, np.float32) for x in df["image_features"]]),
        "instruction": np.stack([np.asarray(x, np.float32) for x in df["instruction_features"]]),
        "e_vec": np.zeros((n, cfg.descriptor_dim), np.float32),
        "e_prompt": np.zeros((n, prompts[next(iter(prompts))].shape[0]), np.float32),
        "state": np.zeros((n, Ws), np.float32),
        "state_mask": np.zeros((n, Ws), bool),
        "ee": np.zeros((n, 7), np.float32),
        "actions": np.zeros((n, C, W), np.float32),
        "action_mask": np.zeros((n, C, W), bool),
        "motion": np.zeros((n, C, EE_DELTA_DIM), np.float32),
        "residual": np.zeros((n, W), np.float32),
        "disp": np.zeros((n, C, 3), np.float32),
        "jmap": np.zeros((n, W, 3), np.float32),
        "tool": np.zeros((n, C, TOOL_DIM), np.float32),
        "scene": np.zeros((n, SCENE_DIM), np.float32),
        "motion_in": np.zeros((n, MOTION_DIM), np.float32),
    }
    if cfg.inputs == "shared":
        for key, col, dim in (("scene", "scene_features", SCENE_DIM), ("motion_in", "motion_features", MOTION_DIM)):
            x = np.stack([np.asarray(v, np.float32) for v in df[col]])
            if x.shape[1] != dim:
                raise PolicyInputError(f"policy input: '{col}' has {x.shape[1]} values per row, expected {dim}")
            a[key] = x
    widths = []
    for row, (robot, state, pose) in enumerate(zip(df["robot"], df["state"], df["ee_pose"])):
        d = descriptor_for(robot)
        if robot not in prompts:
            raise PolicyInputError(f"policy input: robot '{robot}' has no embodiment prompt in this model")
        conv = d.action_convention
        group = stats["groups"].get(f"{robot}|{conv}")
        if group is None:
            raise PolicyInputError(f"policy input: no normalization stats for robot '{robot}' (convention '{conv}')")
        s = normalizer(stats, robot, conv, OBS_STATE).normalize(np.asarray(state, float)[None], clip=False)[0]
        if s.shape[0] > Ws:
            raise PolicyInputError(f"policy input: robot '{robot}' state has {s.shape[0]} dims > state_width {Ws}")
        a["state"][row, : s.shape[0]] = s
        a["state_mask"][row, : s.shape[0]] = True
        pose = np.asarray(pose, float)
        a["ee"][row] = np.concatenate([pose[:3] / d.workspace["p95_reach"], pose[3:7]])
        a["e_vec"][row] = d.to_vector()
        a["e_prompt"][row] = prompts[robot]
        width = len(normalizer(stats, robot, conv, ACTION).span)
        if width > W:
            raise PolicyInputError(f"policy input: robot '{robot}' acts in {width} dims > action_width {W}")
        if conv == "joint_position":
            n_j = min(s.shape[0], width - 1)
            a["residual"][row, :n_j] = s[:n_j]
            span = normalizer(stats, robot, conv, ACTION).span[: s.shape[0]]
            scale = np.where(span > 1e-12, 2.0 / np.where(span > 1e-12, span, 1.0), 0.0)
            a["jmap"][row] = kinematic_map(robot, np.asarray(state, float), d.workspace["p95_reach"], scale, W)
        widths.append((robot, conv, width))
    return a, widths


class RAVLAPythonModel:
    """``mlflow.pyfunc.PythonModel`` behaviour (the base class is attached in :func:`python_model`)."""

    def load_context(self, context) -> None:
        self.policy = PolicyFolder.load(Path(context.artifacts["policy"]))

    def predict(self, context, model_input, params=None):
        import pandas as pd

        return pd.DataFrame(self.policy.predict(model_input))


def predict_frame(model, cfg: RAVLAConfig, stats: dict, prompts: dict, bank, df) -> dict[str, list]:
    """Predicted chunks for the rows of ``df`` in each robot's units (as decoded, and clipped)."""
    from assets.core.feature_keys import ACTION
    from assets.windows.prepare import normalizer
    from models.ravla.memory_bank import EpisodeStub
    from models.ravla.training import Retrieved, predict_raw
    from models.ravla.windows import WindowSet, action_columns
    from models.retrieval.index import RetrievalWeights
    from sim_eval.robots.descriptor import descriptor_for

    arrays, widths = _policy_inputs(df, cfg, stats, prompts)
    stubs = [EpisodeStub(f"query/{i}", r) for i, (r, _, _) in enumerate(widths)]
    ws = WindowSet(np.arange(len(df)), np.zeros(len(df), np.int64), arrays, stubs)
    ret = None
    if bank is not None:
        weights = RetrievalWeights(cfg.alpha, cfg.beta, cfg.gamma)
        idx, score = bank.retrieve(ws, weights, cfg.top_k, per_episode=cfg.items_per_episode)
        ret = Retrieved(idx, score.astype(np.float32), np.full(idx.shape, np.nan, np.float32))
    pred, _ = predict_raw(model, ws, ret, bank)
    raw, clipped = [], []
    for i, (chunk, (robot, conv, width)) in enumerate(zip(pred, widths)):
        cols = action_columns(width, cfg.action_width)
        if cfg.action_space == "tool":
            chunk = decode_tool_row(cfg, stats, robot, conv, cols, df["state"].iloc[i], df["ee_pose"].iloc[i], chunk)
        out = normalizer(stats, robot, conv, ACTION).unnormalize(chunk[:, cols].astype(float), clip=False)
        raw.append(out.tolist())
        d = descriptor_for(robot)
        lo = np.concatenate([np.asarray(d.joint_lower), [-np.inf] * (width - d.dof)])
        hi = np.concatenate([np.asarray(d.joint_upper), [np.inf] * (width - d.dof)])
        clipped.append((np.clip(out, lo, hi) if conv == "joint_position" else out).tolist())
    return {"actions": raw, "actions_clipped": clipped}


def decode_tool_row(cfg: RAVLAConfig, stats: dict, robot: str, conv: str, cols, state, pose, traj) -> np.ndarray:
    """(C, W) normalized actions of one robot for a tool-space policy's (C, 7) time-grid output, decoded as
    the experiment decodes it (``models.ravla.tool_space.decode_trajectory``)."""
    from models.ravla.body_speed import clock_factor
    from models.ravla.tool_space import decode_trajectory
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for(robot)
    return decode_trajectory(
        robot,
        conv,
        np.asarray(state, float),
        np.asarray(pose, float),
        float(d.workspace["p95_reach"]),
        float(d.control_rate_hz),
        cols,
        np.asarray(traj, float),
        stats,
        cfg.action_width,
        cfg.ik_orientation,
        clock_factor(stats, robot) if cfg.clock == "body" else 1.0,
    )


def python_model():
    import mlflow.pyfunc

    class _Model(RAVLAPythonModel, mlflow.pyfunc.PythonModel):
        pass

    return _Model()


def save_policy_folder(
    folder: Path, model, cfg: RAVLAConfig, stats: dict, bank, prompts: dict[str, np.ndarray]
) -> None:
    PolicyFolder(model, cfg, stats, prompts, bank).save(folder)


def log_policy_model(cl, run_id: str, model, cfg: RAVLAConfig, stats: dict, bank, prompts, input_example) -> str:
    """Log the policy as an MLflow pyfunc model of ``run_id``; returns its model URI and tags the run with it."""
    import logging

    import mlflow

    # MLflow warns on every call that a Python object is pickled (this model's code is the installed
    # package) and that pip's version is unknown (uv manages the environment): quiet, not lost.
    for name in ("mlflow.pyfunc", "mlflow.utils.environment"):
        logging.getLogger(name).setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "policy"
        save_policy_folder(folder, model, cfg, stats, bank, prompts)
        mlflow.set_tracking_uri(cl.tracking_uri)
        with mlflow.start_run(run_id=run_id):
            info = mlflow.pyfunc.log_model(
                name="policy_model",
                python_model=python_model(),
                artifacts={"policy": str(folder)},
                input_example=input_example,
                pip_requirements=["torch", "numpy", "pandas", "faiss-cpu", "pyarrow"],
                code_paths=None,
            )
    cl.set_tag(run_id, MODEL_URI_TAG, info.model_uri)
    return info.model_uri
