"""Wall time of `xembody demo` by stage, against the 10-minute budget.

Runs the demo exactly as ``xembody demo`` does (same run config, same persistent Dagster
instance layout) on a fresh data folder in a temporary directory, then prints the wall time of
the generation, of each Dagster run and of each asset step (STEP_SUCCESS durations, slowest
first) as a table and as JSON, and the total as a ratio of the 10-minute budget.

    uv run python benchmarks/demo_stages.py                 # small, the demo's default
    uv run python benchmarks/demo_stages.py --profile tiny  # a minute or two
    uv run python benchmarks/demo_stages.py --compare small paper   # about an hour on 2 cores
    uv run python benchmarks/demo_stages.py --compare small paper --repeat 2  # A B A B, 75 min here

``--compare A B`` runs both demos one after the other in this one command and prints, stage by stage,
the **per-episode ratio** (seconds per recorded episode of B) / (seconds per recorded episode of A):
1.0 is linear in the number of episodes, below it better than linear. A stage is the generation, a
step summed over the runs it appears in (the robot partitions' ``source_episodes`` steps add up), or
the whole demo. Issue #22's goal: the whole demo <= 1.1 and every stage <= 1.2 (stages under
``--min-seconds`` in both are listed but not judged: their ratio is noise).

``--repeat N`` runs the pair N times, alternating (A B A B ...), and judges each stage on its
**fastest** run per profile (``fastest_by_stage``): on an idle machine other work only adds time,
so the minimum of N is the estimate least moved by it (as ``timeit`` advises); every run's
seconds are printed and kept in the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

from pipelines.app.cli import setup_env
from pipelines.app.demo import execute_demo

BUDGET_S = 600.0  # the demo's budget: the whole graph within 10 minutes on 2 cores


LINEAR_GOAL = {"whole demo": 1.1, "stage": 1.2}  # issue #22


def stage_totals(report) -> tuple[dict[str, float], int]:
    """(seconds by stage, recorded episodes) of a demo: ``whole demo``, ``generation`` and every step key summed
    over the runs it ran in."""
    totals = {"whole demo": report.total_seconds, "generation": report.generation_seconds}
    for r in report.runs:
        for key, sec in r.steps.items():
            totals[key] = totals.get(key, 0.0) + sec
    episodes = sum(r.assets.get("raw_recordings", {}).get("episodes", 0) for r in report.runs)
    return totals, int(episodes)


def fastest_by_stage(runs: list[tuple[dict[str, float], int]]) -> tuple[dict[str, float], int]:
    """Each stage's fewest seconds over repeated demos of one profile, and their episode count (which must agree:
    a profile's generation is seeded). A stage missing from some run takes the fastest run that has it."""
    if not runs:
        raise ValueError("no demo runs to combine")
    counts = {n for _, n in runs}
    if len(counts) != 1:
        raise ValueError(f"repeated demos of one profile recorded different episode counts {sorted(counts)}")
    fastest: dict[str, float] = {}
    for totals, _ in runs:
        for stage, sec in totals.items():
            fastest[stage] = min(sec, fastest.get(stage, sec))
    return fastest, counts.pop()


def per_episode_ratios(
    a: dict[str, float], n_a: int, b: dict[str, float], n_b: int, min_seconds: float = 5.0
) -> list[dict]:
    """Per stage: seconds of each, their per-episode ratio (b / n_b) / (a / n_a), whether it is judged (at
    least ``min_seconds`` in either) and whether it meets the goal. Stages of one demo only get no ratio."""
    if n_a <= 0 or n_b <= 0:
        raise ValueError(f"both demos need recorded episodes to compare per episode (got {n_a} and {n_b})")
    rows = []
    for stage in sorted(set(a) | set(b), key=lambda k: (k != "whole demo", -max(a.get(k, 0.0), b.get(k, 0.0)))):
        sa, sb = a.get(stage), b.get(stage)
        ratio = (sb / n_b) / (sa / n_a) if sa and sb else None
        judged = ratio is not None and max(sa, sb) >= min_seconds
        goal = LINEAR_GOAL["whole demo" if stage == "whole demo" else "stage"]
        rows.append({"stage": stage, "a_s": sa, "b_s": sb, "ratio": ratio, "judged": judged,
                     "ok": (ratio <= goal) if judged else None, "goal": goal})  # fmt: skip
    return rows


def compare(profiles: list[str], min_seconds: float, json_out: str | None, repeat: int = 1) -> int:
    if repeat < 1:
        raise SystemExit(f"--repeat must be at least 1, got {repeat}")
    setup_env()
    load_before = os.getloadavg()
    results: dict[str, list[tuple[dict[str, float], int]]] = {p: [] for p in profiles}
    for i in range(repeat):
        for prof in profiles:
            tmp = Path(tempfile.mkdtemp(prefix=f"xembody_demo_bench_{prof}_"))
            report = execute_demo(profile=prof, data_dir=str(tmp / "data"))
            shutil.rmtree(tmp, ignore_errors=True)
            if not report.ok:
                print(f"the {prof} demo failed: nothing to compare")
                return 1
            results[prof].append(stage_totals(report))
            totals, episodes = results[prof][-1]
            line = {"profile": prof, "repeat": i, "episodes": episodes, "seconds": totals, "load": os.getloadavg()}
            print(json.dumps(line), flush=True)  # kept if a later one dies
    (ta, na), (tb, nb) = (fastest_by_stage(results[p]) for p in profiles)
    rows = per_episode_ratios(ta, na, tb, nb, min_seconds)
    a, b = profiles
    if repeat > 1:
        print(f"\neach stage's fastest of {repeat} runs per profile")
    print(f"\nper-episode ratio = ({b} s / {nb} episodes) / ({a} s / {na} episodes); 1.0 = linear")
    print(f"{'stage':<56} {a + ' s':>10} {b + ' s':>10} {'ratio':>7}  verdict")
    for r in rows:
        cell = lambda v: f"{v:10.1f}" if v is not None else f"{'-':>10}"  # noqa: E731
        ratio = f"{r['ratio']:7.2f}" if r["ratio"] is not None else f"{'-':>7}"
        verdict = "" if not r["judged"] else ("ok" if r["ok"] else f"OVER {r['goal']}")
        print(f"{r['stage']:<56} {cell(r['a_s'])} {cell(r['b_s'])} {ratio}  {verdict}")
    bad = [r["stage"] for r in rows if r["judged"] and not r["ok"]]
    print(f"load average before {load_before[0]:.2f}, after {os.getloadavg()[0]:.2f}")
    print("every judged stage within its goal" if not bad else f"over the goal: {', '.join(bad)}")
    doc = {"profiles": profiles, "episodes": [na, nb], "repeat": repeat, "rows": rows, "load_avg_before": load_before,
           "runs": {p: [t for t, _ in results[p]] for p in profiles}}  # fmt: skip
    if json_out:
        Path(json_out).write_text(json.dumps(doc, indent=1) + "\n")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="small", help="dataset profile (default small)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="two profiles: per-episode ratio B / A by stage")
    ap.add_argument("--repeat", type=int, default=1, help="with --compare: run the pair N times, fastest per stage")
    ap.add_argument("--min-seconds", type=float, default=5.0, help="stages shorter in both are not judged")
    ap.add_argument("--keep", action="store_true", help="keep the temporary data folder (its path is printed)")
    ap.add_argument("--json", default=None, help="also write the JSON here")
    args = ap.parse_args()
    if args.compare:
        return compare(list(args.compare), args.min_seconds, args.json, args.repeat)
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
        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
