"""Does semantic curation pay off in training? Seed 002's Table IV on this dataset.

One learned method is trained twice per seed at one budget: on the source-train episodes the
curation mask keeps (arm ``curated``: what the policy experiment trains on) and on every
source-train episode ingestion kept, curated or filtered (arm ``mixed``: seed 002's "All Data").
Each arm x seed is an MLflow run tagged ``xembody.curation_arm``, nested under a comparison run
that carries the table (``models.experiment.reports.curation_table``) and the paired p-values.

What is held fixed, and why:

- **Evaluation.** Both arms are scored on the *curated* target-test and source-test windows: the
  very ``WindowSet`` objects of the curated arm (``run_curation_payoff`` checks it). A filtered episode is a
  failed or miscalibrated demonstration; scoring a policy on how well it reproduces one would reward
  copying the failure, and the curated sets are the ones Tables 1 and 2 report, so the curated row
  reads against them. Source val (``val/loss``, logged only, never used to stop) is curated too.
- **Preprocessing.** The normalization statistics and the body clock are the curated train
  split's in both arms: APE is in normalized units, so one set of statistics keeps the two APEs
  on one scale and the evaluation windows' inputs identical. A mixed episode of a robot that has no
  statistics is left out (``normalizable``) and listed.
- **Budget.** The same epochs, batch size, window stride (``WindowSampling.train_stride``) and
  seeds. The mixed arm is *not* subsampled, so it trains on more windows and takes more optimizer
  steps per epoch (``train/windows``, ``train/steps``): that is the decision a user faces (train on
  everything ingested, or drop what curation filtered), and the data curation throws away is part
  of its cost, as in seed 002 (all 90 trajectories against 44-56 selected, one recipe). If the
  curated arm wins with fewer windows, curation pays off; a count-matched mixed arm would answer
  another question (quality at equal quantity) by dropping curated windows from it.
- **Memory.** A method that retrieves gets, in the mixed arm, a memory bank of the mixed arm's own
  training episodes (the bank is the source train split by definition), at the same memory stride.
- **Pairing.** The two runs of a seed share the initialization and the seed of the data order, so
  the t-test over seeds is paired.

The default method is BC-VLA: the strongest learned baseline that sees no target data in the last
measured Table 1 (docs/policy.md, demo preset at 8 epochs: 0.431 against 0.437-0.438 for the
retrieval baselines and 0.477 for the full method; differences of that size are within seed noise),
the cheapest to train, and it reads no memory bank, whose content would change with the arm too.
Any learned method without target fine-tuning may be named instead.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

from assets.windows.prepare import EpisodeArrays
from assets.windows.prepared import PreparedData
from models.experiment import tracking as T
from models.experiment.policy_experiment import (
    METHODS,
    Budgets,
    Method,
    PolicyData,
    Prepared,
    build_memory_bank,
    normalizable,
    result_metrics,
    run_learned_logged,
)
from models.experiment.reports import CURATION_COUNTS, CURATION_METRICS, curation_table, format_table
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import Features, WindowSampling, episode_tensors, window_set

CURATED, MIXED = T.CURATED_ARM, T.MIXED_ARM
DEFAULT_METHOD = "BC-VLA"
EVAL_ROLES = ("val", "few_shot", "targets", "source_test")  # everything but the training windows
TABLE_FILE = "curation_payoff.txt"
DEFAULT_BUDGETS = Budgets()


def source_train(episodes: Sequence[EpisodeArrays], splits: Mapping[str, dict]) -> list[EpisodeArrays]:
    """The episodes of ``episodes`` in the source robots' train split, in their order."""
    return [
        e
        for e in episodes
        if splits.get(e.uid, {}).get("platform") == "source" and splits[e.uid].get("split") == "train"
    ]


def filtered_source_train(prepared: PreparedData) -> list[EpisodeArrays]:
    """The registered source-train episodes the curation mask filtered (none before curation has run):
    what only the mixed arm trains on, and what ``frame_features`` encodes besides the curated episodes
    when the comparison is on."""
    kept = prepared.splits()
    return [
        e
        for e in source_train(prepared.registered_episodes(curated=False), prepared.splits(curated=False))
        if e.uid not in kept
    ]


@dataclass(frozen=True)
class CurationArms:
    """The data roles of both arms: they share every role but ``memory`` (the source train split)."""

    curated: PolicyData
    mixed: PolicyData

    @property
    def added(self) -> list[EpisodeArrays]:
        """The episodes only the mixed arm trains on: the filtered source-train episodes it can normalize."""
        kept = {e.uid for e in self.curated.memory}
        return [e for e in self.mixed.memory if e.uid not in kept]

    def by_arm(self) -> dict[str, PolicyData]:
        return {CURATED: self.curated, MIXED: self.mixed}


def curation_arms(curated: PolicyData, episodes: Sequence[EpisodeArrays], splits: Mapping[str, dict]) -> CurationArms:
    """Both arms from the curated roles (``policy_data``) and every ingested episode with its split
    (``PreparedData.registered_episodes(curated=False)``, ``splits(curated=False)``).

    The mixed arm's ``memory`` is every source-train episode of ``episodes`` that the curated statistics
    normalize; every other role, the statistics and the body clock are the curated arm's objects.

    Raises:
        ValueError: a curated source-train episode is not among ``episodes`` (they are not every ingested one).
    """
    memory, left_out = normalizable(source_train(episodes, splits), curated.stats)
    missing = sorted({e.uid for e in curated.memory} - {e.uid for e in memory})
    if missing:
        raise ValueError(
            f"curation_arms: {len(missing)} curated source-train episode(s) (e.g. {missing[0]}) are not among the "
            "ingested episodes given; pass every ingested episode (PreparedData.registered_episodes(curated=False))"
        )
    mixed = replace(curated, memory=memory, splits=dict(splits), left_out={**curated.left_out, **left_out})
    return CurationArms(curated, mixed)


def payoff_method(name: str) -> Method:
    """The ``METHODS`` entry ``name``, which must learn and see no target data (no target fine-tuning)."""
    spec = METHODS.get(name)
    if spec is None or not spec.learned or spec.fine_tune or spec.reference is not None:
        eligible = [m for m, s in METHODS.items() if s.learned and not s.fine_tune and s.reference is None]
        raise ValueError(
            f"curation comparison: the method must be learned and see no target data; got {name!r}; "
            f"eligible: {', '.join(eligible)}"
        )
    return spec


def merged_features(a: Features, b: Features) -> Features:
    """The features of ``a`` and ``b`` together (``b`` wins where both have an episode or a text)."""
    return Features({**a.visual, **b.visual}, {**a.text, **b.text}, {**a.scene, **b.scene})


def arm_inputs(
    p: Prepared, arms: CurationArms, features: Features, sampling: WindowSampling, method: str = DEFAULT_METHOD
) -> dict[str, Prepared]:
    """The inputs of both arms: the curated arm is ``p`` (the experiment's own windows, bank and retrieval
    cache); the mixed arm is ``p`` with the training windows of ``arms.mixed.memory`` at
    ``sampling.train_stride`` (and, for a method that retrieves, a memory bank of the same episodes at
    ``sampling.memory_stride``). Every evaluation set is the same object in both arms.

    Raises:
        KeyError: ``features`` lack a filtered episode's frames (``frame_features`` ran with the comparison off).
    """
    cfg = replace(p.base, **payoff_method(method).overrides)
    # A robot without a camera has no image features (the policy sees zeros); one with a camera must have them.
    filmed = {e.robot for r in ("train", *EVAL_ROLES) for e in getattr(p, r).episodes if e.uid in features.visual}
    missing = [e.uid for e in arms.added if e.robot in filmed and e.uid not in features.visual]
    missing += [e.uid for e in arms.added if arms.mixed.info.get(e.uid, {}).get("instruction", "") not in features.text]
    if missing:
        raise KeyError(
            f"no frame or instruction features of {len(set(missing))} filtered source-train episode(s) (e.g. "
            f"{missing[0]}): materialize frame_features with the curation comparison on (preset field curation_payoff)"
        )
    tensors = [episode_tensors(e, arms.mixed.info, p.stats, p.base) for e in arms.mixed.memory]
    train = window_set(tensors, sampling.train_stride, features, p.base)
    bank = build_memory_bank(tensors, sampling.memory_stride, features, cfg) if cfg.use_retrieval else p.bank
    return {CURATED: p, MIXED: replace(p, train=train, bank=bank, _ret={})}


@dataclass(frozen=True)
class ArmRun:
    run_id: str
    arm: str
    seed: int
    ape_target: float
    ape_source: float
    windows: int  # training windows
    episodes: int  # training episodes
    steps: int  # optimizer steps


@dataclass
class PayoffResult:
    parent_run: str
    method: str
    runs: list[ArmRun]
    text: str  # the table as ``format_table`` writes it
    p_target: float | None
    p_source: float | None
    left_out: dict[str, str] = field(default_factory=dict)  # filtered source-train uid -> why the mixed arm lacks it

    def doc(self) -> dict:
        """What ``policies.json`` keeps of the comparison (the report reads the runs back from MLflow)."""
        return {
            "parent_run": self.parent_run,
            "method": self.method,
            "runs": [r.__dict__ for r in self.runs],
            "p_target": self.p_target,
            "p_source": self.p_source,
            "table": self.text,
            "left_out": self.left_out,
        }


def arm_values(runs: Sequence[ArmRun]) -> dict[str, dict[str, dict[int, float]]]:
    """arm -> metric (``CURATION_METRICS``, ``CURATION_COUNTS``) -> seed -> value, as ``curation_table`` reads."""
    out: dict[str, dict[str, dict[int, float]]] = {}
    for r in runs:
        row = out.setdefault(r.arm, {})
        for k, v in zip(
            CURATION_METRICS + CURATION_COUNTS, (r.ape_target, r.ape_source, float(r.episodes), float(r.windows))
        ):
            if math.isfinite(v):
                row.setdefault(k, {})[r.seed] = v
    return out


def run_curation_payoff(
    cl,
    experiment_id: str,
    inputs: Mapping[str, Prepared],
    arms: CurationArms,
    seeds: Sequence[int],
    tags: Mapping[str, str],
    method: str = DEFAULT_METHOD,
    budgets: Budgets = DEFAULT_BUDGETS,
    parent_run_id: str | None = None,
    run_name: str = "curation payoff",
    log: Callable[[str], None] = lambda msg: None,
) -> PayoffResult:
    """Train ``method`` on each arm of ``inputs`` (``arm_inputs``) once per seed; one MLflow run per arm x
    seed under a comparison run (nested under ``parent_run_id`` when given) that gets the table as
    ``report/curation_payoff.txt``, each arm's mean APEs and the paired p-values.

    Raises:
        ValueError: the arms' evaluation sets are not the same objects, or fewer than one seed.
    """
    spec = payoff_method(method)
    if not seeds:
        raise ValueError("curation comparison: at least one seed")
    differ = [r for r in EVAL_ROLES if getattr(inputs[CURATED], r) is not getattr(inputs[MIXED], r)]
    if differ:
        raise ValueError(f"curation comparison: the arms' evaluation sets differ ({', '.join(differ)}); use arm_inputs")
    cfg: RAVLAConfig = replace(inputs[CURATED].base, **spec.overrides)
    data = arms.by_arm()
    runs: list[ArmRun] = []
    parent_tags = {**tags, T.POLICY_TAG: T.CURATION_PARENT, T.METHOD_TAG: method}
    with T.tracked_run(cl, experiment_id, f"{run_name} / {method}", parent_tags, parent_run_id) as parent:
        for k, v in cfg.flat_params().items():
            cl.log_param(parent, k, v)
        cl.log_param(parent, "curation.seeds", ",".join(map(str, seeds)))
        for arm in T.CURATION_ARMS:
            cl.log_param(parent, f"curation.{arm}.episodes", str(len(data[arm].memory)))
        cl.log_param(parent, "curation.added", ",".join(sorted(e.uid for e in arms.added))[:6000])
        for seed in seeds:
            for arm in T.CURATION_ARMS:  # interleaved: load on a shared machine falls on both arms alike
                p = inputs[arm]
                run_tags = {
                    **tags,
                    T.POLICY_TAG: T.CURATION_RUN,
                    T.METHOD_TAG: method,
                    T.SEED_TAG: str(seed),
                    T.CURATION_ARM_TAG: arm,
                }
                with T.tracked_run(cl, experiment_id, f"{method} / {arm} / seed {seed}", run_tags, parent) as rid:
                    res = run_learned_logged(cl, rid, p, cfg, int(seed), budgets)
                    n_eps = len(data[arm].memory)
                    T.log_metrics(
                        cl,
                        rid,
                        {
                            **result_metrics(res),
                            "train/episodes": float(n_eps),
                            "train/windows": float(len(p.train)),
                            "train/steps": float(res.history.steps),
                            "train/seconds": res.history.seconds,
                        },
                    )
                runs.append(
                    ArmRun(rid, arm, int(seed), res.ape_target, res.ape_source, len(p.train), n_eps, res.history.steps)
                )
                log(f"curation {arm} seed {seed}: target APE {res.ape_target:.3f}, source APE {res.ape_source:.3f}")
        title, header, rows, cells = curation_table(method, arm_values(runs))
        text = format_table(header, rows, title)
        summary = {f"{arm}/{m}": c.mean for arm, per in cells.items() for m, c in per.items()}
        p_t, p_s = cells[MIXED]["target/ape"].p, cells[MIXED]["source/ape"].p
        summary |= {"curation/target_ape_p": p_t if p_t is not None else math.nan}
        summary |= {"curation/source_ape_p": p_s if p_s is not None else math.nan}
        summary["curation/target_ape_gain"] = cells[MIXED]["target/ape"].mean - cells[CURATED]["target/ape"].mean
        T.log_metrics(cl, parent, summary)
        cl.log_text(parent, text + "\n", f"report/{TABLE_FILE}")
    left_out = {u: why for u, why in arms.mixed.left_out.items() if u not in arms.curated.left_out}
    return PayoffResult(parent, method, runs, text, p_t, p_s, left_out)


def payoff_experiment(
    cl,
    experiment_id: str,
    prepared: PreparedData,
    data: PolicyData,
    p: Prepared,
    features: Features,
    sampling: WindowSampling,
    seeds: Sequence[int],
    tags: Mapping[str, str],
    method: str = DEFAULT_METHOD,
    budgets: Budgets = DEFAULT_BUDGETS,
    parent_run_id: str | None = None,
    run_name: str = "curation payoff",
    log: Callable[[str], None] = lambda msg: None,
) -> dict:
    """The curation comparison on a prepared dataset whose curated roles are ``data`` and inputs ``p``
    (``policy_data``, ``prepare_experiment``): both arms, their inputs, the runs.

    Returns:
        The record ``policies.json`` keeps: ``PayoffResult.doc()``, or ``{"skipped": why}`` where the mask
        filtered no source-train episode the mixed arm can train on (both arms would be the same).
    """
    arms = curation_arms(data, prepared.registered_episodes(curated=False), prepared.splits(curated=False))
    if not arms.added:
        why = (
            "the curation mask filtered no source-train episode of a registered robot with normalization "
            "statistics, so both arms would train on the same windows"
        )
        log(f"curation comparison not run: {why}")
        left_out = {u: w for u, w in arms.mixed.left_out.items() if u not in arms.curated.left_out}
        return {"skipped": why, "method": method, "left_out": left_out}
    log(f"curation comparison: {method}, {len(arms.curated.memory)} curated vs {len(arms.mixed.memory)} mixed episodes")
    inputs = arm_inputs(p, arms, features, sampling, method)
    return run_curation_payoff(
        cl, experiment_id, inputs, arms, seeds, tags, method, budgets, parent_run_id, run_name, log
    ).doc()
