"""`xembody demo`: the whole graph on the built-in dataset, on a persistent Dagster instance.

What a person sees: one progress bar per stage (the generator, then each Dagster run with a
bar over its steps) and a short summary per run. Dagster keeps the full logs of every run in
the instance (``dagster dev`` shows them); ``--verbose`` prints them too.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from dagster import DagsterInstance, logger
from tqdm import tqdm

from assets.generator.profiles import get_profile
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
    return data.parent / ".xembody" / "dagster"


# The demo's training budget: every method and 5 seeds, but 3 epochs each, and the frames of every 8th
# tick encoded (every window starts there: training, memory bank and evaluation), so the
# whole graph stays within 10 minutes on 2 cores. benchmarks/policy_experiment.py runs the full budget.
DEMO_POLICIES = {
    "epochs": 3,
    "fine_tune_epochs": 2,
    "gate_label_pairs": 60,
    "rcs_windows_per_robot": 3,
    "decoded_per_robot": 4,
}
# The demo evaluates the judge at one frame count (both layouts) against the random baselines; the
# sweep n = 2..10 with the embedding top-k baseline is the asset's default (docs/curation.md).
DEMO_EVALUATION = {"frames": [6], "layouts": ["tile", "stream"], "baselines": False}
DEMO_INPUTS = {"feature_stride": 8, "train_stride": 8, "memory_stride": 8, "eval_stride": 8}


def resource_config(data: Path, profile: str) -> dict:
    """Run config pointing every resource at this demo's stores (no environment variables involved)."""
    return {
        "storage": {"config": {"root": str(data)}},
        "dataset": {"config": {"profile": profile}},
        "mlflow": {"config": {"root": str(data / "mlflow")}},
        "inputs": {"config": DEMO_INPUTS},
    }


def _generate(prof, data: Path, keys: Sequence[str]) -> None:
    from assets.generator.build import generate_profile

    workers = min(2, os.cpu_count() or 1)
    t0 = time.perf_counter()
    with tqdm(total=len(keys), desc="generate recordings", unit="robot", disable=None) as bar:

        def done(result) -> None:
            bar.set_postfix_str(result.robot, refresh=False)
            bar.update(1)

        gen = generate_profile(prof, data / "recordings", keys, workers=workers, on_robot=done)
    print(
        f"  {sum(r.episodes for r in gen)} episodes, {sum(r.frames for r in gen)} frames "
        f"in {time.perf_counter() - t0:.1f}s ({workers} worker processes)"
    )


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


def run_demo(
    profile: str = "small",
    data_dir: str | None = None,
    robots: list[str] | None = None,
    dagster_home: str | None = None,
    verbose: bool = False,
) -> int:
    global CURRENT
    prof = get_profile(profile)  # fail early with a clear message
    data = Path(data_dir or "data").resolve()
    home = Path(dagster_home).resolve() if dagster_home else default_dagster_home(data)
    home.mkdir(parents=True, exist_ok=True)
    from pipelines.definitions import MAIN_JOB, RECORDINGS_JOB, defs, robot_partitions

    keys = robots or [k for k in robot_partitions.get_partition_keys() if k in prof.robots]
    for k in keys:
        get_spec(k)
    print(f"xembody demo: profile '{profile}', data in {data}, Dagster instance in {home}")
    t0 = time.perf_counter()
    # The robot partitions are independent: generate them on every core first (the same library call
    # the asset makes); the Dagster runs below then find them up to date, verify and record them.
    _generate(prof, data, keys)
    loggers = {"console": {"config": {"log_level": "INFO"}}} if verbose else {"progress": {}}
    run_config = {"resources": resource_config(data, profile), "loggers": loggers}
    main_config = {
        **run_config,
        "ops": {"policies": {"config": DEMO_POLICIES}, "curation_evaluation": {"config": DEMO_EVALUATION}},
    }
    failed = []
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
            if not _summarize(result, time.perf_counter() - t, label):
                failed.append(label)
    print(f"xembody demo: {len(runs) - len(failed)}/{len(runs)} runs ok in {time.perf_counter() - t0:.1f}s.")
    print(
        f"  Browse the runs:  DAGSTER_HOME={home} XEMBODY_DATA={data} XEMBODY_PROFILE={profile} "
        "uv run dagster dev -h 127.0.0.1"
    )
    print(
        f"  Compare in MLflow: uv run mlflow ui --backend-store-uri sqlite:///{data / 'mlflow' / 'mlflow.db'} "
        f"-h 127.0.0.1   or   uv run xembody compare --tracking {data / 'mlflow'}"
    )
    return 1 if failed else 0
