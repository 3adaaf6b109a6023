"""``xembody query`` and ``xembody serve-judge``: semantic queries from the shell."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def dataset_dirs(path: Path) -> list[Path]:
    """A LeRobot dataset folder, or every dataset below a folder (up to four levels deep: a robot's
    partition of ``synced_episodes`` lies at ``parts/<robot>/lerobot/<robot>``), sorted."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such dataset folder")
    if (path / "meta" / "info.json").is_file():
        return [path]
    found = sorted({p.parent.parent for depth in range(1, 5) for p in path.glob("*/" * depth + "meta/info.json")})
    if not found:
        raise FileNotFoundError(f"{path}: no LeRobot dataset (meta/info.json) in it or up to four levels below")
    return found


def _judge_dir(args: argparse.Namespace) -> Path:
    return Path(args.judge) if args.judge else Path(args.data) / "prepared" / args.profile / "curation" / "judge"


def _threshold(judge: Path) -> float:
    """The residual threshold the judge's labelled share chose (the engine's default without one)."""
    from assets.curation.engine import EngineConfig

    p = judge / "training.json"
    return float(json.loads(p.read_text())["residual_threshold"]) if p.is_file() else EngineConfig().residual_threshold


def cmd_query(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from assets.curation.cache import AnswerCache
    from assets.curation.engine import EngineConfig, list_episodes, run_query
    from assets.curation.mask import scored
    from assets.curation.queries import Predicate, apply_operator
    from models.judge.curation_stage import make_backend, resolve_query

    refs = list_episodes(dataset_dirs(Path(args.dataset)))
    pred = Predicate(robots=tuple(args.only or ()))
    query = resolve_query(args.question, pred)
    judge = _judge_dir(args)
    backend = make_backend(
        args.backend,
        judge,
        args.base_url,
        args.model or "",
        timeout_s=args.timeout,
        max_retries=args.retries,
        concurrency=args.concurrency,
    )
    cfg = EngineConfig(
        frames=args.frames, layout=args.layout, concurrency=args.concurrency, residual_threshold=_threshold(judge)
    )
    cache = AnswerCache(Path(args.cache) if args.cache else None)
    with tqdm(total=len(refs), desc=f"query {query.name}", unit="ep", file=sys.stderr) as bar:
        answers, stats = run_query(refs, query, backend, cfg, cache, progress=lambda a: bar.update(1))
    rows = scored(answers, query)
    kept, filtered = apply_operator(args.mode, rows, tau=args.tau, k=args.k)
    by_uid = {s.uid: s for s in rows}
    order = kept if args.mode in ("sort", "topk") else [s.uid for s in rows]
    print(f"{'episode':40s} {'score':>6s}  {'kept':4s}  reason")
    for uid in order:
        s = by_uid[uid]
        score = "-" if s.score is None else f"{s.score:.3f}"
        print(f"{uid:40s} {score:>6s}  {'yes' if uid in kept else 'no':4s}  {filtered.get(uid) or ''}")
    print(
        f"{len(kept)} kept, {len(filtered)} filtered of {len(refs)}; {stats.backend_calls} backend calls, "
        f"{stats.cache_hits} cached, {stats.errors} errors, {stats.wall_s:.1f} s",
        file=sys.stderr,
    )
    if args.out:
        from assets.core.files import atomic_write_bytes

        doc = [
            {"uid": s.uid, "score": s.score, "values": s.values, "kept": s.uid in kept, "reason": filtered.get(s.uid)}
            for s in rows
        ]
        atomic_write_bytes(Path(args.out), json.dumps(doc, indent=1).encode())
    return 0


def cmd_serve_judge(args: argparse.Namespace) -> int:
    from models.judge.model import EmbeddedJudge
    from models.judge.server import serve_forever

    serve_forever(EmbeddedJudge.load(_judge_dir(args)), args.host, args.port)
    return 0


def add_commands(sub, data_and_profile) -> None:
    from assets.curation.engine import EngineConfig
    from assets.curation.openai_backend import LOCAL_BASE_URL, OpenAIConfig
    from assets.curation.queries import MODES, OperatorConfig
    from assets.curation.sampling import LAYOUTS

    op, engine = OperatorConfig(), EngineConfig()
    q = sub.add_parser("query", help="ask a question of every episode of a dataset (filter, score, sort, top-k)")
    q.add_argument("dataset", help="a LeRobot dataset folder, or a folder of them (e.g. data/prepared/small/synced)")
    q.add_argument("question", help="a built-in query (clean, quality, task_success, calibration_correct, ...) or text")
    q.add_argument("--mode", choices=list(MODES), default=op.mode)
    q.add_argument("--tau", type=float, default=op.tau, help=f"filter threshold on the score (default {op.tau})")
    q.add_argument("--k", type=int, default=op.k, help=f"topk: the k best are kept (default {op.k})")
    q.add_argument(
        "--frames", type=int, default=engine.frames, help=f"frames sampled per episode (default {engine.frames})"
    )
    q.add_argument("--layout", choices=list(LAYOUTS), default=engine.layout)
    q.add_argument("--backend", choices=["embedded", "openai"], default="embedded")
    q.add_argument("--base-url", default=os.environ.get("OPENAI_BASE_URL", LOCAL_BASE_URL))
    q.add_argument("--model", default=None, help="model name on the OpenAI-compatible server")
    for flag, kind, default, what in (
        ("--timeout", float, OpenAIConfig.timeout_s, "seconds per backend call"),
        ("--retries", int, OpenAIConfig.max_retries, "retries of a failed backend call"),
        ("--concurrency", int, engine.concurrency, "backend calls in flight"),
    ):
        q.add_argument(flag, type=kind, default=default, help=f"{what} (default {default:g})")
    q.add_argument(
        "--only",
        nargs="*",
        metavar="ROBOT",
        help="only these robots (a metadata predicate: no backend call for others)",
    )
    q.add_argument(
        "--judge", default=None, help="embedded judge folder (default <data>/prepared/<profile>/curation/judge)"
    )
    q.add_argument("--cache", default=None, help="answer cache file (sqlite); default: none")
    q.add_argument("--out", default=None, help="write the results as JSON here")
    data_and_profile(q)
    q.set_defaults(func=cmd_query)
    s = sub.add_parser(
        "serve-judge", help="serve the embedded judge as an OpenAI-compatible API (also plain questions)"
    )
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--judge", default=None, help="judge folder (default <data>/prepared/<profile>/curation/judge)")
    data_and_profile(s)
    s.set_defaults(func=cmd_serve_judge)
