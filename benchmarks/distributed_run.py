"""Benchmark: the robot partitions of the recordings job (generation + ingestion) on a dask cluster vs one process.

Run: ``uv run python benchmarks/distributed_run.py [--profile small] [--workers 2]``

Three ways to materialize every robot partition of ``xembody_recordings`` (``raw_recordings`` then
``source_episodes``), each on its own fresh data folder, all in this one command:

* ``one process``: the partitions one after the other, each run in this process (``materialize``), the
  baseline of the ratios;
* ``2 local runs``: the strongest one-machine alternative, ``dagster job execute`` per partition, two at a time,
  in-process executor (what a run queue with ``max_concurrent_runs: 2`` does);
* ``dask``: every partition's run launched at once, each step a task on a real ``dask.distributed`` cluster
  (``dask scheduler`` and ``--workers`` worker processes on 127.0.0.1, ``XEMBODY_EXECUTOR=dask``).

It prints the wall time of each and the ratios one-process / method (> 1: faster), checks that every partition's
ingest fingerprint and kept episodes equal the one-process run's, and prints the load average before and after
(2 cores: another job's load halves every figure).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

from dagster import DagsterInstance, materialize

from pipelines.app.cli import setup_env
from pipelines.app.distributed import dask_cluster, launch_runs
from pipelines.definitions import RECORDINGS_JOB, resources_for
from pipelines.defs.ingest import raw_recordings, source_conservation, source_episodes


def run_config(data: Path, profile: str) -> dict:
    return {
        "resources": {
            "storage": {"config": {"root": str(data)}},
            "dataset": {"config": {"profile": profile}},
            "mlflow": {"config": {"root": str(data / "mlflow")}},
        }
    }


def outcome(data: Path, profile: str, robots: list[str]) -> dict:
    """Per robot: the ingest fingerprint and the kept episodes (what must not depend on where it ran)."""
    out = {}
    for r in robots:
        rep = json.loads((data / "prepared" / profile / "synced/parts" / r / "ingest_report.json").read_text())
        out[r] = (rep["fingerprint"], [k["episode"] for k in rep["kept"]], len(rep["quarantined"]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="small")
    ap.add_argument("--workers", type=int, default=2, help="dask worker processes (default 2)")
    args = ap.parse_args()
    setup_env()
    from assets.generator.profiles import get_profile

    robots = list(get_profile(args.profile).robots)
    tmp = Path(tempfile.mkdtemp(prefix="xembody_dist_bench_"))
    print(f"profile {args.profile}: {len(robots)} robot partitions; {os.cpu_count()} cores, {platform.processor()}")
    load0 = os.getloadavg()
    times: dict[str, float] = {}

    data = tmp / "one_process"
    t0 = time.perf_counter()
    with DagsterInstance.ephemeral() as instance:
        resources = resources_for(data, args.profile)
        for r in robots:
            part = [raw_recordings, source_episodes, source_conservation]
            assert materialize(part, partition_key=r, resources=resources, instance=instance).success, r
    times["one process"] = time.perf_counter() - t0
    reference = outcome(data, args.profile, robots)
    print(f"  one process     {times['one process']:7.1f} s")

    data = tmp / "local_runs"
    (tmp / "home_local").mkdir()
    env = dict(os.environ, XEMBODY_EXECUTOR="in_process", HF_HUB_OFFLINE="1")
    t0 = time.perf_counter()
    runs = launch_runs(
        RECORDINGS_JOB, robots, run_config(data, args.profile), tmp / "home_local", env, tmp / "logs_local",
        max_parallel=2,
    )  # fmt: skip
    times["2 local runs"] = time.perf_counter() - t0
    assert all(r.returncode == 0 for r in runs), [str(r.log) for r in runs if r.returncode]
    assert outcome(data, args.profile, robots) == reference
    print(f"  2 local runs    {times['2 local runs']:7.1f} s")

    data = tmp / "dask"
    (tmp / "home_dask").mkdir()
    t0 = time.perf_counter()
    with dask_cluster(workers=args.workers, log_dir=tmp) as cluster:
        t_up = time.perf_counter() - t0
        runs = launch_runs(
            RECORDINGS_JOB, robots, run_config(data, args.profile), tmp / "home_dask", cluster.env, tmp / "logs_dask"
        )
    times["dask"] = time.perf_counter() - t0
    assert all(r.returncode == 0 for r in runs), [str(r.log) for r in runs if r.returncode]
    assert outcome(data, args.profile, robots) == reference
    print(f"  dask ({args.workers} workers) {times['dask']:7.1f} s (cluster up in {t_up:.1f} s)")

    base = times["one process"]
    print("\nspeed-up against one process (> 1: faster); every partition's fingerprint and kept episodes equal:")
    for name, t in times.items():
        print(f"  {name:<16} {t:7.1f} s   x{base / t:.2f}")
    print(f"load average before {load0[0]:.2f}, after {os.getloadavg()[0]:.2f}")
    print(json.dumps({"profile": args.profile, "workers": args.workers, "seconds": times}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
