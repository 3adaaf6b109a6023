"""`xembody demo`: run the main job for every robot partition on a persistent Dagster instance."""

from __future__ import annotations

import os
import time
from pathlib import Path

from dagster import DagsterInstance

from assets.generator.profiles import get_profile
from sim_eval.robots.registry import get_spec


def dagster_home(data_dir: Path) -> Path:
    home = Path(os.environ.get("DAGSTER_HOME") or (data_dir.parent / ".xembody" / "dagster"))
    home.mkdir(parents=True, exist_ok=True)
    os.environ["DAGSTER_HOME"] = str(home)
    return home


def run_demo(profile: str = "small", data_dir: str | None = None, robots: list[str] | None = None) -> int:
    prof = get_profile(profile)  # fail early with a clear message
    data = Path(data_dir or os.environ.get("XEMBODY_DATA") or Path.cwd() / "data").resolve()
    os.environ["XEMBODY_DATA"] = str(data)
    os.environ["XEMBODY_PROFILE"] = profile
    home = dagster_home(data)
    from pipelines.definitions import MAIN_JOB, RECORDINGS_JOB, defs, robot_partitions

    rec_job = defs.resolve_job_def(RECORDINGS_JOB)
    main_job = defs.resolve_job_def(MAIN_JOB)
    keys = robots or [k for k in robot_partitions.get_partition_keys() if k in prof.robots]
    for k in keys:
        get_spec(k)
    print(f"xembody demo: profile '{profile}', data in {data}, Dagster instance in {home}")
    t0 = time.perf_counter()
    # The robot partitions are independent: generate them on every core first (the same library call
    # the asset makes); the Dagster runs below then find them up to date, verify and record them.
    from assets.generator.build import generate_profile
    from pipelines.resources import StorageResource

    workers = min(2, os.cpu_count() or 1)
    print(f"  generating {prof.n_episodes} episodes with {workers} worker processes ...")
    gen = generate_profile(prof, StorageResource().path("recordings"), keys, workers=workers,
                           progress=lambda m: print(f"    {m}"))
    print(f"  generated in {time.perf_counter() - t0:.1f}s ({sum(r.frames for r in gen)} frames)")
    failed = []
    log_cfg = {"loggers": {"console": {"config": {"log_level": "INFO"}}}}
    with DagsterInstance.get() as instance:
        runs = [(f"recordings[{key}]", rec_job, key) for key in keys] + [("main", main_job, None)]
        for label, job, key in runs:
            t = time.perf_counter()
            result = job.execute_in_process(partition_key=key, instance=instance, raise_on_error=False,
                                            run_config=log_cfg)
            mats = [e for e in result.all_events if e.event_type_value == "ASSET_MATERIALIZATION"]
            checks = [e for e in result.all_events if e.event_type_value == "ASSET_CHECK_EVALUATION"]
            passed = all(e.event_specific_data.passed for e in checks)
            print(f"  [{label}] run {result.run_id[:8]}: {'ok' if result.success else 'FAILED'}, "
                  f"{len(mats)} asset(s) materialized, {len(checks)} check(s) {'passed' if passed else 'FAILED'}"
                  f" ({time.perf_counter() - t:.1f}s)")
            for m in mats:
                md = m.event_specific_data.materialization.metadata
                shown = {k: v.value for k, v in md.items() if k in SHOWN}
                print(f"      {m.asset_key.to_user_string()}: {shown}")
            for c in checks:
                d = c.event_specific_data
                if "decision" in d.metadata:
                    print(f"      check {d.check_name}: {'passed' if d.passed else 'FAILED'}; champion: "
                          f"{d.metadata['decision'].value}")
            if not (result.success and passed):
                failed.append(label)
    print(f"xembody demo: {len(runs) - len(failed)}/{len(runs)} runs ok in {time.perf_counter() - t0:.1f}s. "
          "Browse them with: uv run dagster dev -h 127.0.0.1 (DAGSTER_HOME as above)")
    return 1 if failed else 0


SHOWN = ("episodes", "frames", "by_defect", "inputs", "kept", "quarantined", "quarantine_reasons", "counts",
         "groups", "windows", "by_split", "executable_rate", "per_robot", "runs", "target_ape", "files")
