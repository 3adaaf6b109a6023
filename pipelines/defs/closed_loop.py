"""Closed-loop success in simulation, after the policies: the champion (or every logged policy model),
the scripted expert, hold, the few-shot ridge and the training-free retargeting policy on unseen scenes of
each target robot
(models/experiment/closed_loop.py)."""

from dagster import AssetCheckResult, AssetExecutionContext, Config, MaterializeResult, MetadataValue
from pydantic import Field

from pipelines.defs.common import blocking_check, check_result, stage_asset
from pipelines.defs.policy import ChampionGateResource, TrainingResource, policies, policies_doc
from pipelines.defs.resources import MlflowResource, ProjectResource

CLOSED_LOOP_FILE = "closed_loop.json"
EXPERT_MIN_RATE = 0.95  # below it the simulator, not the policy, is wrong
HOLD_MAX_RATE = 0.05  # above it the scenes are too easy to tell a policy from standing still


class ClosedLoopConfig(Config):
    """Run config of ``closed_loop_eval``; unset values come from the ``training`` resource's preset."""

    scenes_per_robot: int = Field(-1, description="unseen scenes per target robot (< 0: the preset's)")
    methods: str = Field(
        "", description='whose models run beside the expert and hold: "champion" or "logged" (empty: the preset\'s)'
    )
    videos_per_robot: int = Field(1, description="rollouts per robot and method logged as animated GIFs")
    seed: int = Field(0, description="seed of the scenes' layouts (a stream no recording is drawn from)")


def _policy_methods(cl, which: str, model_name: str, doc: dict, stats: dict, memory, meta: dict, log):
    """The few-shot ridge (its fit from the first of its runs: every seed's is the same) where ``policies``
    ran it, then the champion (``which == "champion"``), or the training-free retrieval + retargeting
    policy (on ``memory``, the source train episodes) and every policy run that logged a model
    (``"logged"``)."""
    from models.baselines.references import REFERENCES
    from models.experiment import tracking as T
    from models.experiment.closed_loop import policy_method, retarget_method, ridge_method
    from models.experiment.policy_experiment import RETARGETING, RIDGE_ARTIFACT
    from models.ravla.pyfunc import MODEL_URI_TAG

    out = []
    retargeting = next((r for r in doc["runs"] if r["method"] == RETARGETING), None)
    if retargeting is not None and which == "logged":  # ~10 s per 10 scenes of 2 robots: not in the demo
        out.append(retarget_method(memory, meta, retargeting["run_id"]))
    ridge = next((r for r in doc["runs"] if r["method"] == REFERENCES["few_shot_ridge"]), None)
    if ridge is not None and any(a.path == RIDGE_ARTIFACT for a in cl.list_artifacts(ridge["run_id"], "reference")):
        out.append(ridge_method(cl, ridge["run_id"], stats))
    if which == "champion":
        from mlflow.exceptions import MlflowException

        try:
            mv = cl.get_model_version_by_alias(model_name, T.CHAMPION)
        except MlflowException:
            log(f"closed loop: no '{model_name}@champion' yet; only the references run")
            return out
        run = cl.get_run(mv.run_id)
        method = run.data.tags.get(T.METHOD_TAG, "policy")
        seed = run.data.tags.get(T.SEED_TAG)
        return out + [
            policy_method(f"{method} (champion v{mv.version})", mv.source, mv.run_id, int(seed) if seed else None)
        ]
    for r in doc["runs"]:
        if r.get("has_model"):
            uri = cl.get_run(r["run_id"]).data.tags.get(MODEL_URI_TAG)
            if uri:
                out.append(policy_method(r["method"], uri, r["run_id"], int(r["seed"])))
    return out


@stage_asset(
    "policy",
    [policies],
    "Closed-loop success in Drake on scenes no recording used: each control tick renders the robot's camera, "
    "runs the policy through its LeRobot-style face and executes the action through the validator's clipping "
    "and rate limits; objects follow the generator's grasp, carry, push and release rules; success by the "
    "labels' rule. The scripted expert, hold and the few-shot ridge, with the champion (demo) or every logged "
    "model and the training-free retargeting policy (full); per robot the success rate and its 95 % interval as MLflow metrics, a plot and rollout GIFs.",
)
def closed_loop_eval(
    context: AssetExecutionContext,
    config: ClosedLoopConfig,
    project: ProjectResource,
    training: TrainingResource,
    mlflow: MlflowResource,
    champion: ChampionGateResource,
) -> MaterializeResult:
    from assets.generator.closed_loop import eval_scenes
    from models.experiment.closed_loop import pooled, reference_methods, run_closed_loop, summary_table
    from sim_eval.robots.registry import builtin_robot_names

    preset = training.training_preset()
    n = config.scenes_per_robot if config.scenes_per_robot >= 0 else preset.closed_loop_scenes
    which = config.methods or preset.closed_loop_methods
    if which not in ("champion", "logged"):
        raise ValueError(f'closed_loop_eval: methods must be "champion" or "logged"; got {which!r}')
    targets = sorted({s["robot"] for s in project.prepared().splits().values() if s["platform"] == "target"})
    robots = [r for r in targets if r in builtin_robot_names()]
    for r in sorted(set(targets) - set(robots)):
        context.log.warning(f"closed loop: {r} has no built-in scene (not a built-in robot); left out")
    scenes = {r: eval_scenes(r, n, config.seed) for r in robots}
    cl = mlflow.client()
    doc = policies_doc(project)
    prepared = project.prepared()
    memory, meta = [], {}
    if which == "logged":  # the retargeting policy retrieves from the source train episodes: read them only then
        from models.experiment.policy_experiment import policy_data

        pdata = policy_data(prepared)
        memory, meta = pdata.memory, pdata.info
    learned = _policy_methods(cl, which, champion.model_name, doc, prepared.stats(), memory, meta, context.log.info)
    methods = reference_methods() + learned
    tags = {"dagster.run_id": context.run.run_id, "xembody.dataset_version": doc.get("dataset_version", "")}
    parent, outcomes = run_closed_loop(
        cl,
        mlflow.experiment_id(cl),
        scenes,
        methods,
        f"closed loop/{project.profile().name}",
        tags,
        config.videos_per_robot,
        log=context.log.info,
    )
    table = summary_table(pooled(outcomes), robots)
    record = {
        "parent_run": parent,
        "scenes_per_robot": n,
        "seed": config.seed,
        "methods": [
            {
                "method": o.method,
                "run_id": o.run_id,
                "reference": m.reference,
                "policy_run": m.policy_run,
                "seed": m.seed,
                "rates": {r: dict(zip(("rate", "low", "high", "n"), o.rate(r))) for r in robots},
            }
            for m, o in zip(methods, outcomes)
        ],
        "table": table,
    }
    project.prepared().write_json(CLOSED_LOOP_FILE, record, allow_nan=True)
    project.publish(CLOSED_LOOP_FILE)
    return MaterializeResult(
        metadata={
            "parent_run": parent,
            "scenes_per_robot": n,
            "methods": which,
            "success": MetadataValue.md(table),
            "rates": MetadataValue.json(
                {o.method: {r: [round(v, 3) for v in o.rate(r)[:3]] for r in robots} for o in pooled(outcomes)}
            ),
        }
    )


@blocking_check(
    closed_loop_eval,
    f"The references calibrate the simulator: on every target robot the scripted expert succeeds in at least "
    f"{EXPERT_MIN_RATE:.0%} of the scenes and hold in at most {HOLD_MAX_RATE:.0%}.",
)
def closed_loop_references(project: ProjectResource) -> AssetCheckResult:
    from models.experiment.closed_loop import EXPERT, HOLD

    record = project.prepared().read_json(CLOSED_LOOP_FILE, "closed_loop_eval")
    rates = {m["method"]: m["rates"] for m in record["methods"] if m["method"] in (EXPERT, HOLD)}
    problems = []
    for robot, v in rates.get(EXPERT, {}).items():
        if not v["rate"] >= EXPERT_MIN_RATE:
            problems.append(f"expert on {robot}: {v['rate']:.2f} < {EXPERT_MIN_RATE}")
    for robot, v in rates.get(HOLD, {}).items():
        if not v["rate"] <= HOLD_MAX_RATE:
            problems.append(f"hold on {robot}: {v['rate']:.2f} > {HOLD_MAX_RATE}")
    return check_result(not problems and bool(rates), problems=problems, rates=rates)


__all__ = ["closed_loop_eval", "closed_loop_references"]
