"""The policy experiment: every method on the held-out target robots, once per seed, each an MLflow run.

Plain Python over the prepared data, the frozen-encoder features, the memory bank and an MLflow
client; the Dagster asset ``policies`` only wires resources and config into
:func:`run_policy_experiment`.

Learned methods are the retrieval-augmented VLA (``RAVLAConfig``) with fields changed; the
training-free retrieval + retargeting policy stays as the reference of what retrieval and
kinematics achieve without learning. Data roles (``PolicyData``): training and the memory bank
use the source robots' train split only; ``val/loss`` is on the source val split; target
metrics on the target robots' test episodes; the target few-shot share is read only by the
fine-tuning baseline (and gave the targets their normalization statistics).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from assets.core.feature_keys import OBS_STATE
from assets.windows.prepare import EpisodeArrays
from assets.windows.prepared import PreparedData
from assets.windows.windowing import WindowConfig
from models.baselines.references import BOUNDS, REFERENCES
from models.encoders.frozen import DEFAULT_IMAGE_PX
from models.experiment import tracking as T
from models.ravla.body_speed import with_body_clock
from models.ravla.compatibility import CompatibilityOracle
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.keypose import JOINT_LOG_TICKS, with_timing_law
from models.ravla.memory_bank import MemoryBank
from models.ravla.windows import (
    EpisodeTensors,
    Features,
    WindowSampling,
    WindowSet,
    denormalize_actions,
    episode_tensors,
    window_set,
)

RETARGETING = "Retrieval + Retargeting (no training)"


@dataclass(frozen=True)
class Method:
    table: str  # "baselines" | "ablations" | "both"
    overrides: Mapping[str, Any] = field(default_factory=dict)  # RAVLAConfig fields (RetrievalConfig for retargeting)
    learned: bool = True
    fine_tune: bool = False
    reference: str | None = None  # a key of models.baselines.references.REFERENCES: nothing trained


REF = REFERENCES  # method name of each reference


_NO_ADAPT = {"use_gate": False, "embodiment_decoder": False}
METHODS: dict[str, Method] = {
    "BC-VLA": Method("baselines", {"use_retrieval": False, "embodiment_decoder": False}),
    "VLA + Language Retrieval": Method("baselines", {"alpha": 0.0, "beta": 1.0, "gamma": 0.0, **_NO_ADAPT}),
    "VLA + Vision-Language Retrieval": Method("baselines", {"gamma": 0.0, **_NO_ADAPT}),
    "VLA + Target Fine-tuning": Method(
        "baselines", {"use_retrieval": False, "embodiment_decoder": False}, fine_tune=True
    ),
    RETARGETING: Method("baselines", {}, learned=False),
    REF["hold"]: Method("baselines", learned=False, reference="hold"),
    REF["few_shot_ridge"]: Method("baselines", learned=False, reference="few_shot_ridge"),
    REF["mean_action"]: Method("baselines", learned=False, reference="mean_action"),
    REF["tool_ik"]: Method("baselines", learned=False, reference="tool_ik"),
    T.PROPOSED: Method("both", {}),
    "w/o Embodiment-Aware Retrieval": Method("ablations", {"gamma": 0.0}),
    "w/o Compatibility Gate": Method("ablations", {"use_gate": False}),
    "w/o Action Adaptation Decoder": Method("ablations", {"embodiment_decoder": False}),
    "w/o Retrieval": Method("ablations", {"use_retrieval": False}),
    "Flow-Matching Decoder": Method("ablations", {"decoder": "flow"}),
}


@dataclass
class PolicyData:
    """The prepared episodes by role (see the module docstring)."""

    version: str  # dataset fingerprint
    stats: dict
    info: dict[str, dict]
    splits: dict[str, dict]
    memory: list[EpisodeArrays]  # source train: training windows and the memory bank
    val: list[EpisodeArrays]  # source val
    few_shot: list[EpisodeArrays]  # target train share
    targets: list[EpisodeArrays]  # target test
    source_test: list[EpisodeArrays]
    left_out: dict[str, str] = field(default_factory=dict)  # uid -> why it is not used (``normalizable``)

    @property
    def all_episodes(self) -> list[EpisodeArrays]:
        return self.memory + self.val + self.few_shot + self.targets + self.source_test


def normalizable(episodes: list[EpisodeArrays], stats: dict) -> tuple[list[EpisodeArrays], dict[str, str]]:
    """The episodes whose (robot, action convention) has normalization statistics, and the others with
    the reason: a robot none of whose episodes is in the train split (one or two new episodes, say,
    arriving through the inbox) cannot be normalized, so it stays out of training and evaluation."""
    groups = stats.get("groups", {})
    left_out = {
        e.uid: f"no normalization statistics for {e.robot} ({e.convention}): none of its episodes is in the train split"
        for e in episodes
        if f"{e.robot}|{e.convention}" not in groups
    }
    return [e for e in episodes if e.uid not in left_out], left_out


def policy_data(prepared: PreparedData) -> PolicyData:
    """The data roles of the curated episodes of robots in the registry (``PreparedData.registered_episodes``)."""
    stats = prepared.stats()  # first: a missing statistics file names its asset before anything is read
    return policy_roles(
        prepared.registered_episodes(),
        prepared.splits(),
        stats,
        prepared.episode_info(),
        prepared.report()["fingerprint"],
    )


def policy_roles(
    episodes: Sequence[EpisodeArrays],
    splits: Mapping[str, dict],
    stats: dict,
    info: dict[str, dict],
    version: str,
) -> PolicyData:
    """The data roles of ``episodes`` by their ``splits`` (uid -> split and platform), the episodes that
    cannot be normalized with ``stats`` left out (``normalizable``).

    Raises:
        ValueError: no episode is a target robot's test episode.
    """
    episodes, left_out = normalizable(list(episodes), stats)
    splits = dict(splits)

    def pick(platform: str, split: str) -> list[EpisodeArrays]:
        return [e for e in episodes if splits[e.uid]["platform"] == platform and splits[e.uid]["split"] == split]

    source_train = pick("source", "train")
    data = PolicyData(
        version=version,
        stats=with_timing_law(with_body_clock(stats, source_train), source_train) if source_train else stats,
        info=info,
        splits=splits,
        memory=source_train,
        val=pick("source", "val"),
        few_shot=pick("target", "train"),
        targets=pick("target", "test"),
        source_test=pick("source", "test"),
        left_out=left_out,
    )
    if not data.targets:
        raise ValueError(
            "no target-robot test episodes: the held-out robots in splits.json have nothing to evaluate on "
            f"(targets: {sorted({s['robot'] for s in splits.values() if s['platform'] == 'target'}) or 'none'})"
        )
    return data


def build_memory_bank(
    episodes: Sequence[EpisodeTensors], stride: int, features: Features, cfg: RAVLAConfig
) -> MemoryBank:
    """The memory bank of ``episodes`` (the source train split): one item per window every ``stride`` ticks,
    without the Drake Jacobian map (items do not need it), keyed as ``cfg.retrieval_keys`` says, indexed as
    ``cfg.index_type`` says."""
    items = window_set(list(episodes), stride, features, cfg, kinematic_map=False)
    return MemoryBank.build(items, keys=cfg.retrieval_keys, index_type=cfg.index_type, action_space=cfg.action_space)


def result_metrics(res) -> dict[str, float]:
    """The MLflow metrics every method's run logs from its result: target and source APE, CEG, RCS and
    the target APE per robot."""
    return {
        "target/ape": res.ape_target,
        "source/ape": res.ape_source,
        "target/ceg": res.ceg,
        "target/rcs": res.rcs,
        **{f"target/{rb}/ape": v for rb, v in res.ape_by_robot.items()},
    }


@dataclass(frozen=True)
class Budgets:
    """How much Drake work and logging an experiment spends (per materialization, cached across runs)."""

    gate_label_pairs: int = 400  # (query, item) pairs labelled for the gate's supervision
    rcs_windows_per_robot: int = 8  # target windows whose top-k are checked for RCS
    decoded_per_robot: int = 24  # decoded target chunks logged for Drake validation


@dataclass
class Prepared:
    """Window sets of every role, the memory bank and the Drake oracle, built once per experiment."""

    base: RAVLAConfig
    train: WindowSet
    val: WindowSet
    few_shot: WindowSet
    targets: WindowSet
    source_test: WindowSet
    bank: MemoryBank
    oracle: CompatibilityOracle
    stats: dict
    _ret: dict = field(default_factory=dict)

    def retrieved(self, cfg: RAVLAConfig, role: str, budgets: Budgets):
        """Retrieval of one role's windows under ``cfg``'s weights, cached by (weights, k, role)."""
        from models.ravla.training import label_gate, retrieve

        if not cfg.use_retrieval:
            return None
        key = (cfg.alpha, cfg.beta, cfg.gamma, cfg.top_k, role)
        if key not in self._ret:
            ws = getattr(self, role)
            ret = retrieve(ws, self.bank, cfg) if len(ws) else None
            if ret is not None and role == "train" and budgets.gate_label_pairs > 0:
                ret = label_gate(ws, ret, self.bank, self.oracle, budgets.gate_label_pairs)
            self._ret[key] = ret
        return self._ret[key]


def prepare_experiment(
    data: PolicyData,
    features: Features,
    bank: MemoryBank,
    base: RAVLAConfig,
    sampling: WindowSampling,
    oracle: CompatibilityOracle,
) -> Prepared:
    tensors = {e.uid: episode_tensors(e, data.info, data.stats, base) for e in data.all_episodes}
    ws = lambda eps, stride: window_set([tensors[e.uid] for e in eps], stride, features, base)  # noqa: E731
    return Prepared(
        base=base,
        train=ws(data.memory, sampling.train_stride),
        val=ws(data.val, sampling.eval_stride),
        few_shot=ws(data.few_shot, sampling.train_stride),
        targets=ws(data.targets, sampling.eval_stride),
        source_test=ws(data.source_test, sampling.eval_stride),
        bank=bank,
        oracle=oracle,
        stats=data.stats,
    )


@dataclass
class LearnedResult:
    ape_target: float
    ape_source: float
    rcs: float
    ape_by_robot: dict[str, float]
    decoded: dict[str, np.ndarray]  # robot -> (n, C, action_dim) in the robot's units, as decoded
    q_starts: dict[str, np.ndarray]
    model: Any
    history: Any

    @property
    def ceg(self) -> float:
        return self.ape_target - self.ape_source


def _by_robot(ws: WindowSet, values: np.ndarray) -> dict[str, float]:
    robots = np.array(ws.robots)
    return {r: float(values[robots == r].mean()) for r in sorted(set(robots))}


def _decoded(ws: WindowSet, pred: np.ndarray, stats: dict, per_robot: int):
    from models.ravla.training import rcs_rows

    decoded: dict[str, list] = {}
    q0: dict[str, list] = {}
    for r in rcs_rows(ws, per_robot):
        e: EpisodeTensors = ws.episodes[ws.episode[r]]
        decoded.setdefault(e.robot, []).append(denormalize_actions(e, pred[r], stats))
        q0.setdefault(e.robot, []).append(e.raw.features[OBS_STATE][ws.start[r]])
    return {k: np.stack(v) for k, v in decoded.items()}, {k: np.stack(v) for k, v in q0.items()}


def run_learned_logged(
    cl, run_id: str, p: Prepared, cfg: RAVLAConfig, seed: int, budgets: Budgets, fine_tune: bool = False
):
    """``run_learned`` inside the MLflow run ``run_id``: the flattened config as its params, the per-epoch
    losses as its metrics."""
    for k, v in cfg.flat_params().items():
        cl.log_param(run_id, k, v)
    return run_learned(
        p, cfg, seed, budgets, fine_tune=fine_tune, log_metrics=lambda m, step: T.log_metrics(cl, run_id, m, step=step)
    )


def run_learned(
    p: Prepared, cfg: RAVLAConfig, seed: int, budgets: Budgets, fine_tune: bool = False, log_metrics=None
) -> LearnedResult:
    """Train one variant with one seed and score it on the target test windows."""
    from models.ravla.training import predict, rcs_rows, train, weighted_rcs, window_ape

    ret = {role: p.retrieved(cfg, role, budgets) for role in ("train", "val", "few_shot", "targets", "source_test")}
    model, hist = train(
        cfg,
        p.train,
        ret["train"],
        p.bank,
        seed,
        val=(p.val, ret["val"]) if len(p.val) else None,
        fine_tune=(p.few_shot, ret["few_shot"]) if fine_tune else None,
        log_metrics=log_metrics,
    )
    pred_t, w_t = predict(model, p.targets, ret["targets"], p.bank, p.stats)
    pred_s, _ = predict(model, p.source_test, ret["source_test"], p.bank, p.stats)
    ape_t, ape_s = window_ape(pred_t, p.targets), window_ape(pred_s, p.source_test)
    rcs = float("nan")
    if ret["targets"] is not None:
        rows = rcs_rows(p.targets, budgets.rcs_windows_per_robot)
        rcs = weighted_rcs(p.targets, ret["targets"], w_t, p.bank, p.oracle, rows)
    decoded, q0 = _decoded(p.targets, pred_t, p.stats, budgets.decoded_per_robot)
    return LearnedResult(
        ape_target=float(ape_t.mean()),
        ape_source=float(ape_s.mean()) if len(ape_s) else float("nan"),
        rcs=rcs,
        ape_by_robot=_by_robot(p.targets, ape_t),
        decoded=decoded,
        q_starts=q0,
        model=model,
        history=hist,
    )


def run_reference(p: Prepared, kind: str, budgets: Budgets) -> LearnedResult:
    """Score one reference (``models.baselines.references``) on the target and source test windows.
    The few-shot ridge fits each target robot on its few-shot windows and each source robot on its
    training windows; nothing else is fitted."""
    from models.baselines import references as R
    from models.ravla.training import window_ape

    def chunks(ws, fit):
        if kind == "hold":
            return R.hold_chunks(ws, p.stats)
        if kind == "few_shot_ridge":
            return R.few_shot_ridge(fit, ws, p.stats)[0]
        if kind == "mean_action":
            return R.mean_action_chunks(ws)
        if kind == "tool_ik":
            return R.tool_ik_chunks(ws, p.stats)
        raise ValueError(f"unknown reference '{kind}'; known: {', '.join(REFERENCES)}")

    fit = R.fit_few_shot_ridge(p.few_shot, p.stats, p.targets.robots) if kind == "few_shot_ridge" else None
    pred_t = R.ridge_chunks(fit, p.targets, p.stats) if fit is not None else chunks(p.targets, p.few_shot)
    pred_s = chunks(p.source_test, p.train) if len(p.source_test) else np.zeros((0,))
    ape_t = window_ape(pred_t, p.targets)
    ape_s = window_ape(pred_s, p.source_test) if len(p.source_test) else np.zeros(0)
    decoded, q0 = _decoded(p.targets, pred_t, p.stats, budgets.decoded_per_robot)
    return LearnedResult(
        ape_target=float(ape_t.mean()),
        ape_source=float(ape_s.mean()) if len(ape_s) else float("nan"),
        rcs=float("nan"),
        ape_by_robot=_by_robot(p.targets, ape_t),
        decoded=decoded,
        q_starts=q0,
        model=fit,  # the few-shot ridge's target fit (models.baselines.references.RidgeFit), logged with its runs
        history=None,
    )


RIDGE_ARTIFACT = "reference/few_shot_ridge.npz"  # a few-shot ridge run's target fit, for closed-loop evaluation


@dataclass(frozen=True)
class RunRecord:
    run_id: str
    method: str
    seed: int
    ape: float
    ceg: float
    rcs: float
    has_model: bool = False
    reference: str | None = None  # "reference" or "bound": never best, never champion


def run_policy_experiment(
    cl,
    experiment_id: str,
    data: PolicyData,
    p: Prepared | None,
    wcfg: WindowConfig,
    seeds: Sequence[int],
    run_name: str,
    tags: Mapping[str, str],
    methods: Mapping[str, Method] = METHODS,
    budgets: Budgets = Budgets(),
    log: Callable[[str], None] = lambda msg: None,
    log_model: Callable[[str, Any, RAVLAConfig, str], bool] | None = None,
) -> tuple[str, list[RunRecord]]:
    """One parent MLflow run, a nested run per method x seed; returns the parent's id and the runs.

    ``p`` (the learned methods' inputs) may be None when only the training-free method runs.
    ``log_model(run_id, model, cfg, method)`` logs a trained policy as an MLflow model (True if it did)."""
    records: list[RunRecord] = []
    ref_results: dict[str, LearnedResult] = {}
    with T.tracked_run(cl, experiment_id, run_name, {**tags, T.POLICY_TAG: "parent"}) as parent:
        if p is not None:
            cl.log_param(parent, "memory_bank.items", str(len(p.bank)))
            for k, v in p.base.flat_params().items():
                cl.log_param(parent, k, v)
        for method, spec in methods.items():
            for seed in seeds:
                run_tags = {
                    **tags,
                    T.POLICY_TAG: "policy",
                    T.METHOD_TAG: method,
                    T.TABLE_TAG: spec.table,
                    T.SEED_TAG: str(seed),
                }
                if spec.reference is not None:
                    run_tags[T.REFERENCE_TAG] = "bound" if spec.reference in BOUNDS else "reference"
                with T.tracked_run(cl, experiment_id, f"{method} / seed {seed}", run_tags, parent) as rid:
                    if spec.learned:
                        if p is None:
                            raise ValueError(f"method '{method}' is learned but no training data was prepared")
                        cfg = replace(p.base, **spec.overrides)
                        res = run_learned_logged(cl, rid, p, cfg, int(seed), budgets, spec.fine_tune)
                        extra = {"train/seconds": res.history.seconds, "train/steps": float(res.history.steps)}
                        if res.history.val_loss:
                            extra["val/final_loss"] = res.history.val_loss[-1]
                    elif spec.reference is not None:
                        if p is None:
                            raise ValueError(f"reference '{method}' needs the prepared windows")
                        if spec.reference not in ref_results:  # deterministic: computed once, logged per seed
                            ref_results[spec.reference] = run_reference(p, spec.reference, budgets)
                        res = ref_results[spec.reference]
                        extra = {}
                        if res.model is not None:
                            _log_ridge(cl, rid, res.model)
                    else:
                        res = _run_retargeting(data, spec, wcfg, int(seed), cl, rid)
                        extra = {}
                    T.log_metrics(
                        cl,
                        rid,
                        {**result_metrics(res), **extra},
                    )
                    T.log_decoded(cl, rid, res.decoded, res.q_starts)
                    has_model = bool(spec.learned and log_model is not None and log_model(rid, res.model, cfg, method))
                ref_kind = run_tags.get(T.REFERENCE_TAG)
                records.append(RunRecord(rid, method, int(seed), res.ape_target, res.ceg, res.rcs, has_model, ref_kind))
                log(f"{method} seed {seed}: target APE {res.ape_target:.3f}, CEG {res.ceg:.3f}, RCS {res.rcs:.3f}")
        if p is not None:
            p.oracle.save()
    return parent, records


def _log_ridge(cl, run_id: str, fit) -> None:
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / Path(RIDGE_ARTIFACT).name
        fit.save(path)
        cl.log_artifact(run_id, str(path), str(Path(RIDGE_ARTIFACT).parent))


def experiment_inputs(
    pdata: PreparedData,
    methods: Mapping[str, Method],
    base: RAVLAConfig,
    sampling: WindowSampling,
    features_path,
    memory_dir: str,
    log_models: str = "proposed",
    windows: bool = False,
    image_px: int = DEFAULT_IMAGE_PX,
):
    """(policy data, the learned methods' prepared inputs or None if no method learns, a model logger
    ``log_model(cl, run_id, model, cfg, method) -> bool`` or None) from what the earlier assets wrote.
    ``windows``: prepare the inputs even when no method of ``methods`` needs them (the curation
    comparison trains on them). ``image_px``: the resolution the frame features were encoded at, which
    the logged model's image encoder uses too."""
    from models.ravla.features import load_features

    data = policy_data(pdata)
    if not windows and not any(spec.learned or spec.reference for spec in methods.values()):
        return data, None, None
    feats = load_features(features_path)
    tensors = {e.uid: episode_tensors(e, data.info, data.stats, base) for e in data.memory}
    bank = MemoryBank.load(pdata.path(memory_dir), tensors)
    if base.tool_like and bank.action_space != base.action_space:
        raise ValueError(
            f"{pdata.path(memory_dir)}: the memory bank's items hold '{bank.action_space}' targets, the policies "
            f"predict '{base.action_space}': materialize memory_bank again with the same action_space"
        )
    oracle = CompatibilityOracle(base.chunk_size, pdata.path(memory_dir) / "compat.json")
    p = prepare_experiment(data, feats, bank, base, sampling, oracle)
    prompts = embodiment_prompts(feats)

    def log_model(cl, rid: str, model, cfg: RAVLAConfig, method: str) -> bool:
        from models.ravla.pyfunc import log_policy_model

        if log_models == "none" or (log_models == "proposed" and method != T.PROPOSED):
            return False
        bank_ = bank if cfg.use_retrieval else None
        example = policy_input_example(p.targets)
        log_policy_model(cl, rid, model, cfg, data.stats, bank_, prompts, example, image_px=image_px)
        return True

    return data, p, log_model


def embodiment_prompts(features: Features) -> dict[str, np.ndarray]:
    """robot -> the sentence features of its embodiment prompt, for every registered robot encoded."""
    from sim_eval.robots.descriptor import descriptor_for
    from sim_eval.robots.registry import robot_names

    out = {}
    for r in robot_names():
        t = descriptor_for(r).to_prompt()
        if t in features.text:
            out[r] = features.text[t]
    return out


def policy_input_example(ws: WindowSet, n: int = 2):
    """A few raw rows of the MLflow model's input (``models.ravla.pyfunc.RAW_COLUMNS`` and
    ``OPTIONAL_COLUMNS``) from real windows: the robot's camera frame rendered at the window's joint
    state (the instruction's cube and plate on the table, as a base64 PNG), the instruction, the state,
    the tool pose of this and of the previous tick, the gripper command in force, the recorded
    calibration (None where the window has no previous tick or the episode no calibration) and the arm's
    joint states up to this tick (``joint_log``)."""
    import pandas as pd

    from assets.core.feature_keys import ACTION, EE_POSE
    from sim_eval.robots.descriptor import descriptor_for

    rows = []
    for r in range(min(n, len(ws))):
        e = ws.episodes[ws.episode[r]]
        s = int(ws.start[r])
        f = e.raw.features
        g = float(np.clip(f[ACTION][s - 1, -1], 0.0, 1.0)) if s > 0 else None
        rows.append(
            {
                "robot": e.robot,
                "image": _example_frame(e.robot, f[OBS_STATE][s], 1.0 if g is None else g, e.instruction),
                "instruction": e.instruction,
                "state": f[OBS_STATE][s].tolist(),
                "ee_pose": f[EE_POSE][s].tolist(),
                "previous_ee_pose": f[EE_POSE][s - 1].tolist() if s > 0 else None,
                "gripper_command": g,
                "calibration": json.dumps(e.calibration) if e.calibration else None,
                "joint_log": f[OBS_STATE][
                    max(0, s + 1 - JOINT_LOG_TICKS) : s + 1, : descriptor_for(e.robot).dof
                ].tolist(),
            }
        )
    return pd.DataFrame(rows)


def _example_frame(robot: str, state: np.ndarray, gripper: float, instruction: str) -> str:
    """A base64 PNG of the robot's camera frame at ``state`` with the instruction's cube and plate
    (``models.encoders.scene.ground_instruction``) placed in front of it."""
    from pydrake.math import RigidTransform

    from assets.generator.scene import COLORS, scene_for
    from models.deploy.observation import encode_image
    from models.encoders.scene import ground_instruction
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for(robot)
    reach = float(d.workspace["p95_reach"])
    g = ground_instruction(instruction)
    poses = {}
    if g.object_color in COLORS:
        poses[f"cube_{g.object_color}"] = RigidTransform([0.55 * reach, 0.15 * reach, 0.02])
    if g.plate_color in COLORS:
        poses[f"target_{g.plate_color}"] = RigidTransform([0.55 * reach, -0.2 * reach, 0.002])
    q = np.asarray(state, float)[: d.dof]
    return encode_image(scene_for(robot).render(q, gripper, poses))


def _run_retargeting(data: PolicyData, spec: Method, wcfg: WindowConfig, seed: int, cl, rid: str):
    from models.baselines.retrieval_retarget import RetrievalConfig, evaluate

    cfg = RetrievalConfig(**spec.overrides)
    ev = evaluate(data.memory, data.targets, data.source_test, data.info, data.stats, cfg, wcfg, seed)
    cl.log_param(rid, "retrieval", json.dumps(asdict(cfg), sort_keys=True))
    ev.decoded = {rb: np.stack(v) for rb, v in ev.decoded.items()}
    ev.q_starts = {rb: np.stack(v) for rb, v in ev.q_starts.items()}
    return ev
