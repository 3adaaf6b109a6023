"""`xembody ui`: both UIs on the last demo's stores, and nothing left running once it stops."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import uuid
from pathlib import Path

import pytest

from pipelines.app.ui import (
    DemoRecord,
    dagster_answers,
    descendants,
    kill_now,
    last_demo_path,
    mlflow_answers,
    processes_with_env,
    read_record,
    resolve_settings,
    write_record,
)

pytestmark = pytest.mark.slow  # servers and subprocesses: the whole suite, not the fast lane

MARK = "XEMBODY_TEST_MARK"  # inherited by every process `xembody ui` starts: how the test finds them all


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _xembody() -> list[str]:
    exe = shutil.which("xembody", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "pipelines.app.cli"]


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _gql(port: int, query: str, variables: dict | None = None) -> dict:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/graphql",
        data=json.dumps({"query": query, "variables": variables or {}}).encode(),
        headers={"Content-Type": "application/json"},
    )
    return json.loads(urllib.request.urlopen(req, timeout=30).read())


def _record(tmp_path: Path, profile: str = "tiny", mlflow: Path | None = None) -> DemoRecord:
    data = tmp_path / "data"
    rec = DemoRecord(
        data=str(data),
        profile=profile,
        dagster_home=str(tmp_path / ".xembody" / "dagster"),
        mlflow=str(mlflow or data / "mlflow"),
        status="ok",
    )
    write_record(rec)
    return rec


def test_settings_take_flags_then_the_demo_record_then_the_environment(tmp_path):
    data = tmp_path / "data"
    env = {"XEMBODY_PROFILE": "paper", "DAGSTER_HOME": str(tmp_path / "home_env"), "XEMBODY_DATA": str(data)}
    s = resolve_settings(env=env)  # no record yet: the environment, then the defaults
    assert (s.profile, s.dagster_home, s.mlflow, s.record) == ("paper", tmp_path / "home_env", data / "mlflow", None)
    assert s.sources == {
        "data": "$XEMBODY_DATA",
        "profile": "$XEMBODY_PROFILE",
        "dagster_home": "$DAGSTER_HOME",
        "mlflow": "default",
    }
    rec = _record(tmp_path, profile="tiny", mlflow=tmp_path / "store")
    s = resolve_settings(env=env)  # the demo's record beats what the shell exports
    assert (s.profile, str(s.dagster_home), s.mlflow) == ("tiny", rec.dagster_home, tmp_path / "store")
    assert s.record == last_demo_path(data) == tmp_path / ".xembody" / "last_demo.json"
    assert s.sources["profile"] == "last demo"
    s = resolve_settings(data=str(data), profile="small", dagster_home=str(tmp_path / "h"), env={})
    assert (s.profile, s.dagster_home, s.sources["profile"]) == ("small", tmp_path / "h", "--profile")
    env_out = s.env({"PATH": "/bin"})
    assert env_out["XEMBODY_PROFILE"] == "small" and env_out["XEMBODY_DATA"] == str(data)
    assert env_out["XEMBODY_MLFLOW"] == str(tmp_path / "store") and env_out["DAGSTER_HOME"] == str(tmp_path / "h")
    assert read_record(data) == rec
    last_demo_path(data).write_text("{not json")
    with pytest.raises(ValueError, match="last_demo.json: not a demo record"):
        read_record(data)


def _start_ui(args: list[str], tmp_path: Path, mark: str) -> tuple[subprocess.Popen, list[str]]:
    env = {k: v for k, v in os.environ.items() if k not in ("DAGSTER_HOME", "XEMBODY_MLFLOW")}
    # The shell says `small` and another data folder: the record on --data must win (the bug this fixes).
    env |= {"XEMBODY_PROFILE": "small", "XEMBODY_DATA": str(tmp_path / "elsewhere"), "HF_HUB_OFFLINE": "1", MARK: mark}
    proc = subprocess.Popen(
        _xembody() + ["ui", *args],
        cwd=tmp_path,  # no workspace.yaml here or above: the repository's is found
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    return proc, lines


def _wait_for(lines: list[str], proc: subprocess.Popen, needle: str, timeout_s: float) -> None:
    deadline = time.time() + timeout_s
    while not any(needle in line for line in lines):
        if proc.poll() is not None or time.time() > deadline:
            raise AssertionError(f"no {needle!r} (exit code {proc.poll()}):\n{''.join(lines)[-4000:]}")
        time.sleep(0.5)


def _kill_marked(proc: subprocess.Popen, mark: str) -> None:
    """Whatever happened: nothing the test started may outlive it."""
    kill_now([*processes_with_env(MARK, mark), *descendants(proc.pid)])
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)


def _gone(mark: str, timeout_s: float = 10.0) -> list:
    deadline = time.time() + timeout_s
    while (left := processes_with_env(MARK, mark)) and time.time() < deadline:
        time.sleep(0.2)
    return left


def test_ui_serves_the_recorded_stores_and_stops_both_on_sigterm(tmp_path):
    from models.experiment.tracking import TrackingConfig, client, experiment_id

    rec = _record(tmp_path)
    cfg = TrackingConfig(Path(rec.mlflow))
    experiment_id(client(cfg), "xembody", cfg)  # the store the demo wrote holds its experiment
    port, mlflow_port, mark = _free_port(), _free_port(), uuid.uuid4().hex
    proc, lines = _start_ui(
        ["--data", rec.data, "--port", str(port), "--mlflow-port", str(mlflow_port)], tmp_path, mark
    )
    try:
        _wait_for(lines, proc, "Ctrl-C stops both", timeout_s=300)
        out = "".join(lines)
        assert f"http://127.0.0.1:{port}" in out and f"http://127.0.0.1:{mlflow_port}" in out
        assert "profile 'tiny' (last demo)" in out
        assert dagster_answers(port) and mlflow_answers(mlflow_port)
        # The code location's resources are bound to the variables, and the variables to the record.
        doc = _gql(
            port,
            "{ workspaceOrError { ... on Workspace { locationEntries { name locationOrLoadError { ... on RepositoryLocation"
            " { repositories { name allTopLevelResourceDetails { name configuredValues { key value type } } } } } } } } }",
        )
        (entry,) = doc["data"]["workspaceOrError"]["locationEntries"]
        (repo,) = entry["locationOrLoadError"]["repositories"]
        values = {
            (r["name"], v["key"]): (v["type"], v["value"])
            for r in repo["allTopLevelResourceDetails"]
            for v in r["configuredValues"]
        }
        assert values[("dataset", "profile")] == ("ENV_VAR", "XEMBODY_PROFILE")
        assert values[("storage", "root")] == ("ENV_VAR", "XEMBODY_DATA")
        assert values[("mlflow", "root")] == ("ENV_VAR", "XEMBODY_MLFLOW")
        servers = [p for p in descendants(proc.pid) if b"api\0grpc" in Path(f"/proc/{p.pid}/cmdline").read_bytes()]
        assert servers, "no code server below `xembody ui`"
        for p in servers:  # the processes that load the definitions and launch runs
            env = dict(kv.split("=", 1) for kv in Path(f"/proc/{p.pid}/environ").read_text().split("\0") if "=" in kv)
            assert env["XEMBODY_PROFILE"] == "tiny" and env["XEMBODY_DATA"] == rec.data
            assert env["DAGSTER_HOME"] == rec.dagster_home and env["XEMBODY_MLFLOW"] == rec.mlflow
        with urllib.request.urlopen(
            f"http://127.0.0.1:{mlflow_port}/api/2.0/mlflow/experiments/search?max_results=10", timeout=30
        ) as r:
            assert "xembody" in {e["name"] for e in json.loads(r.read())["experiments"]}
        below = processes_with_env(MARK, mark)
        assert len(below) >= 6  # xembody ui, dagster dev, webserver, daemon, code servers, mlflow + workers
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=90) == 0, "".join(lines)[-3000:]
        assert "SIGTERM received, stopping both" in "".join(lines)
        assert not _gone(mark), "processes outlived `xembody ui`"
        assert not _port_open(port) and not _port_open(mlflow_port)
    finally:
        _kill_marked(proc, mark)


def test_ui_exits_nonzero_when_one_server_dies_and_stops_the_other(tmp_path):
    rec = _record(tmp_path)
    bad = tmp_path / "workspace.yaml"
    bad.write_text("load_from: 5\n")  # dagster dev refuses it at start-up
    port, mlflow_port, mark = _free_port(), _free_port(), uuid.uuid4().hex
    args = ["--data", rec.data, "--port", str(port), "--mlflow-port", str(mlflow_port), "--workspace", str(bad)]
    proc, lines = _start_ui(args, tmp_path, mark)
    try:
        assert proc.wait(timeout=180) == 1
        out = "".join(lines)
        assert "dagster dev exited early with code 1; stopping the other" in out
        assert "DagsterInvalidConfigError" in out  # the tail of its log says why
        assert not _gone(mark), "mlflow ui outlived `xembody ui`"
        assert not _port_open(mlflow_port)
    finally:
        _kill_marked(proc, mark)


def test_ui_refuses_a_port_in_use(tmp_path):
    rec = _record(tmp_path)
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run(
            _xembody() + ["ui", "--data", rec.data, "--port", str(port), "--mlflow-port", str(_free_port())],
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert out.returncode == 2
    assert f"--port: port {port} on 127.0.0.1 is already in use" in out.stderr and "Traceback" not in out.stderr
