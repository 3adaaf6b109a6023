"""Runs on a ``dask.distributed`` cluster: start one here, and launch partition runs of a job side by side.

``dask_cluster`` starts a real scheduler and worker processes (the ``dask scheduler`` and ``dask worker``
command lines of ``distributed``) on 127.0.0.1 and stops every one of them on exit; in production the
scheduler's address comes from ``XEMBODY_DASK_SCHEDULER`` and the workers run wherever the cluster runs.
``launch_runs`` starts one ``dagster job execute`` process per partition, all at once, as Dagster's run
launcher starts one run worker per run; with ``XEMBODY_EXECUTOR=dask`` each run sends its steps to the
cluster, so the partitions of a job run in parallel on its workers (docs/scale-out.md).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

DEFINITIONS_MODULE = "pipelines.definitions"


class ClusterError(RuntimeError):
    """The cluster did not come up, or a run on it failed to launch."""


def _bin(name: str) -> str:
    """The command-line tool ``name`` of this Python environment."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def dask_env(address: str, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment of a process that runs steps on the cluster at ``address`` (workers and run launchers
    alike: a worker reconstructs the job, so it must see the same executor)."""
    env = dict(os.environ if base is None else base)
    env |= {"XEMBODY_EXECUTOR": "dask", "XEMBODY_DASK_SCHEDULER": address, "HF_HUB_OFFLINE": "1"}
    return env


@dataclass
class Cluster:
    address: str
    processes: list[subprocess.Popen]
    env: dict[str, str]


@contextlib.contextmanager
def dask_cluster(
    workers: int = 2, threads: int = 1, timeout_s: float = 120.0, log_dir: Path | None = None
) -> Iterator[Cluster]:
    """A scheduler and ``workers`` worker processes of ``threads`` threads each on 127.0.0.1 (Dagster steps
    are not thread-safe: keep ``threads`` at 1). Every process it started, the workers' nannies' children
    included, is stopped on exit (a process group each, SIGTERM then SIGKILL).

    Raises:
        ClusterError: the scheduler or the workers were not up within ``timeout_s``.
    """
    from distributed import Client

    folder = Path(tempfile.mkdtemp(prefix="xembody_dask_"))
    logs = log_dir or folder
    sched_file = folder / "scheduler.json"
    procs: list[subprocess.Popen] = []

    def start(args: list[str], log: str, env: dict[str, str]) -> subprocess.Popen:
        out = open(logs / log, "w")
        p = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
        p._xembody_log = out  # type: ignore[attr-defined]
        procs.append(p)
        return p

    try:
        base = dict(os.environ, HF_HUB_OFFLINE="1")
        start(
            [_bin("dask"), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(sched_file)],
            "scheduler.log",
            base,
        )  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while not sched_file.is_file():
            if procs[0].poll() is not None or time.monotonic() > deadline:
                raise ClusterError(f"the dask scheduler did not start (log: {logs / 'scheduler.log'})")
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        env = dask_env(address, base)
        start(
            [_bin("dask"), "worker", address, "--nworkers", str(workers), "--nthreads", str(threads),
             "--no-dashboard", "--memory-limit", "0", "--local-directory", str(folder / "workers")],
            "workers.log",
            env,
        )  # fmt: skip
        with Client(address, timeout=timeout_s) as client:
            try:
                client.wait_for_workers(workers, timeout=max(1.0, deadline - time.monotonic()))
            except TimeoutError:
                raise ClusterError(f"{workers} dask workers did not connect (log: {logs / 'workers.log'})") from None
        yield Cluster(address, procs, env)
    finally:
        stop(procs)


def stop(procs: Sequence[subprocess.Popen], grace_s: float = 20.0) -> None:
    """Stop each process's whole group: SIGTERM, then SIGKILL for what is still there after ``grace_s``."""
    for p in reversed(procs):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in reversed(procs):
        while time.monotonic() < deadline and group_alive(p.pid):
            p.poll()
            time.sleep(0.1)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        log = getattr(p, "_xembody_log", None)
        if log is not None:
            log.close()


def group_alive(pgid: int) -> bool:
    """Whether any process of the group ``pgid`` is still there (zombies of our own children aside)."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # the group leader may be our own zombie child: reap it and look again
        os.waitpid(pgid, os.WNOHANG)
    except ChildProcessError:
        pass
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    return True


@dataclass
class LaunchedRun:
    partition: str
    returncode: int
    seconds: float
    log: Path


def launch_runs(
    job: str,
    partitions: Sequence[str],
    run_config: Mapping,
    dagster_home: Path,
    env: Mapping[str, str],
    log_dir: Path,
    timeout_s: float = 1800.0,
    max_parallel: int = 0,
) -> list[LaunchedRun]:
    """Run partition ``p`` of ``job`` for every ``p`` in ``partitions``, one ``dagster job execute`` process each
    against the instance in ``dagster_home``, all at once (``max_parallel`` > 0: at most that many at a time, in
    order); waits for all of them. A run that fails keeps its log in ``log_dir`` (its return code says so); the
    caller reads results from the instance.

    Raises:
        ClusterError: the runs did not finish within ``timeout_s`` (they are stopped).
    """
    from dagster import DagsterInstance

    log_dir.mkdir(parents=True, exist_ok=True)
    with DagsterInstance.from_config(str(dagster_home)):
        pass  # its storage created once here: runs starting at the same moment would race to create it
    cfg = log_dir / f"{job}.run_config.yaml"
    cfg.write_text(yaml.safe_dump(dict(run_config)))
    env = dict(env, DAGSTER_HOME=str(dagster_home))
    waiting = list(partitions)
    running: dict[str, tuple[subprocess.Popen, float, Path]] = {}
    done: dict[str, LaunchedRun] = {}
    t_start = time.perf_counter()
    try:
        while waiting or running:
            while waiting and (max_parallel <= 0 or len(running) < max_parallel):
                part = waiting.pop(0)
                log = log_dir / f"{job}.{part}.log"
                fh = open(log, "w")
                args = [_bin("dagster"), "job", "execute", "-m", DEFINITIONS_MODULE, "-j", job, "-c", str(cfg),
                        "--tags", json.dumps({"dagster/partition": part})]  # fmt: skip
                p = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)
                p._xembody_log = fh  # type: ignore[attr-defined]
                running[part] = (p, time.perf_counter(), log)
            for part, (p, t0, log) in list(running.items()):
                if p.poll() is not None:
                    done[part] = LaunchedRun(part, p.returncode, time.perf_counter() - t0, log)
                    stop([p], grace_s=1.0)
                    del running[part]
            if time.perf_counter() - t_start > timeout_s:
                raise ClusterError(f"runs of {job} still running after {timeout_s:.0f} s: {', '.join(running)}")
            time.sleep(0.2)
        return [done[p] for p in partitions]
    finally:
        stop([p for p, _, _ in running.values()], grace_s=5.0)
