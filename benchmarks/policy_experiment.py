"""The full policy experiment on a prepared profile: every method x 5 seeds through the real assets.

Materializes ``frame_features -> memory_bank -> policies -> kinematic_validation -> experiment_report``
on data prepared by the main job (``xembody demo`` or the Dagster UI), then prints Tables 1 and 2
and the full method's relative gains against BC-VLA next to the paper's (APE -27 %, CEG -43 %,
RCS +40 %). Usage::

    uv run python benchmarks/policy_experiment.py --data data --profile small --preset full

Needs the recordings and the preparation stage materialized for that profile under ``--data``; ``--prepare``
materializes them first, as the main job would, without its policy stage at the demo's budget: the profile's
recordings generated and ingested (the recordings job, one run per robot partition) and every asset of the main job
upstream of ``policies`` (ingest union, preparation, curation), in the Dagster instance the demo uses, so the runs
show in the UI. For ``paper``::

    uv run python benchmarks/policy_experiment.py --data data --profile paper --preset full --prepare \
        --methods "BC-VLA" "Proposed Method" "Hold (no motion)" "Few-shot ridge (target data)"
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

PAPER_GAINS = {"target/ape": -0.27, "target/ceg": -0.43, "target/rcs": 0.40}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data")
    ap.add_argument("--profile", default="small")
    ap.add_argument("--preset", default="full", help="training preset (models/experiment/presets.py)")
    ap.add_argument("--epochs", type=int, default=-1, help="override the preset's epochs (< 0: the preset's)")
    ap.add_argument("--seeds", type=int, default=0, help="seeds 0..N-1 (0: the preset's)")
    ap.add_argument("--methods", nargs="*", default=[])
    ap.add_argument("--gate-label-pairs", type=int, default=-1, help="< 0: the preset's")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--action-space", default="", help="tool, keypose or joint (empty: RAVLAConfig's default)")
    ap.add_argument("--keypose-head", default="", help="direct or anchored (empty: RAVLAConfig's default)")
    ap.add_argument("--no-curation-payoff", action="store_true", help="skip the curated-vs-mixed comparison")
    ap.add_argument(
        "--prepare", action="store_true", help="first generate, ingest and prepare the profile (module docstring)"
    )
    args = ap.parse_args()

    import numpy as np
    import torch
    from dagster import DagsterInstance, materialize

    from models.experiment.tracking import TrackingConfig, client, policy_metric_values
    from pipelines.definitions import resources_for
    from pipelines.defs.policy import (
        TrainingResource,
        frame_features,
        kinematic_validation,
        memory_bank,
        memory_bank_no_leakage,
        policies,
        policy_metrics_finite,
    )
    from pipelines.defs.report import experiment_report

    if args.threads:
        torch.set_num_threads(args.threads)
    data = Path(args.data).resolve()
    training = TrainingResource(
        preset=args.preset,
        **({"action_space": args.action_space} if args.action_space else {}),
        **({"keypose_head": args.keypose_head} if args.keypose_head else {}),
        **({"curation_payoff": False} if args.no_curation_payoff else {}),
    )
    resources = resources_for(data, args.profile, training=training)
    cfg = {"seeds": list(range(args.seeds)), "epochs": args.epochs, "gate_label_pairs": args.gate_label_pairs}
    if args.methods:
        cfg["methods"] = args.methods
    if args.prepare:
        prepare(data, args.profile)
    t0 = time.perf_counter()
    with DagsterInstance.ephemeral() as instance:
        res = materialize(
            [
                frame_features,
                memory_bank,
                memory_bank_no_leakage,
                policies,
                policy_metrics_finite,
                kinematic_validation,
                experiment_report,
            ],
            resources=resources,
            instance=instance,
            run_config={"ops": {"policies": {"config": cfg}}},
        )
    wall = time.perf_counter() - t0
    print(f"materialized in {wall:.0f} s: success={res.success}")
    report = data / "reports" / args.profile
    for name in ("baselines.txt", "ablations.txt"):
        if (report / name).is_file():
            print((report / name).read_text())
    cl = client(TrackingConfig(data / "mlflow"))
    doc = json.loads((data / "prepared" / args.profile / "policies.json").read_text())
    values = policy_metric_values(cl, "xembody", list(PAPER_GAINS), [r["run_id"] for r in doc["runs"]])
    rows = {**values.get("baselines", {}), **values.get("ablations", {})}
    full = rows.get("Proposed Method")
    if full:
        print("relative change of the full method (measured | paper, against BC-VLA):")
        for m, paper in PAPER_GAINS.items():
            # BC-VLA retrieves nothing, so its RCS is n/a: RCS is compared with vision-language retrieval
            ref = "BC-VLA" if m != "target/rcs" else "VLA + Vision-Language Retrieval"
            a = np.mean(list(full.get(m, {}).values()) or [np.nan])
            b = np.mean(list(rows.get(ref, {}).get(m, {}).values()) or [np.nan])
            print(f"  {m:12s} {a:.3f} vs {b:.3f} ({ref}): {(a - b) / abs(b):+.1%} | {paper:+.0%}")


def prepare(data: Path, profile: str) -> None:
    """The profile's recordings job (per robot partition) and the main job's assets upstream of ``policies`` but
    the preset's own (``frame_features``, ``memory_bank``), in the demo's Dagster instance; raises if a run fails."""
    from dagster import AssetSelection, DagsterInstance

    from assets.generator.profiles import get_profile
    from pipelines.app.demo import (
        DEMO_EVALUATION,
        PROFILE_OPS,
        default_dagster_home,
        generate_recordings,
        resource_config,
    )
    from pipelines.definitions import MAIN_JOB, RECORDINGS_JOB, defs, robot_partitions
    from pipelines.defs.policy import frame_features, memory_bank, policies

    prof = get_profile(profile)
    keys = [k for k in robot_partitions.get_partition_keys() if k in prof.robots]
    t0 = time.perf_counter()
    print(f"generated {profile} in {generate_recordings(prof, data, keys):.0f} s")
    run_config = {"resources": resource_config(data, profile)}
    # frame_features and the memory bank follow the training preset: the benchmark materializes them below
    upstream = AssetSelection.assets(policies).upstream(include_self=False) - AssetSelection.assets(
        frame_features, memory_bank
    )
    main = defs.resolve_job_def(MAIN_JOB)
    selection = upstream.resolve(defs.resolve_asset_graph()) & set(main.asset_layer.executable_asset_keys)
    home = default_dagster_home(data)
    home.mkdir(parents=True, exist_ok=True)
    with DagsterInstance.from_config(str(home)) as instance:
        for key in keys:
            res = defs.resolve_job_def(RECORDINGS_JOB).execute_in_process(
                partition_key=key, instance=instance, run_config=run_config, raise_on_error=True
            )
            print(f"recordings[{key}]: success={res.success} ({time.perf_counter() - t0:.0f} s)")
        cfg = {
            **run_config,
            "ops": {"curation_evaluation": {"config": DEMO_EVALUATION}, **PROFILE_OPS.get(profile, {})},
        }
        res = main.execute_in_process(
            instance=instance, run_config=cfg, asset_selection=sorted(selection), raise_on_error=True
        )
    print(f"prepared {profile} ({len(selection)} assets of the main job) in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
