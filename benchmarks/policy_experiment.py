"""The full policy experiment on a prepared profile: every method x 5 seeds through the real assets.

Materializes ``frame_features -> memory_bank -> policies -> kinematic_validation -> experiment_report``
on data prepared by the main job (``xembody demo`` or the Dagster UI), then prints Tables 1 and 2
and the full method's relative gains against BC-VLA next to the paper's (APE -27 %, CEG -43 %,
RCS +40 %). Usage::

    uv run python benchmarks/policy_experiment.py --data data --profile small --preset full

Needs the recordings and the preparation stage materialized for that profile under ``--data``.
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
    ap.add_argument("--no-curation-payoff", action="store_true", help="skip the curated-vs-mixed comparison")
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
        **({"curation_payoff": False} if args.no_curation_payoff else {}),
    )
    resources = resources_for(data, args.profile, training=training)
    cfg = {"seeds": list(range(args.seeds)), "epochs": args.epochs, "gate_label_pairs": args.gate_label_pairs}
    if args.methods:
        cfg["methods"] = args.methods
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


if __name__ == "__main__":
    main()
