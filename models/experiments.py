"""The policy experiment: every method on the held-out target robots, once per seed, each an MLflow run.

Plain Python over the prepared data and an MLflow client; the Dagster asset ``policies`` only
wires resources and config into :func:`run_policy_experiment`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from assets.windows.prepare import EpisodeArrays
from assets.windows.prepared import PreparedData
from assets.windows.windowing import WindowConfig
from sim_eval import tracking as T


@dataclass(frozen=True)
class Method:
    table: str  # "baselines" | "ablations" | "both"
    overrides: Mapping[str, Any]  # RetrievalConfig fields


METHODS: dict[str, Method] = {
    "Retrieval + Retargeting (no training)": Method("both", {}),
    "w/o Compatibility Gate": Method("ablations", {"gate": False}),
    "w/o Embodiment-Aware Retrieval": Method("ablations", {"gamma": 0.0}),
}


@dataclass
class PolicyData:
    """What a policy sees (memory: source-platform train episodes) and is scored on."""

    version: str  # dataset fingerprint
    stats: dict
    info: dict[str, dict]
    memory: list[EpisodeArrays]
    targets: list[EpisodeArrays]
    source_test: list[EpisodeArrays]


def policy_data(prepared: PreparedData) -> PolicyData:
    episodes = prepared.episodes()
    splits = prepared.splits()

    def pick(platform: str, keep: Callable[[str], bool]) -> list[EpisodeArrays]:
        return [e for e in episodes if splits[e.uid]["platform"] == platform and keep(splits[e.uid]["split"])]

    targets = pick("target", lambda s: s != "train")
    if not targets:  # a small dataset may have every target episode in train: evaluate on all of them
        targets = pick("target", lambda s: True)
    return PolicyData(
        version=prepared.report()["fingerprint"],
        stats=prepared.stats(),
        info=prepared.episode_info(),
        memory=pick("source", lambda s: s == "train"),
        targets=targets,
        source_test=pick("source", lambda s: s == "test"),
    )


@dataclass(frozen=True)
class RunRecord:
    run_id: str
    method: str
    seed: int
    ape: float
    ceg: float
    rcs: float


def run_policy_experiment(
    cl,
    experiment_id: str,
    data: PolicyData,
    wcfg: WindowConfig,
    seeds: Sequence[int],
    run_name: str,
    tags: Mapping[str, str],
    methods: Mapping[str, Method] = METHODS,
    log: Callable[[str], None] = lambda msg: None,
) -> tuple[str, list[RunRecord]]:
    """One parent MLflow run, a nested run per method × seed; returns the parent's id and the runs."""
    from models.retrieval_baseline import RetrievalConfig, evaluate

    records: list[RunRecord] = []
    with T.tracked_run(cl, experiment_id, run_name, {**tags, T.POLICY_TAG: "parent"}) as parent:
        for method, spec in methods.items():
            cfg = RetrievalConfig(**spec.overrides)
            for seed in seeds:
                ev = evaluate(
                    data.memory, data.targets, data.source_test or data.memory, data.info, data.stats, cfg, wcfg, seed
                )
                run_tags = {
                    **tags,
                    T.POLICY_TAG: "policy",
                    T.METHOD_TAG: method,
                    T.TABLE_TAG: spec.table,
                    T.SEED_TAG: str(seed),
                }
                with T.tracked_run(cl, experiment_id, f"{method} / seed {seed}", run_tags, parent) as rid:
                    T.log_metrics(
                        cl,
                        rid,
                        {
                            "target/ape": ev.ape_target,
                            "source/ape": ev.ape_source,
                            "target/ceg": ev.ceg,
                            "target/rcs": ev.rcs,
                            **{f"target/{rb}/ape": v for rb, v in ev.ape_by_robot.items()},
                        },
                    )
                    cl.log_param(rid, "retrieval", json.dumps(asdict(cfg), sort_keys=True))
                    T.log_decoded(
                        cl,
                        rid,
                        {rb: np.stack(v) for rb, v in ev.decoded.items()},
                        {rb: np.stack(v) for rb, v in ev.q_starts.items()},
                    )
                records.append(RunRecord(rid, method, int(seed), ev.ape_target, ev.ceg, ev.rcs))
                log(f"{method} seed {seed}: target APE {ev.ape_target:.3f}, CEG {ev.ceg:.3f}, RCS {ev.rcs:.3f}")
    return parent, records
