"""Benchmark: the curation engine's pipelining, its cost on long episodes, and its cache.

Run: ``uv run python benchmarks/curation_engine.py --data data/prepared/small/synced [--judge DIR]
[--episodes 60] [--frames 6]`` (the datasets `xembody demo` wrote; without ``--judge`` a judge is
trained first on the usual labelled share).

Prints, all measured in this one process:

1. **pipelined ÷ slowest stage**: the ``clean`` query over ``--episodes`` episodes. Each stage is
   first run once to warm up (file hashes, Drake plants and renderers), then each stage alone,
   in order, in the main thread (load every episode; decode every loaded one;
   infer every decoded one), then the pipelined engine (bounded queues, one load, one decode and
   ``--concurrency`` infer threads) runs the same work with a fresh cache. The ratio is the
   pipelined throughput over the slowest stage's throughput alone (goal >= 0.9: the pipeline
   costs no more than its bottleneck).
2. **cost per trajectory at 8x the length, same n**: a robot's dataset holds its episodes back
   to back in one video; spans of T and of 8T frames of it stand for an episode and one 8x
   longer. Per span: ``n`` frames sampled with the engine's formula, decoded, and judged. The
   ratio is the mean cost per trajectory at 8T over that at T (goal <= 1.2), for the engine's
   sparse decode (a seek per frame) and, for contrast, for decoding the span first to last.
3. **re-run of an unchanged query**: backend calls counted on the first and second run with one
   answer cache file (goal: 0 on the second).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from assets.curation.cache import AnswerCache
from assets.curation.engine import EngineConfig, decode_stage, infer_stage, list_episodes, load_stage, run_query
from assets.curation.queries import builtin_query
from assets.curation.sampling import sample_ticks
from benchmarks.timing import time_call
from pipelines.app.cli_curation import dataset_dirs


class CountingBackend:
    """The judge, with its calls counted."""

    def __init__(self, judge):
        self.judge, self.name, self.model, self.calls = judge, judge.name, judge.model, 0

    def answer(self, request):
        self.calls += 1
        return self.judge.answer(request)


def _judge(args, refs):
    from models.judge.model import EmbeddedJudge
    from models.judge.training import episode_labels, judge_share, train_judge

    if args.judge:
        return EmbeddedJudge.load(Path(args.judge)), float(
            json.loads((Path(args.judge) / "training.json").read_text())["residual_threshold"]
        )
    from assets.windows.splits import SplitConfig, assign_splits

    splits = assign_splits([(r.robot, r.uid) for r in refs], SplitConfig())
    trained = train_judge(refs, episode_labels(refs), judge_share(refs, splits), EngineConfig(frames=args.frames))
    return trained.judge, trained.residual_threshold


def pipelining(refs, backend, cfg) -> dict:
    from assets.curation.engine import RunStats

    query = builtin_query("clean")
    run_query(refs, query, backend, cfg, AnswerCache(None))  # warm-up: files hashed, plants and renderers built
    t = time.perf_counter()
    loaded = [load_stage(r, cfg) for r in refs]
    t_load = time.perf_counter() - t
    t = time.perf_counter()
    decoded = [decode_stage(item, query, cfg) for item in loaded]
    t_decode = time.perf_counter() - t
    t = time.perf_counter()
    for d in decoded:
        infer_stage(d, backend, AnswerCache(None), RunStats())
    t_infer = time.perf_counter() - t
    t = time.perf_counter()
    _, stats = run_query(refs, query, backend, cfg, AnswerCache(None))
    wall = time.perf_counter() - t
    slowest = max(t_load, t_decode, t_infer)
    return {
        "episodes": len(refs),
        "alone_s": {"load": round(t_load, 2), "decode": round(t_decode, 2), "infer": round(t_infer, 2)},
        "pipelined_s": round(wall, 2),
        "ratio": round(slowest / wall, 3),
        "errors": stats.errors,
    }


def long_episodes(refs, judge, cfg, repeats: int = 8) -> dict:
    """Cost per trajectory of spans of T and 8T frames of one robot's video, same n."""
    from assets.curation.backend import JudgeRequest
    from assets.curation.queries import LIBRARY
    from assets.curation.sampling import layout_images
    from assets.episodes.frame_reader import dataset_info, episode_row, episode_video_file
    from assets.episodes.frames import decode_video_frames

    ref = refs[0]
    info = dataset_info(ref.dataset_dir)
    key = next(k for k, v in info["features"].items() if v["dtype"] == "video")
    path, _ = episode_video_file(ref.dataset_dir, info, episode_row(ref.dataset_dir, 0), key, str(ref.dataset_dir))
    total = int(sum(r.n_ticks for r in refs if r.dataset_dir == ref.dataset_dir))
    T = int(statistics.median(r.n_ticks for r in refs if r.dataset_dir == ref.dataset_dir))
    cond = LIBRARY["task_success"]
    out = {"video_frames": total, "T": T}
    for mode, sparse in (("sparse seek (engine)", None), ("span decode", False)):
        per = {}
        for length in (T, repeats * T):
            starts = np.linspace(0, total - length - 1, 12).astype(int)

            def trajectory(s0) -> None:
                frames = decode_video_frames(path, s0 + sample_ticks(length, cfg.frames), sparse=sparse)
                images, lay = layout_images(frames, cfg.layout)
                req = JudgeRequest(cond.question, "yesno", ref.instruction, cfg.layout, images, {**lay, "robot": None})
                judge.success_prob(req)

            per[length] = time_call(trajectory, inputs=[(s0,) for s0 in starts], warmup=0).median_s
        out[mode] = {
            "per_trajectory_ms": {f"T={k}": round(v * 1000, 1) for k, v in per.items()},
            "ratio": round(per[repeats * T] / per[T], 3),
        }
    return out


def rerun(refs, backend, cfg) -> dict:
    query = builtin_query("clean")
    with tempfile.TemporaryDirectory() as tmp:
        cache_path = Path(tmp) / "answers.sqlite"
        backend.calls = 0
        run_query(refs, query, backend, cfg, AnswerCache(cache_path))
        first = backend.calls
        backend.calls = 0
        _, stats = run_query(refs, query, backend, cfg, AnswerCache(cache_path))
        return {"first_run_calls": first, "second_run_calls": backend.calls, "second_run_cache_hits": stats.cache_hits}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="data/prepared/small/synced")
    ap.add_argument("--judge", default=None)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--concurrency", type=int, default=2)
    args = ap.parse_args()
    refs = list_episodes(dataset_dirs(Path(args.data)))
    judge, threshold = _judge(args, refs)
    cfg = EngineConfig(frames=args.frames, concurrency=args.concurrency, residual_threshold=threshold)
    backend = CountingBackend(judge)
    sub = refs[:: max(1, len(refs) // args.episodes)][: args.episodes]
    result = {
        "pipelining": pipelining(sub, backend, cfg),
        "long_episodes": long_episodes(refs, judge, cfg),
        "rerun": rerun(sub, backend, cfg),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
