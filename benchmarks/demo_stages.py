"""Wall time of `xembody demo` by stage, against the 10-minute budget.

Runs the demo exactly as ``xembody demo`` does (same run config, same persistent Dagster
instance layout) on a fresh data folder in a temporary directory, then prints the wall time of
the generation, of each Dagster run and of each asset step (STEP_SUCCESS durations, slowest
first) as a table and as JSON, and the total as a ratio of the 10-minute budget.

    uv run python benchmarks/demo_stages.py                 # small, the demo's default
    uv run python benchmarks/demo_stages.py --profile tiny  # a minute or two
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from pipelines.app.cli import setup_env
from pipelines.app.demo import execute_demo

BUDGET_S = 600.0  # the demo's budget: the whole graph within 10 minutes on 2 cores


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="small", help="dataset profile (default small)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary data folder (its path is printed)")
    ap.add_argument("--json", default=None, help="also write the JSON here")
    args = ap.parse_args()
    setup_env()
    tmp = Path(tempfile.mkdtemp(prefix="xembody_demo_bench_"))
    load_before = os.getloadavg()  # 2 cores: another job's load doubles every figure
    t0 = time.perf_counter()
    report = execute_demo(profile=args.profile, data_dir=str(tmp / "data"))
    wall = time.perf_counter() - t0  # the Dagster imports and instance set-up included, unlike the demo total
    rows = report.stage_times()
    print(f"\n{'stage':<72} {'kind':<10} {'seconds':>9} {'share':>6}")
    for r in rows:
        print(f"{r['stage']:<72} {r['kind']:<10} {r['seconds']:>9.1f} {r['seconds'] / report.total_seconds:>6.1%}")
    print(f"{'demo total (generation + runs)':<72} {'total':<10} {report.total_seconds:>9.1f}")
    print(f"{'execute_demo, with imports and set-up':<72} {'total':<10} {wall:>9.1f}")
    print(
        f"demo total / 10-minute budget = {report.total_seconds / BUDGET_S:.2f}   (with set-up: {wall / BUDGET_S:.2f})"
    )
    doc = {
        "profile": args.profile,
        "ok": report.ok,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "load_avg_before": load_before,
            "load_avg_after": os.getloadavg(),
        },
        "stages": rows,
        "demo_total_s": round(report.total_seconds, 2),
        "with_setup_s": round(wall, 2),
        "budget_s": BUDGET_S,
        "ratio_to_budget": round(report.total_seconds / BUDGET_S, 3),
    }
    print(json.dumps(doc, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    if args.keep:
        print(f"data kept in {tmp}")
    else:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
