"""Closed-loop success in simulation: every method on the same unseen scenes of each target robot,
with the scripted expert and hold as the references that calibrate the simulator.

``run_closed_loop`` rolls each method out on every scene (``sim_eval.closed_loop.rollout`` on the
scenes of ``assets.generator.closed_loop``), and logs to MLflow one parent run (``POLICY_TAG`` =
``closed_loop_parent``) with a nested run per method (``closed_loop``): the success rate per robot
with its 95 % Wilson interval, the share of ticks whose command was executable as the policy
commanded it (before clipping), a few rollouts as animated GIFs, and on the parent a plot of every
method's rate. A method that came from a policy run gets the same metrics on that run as well, so the
policies' table in MLflow shows offline APE and closed-loop success side by side.

The expert is a bound (it reads the true layout); hold is the trivial reference (it never moves the
object). If the expert fails, the simulator is wrong, not the policy.
"""

from __future__ import annotations

import io
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.experiment import tracking as T

CLOSED_LOOP_RUN, CLOSED_LOOP_PARENT = "closed_loop", "closed_loop_parent"
SOURCE_RUN_TAG = "xembody.policy_run"  # the policy run a closed-loop method's model came from
EXPERT, HOLD = "Scripted expert", "Hold (no motion)"
GIF_FPS = 5  # rollout GIFs keep a frame every 0.2 s


@dataclass
class ClosedLoopMethod:
    """A controller factory (scene -> controller) and where it came from."""

    name: str
    make: Callable  # EvalScene -> controller with reset() / select_action(observation)
    reference: str | None = None  # "bound" (sees the truth), "reference" (nothing learned) or None
    policy_run: str | None = None  # the policy run whose model it is
    needs_camera: bool = True
    seed: int | None = None  # the policy run's training seed
    videos: bool = True  # log the first rollouts of each robot as GIFs


@dataclass
class MethodOutcome:
    method: str
    per_robot: dict[str, list] = field(default_factory=dict)  # robot -> [RolloutResult]
    run_id: str | None = None

    def rate(self, robot: str) -> tuple[float, float, float, int]:
        """(success rate, 95 % low, 95 % high, scenes) on ``robot``."""
        from sim_eval.closed_loop import wilson_interval

        res = self.per_robot.get(robot, [])
        k, n = sum(r.success for r in res), len(res)
        lo, hi = wilson_interval(k, n)
        return (k / n if n else float("nan")), lo, hi, n


def pooled(outcomes: Sequence[MethodOutcome]) -> list[MethodOutcome]:
    """One outcome per method name, the rollouts of its seeds pooled (in first-seen order)."""
    out: dict[str, MethodOutcome] = {}
    for o in outcomes:
        p = out.setdefault(o.method, MethodOutcome(o.method))
        for robot, res in o.per_robot.items():
            p.per_robot.setdefault(robot, []).extend(res)
    return list(out.values())


def policy_method(
    name: str, model_uri: str, policy_run: str | None = None, seed: int | None = None, n_action_steps=None
):
    """A closed-loop method of a logged policy model, driven through its LeRobot-style face (one face per
    robot, loaded once; the rollout resets it before every scene)."""
    from models.deploy.lerobot_policy import XembodyPolicy, local_model_dir
    from models.deploy.robot_model import RobotPolicy

    loaded: list[RobotPolicy] = []  # the model loads on the first scene, once for every robot
    faces: dict[str, XembodyPolicy] = {}

    def make(scene):
        if not loaded:
            loaded.append(RobotPolicy.from_model_dir(local_model_dir(model_uri)))
        if scene.robot not in faces:
            # unclipped: the simulator clips, and its raw_ok_share counts what the policy commanded
            faces[scene.robot] = XembodyPolicy(loaded[0], scene.robot, n_action_steps, clip=False)
        return faces[scene.robot]

    return ClosedLoopMethod(name, make, policy_run=policy_run, seed=seed)


def ridge_method(cl, run_id: str, stats: dict) -> ClosedLoopMethod:
    """The few-shot ridge of a policy run that logged its target fit (``RIDGE_ARTIFACT``), in closed loop."""
    import mlflow

    from models.baselines.references import REFERENCES, RidgeController, RidgeFit
    from models.experiment.policy_experiment import RIDGE_ARTIFACT

    path = mlflow.artifacts.download_artifacts(
        run_id=run_id, artifact_path=RIDGE_ARTIFACT, tracking_uri=cl.tracking_uri
    )
    fit = RidgeFit.load(path)
    return ClosedLoopMethod(
        REFERENCES["few_shot_ridge"],
        lambda scene: RidgeController(fit, stats, scene.robot),
        reference="reference",
        policy_run=run_id,
        needs_camera=False,
    )


def retarget_method(memory, meta: dict, policy_run: str | None = None) -> ClosedLoopMethod:
    """The training-free retrieval + retargeting policy in closed loop, retrieving from ``memory`` (the
    source robots' train episodes; ``meta`` their instructions and tasks)."""
    from models.baselines.retarget_controller import RetargetController
    from models.experiment.policy_experiment import RETARGETING

    controllers: dict[str, RetargetController] = {}

    def make(scene):
        if scene.robot not in controllers:
            controllers[scene.robot] = RetargetController.of(memory, meta, scene.robot)
        return controllers[scene.robot]

    return ClosedLoopMethod(RETARGETING, make, policy_run=policy_run, needs_camera=False)


def reference_methods() -> list[ClosedLoopMethod]:
    from assets.generator.closed_loop import ExpertController, HoldController

    return [
        ClosedLoopMethod(EXPERT, ExpertController, reference="bound", needs_camera=False),
        ClosedLoopMethod(
            HOLD, lambda scene: HoldController(scene.robot), reference="reference", needs_camera=False, videos=False
        ),
    ]


def method_metrics(out: MethodOutcome) -> dict[str, float]:
    """``closed_loop/success_rate/<robot>`` with ``.../ci_low``, ``.../ci_high``, the scene count, the raw
    executable share, and the rate over all robots' scenes pooled."""
    from sim_eval.closed_loop import wilson_interval

    m: dict[str, float] = {}
    k = n = 0
    for robot, res in sorted(out.per_robot.items()):
        rate, lo, hi, cnt = out.rate(robot)
        m |= {
            f"closed_loop/success_rate/{robot}": rate,
            f"closed_loop/ci_low/{robot}": lo,
            f"closed_loop/ci_high/{robot}": hi,
            f"closed_loop/scenes/{robot}": float(cnt),
            f"closed_loop/raw_ok_share/{robot}": float(np.mean([r.raw_ok_share for r in res])) if res else float("nan"),
        }
        k += sum(r.success for r in res)
        n += cnt
    if n:
        lo, hi = wilson_interval(k, n)
        m |= {"closed_loop/success_rate": k / n, "closed_loop/ci_low": lo, "closed_loop/ci_high": hi}
    return m


def gif_bytes(frames: Sequence[np.ndarray], fps: int = GIF_FPS) -> bytes:
    from PIL import Image

    images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return buf.getvalue()


def rates_figure(outcomes: Sequence[MethodOutcome], robots: Sequence[str]):
    """Grouped bars: each method's success rate per robot with its 95 % interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(outcomes) * len(robots) / 2, 3.6))
    width = 0.8 / max(len(outcomes), 1)
    x = np.arange(len(robots))
    for i, out in enumerate(outcomes):
        vals = [out.rate(r) for r in robots]
        rate = np.array([v[0] for v in vals])
        err = np.clip(np.array([[v[0] - v[1] for v in vals], [v[2] - v[0] for v in vals]]), 0.0, None)
        ax.bar(x + (i - (len(outcomes) - 1) / 2) * width, rate, width, yerr=err, capsize=3, label=out.method)
    ax.set_xticks(x, robots)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("closed-loop success (95 % CI)")
    ax.set_title(f"success on unseen scenes ({sum(len(v) for v in outcomes[0].per_robot.values())} per method)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return fig


def _log_videos(cl, run_id: str, results: Sequence) -> int:
    n = 0
    with tempfile.TemporaryDirectory() as d:
        for r in results:
            if r.video:
                p = Path(d) / f"{r.task}-{'success' if r.success else 'failure'}.gif"
                p.write_bytes(gif_bytes(r.video))
                cl.log_artifact(run_id, str(p), "rollouts")
                n += 1
    return n


def evaluate_method(
    method: ClosedLoopMethod,
    scenes: Mapping[str, Sequence],
    videos_per_robot: int = 1,
    log: Callable[[str], None] = lambda msg: None,
) -> MethodOutcome:
    """Roll ``method`` out on every scene; the first ``videos_per_robot`` scenes of each robot keep their frames."""
    from assets.generator.closed_loop import sim_task
    from sim_eval.closed_loop import rollout

    out = MethodOutcome(method.name)
    for robot, robot_scenes in scenes.items():
        for i, scene in enumerate(robot_scenes):
            video = i < videos_per_robot
            task = sim_task(scene, render=method.needs_camera or video)
            every = max(1, int(round(scene.rate_hz / GIF_FPS))) if video else 0
            res = rollout(task, method.make(scene), video_every=every)
            out.per_robot.setdefault(robot, []).append(res)
        rate, lo, hi, n = out.rate(robot)
        log(f"closed loop: {method.name} on {robot}: {rate:.2f} [{lo:.2f}, {hi:.2f}] over {n} scenes")
    return out


def run_closed_loop(
    cl,
    experiment_id: str,
    scenes: Mapping[str, Sequence],
    methods: Sequence[ClosedLoopMethod],
    run_name: str,
    tags: Mapping[str, str],
    videos_per_robot: int = 1,
    log: Callable[[str], None] = lambda msg: None,
) -> tuple[str, list[MethodOutcome]]:
    """One parent run, a nested run per method; returns the parent's id and every method's outcome."""
    outcomes: list[MethodOutcome] = []
    robots = sorted(scenes)
    with T.tracked_run(cl, experiment_id, run_name, {**tags, T.POLICY_TAG: CLOSED_LOOP_PARENT}) as parent:
        cl.log_param(parent, "closed_loop.scenes", str({r: len(s) for r, s in sorted(scenes.items())}))
        for method in methods:
            run_tags = {**tags, T.POLICY_TAG: CLOSED_LOOP_RUN, T.METHOD_TAG: method.name}
            if method.reference:
                run_tags[T.REFERENCE_TAG] = method.reference
            if method.policy_run:
                run_tags[SOURCE_RUN_TAG] = method.policy_run
            if method.seed is not None:
                run_tags[T.SEED_TAG] = str(method.seed)
            label = method.name + (f" / seed {method.seed}" if method.seed is not None else "")
            with T.tracked_run(cl, experiment_id, f"closed loop / {label}", run_tags, parent) as rid:
                out = evaluate_method(method, scenes, videos_per_robot if method.videos else 0, log)
                out.run_id = rid
                metrics = method_metrics(out)
                T.log_metrics(cl, rid, metrics)
                T.log_json_artifact(
                    cl,
                    rid,
                    {
                        r: [{k: v for k, v in vars(x).items() if k != "video"} for x in res]
                        for r, res in out.per_robot.items()
                    },
                    "rollouts.json",
                    "closed_loop",
                )
                _log_videos(cl, rid, [x for res in out.per_robot.values() for x in res])
                if method.policy_run:
                    T.log_metrics(cl, method.policy_run, metrics)
            outcomes.append(out)
        if outcomes:
            T.log_figure(cl, parent, rates_figure(pooled(outcomes), robots), "closed_loop_success.png")
            table = summary_table(pooled(outcomes), robots)
            T.log_json_artifact(cl, parent, {"table": table}, "summary.json", "closed_loop")
    return parent, outcomes


def summary_table(outcomes: Sequence[MethodOutcome], robots: Sequence[str]) -> str:
    """A markdown table: method x robot success rate with its 95 % interval (pass ``pooled`` outcomes to
    read one row per method)."""
    head = "| method | " + " | ".join(robots) + " |\n|---|" + "---|" * len(robots) + "\n"
    rows = []
    for out in outcomes:
        cells = []
        for r in robots:
            rate, lo, hi, n = out.rate(r)
            cells.append(f"{rate:.2f} [{lo:.2f}, {hi:.2f}] (n={n})")
        rows.append(f"| {out.method} | " + " | ".join(cells) + " |")
    return head + "\n".join(rows)
