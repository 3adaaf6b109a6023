"""Benchmark: the curation evaluation on a prepared profile, outside Dagster.

Run: ``uv run python benchmarks/curation_evaluation.py --data data/prepared/paper/synced
--out reports/curation_paper [--frames 2 4 6 8 10] [--layouts tile stream]``

What ``curation_judge`` + ``curation_evaluation`` do in the graph, on any ingested profile: the
splits as ``dataset_splits`` assigns them (seed 0, targets pepper_arm and so101), the judge trained
on the labelled share (20 %, no test episode; it also chooses the residual threshold), then failure
and calibration-error detection on every other episode for each frame count and layout, against
the embedding top-k, known-ratio random and coin-flip baselines. Writes ``evaluation.json`` and
``curation_f1.png`` to ``--out`` and prints the F1 table.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from assets.curation.engine import EngineConfig, list_episodes
from assets.curation.sampling import LAYOUTS
from assets.windows.splits import SplitConfig, assign_splits
from models.judge.evaluation import evaluate, f1_plot
from models.judge.training import EVAL_FRAMES, episode_labels, judge_share, train_judge
from pipelines.app.cli_curation import dataset_dirs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="a folder of ingested LeRobot datasets")
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, nargs="+", default=list(EVAL_FRAMES))
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS))
    ap.add_argument("--no-baselines", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    refs = list_episodes(dataset_dirs(Path(args.data)))
    labels = episode_labels(refs)
    splits = assign_splits([(r.robot, r.uid) for r in refs], SplitConfig())
    t0 = time.perf_counter()
    trained = train_judge(refs, labels, judge_share(refs, splits), EngineConfig())
    trained.judge.save(out / "judge")
    t_train = time.perf_counter() - t0
    res = evaluate(
        refs, labels, trained, tuple(args.frames), tuple(args.layouts), not args.no_baselines, progress=print
    )
    res["seconds"] = {"train": round(t_train, 1), "evaluate": round(time.perf_counter() - t0 - t_train, 1)}
    res["notes"] = trained.notes
    (out / "evaluation.json").write_text(json.dumps(res, indent=1, sort_keys=True))
    f1_plot(res).savefig(out / "curation_f1.png", dpi=110)
    print(f"{len(refs)} episodes, share {res['share']} ({trained.positives} failures), evaluated {res['episodes']}")
    for task in ("failure", "calibration"):
        for key, m in sorted(res[task].items()):
            print(
                f"{task:12s} {key:22s} acc {m['accuracy']:.3f} prec {m['precision']:.3f} "
                f"rec {m['recall']:.3f} F1 {m['f1']:.3f}"
            )
    for kind, per_n in res["by_kind"].items():
        print(kind, per_n)


if __name__ == "__main__":
    main()
