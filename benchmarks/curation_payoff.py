"""Does semantic curation pay off in training? Table 4 (seed 002's Table IV) on a prepared profile.

Trains one learned method (default BC-VLA) on the source-train episodes the curation mask keeps and
on every kept (ingested) source-train episode, curated or filtered, at a training preset's budget,
once per seed, scores both arms on the same curated target-test and source-test windows, and prints
"Curation pays off?" with target and source APE (mean ± SD over seeds) and the paired t-test of the
mixed arm against the curated one. The same functions as ``policies`` with the preset field
``curation_payoff`` on (models/experiment/curation_payoff.py); every run is logged to the profile's
MLflow store (experiment ``xembody``, parent run ``curation payoff/<profile> / <method>``, each arm x
seed tagged ``xembody.curation_arm``). Usage::

    uv run python benchmarks/curation_payoff.py --data data --profile small --preset demo --seeds 5

Needs the preparation and curation stages materialized for that profile under ``--data`` (``uv run
xembody demo`` does). Frames are encoded through the feature cache, so what the demo encoded is not
encoded again; nothing the assets wrote (features file, memory bank, ``policies.json``) is changed.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path


def main() -> None:
    from models.experiment.curation_payoff import DEFAULT_METHOD

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data")
    ap.add_argument("--profile", default="small")
    ap.add_argument("--preset", default="demo", help="training preset (models/experiment/presets.py)")
    ap.add_argument("--method", default=DEFAULT_METHOD, help="a learned method without target fine-tuning")
    ap.add_argument("--seeds", type=int, default=0, help="seeds 0..N-1 (0: the preset's)")
    ap.add_argument("--epochs", type=int, default=-1, help="override the preset's epochs (< 0: the preset's)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--out", default="", help="also write the table to this file")
    args = ap.parse_args()

    import torch

    from assets.windows.prepared import PreparedData
    from models.experiment.curation_payoff import filtered_source_train, payoff_experiment, payoff_method
    from models.experiment.policy_experiment import build_memory_bank, policy_data, prepare_experiment
    from models.ravla.compatibility import CompatibilityOracle
    from models.ravla.features import compute_features
    from models.ravla.windows import episode_tensors
    from pipelines.defs.policy import MEMORY_DIR, TrainingResource
    from pipelines.defs.prepare import PrepareResource
    from pipelines.defs.resources import MlflowResource

    if args.threads:
        torch.set_num_threads(args.threads)
    payoff_method(args.method)
    data_root = Path(args.data).resolve()
    # The resources' defaults and paths, as `xembody demo` sets them up (resources_for), used directly.
    prepare, training = PrepareResource(), TrainingResource(preset=args.preset)
    mlflow = MlflowResource(root=str(data_root / "mlflow"))
    preset = training.training_preset()
    preset = replace(
        preset,
        seeds=tuple(range(args.seeds)) if args.seeds else preset.seeds,
        epochs=args.epochs if args.epochs >= 0 else preset.epochs,
    )
    s = preset.sampling
    print(
        f"preset {preset.name}: {args.method} x seeds {list(preset.seeds)} x 2 arms, {preset.epochs} epochs, "
        f"training windows every {s.train_stride} ticks, evaluation windows every {s.eval_stride}"
    )
    t0 = time.perf_counter()
    pdata = PreparedData(data_root / "prepared" / args.profile)
    data = policy_data(pdata)
    episodes = pdata.registered_episodes() + filtered_source_train(pdata)
    feats, rep = compute_features(
        pdata, episodes, pdata.episode_info(), preset.sampling, data_root / training.cache, training.image_px
    )
    print(f"features: {rep.frames} frames ({rep.image_misses} newly encoded) in {time.perf_counter() - t0:.0f} s")
    base = training.base_config(prepare, epochs=preset.epochs, fine_tune_epochs=preset.fine_tune_epochs)
    tensors = [episode_tensors(e, data.info, data.stats, base) for e in data.memory]
    bank = build_memory_bank(tensors, preset.sampling.memory_stride, feats, base)
    oracle = CompatibilityOracle(base.chunk_size, pdata.path(MEMORY_DIR) / "compat.json")
    p = prepare_experiment(data, feats, bank, base, preset.sampling, oracle)
    cl = mlflow.client()
    t1 = time.perf_counter()
    record = payoff_experiment(
        cl,
        mlflow.experiment_id(cl),
        pdata,
        data,
        p,
        feats,
        preset.sampling,
        list(preset.seeds),
        {"xembody.dataset_version": data.version, "xembody.benchmark": "curation_payoff"},
        args.method,
        preset.budgets,
        run_name=f"curation payoff/{args.profile}",
        log=print,
    )
    print(f"trained in {time.perf_counter() - t1:.0f} s ({time.perf_counter() - t0:.0f} s in all)")
    text = record.get("table") or f"not run: {record['skipped']}"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
