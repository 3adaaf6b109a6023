"""Mutation testing of the decision modules with mutmut, and the kill rate per module.

    uv run python benchmarks/mutation.py                 # run (incremental), then report
    uv run python benchmarks/mutation.py --report-only   # report the last run
    uv run python benchmarks/mutation.py "models.experiment.reports*" --max-children 1

The modules and the tests each mutant runs are configured in setup.cfg ([mutmut]); mutmut keeps
its working copy and results in mutants/ (git-ignored) and re-tests only mutants whose function
or tests changed. Kill rate = killed / (killed + survived), where timeouts count as killed and
mutants that no selected test reaches ("no tests") count as survived. Not run in CI.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUTANTS = ROOT / "mutants"
LOG = MUTANTS / "mutation-run.log"

# mutmut's exit codes (mutmut/stats.py): what each result means here.
KILLED = {1: "killed", 3: "killed", 36: "timeout", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout"}
SURVIVED = {0: "survived", 33: "no tests", 5: "no tests"}


def run_mutmut(patterns: list[str], max_children: int) -> int:
    """``mutmut run`` with its progress spinner sent to mutants/mutation-run.log."""
    MUTANTS.mkdir(exist_ok=True)
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(max_children), *patterns]
    print("running:", " ".join(cmd[1:]), f"(log: {LOG.relative_to(ROOT)})", flush=True)
    with LOG.open("w") as log:
        return subprocess.call(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def module_results() -> dict[str, Counter]:
    """Per mutated file: counts of killed, timeout, survived, no tests and anything else."""
    out: dict[str, Counter] = {}
    for meta in sorted(MUTANTS.rglob("*.py.meta")):
        module = meta.relative_to(MUTANTS).as_posix().removesuffix(".meta")
        try:
            codes = json.loads(meta.read_text())["exit_code_by_key"]
        except (json.JSONDecodeError, KeyError) as exc:  # e.g. a run killed while writing it
            print(f"{meta.relative_to(ROOT)}: unreadable mutmut results ({exc}); delete it to re-test", file=sys.stderr)
            continue
        c: Counter = Counter()
        for code in codes.values():
            c[KILLED.get(code) or SURVIVED.get(code) or ("not checked" if code is None else f"other ({code})")] += 1
        out[module] = c
    return out


def kill_rate(c: Counter) -> float:
    killed = c["killed"] + c["timeout"]
    tested = killed + c["survived"] + c["no tests"]
    return killed / tested if tested else float("nan")


def report(results: dict[str, Counter]) -> str:
    cols = ("killed", "timeout", "survived", "no tests")
    lines = [f"{'module':32s} " + " ".join(f"{k:>9s}" for k in cols) + "  kill rate  other"]
    total: Counter = Counter()
    for module, c in results.items():
        total.update(c)
        other = ", ".join(f"{k}={v}" for k, v in c.items() if k not in cols)
        lines.append(f"{module:32s} " + " ".join(f"{c[k]:9d}" for k in cols) + f"  {kill_rate(c):8.1%}  {other}")
    other = ", ".join(f"{k}={v}" for k, v in total.items() if k not in cols)
    lines.append(f"{'overall':32s} " + " ".join(f"{total[k]:9d}" for k in cols) + f"  {kill_rate(total):8.1%}  {other}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("patterns", nargs="*", help="mutant name globs, e.g. 'assets.windows.stats*' (default: all)")
    p.add_argument("--max-children", type=int, default=2, help="parallel mutant workers (default 2)")
    p.add_argument("--report-only", action="store_true", help="do not run mutmut, report mutants/ as it is")
    args = p.parse_args(argv)
    if not args.report_only:
        rc = run_mutmut(args.patterns, args.max_children)
        if rc != 0:
            print(f"mutmut exited with {rc}; see {LOG.relative_to(ROOT)}", file=sys.stderr)
    results = module_results()
    if not results:
        print("no mutmut results in mutants/: run without --report-only first", file=sys.stderr)
        return 1
    print(report(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
