"""The `xembody` command line: generate the built-in dataset, run the demo DAG."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from assets.recordings.expert import UnreachableTargetError
from assets.recordings.profiles import PROFILES, UnknownProfileError, get_profile
from sim_eval.robots.registry import UnknownRobotError, get_spec

EXPECTED_ERRORS = (UnknownRobotError, UnknownProfileError, UnreachableTargetError, ValueError, FileNotFoundError)


def _setup_env() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def cmd_generate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from assets.recordings.build import generate_profile

    profile = get_profile(args.profile).with_overrides(seed=args.seed)
    robots = args.robots or list(profile.robots)
    for r in robots:
        get_spec(r)
        if r not in profile.robots:
            raise ValueError(f"robot '{r}' is not part of profile '{profile.name}' ({', '.join(profile.robots)})")
    total = len(robots) * len(profile.families) * profile.episodes_per_pair
    t0 = time.perf_counter()
    with tqdm(total=total, desc=f"generate {profile.name}", unit="ep", disable=args.quiet) as bar:
        def progress(msg: str) -> None:
            if "up to date" in msg:
                bar.update(len(profile.families) * profile.episodes_per_pair)
            elif args.workers > 1 and "episodes," in msg:
                bar.update(len(profile.families) * profile.episodes_per_pair)
            else:
                bar.update(1)
            bar.set_postfix_str(msg.split(":")[0])

        results = generate_profile(profile, Path(args.out), robots, workers=args.workers, progress=progress,
                                   force=args.force)
    secs = time.perf_counter() - t0
    summary = {
        "profile": profile.name, "out": str(Path(args.out) / profile.name), "seconds": round(secs, 2),
        "episodes": sum(r.episodes for r in results), "frames": sum(r.frames for r in results),
        "robots": {r.robot: {"episodes": r.episodes, "frames": r.frames, "up_to_date": r.skipped,
                             "defects": r.by_defect} for r in results},
    }
    print(json.dumps(summary, indent=1))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipelines.demo import run_demo

    return run_demo(profile=args.profile, data_dir=args.data, robots=args.robots)


def cmd_robots(args: argparse.Namespace) -> int:
    from sim_eval.robots.descriptor import descriptor_for
    from sim_eval.robots.registry import robot_names

    for name in args.names or robot_names():
        d = descriptor_for(get_spec(name).name)
        print(d.to_json() if args.json else f"{name:11s} {d.to_prompt()}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="xembody", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write the built-in cross-embodiment recordings as MCAP files")
    g.add_argument("--profile", default="tiny", help=f"one of {', '.join(PROFILES)} (default tiny)")
    g.add_argument("--out", default="data/recordings", help="output folder (a <profile>/<robot>/ tree is made)")
    g.add_argument("--robots", nargs="*", help="only these robots (default: all of the profile)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    g.add_argument("--force", action="store_true", help="regenerate even if files are up to date")
    g.add_argument("--quiet", action="store_true")
    g.set_defaults(func=cmd_generate)
    d = sub.add_parser("demo", help="materialize the whole Dagster DAG on the built-in dataset")
    d.add_argument("--profile", default="small")
    d.add_argument("--data", default=None, help="data folder (default ./data or $XEMBODY_DATA)")
    d.add_argument("--robots", nargs="*", help="only these robot partitions")
    d.set_defaults(func=cmd_demo)
    r = sub.add_parser("robots", help="list the embodiment registry")
    r.add_argument("names", nargs="*")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=cmd_robots)
    return p


def main(argv: list[str] | None = None) -> int:
    _setup_env()
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except EXPECTED_ERRORS as exc:
        print(f"xembody: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
