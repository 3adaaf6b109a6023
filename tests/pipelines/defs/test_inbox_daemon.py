"""The inbox through the real daemon: a real ``dagster-daemon run`` on the repo's workspace.yaml
picks up a recording dropped into the inbox and runs its ingestion; restarted, its cursor holds
(the same file is not requested again, a second new file is), and the two kept episodes reach
the retraining threshold (2): the sensor requests the main job once."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from dagster import DagsterInstance, DagsterRunStatus, RunsFilter

from pipelines.definitions import INBOX_JOB, MAIN_JOB
from pipelines.defs.inbox import INBOX_SENSOR, inbox_recordings

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[3]
FIRST, SECOND = "ur5/ur5-relocate-0000.mcap", "xarm7/xarm7-pull-0000.mcap"  # one clean episode each
# Inbox runs one at a time; main runs never leave the queue (limit 0): the test sees the
# retraining requested without spending minutes on it.
DAGSTER_YAML = """\
telemetry:
  enabled: false
run_coordinator:
  module: dagster._core.run_coordinator
  class: QueuedRunCoordinator
  config:
    dequeue_interval_seconds: 1
    tag_concurrency_limits:
      - key: xembody/stage
        value: inbox
        limit: 1
      - key: xembody/stage
        value: main
        limit: 0
"""
DONE = {DagsterRunStatus.SUCCESS, DagsterRunStatus.FAILURE, DagsterRunStatus.CANCELED}


class Daemon:
    """``dagster-daemon run`` in its own session; ``stop()`` ends it and every process it started."""

    def __init__(self, env: dict, log: Path):
        self.log = log
        exe = Path(sys.executable).parent / "dagster-daemon"
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(
                [str(exe), "run", "-w", "workspace.yaml"],
                cwd=REPO,
                env=env,
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-3000:]

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise AssertionError(f"dagster-daemon exited with {self.proc.returncode}:\n{self.tail()}")

    def stop(self) -> None:
        """SIGTERM to the process group (daemon, code server, run workers), SIGKILL after 30 s;
        returns once no process of the group is left."""
        pgid = self.proc.pid  # start_new_session: the daemon leads its own group
        for sig, grace in ((signal.SIGTERM, 30.0), (signal.SIGKILL, 10.0)):
            try:
                os.killpg(pgid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                continue
            deadline = time.time() + grace  # the daemon is gone: wait for its children
            while time.time() < deadline and _group_alive(pgid):
                time.sleep(0.2)
            if not _group_alive(pgid):
                break
        self.proc.wait(timeout=10)
        assert not _group_alive(pgid), f"processes of the daemon's group {pgid} are still running"


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _wait(what: str, fn, daemon: Daemon, timeout: float = 180.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        daemon.check_alive()
        value = fn()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout:.0f}s waiting for {what}; daemon log:\n{daemon.tail()}")


def _drop(src: Path, inbox: Path) -> None:
    """Copy a recording into the inbox the way a careful uploader does: hidden name, then rename."""
    tmp = inbox / f".{src.name}.part"
    shutil.copy(src, tmp)
    tmp.rename(inbox / src.name)


def _sensor_state(instance: DagsterInstance):
    states = [s for s in instance.all_instigator_state() if s.name == INBOX_SENSOR]
    return states[0] if states else None


def _ticks(instance: DagsterInstance, after: float = 0.0) -> list:
    state = _sensor_state(instance)
    if state is None:
        return []
    return [t for t in instance.get_ticks(state.instigator_origin_id, state.selector_id) if t.timestamp > after]


def _inbox_runs(instance: DagsterInstance) -> list:
    return instance.get_runs(RunsFilter(job_name=INBOX_JOB))


def _finished_run_for(instance: DagsterInstance, name: str):
    runs = [r for r in _inbox_runs(instance) if r.tags.get("xembody/inbox_name") == name]
    return runs[0] if runs and runs[0].status in DONE else None


def test_daemon_ingests_a_dropped_recording_and_its_cursor_survives_a_restart(tmp_path, tiny_dataset):
    home, data = tmp_path / "dagster_home", tmp_path / "data"
    home.mkdir()
    (home / "dagster.yaml").write_text(DAGSTER_YAML)
    inbox = data / "inbox"
    inbox.mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("XEMBODY_", "DAGSTER_"))}
    env.update(
        DAGSTER_HOME=str(home),
        XEMBODY_DATA=str(data),
        XEMBODY_PROFILE="tiny",
        XEMBODY_INBOX_INTERVAL_S="1",
        XEMBODY_INBOX_SETTLE_S="1",
        XEMBODY_RETRAIN_THRESHOLD="2",
        XEMBODY_REBUILD_SCHEDULE="stopped",
        HF_HUB_OFFLINE="1",
        # Bytecode of the daemon's code server reused by its run workers and the second daemon (where
        # PYTHONDONTWRITEBYTECODE is set, each process would compile torch and LeRobot again).
        PYTHONPYCACHEPREFIX=str(tmp_path / "pycache"),
    )
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    first, second = Path(FIRST).name, Path(SECOND).name
    daemon = None
    with DagsterInstance.from_config(str(home)) as instance:
        try:
            daemon = Daemon(env, tmp_path / "daemon-1.log")
            _wait("the inbox sensor's first tick", lambda: _ticks(instance), daemon)
            _drop(tiny_dataset / FIRST, inbox)
            run1 = _wait(f"the ingestion run of {first}", lambda: _finished_run_for(instance, first), daemon)
            assert run1.status == DagsterRunStatus.SUCCESS, daemon.tail()
            key1 = run1.tags["dagster/partition"]
            assert key1.startswith("ur5-relocate-0000-") and run1.tags["xembody/stage"] == "inbox"
            (mat,) = instance.fetch_materializations(inbox_recordings.key, limit=10).records
            assert mat.asset_materialization.partition == key1
            assert mat.asset_materialization.metadata["kept"].value == 1
            assert (data / "prepared" / "tiny" / "inbox" / key1 / "inbox_entry.json").is_file()

            daemon.stop()
            restarted_at = time.time()
            daemon = Daemon(env, tmp_path / "daemon-2.log")
            _drop(tiny_dataset / SECOND, inbox)
            run2 = _wait(f"the ingestion run of {second}", lambda: _finished_run_for(instance, second), daemon)
            assert run2.status == DagsterRunStatus.SUCCESS, daemon.tail()
            key2 = run2.tags["dagster/partition"]

            def retrain():  # created NOT_STARTED, then submitted to the queue
                runs = instance.get_runs(RunsFilter(job_name=MAIN_JOB, tags={"xembody/trigger": "inbox"}))
                return runs if runs and all(r.status != DagsterRunStatus.NOT_STARTED for r in runs) else None

            (main,) = _wait("the retraining run", retrain, daemon)
            assert main.tags["xembody/inbox_episodes"] == "2" and main.status == DagsterRunStatus.QUEUED
            # One more tick after the retraining request: still nothing requested twice.
            seen = len(_ticks(instance, restarted_at))
            _wait("another sensor tick", lambda: len(_ticks(instance, restarted_at)) > seen, daemon, timeout=60)

            assert sorted(r.tags["dagster/partition"] for r in _inbox_runs(instance)) == sorted([key1, key2])
            after_restart = _ticks(instance, restarted_at)
            requested = {k for t in after_restart for k in t.run_keys}
            assert key2 in requested and key1 not in requested  # the restarted sensor never asked for it again
            cursor = json.loads(_sensor_state(instance).instigator_data.cursor)
            assert set(cursor["requested"]) == {key1, key2} and cursor["retrains"] == 1
            assert cursor["seen"][first]["key"] == key1 and (inbox / first).is_file()
        finally:
            if daemon is not None:
                daemon.stop()
            shutil.rmtree(tmp_path / "pycache", ignore_errors=True)  # ~120 MB of bytecode
