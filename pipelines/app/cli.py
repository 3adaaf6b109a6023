"""The `xembody` command line: generate the built-in dataset, run the demo DAG, open its UIs."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from assets.core.store import DEFAULT_DATA_ROOT
from assets.generator.expert import UnreachableTargetError
from assets.generator.profiles import DEFAULT_PROFILE, PROFILES, UnknownProfileError, get_profile
from sim_eval.robots.plant import RobotModelError
from sim_eval.robots.registry import ROBOTS_ENV, UnknownRobotError, get_spec, register_robots_file
from sim_eval.validation import InvalidActionError

EXPECTED_ERRORS = (
    UnknownRobotError,
    RobotModelError,
    UnknownProfileError,
    UnreachableTargetError,
    InvalidActionError,
    ValueError,
    FileNotFoundError,
    KeyError,
)


def setup_env() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per stage is ours to draw
    os.environ.setdefault("MLFLOW_LOGGING_LEVEL", "WARNING")  # its INFO lines are for MLflow's own debugging


def cmd_generate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from assets.generator.build import generate_profile

    profile = get_profile(args.profile).with_overrides(seed=args.seed)
    robots = args.only or list(profile.robots)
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

        results = generate_profile(
            profile, Path(args.out), robots, workers=args.workers, progress=progress, force=args.force
        )
    secs = time.perf_counter() - t0
    summary = {
        "profile": profile.name,
        "out": str(Path(args.out) / profile.name),
        "seconds": round(secs, 2),
        "episodes": sum(r.episodes for r in results),
        "frames": sum(r.frames for r in results),
        "robots": {
            r.robot: {"episodes": r.episodes, "frames": r.frames, "up_to_date": r.skipped, "defects": r.by_defect}
            for r in results
        },
    }
    print(json.dumps(summary, indent=1))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pipelines.app.demo import run_demo

    return run_demo(
        profile=args.profile,
        data_dir=args.data,
        robots=args.only,
        dagster_home=args.dagster_home,
        verbose=args.verbose,
    )


def cmd_ingest(args: argparse.Namespace) -> int:
    from assets.episodes.ingest import IngestConfig, ingest

    missing = [s for s in args.sources if not Path(s).exists()]
    cfg = IngestConfig(
        tolerance_s=args.tolerance,
        use_videos=not args.images,
        mapping=args.mapping,
        writer=args.writer,
        control_rate_hz=args.control_rate,
    )
    report = ingest(
        args.sources,
        args.out,
        cfg,
        progress=None if args.quiet else (lambda m: print(m, file=sys.stderr)),
        force=args.force,
    )
    d = report.to_dict()
    if args.report:
        Path(args.report).write_text(json.dumps(d, indent=1, sort_keys=True))
    print(
        json.dumps(
            {
                k: d[k]
                for k in (
                    "episodes_in",
                    "episodes_kept",
                    "episodes_quarantined",
                    "frames",
                    "quarantine_reasons",
                    "flag_counts",
                    "fingerprint",
                    "skipped",
                )
            },
            indent=1,
        )
    )
    failures = [f"input path does not exist: {m}" for m in missing]
    if not report.kept:
        failures.append(f"no episode was kept ({len(report.quarantined)} quarantined; see the report)")
    if not report.conserved:
        failures.append("kept + quarantined differs from the input episodes")
    for f in failures:
        print(f"xembody: ingest: {f}", file=sys.stderr)
    return 1 if failures else 0


def cmd_validate(args: argparse.Namespace) -> int:
    import numpy as np

    from sim_eval.validation import validate_chunks

    path = Path(args.actions)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    if path.suffix == ".npz":
        data = np.load(path)
        actions = data["actions"]
        q_start = data["q_start"] if "q_start" in data else None
    elif path.suffix == ".npy":
        actions, q_start = np.load(path), None
    else:
        doc = json.loads(path.read_text())
        actions, q_start = np.asarray(doc["actions"], float), doc.get("q_start")
    results = validate_chunks(args.robot, actions, q_start)
    rate = sum(r["executable"] for r in results) / len(results)
    print(
        json.dumps(
            {
                "robot": args.robot,
                "chunks": len(results),
                "executable_rate": rate,
                "start_outside_limits": sum(r["verdict"] == "start_outside_limits" for r in results),
                "results": results,
            },
            indent=1,
            default=float,
        )
    )
    return 0 if rate == 1.0 else 1


def cmd_compare(args: argparse.Namespace) -> int:
    from models.experiment.comparison import run_compare

    return run_compare(experiment=args.experiment, out=args.out, tracking=args.tracking)


def cmd_explain(args: argparse.Namespace) -> int:
    from models.experiment.explain import explain, format_explanation
    from models.experiment.tracking import TrackingConfig, client

    data = Path(args.data)
    tracking = Path(args.tracking) if args.tracking else data / "mlflow"
    if not (tracking / "mlflow.db").is_file():
        raise FileNotFoundError(f"{tracking / 'mlflow.db'}: no MLflow store (run `xembody demo` or pass --tracking)")
    prepared_root = data / "prepared" / args.profile
    if not prepared_root.is_dir():
        raise FileNotFoundError(f"{prepared_root}: no prepared data for profile '{args.profile}' (run `xembody demo`)")
    episode = args.episode.replace("/", "_")
    out = Path(args.out) if args.out else Path("reports") / f"explain_{args.run[:8]}_{episode}_t{args.step}.png"
    result = explain(client(TrackingConfig(tracking)), args.run, prepared_root, args.episode, args.step, out)
    print(format_explanation(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="xembody", description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="write the built-in cross-embodiment recordings as MCAP files")
    g.add_argument("--profile", default="tiny", help=f"one of {', '.join(PROFILES)} (default tiny)")
    g.add_argument("--out", default="data/recordings", help="output folder (a <profile>/<robot>/ tree is made)")
    g.add_argument("--only", nargs="*", metavar="ROBOT", help="only these robots (default: all of the profile)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    g.add_argument("--force", action="store_true", help="regenerate even if files are up to date")
    g.add_argument("--quiet", action="store_true")
    g.set_defaults(func=cmd_generate)
    d = sub.add_parser("demo", help="materialize the whole Dagster DAG on the built-in dataset")
    _data_and_profile(d)
    d.add_argument(
        "--dagster-home",
        default=os.environ.get("DAGSTER_HOME") or None,
        help="Dagster instance folder (default $DAGSTER_HOME, else .xembody/dagster beside the data)",
    )
    d.add_argument("--only", nargs="*", metavar="ROBOT", help="only these robot partitions")
    d.add_argument("--verbose", action="store_true", help="print Dagster's full run logs instead of progress bars")
    d.set_defaults(func=cmd_demo)
    i = sub.add_parser("ingest", help="read raw logs (MCAP, ROS 2 MCAP, LeRobot, RLDS) into synced LeRobot v3 datasets")
    i.add_argument("sources", nargs="+", help="files or folders")
    i.add_argument("--out", required=True)
    i.add_argument("--mapping", help="YAML topic mapping for ROS 2 MCAP files")
    i.add_argument("--report", help="write the JSON ingest report here")
    i.add_argument("--tolerance", type=float, default=None, help="sync tolerance [s] (default: half a period)")
    i.add_argument(
        "--control-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="control rate of RLDS files that record none (RLDS has no timestamps)",
    )
    i.add_argument("--images", action="store_true", help="store frames as PNG images instead of video")
    i.add_argument(
        "--writer",
        choices=["stream", "lerobot"],
        default="stream",
        help="dataset writer: 'stream' (fast, default) or 'lerobot' (LeRobotDataset.save_episode)",
    )
    i.add_argument("--force", action="store_true")
    i.add_argument("--quiet", action="store_true")
    i.set_defaults(func=cmd_ingest)
    v = sub.add_parser("validate", help="check action chunks on a robot with Drake (limits, IK, collisions)")
    v.add_argument("robot")
    v.add_argument("actions", help=".npz (actions[, q_start]), .npy or .json {actions, q_start}")
    v.set_defaults(func=cmd_validate)
    c = sub.add_parser("compare", help="print the comparison tables from MLflow and write the plots")
    c.add_argument("--experiment", default="xembody")
    c.add_argument("--out", default="reports", help="folder for tables and plots")
    c.add_argument("--tracking", default=None, help="MLflow folder (default data/mlflow or $XEMBODY_MLFLOW)")
    c.set_defaults(func=cmd_compare)
    x = sub.add_parser(
        "explain", help="show one window's retrieved items with their scores, gates and fusion weights, as an image"
    )
    x.add_argument("run", help="MLflow run id of a policy run that logged a model (Proposed Method)")
    x.add_argument("episode", help="episode uid, <robot>/<episode_key> (e.g. so101/so101-push-0003)")
    x.add_argument("step", type=int, help="the window's first tick (one with a frame feature)")
    _data_and_profile(x)
    x.add_argument("--tracking", default=None, help="MLflow folder (default <data>/mlflow)")
    x.add_argument("--out", default=None, help="image file (default reports/explain_<run>_<episode>_t<step>.png)")
    x.set_defaults(func=cmd_explain)
    from pipelines.app.cli_curation import add_commands

    add_commands(sub, _data_and_profile)
    from pipelines.app.cli_robots import add_commands as add_robot_commands

    add_robot_commands(sub)
    from pipelines.app.cli_ui import add_commands as add_ui_commands

    add_ui_commands(sub)
    for cmd in sub.choices.values():
        cmd.add_argument(
            "--robots",
            action="append",
            default=[],
            metavar="FILE",
            dest="robots_files",
            help="a robots YAML file to add to the registry (repeatable; also $XEMBODY_ROBOTS)",
        )
    return p


def _data_and_profile(p: argparse.ArgumentParser) -> None:
    """The ``--profile`` and ``--data`` options every command on the project's stores shares."""
    p.add_argument(
        "--profile",
        default=os.environ.get("XEMBODY_PROFILE") or DEFAULT_PROFILE,
        help="dataset profile (default $XEMBODY_PROFILE, else small)",
    )
    p.add_argument(
        "--data",
        default=os.environ.get("XEMBODY_DATA") or DEFAULT_DATA_ROOT,
        help="data folder (default $XEMBODY_DATA, else ./data)",
    )


def main(argv: list[str] | None = None) -> int:
    setup_env()
    args = build_parser().parse_args(argv)
    try:
        for f in args.robots_files:
            register_robots_file(f)
        if args.robots_files:  # child processes (Dagster runs) see them too
            os.environ[ROBOTS_ENV] = os.pathsep.join(
                [
                    *filter(None, os.environ.get(ROBOTS_ENV, "").split(os.pathsep)),
                    *(str(Path(f).resolve()) for f in args.robots_files),
                ]
            )
        return args.func(args)
    except EXPECTED_ERRORS as exc:
        print(f"xembody: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
