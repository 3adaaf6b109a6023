"""`xembody demo`: the whole graph on the built-in dataset, on a persistent Dagster instance.

What a person sees: one progress bar per stage (the generator, then each Dagster run with a
bar over its steps), a short summary per run, and a closing summary read in ten seconds (counts
per stage, the semantic filter's F1, Table 1, the Drake executable rates, wall time per stage and
step, the commands that open both UIs). Dagster keeps the full logs of every run in the instance
(``xembody ui`` shows them); ``--verbose`` prints them too. What the demo used (data folder,
profile, Dagster home, MLflow store) is recorded in ``.xembody/last_demo.json`` beside the data
folder, which ``xembody ui`` reads.
"""

from __future__ import annotations

import logging
import math
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dagster import DagsterInstance, logger
from tqdm import tqdm

from assets.core.store import DEFAULT_DATA_ROOT
from assets.curation.engine import EngineConfig
from assets.curation.sampling import LAYOUTS
from assets.generator.profiles import DEFAULT_PROFILE, get_profile
from models.experiment.tracking import PROPOSED
from sim_eval.robots.registry import get_spec

# Materialization metadata shown in the per-run summary, in this order.
SHOWN = (
    "episodes",
    "frames",
    "inputs",
    "kept",
    "quarantined",
    "quarantine_reasons",
    "counts",
    "windows",
    "by_split",
    "executable_rate",
    "runs",
    "target_ape",
)


@dataclass
class StepBar:
    """A tqdm bar over a Dagster run's steps, fed by the run's log records."""

    bar: tqdm | None = None
    warnings: list[str] = field(default_factory=list)

    def handle(self, record: logging.LogRecord) -> None:
        meta = getattr(record, "dagster_meta", None) or {}
        event = meta.get("dagster_event")
        if event is not None and self.bar is not None:
            kind = event.event_type_value
            if kind == "STEP_START":
                self.bar.set_postfix_str(event.step_key or "", refresh=True)
            elif kind in ("STEP_SUCCESS", "STEP_FAILURE", "STEP_SKIPPED"):
                self.bar.update(1)
        if record.levelno >= logging.WARNING and event is None:
            self.warnings.append(meta.get("orig_message") or record.getMessage())


CURRENT = StepBar()


class _ToStepBar(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        CURRENT.handle(record)


@logger(description="Feeds xembody demo's progress bar; keeps the console quiet.")
def progress_logger(_init_context) -> logging.Logger:
    log = logging.getLogger("xembody.demo.progress")
    log.setLevel(logging.DEBUG)
    log.propagate = False
    if not any(isinstance(h, _ToStepBar) for h in log.handlers):
        log.addHandler(_ToStepBar())
    return log


def default_dagster_home(data: Path) -> Path:
    """``.xembody/dagster`` beside the data folder (the demo's record, ``last_demo.json``, sits next to it)."""
    from pipelines.app.ui import state_dir

    return state_dir(data) / "dagster"


# The demo's training budget is the `demo` preset (models/experiment/presets.py): every method and 5
# seeds, 3 epochs each, every 8th tick's frames encoded, so the whole graph stays within 10 minutes on
# 2 cores. Materializing from the UI uses the same preset by default; `full` is the papers' budget.
DEMO_PRESET = "demo"
# The demo evaluates the judge at one frame count (both layouts) against the random baselines; the
# sweep n = 2..10 with the embedding top-k baseline is the asset's default (docs/curation.md).
DEMO_EVALUATION = {"frames": [EngineConfig.frames], "layouts": list(LAYOUTS), "baselines": False}
# tiny's labelled share (2 episodes) holds one class only, too few to train the judge's success head: the tiny
# demo curates by the deterministic calibration verdict (as tests/pipelines/test_definitions.py does).
PROFILE_OPS = {"tiny": {"semantic_scores": {"config": {"query": "calibration_correct"}}}}


def resource_config(data: Path, profile: str) -> dict:
    """Run config pointing every resource at this demo's stores (no environment variables involved)."""
    return {
        "storage": {"config": {"root": str(data)}},
        "dataset": {"config": {"profile": profile}},
        "mlflow": {"config": {"root": str(data / "mlflow")}},
        "training": {"config": {"preset": DEMO_PRESET}},
    }


def generate_recordings(prof, data: Path, keys: Sequence[str]) -> float:
    """Generate the robots' recordings on up to 2 processes; returns the wall time in seconds."""
    from assets.generator.build import generate_profile

    workers = min(2, os.cpu_count() or 1)
    t0 = time.perf_counter()
    with tqdm(total=len(keys), desc="generate recordings", unit="robot", disable=None) as bar:

        def done(result) -> None:
            bar.set_postfix_str(result.robot, refresh=False)
            bar.update(1)

        gen = generate_profile(prof, data / "recordings", keys, workers=workers, on_robot=done)
    seconds = time.perf_counter() - t0
    print(
        f"  {sum(r.episodes for r in gen)} episodes, {sum(r.frames for r in gen)} frames "
        f"in {seconds:.1f}s ({workers} worker processes)"
    )
    return seconds


def _summarize(result, seconds: float, label: str) -> bool:
    mats = [e for e in result.all_events if e.event_type_value == "ASSET_MATERIALIZATION"]
    checks = [e for e in result.all_events if e.event_type_value == "ASSET_CHECK_EVALUATION"]
    passed = all(e.event_specific_data.passed for e in checks)
    print(
        f"  [{label}] run {result.run_id[:8]}: {'ok' if result.success else 'FAILED'}, {len(mats)} asset(s), "
        f"{len(checks)} check(s) {'passed' if passed else 'FAILED'}, {seconds:.1f}s"
    )
    for e in result.all_events:
        if e.event_type_value == "STEP_FAILURE":
            err = e.event_specific_data.error
            print(f"      step {e.step_key} failed: {err.cls_name}: {err.message.strip()[:2000]}")
    for m in mats:
        md = m.event_specific_data.materialization.metadata
        shown = ", ".join(f"{k}={_short(md[k].value)}" for k in SHOWN if k in md)
        if shown:
            print(f"      {m.asset_key.to_user_string()}: {shown}")
    for c in checks:
        d = c.event_specific_data
        if not d.passed or "decision" in d.metadata:
            extra = f"; champion: {d.metadata['decision'].value}" if "decision" in d.metadata else ""
            print(f"      check {d.check_name}: {'passed' if d.passed else 'FAILED'}{extra}")
    return bool(result.success and passed)


def _short(v) -> str:
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_short(x)}" for k, x in v.items()) + "}"
    return str(v)


# --- the closing summary ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunFacts:
    """What the closing summary reads from one Dagster run, as plain values (no Dagster types)."""

    label: str
    run_id: str
    success: bool
    seconds: float  # wall time of the whole run (executor and resource set-up included)
    assets: dict[str, dict[str, Any]]  # asset key -> metadata of its (last) materialization in the run
    checks: dict[str, dict[str, Any]]  # check name -> {"passed": bool, **its metadata}
    steps: dict[str, float]  # step key -> seconds, for the steps that succeeded (STEP_SUCCESS duration)
    failed_steps: tuple[str, ...] = ()


def _plain(v: Any) -> Any:
    return getattr(v, "value", v)  # MetadataValue -> its value; json -> dict/list, md/path -> str


def run_facts(result, seconds: float, label: str) -> RunFacts:
    """The facts of a run from its events (an ``ExecuteInProcessResult`` or anything with ``all_events``)."""
    assets: dict[str, dict[str, Any]] = {}
    checks: dict[str, dict[str, Any]] = {}
    steps: dict[str, float] = {}
    failed: list[str] = []
    for e in result.all_events:
        kind = e.event_type_value
        if kind == "ASSET_MATERIALIZATION":
            mat = e.event_specific_data.materialization
            assets[mat.asset_key.to_user_string()] = {k: _plain(v) for k, v in mat.metadata.items()}
        elif kind == "ASSET_CHECK_EVALUATION":
            d = e.event_specific_data
            checks[d.check_name] = {"passed": bool(d.passed), **{k: _plain(v) for k, v in d.metadata.items()}}
        elif kind == "STEP_SUCCESS":
            steps[e.step_key] = e.event_specific_data.duration_ms / 1000.0
        elif kind == "STEP_FAILURE":
            failed.append(e.step_key)
    return RunFacts(label, result.run_id, bool(result.success), seconds, assets, checks, steps, tuple(failed))


@dataclass
class DemoReport:
    """One demo: where it wrote, how long each stage took, and the facts of every run."""

    profile: str
    data: Path
    dagster_home: Path
    mlflow: Path
    generation_seconds: float = 0.0
    total_seconds: float = 0.0
    runs: list[RunFacts] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.runs) and all(r.success and all(c["passed"] for c in r.checks.values()) for r in self.runs)

    def stage_times(self) -> list[dict[str, Any]]:
        """Wall time by stage: generation, each run, and each step of each run (slowest first)."""
        rows = [{"stage": "generate recordings", "kind": "generation", "seconds": self.generation_seconds}]
        for r in self.runs:
            rows.append({"stage": r.label, "kind": "run", "seconds": r.seconds})
            for key, sec in sorted(r.steps.items(), key=lambda kv: -kv[1]):
                rows.append({"stage": f"{r.label} / {key}", "kind": "step", "seconds": sec})
        return rows


def _find(report: DemoReport, asset: str) -> dict[str, Any] | None:
    """The metadata of ``asset``'s last materialization in the demo."""
    found = [r.assets[asset] for r in report.runs if asset in r.assets]
    return found[-1] if found else None


def _check(report: DemoReport, name: str) -> dict[str, Any] | None:
    found = [r.checks[name] for r in report.runs if name in r.checks]
    return found[-1] if found else None


def _counts(d: dict | None) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted((d or {}).items(), key=lambda kv: (-kv[1], kv[0])))


def _rate(v: Any) -> str:
    return "n/a" if not isinstance(v, int | float) or math.isnan(v) else f"{v:.3f}"


def _secs(v: float) -> str:
    return f"{v:.1f}s" if v < 600 else f"{v / 60:.1f} min"


def table_1_cells(text: str) -> tuple[str | None, dict[str, list[str]]]:
    """(reference method of the t-tests, {method: [APE cell, ...]}) from Table 1 as the report writes it."""
    ref, rows, header = None, {}, None
    for line in text.strip().strip("`").splitlines():
        if m := re.search(r"against '([^']+)'", line):
            ref = m.group(1)
        cells = re.split(r"\s{2,}", line.strip())
        if header is None and cells and cells[0] == "Method":
            header = cells
        elif header is not None and len(cells) >= 2 and not set(cells[0]) <= {"-"}:
            rows[cells[0]] = cells[1:]
    return ref, rows


def _table_1_line(report: DemoReport, here: Path) -> str:
    md = _find(report, "experiment_report")
    if md is None:
        return "not produced (experiment_report did not run)"
    ref, rows = table_1_cells(str(md.get("table_1", "")))
    if not rows:
        return "empty (no policy run to compare)"

    def ape(method: str) -> float:
        m = re.match(r"\s*([-\d.]+)", rows[method][0])
        return float(m.group(1)) if m else math.inf

    from models.baselines.references import REFERENCES

    refs = set(REFERENCES.values())
    ranked = sorted((m for m in rows if m not in refs), key=ape)  # references and bounds are not ranked
    path = report.data / "reports" / report.profile / "baselines.txt"
    path = path.relative_to(here) if path.is_relative_to(here) else path
    if PROPOSED in rows:
        line = f"{PROPOSED} APE {rows[PROPOSED][0]}, {ranked.index(PROPOSED) + 1} of {len(ranked)} by APE"
        if ref and ref in rows and ref != PROPOSED:
            line += f"; strongest baseline {ref} {rows[ref][0]}"
    elif ranked:
        line = f"best APE {ranked[0]} {rows[ranked[0]][0]} ({len(ranked)} methods)"
    else:
        line = "no learned or baseline method"
    hold = REFERENCES["hold"]
    if hold in rows:
        line += f"; {hold} {rows[hold][0].split(' (')[0]}"
    return f"{line}  [{path}]"


def _closed_loop_lines(md: dict[str, Any] | None) -> list[str]:
    """Closed-loop success per method and target robot on the unseen scenes, a line per method."""
    if md is None:
        return ["  closed loop not run (closed_loop_eval did not run)"]
    out = [f"  closed loop success on {md.get('scenes_per_robot', '?')} unseen scenes per target robot (95 % CI):"]
    for method, by_robot in (md.get("rates") or {}).items():
        cells = ", ".join(f"{r} {v[0]:.2f} [{v[1]:.2f}, {v[2]:.2f}]" for r, v in by_robot.items())
        out.append(f"              {method}: {cells}")
    return out


def summary_lines(report: DemoReport, cwd: Path | None = None) -> list[str]:
    """What ``xembody demo`` prints last: the counts per stage, the filter's F1, Table 1, Drake, wall times, UIs."""
    from pipelines.app.ui import UiSettings, shell_commands

    runs_ok = sum(r.success for r in report.runs)
    out = [
        f"xembody demo: {runs_ok}/{len(report.runs)} runs ok in {_secs(report.total_seconds)} "
        f"(profile '{report.profile}', data in {report.data})"
    ]
    # Counts per stage.
    recorded = sum(r.assets["raw_recordings"].get("episodes", 0) for r in report.runs if "raw_recordings" in r.assets)
    parts = [f"{recorded} recorded"]
    if (sy := _find(report, "synced_episodes")) is not None:
        reasons = _counts(sy.get("quarantine_reasons"))
        parts.append(
            f"ingestion kept {sy['kept']}, quarantined {sy['quarantined']}" + (f" ({reasons})" if reasons else "")
        )
    if (cu := _find(report, "curated_episodes")) is not None:
        reasons = _counts(cu.get("reasons"))
        parts.append(f"curation kept {cu['kept']}, filtered {cu['filtered']}" + (f" ({reasons})" if reasons else ""))
    if (w := _find(report, "episode_windows")) is not None:
        parts.append(f"{w['windows']} windows ({_counts(w.get('by_split'))})")
    if (po := _find(report, "policies")) is not None:
        parts.append(f"{po['runs']} policy runs")
    out.append("  episodes    " + " -> ".join(parts[:3]))
    if parts[3:]:
        out.append("              -> " + " -> ".join(parts[3:]))
    # The semantic filter against the labels it never saw.
    if (ev := _find(report, "curation_evaluation")) is not None:
        out.append(
            f"  filter F1   failure {_rate(ev.get('failure_f1'))}, calibration error {_rate(ev.get('calibration_f1'))} "
            f"({ev.get('episodes', '?')} held-out episodes)"
        )
    else:
        out.append("  filter F1   not measured (curation_evaluation did not run)")
    # Drake: recorded actions, then the champion candidate's decoded actions.
    drake = []
    if (rv := _find(report, "recorded_validation")) is not None:
        drake.append(f"recorded actions {_rate(rv.get('executable_rate'))} of {rv.get('chunks', '?')} chunks")
    if (kv := _check(report, "kinematic_validation")) is not None:
        moved = "moved to it" if kv.get("champion_moved") else "not moved"
        drake.append(
            f"{kv.get('candidate_method', '?')} {_rate(kv.get('raw_executable_rate'))} as decoded, "
            f"{_rate(kv.get('repaired_executable_rate'))} repaired (gate {kv.get('threshold', '?')}; champion {moved})"
        )
    out.append("  Drake exec  " + ("; ".join(drake) if drake else "not validated (no Drake stage ran)"))
    here = (cwd or Path.cwd()).resolve()
    out.append("  Table 1     " + _table_1_line(report, here))
    out += _closed_loop_lines(_find(report, "closed_loop_eval"))
    # Wall time: generation, each run, then the slowest steps.
    rec = [r for r in report.runs if r.label.startswith("recordings")]
    times = [f"generate {_secs(report.generation_seconds)}"]
    if rec:
        times.append(f"recordings {_secs(sum(r.seconds for r in rec))} ({len(rec)} run{'s' * (len(rec) != 1)})")
    times += [f"{r.label} {_secs(r.seconds)}" for r in report.runs if r not in rec]
    out.append("  wall time   " + ", ".join(times))
    for r in report.runs:
        if r in rec or not r.steps:
            continue
        ranked = sorted(r.steps.items(), key=lambda kv: -kv[1])
        shown = [(k, v) for k, v in ranked if v >= 1.0][:8]
        rest = len(ranked) - len(shown)
        tail = f" (+{rest} steps, {_secs(sum(v for _, v in ranked[len(shown) :]))})" if rest else ""
        out.append(f"  {r.label} steps  " + ", ".join(f"{k} {_secs(v)}" for k, v in shown) + tail)
    # The UIs on these stores.
    ui = "uv run xembody ui" + ("" if report.data == here / "data" else f" --data {report.data}")
    settings = UiSettings(report.data, report.profile, report.dagster_home, report.mlflow, (), None, {})
    dagster_cmd, mlflow_cmd = shell_commands(settings)
    out += [
        f"  Open both UIs:  {ui}",
        f"    or by hand:   {dagster_cmd}",
        f"                  {mlflow_cmd}",
    ]
    return out


def run_demo(
    profile: str | None = None,
    data_dir: str | None = None,
    robots: list[str] | None = None,
    dagster_home: str | None = None,
    verbose: bool = False,
) -> int:
    """``xembody demo``: 0 when every run and check passed, 1 otherwise."""
    return 0 if execute_demo(profile, data_dir, robots, dagster_home, verbose).ok else 1


def execute_demo(
    profile: str | None = None,
    data_dir: str | None = None,
    robots: list[str] | None = None,
    dagster_home: str | None = None,
    verbose: bool = False,
) -> DemoReport:
    """Generate, run every job, record what was used (``.xembody/last_demo.json``) and print the summary.

    Args:
        profile: dataset profile (default ``$XEMBODY_PROFILE``, else ``small``).
        data_dir: data folder (default ``$XEMBODY_DATA``, else ``./data``).
        robots: robot partitions (default: all of the profile).
        dagster_home: Dagster instance folder (default ``.xembody/dagster`` beside the data).
        verbose: print Dagster's logs instead of progress bars.
    """
    global CURRENT
    from pipelines.app.ui import DemoRecord, write_record
    from sim_eval.robots.registry import ROBOTS_ENV

    profile = profile or os.environ.get("XEMBODY_PROFILE") or DEFAULT_PROFILE
    prof = get_profile(profile)  # fail early with a clear message
    data = Path(data_dir or os.environ.get("XEMBODY_DATA") or DEFAULT_DATA_ROOT).resolve()
    home = Path(dagster_home).resolve() if dagster_home else default_dagster_home(data)
    home.mkdir(parents=True, exist_ok=True)
    from pipelines.definitions import MAIN_JOB, RECORDINGS_JOB, defs, robot_partitions

    keys = robots or [k for k in robot_partitions.get_partition_keys() if k in prof.robots]
    for k in keys:
        get_spec(k)
    report = DemoReport(profile, data, home, data / "mlflow")
    record = DemoRecord(
        data=str(data),
        profile=profile,
        dagster_home=str(home),
        mlflow=str(report.mlflow),
        robots_files=tuple(filter(None, os.environ.get(ROBOTS_ENV, "").split(os.pathsep))),
        started=_now(),
    )
    write_record(record)  # before the runs: an interrupted demo can be browsed too
    print(f"xembody demo: profile '{profile}', data in {data}, Dagster instance in {home}")
    t0 = time.perf_counter()
    # The robot partitions are independent: generate them on every core first (the same library call
    # the asset makes); the Dagster runs below then find them up to date, verify and record them.
    report.generation_seconds = generate_recordings(prof, data, keys)
    loggers = {"console": {"config": {"log_level": "INFO"}}} if verbose else {"progress": {}}
    run_config = {"resources": resource_config(data, profile), "loggers": loggers}
    main_config = {
        **run_config,
        "ops": {
            "curation_evaluation": {"config": DEMO_EVALUATION},
            **PROFILE_OPS.get(profile, {}),
        },
    }
    with DagsterInstance.from_config(str(home)) as instance:
        jobs = {name: defs.resolve_job_def(name) for name in (RECORDINGS_JOB, MAIN_JOB)}
        jobs = {n: j.with_logger_defs({**j.loggers, "progress": progress_logger}) for n, j in jobs.items()}
        runs = [(f"recordings[{key}]", RECORDINGS_JOB, key) for key in keys] + [("main", MAIN_JOB, None)]
        for label, name, key in runs:
            job = jobs[name]
            t = time.perf_counter()
            with tqdm(
                total=len(job.graph.nodes), desc=label, unit="step", leave=False, disable=True if verbose else None
            ) as bar:
                CURRENT = StepBar(bar)
                result = job.execute_in_process(
                    partition_key=key,
                    instance=instance,
                    raise_on_error=False,
                    run_config=main_config if name == MAIN_JOB else run_config,
                )
            for w in CURRENT.warnings[:10]:
                print(f"      warning: {w}")
            seconds = time.perf_counter() - t
            _summarize(result, seconds, label)
            report.runs.append(run_facts(result, seconds, label))
    report.total_seconds = time.perf_counter() - t0
    write_record(
        replace(
            record,
            status="ok" if report.ok else "failed",
            finished=_now(),
            runs={r.label: r.run_id for r in report.runs},
        )
    )
    print()
    for line in summary_lines(report):
        print(line)
    return report


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
