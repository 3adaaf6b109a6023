"""The Dagster UI really serves the code location, and a run launched through it materializes.

One ``dagster dev`` (webserver + daemon, bound to 127.0.0.1) per module: its GraphQL API lists
the assets, and a materialization launched through it (queued, dequeued by the daemon, executed
by the default run launcher in a process of its own) records its asset and check results.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from pathlib import Path

import pytest

from pipelines.app.ui import kill_now, processes_with_env

pytestmark = pytest.mark.slow  # servers and subprocesses: the whole suite, not the fast lane

REPO = Path(__file__).resolve().parents[3]
QUERY = "{ assetNodes { assetKey { path } partitionKeys } }"
MARK = "XEMBODY_TEST_MARK"  # inherited by every process dagster dev starts, runs included
CODE_SERVER_HEARTBEAT_S = 45  # the --heartbeat-timeout dagster dev starts its code server with


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gql(port: int, query: str, variables: dict | None = None) -> dict:
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}/graphql",
        data=json.dumps({"query": query, "variables": variables or {}}).encode(),
        headers={"Content-Type": "application/json"},
    )
    body = json.loads(urllib.request.urlopen(req, timeout=30).read())
    assert not body.get("errors"), body["errors"]
    return body["data"]


def _cmdlines(procs) -> list[str]:
    out = []
    for p in procs:
        try:
            cmd = Path(f"/proc/{p.pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:300]
            threads = sorted({t.read_text().strip() for t in Path(f"/proc/{p.pid}/task").glob("*/comm")})
            out.append(f"{p.pid}: {cmd} (threads: {', '.join(threads)})")
        except OSError:
            out.append(f"{p.pid}: gone")
    return out


def _default_signals() -> None:
    # A shell's `&` starts pytest with SIGINT ignored, and `dagster dev` maps SIGTERM to SIGINT's handler:
    # give the child the default dispositions so SIGTERM stops it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


@pytest.fixture(scope="module")
def dagster_dev(tmp_path_factory):
    """``(port, home)`` of a running ``dagster dev`` on the tiny profile; stopped, every process of it, after."""
    home = tmp_path_factory.mktemp("dagster_dev")
    port, mark = _free_port(), uuid.uuid4().hex
    env = {
        **{k: v for k, v in os.environ.items() if k != "XEMBODY_MLFLOW"},
        "DAGSTER_HOME": str(home),
        "XEMBODY_DATA": str(home / "data"),
        "XEMBODY_PROFILE": "tiny",
        "HF_HUB_OFFLINE": "1",
        MARK: mark,
    }
    exe = Path(sys.executable).parent / "dagster"
    log = (home / "dagster.log").open("w")
    proc = subprocess.Popen(
        [str(exe), "dev", "-w", "workspace.yaml", "-h", "127.0.0.1", "-p", str(port)],
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
        preexec_fn=_default_signals,
    )
    try:
        deadline, nodes = time.time() + 300, None
        while time.time() < deadline and nodes is None:
            if proc.poll() is not None:
                raise AssertionError(f"dagster dev exited: {(home / 'dagster.log').read_text()[-3000:]}")
            try:
                nodes = _gql(port, QUERY)["assetNodes"] or None
            except (OSError, KeyError, TypeError, ValueError, AssertionError):
                time.sleep(1.0)
        assert nodes, "dagster dev never listed the assets"
        yield port, home, nodes
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        # dagster dev's code server stops on its own once the webserver's heartbeat is gone for
        # --heartbeat-timeout (45 s) and its shutdown grace: it sometimes takes that long after SIGTERM (about 58 s seen)
        deadline = time.time() + 2 * CODE_SERVER_HEARTBEAT_S
        while (left := processes_with_env(MARK, mark)) and time.time() < deadline:
            time.sleep(0.5)
        described = _cmdlines(left)  # before they are killed
        kill_now(processes_with_env(MARK, mark))  # whatever the outcome: none may outlive the module
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
        log.close()
        assert not left, (
            f"{len(left)} process(es) of dagster dev outlived SIGTERM by {2 * CODE_SERVER_HEARTBEAT_S} s: {described}"
        )


def test_webserver_lists_assets(dagster_dev):
    _, _, nodes = dagster_dev
    by_key = {"/".join(n["assetKey"]["path"]): n for n in nodes}
    assert "raw_recordings" in by_key
    assert "pepper_arm" in by_key["raw_recordings"]["partitionKeys"]


LOCATIONS = """{ workspaceOrError { ... on Workspace { locationEntries { name loadStatus
  locationOrLoadError { ... on RepositoryLocation { repositories { name jobs { name } } } } } } } }"""
LAUNCH = """mutation($p: ExecutionParams!) { launchRun(executionParams: $p) {
  __typename ... on LaunchRunSuccess { run { runId status } } ... on PythonError { message }
  ... on RunConfigValidationInvalid { errors { message } } ... on InvalidSubsetError { message } } }"""
RUN = """query($r: ID!) { runOrError(runId: $r) { ... on Run { status tags { key value }
  stats { ... on RunStatsSnapshot { stepsSucceeded stepsFailed materializations } } } } }"""
MATERIALIZATIONS = """{ assetNodes(assetKeys: [{path: ["raw_recordings"]}]) { assetMaterializations(partitions: ["pepper_arm"]) {
  runId partition metadataEntries { label ... on IntMetadataEntry { intValue } } } } }"""
CHECKS = """{ assetCheckExecutions(assetKey: {path: ["raw_recordings"]}, checkName: "recordings_match_manifest", limit: 5) {
  runId status evaluation { success } } }"""


def test_materialization_launched_through_the_webserver_runs_in_the_daemon(dagster_dev):
    port, home, _ = dagster_dev
    entries = _gql(port, LOCATIONS)["workspaceOrError"]["locationEntries"]
    (location,) = [e for e in entries if e["loadStatus"] == "LOADED"]
    assert location["name"] == "xembody"  # workspace.yaml's location_name
    (repo,) = location["locationOrLoadError"]["repositories"]
    assert "xembody_recordings" in {j["name"] for j in repo["jobs"]}
    params = {
        "selector": {
            "repositoryLocationName": location["name"],
            "repositoryName": repo["name"],
            "jobName": "xembody_recordings",
            "assetSelection": [{"path": ["raw_recordings"]}],
        },
        "executionMetadata": {"tags": [{"key": "dagster/partition", "value": "pepper_arm"}]},
    }
    launched = _gql(port, LAUNCH, {"p": params})["launchRun"]
    assert launched["__typename"] == "LaunchRunSuccess", launched
    run_id = launched["run"]["runId"]
    assert launched["run"]["status"] == "QUEUED"  # dagster dev's instance queues; its daemon launches
    deadline, run = time.time() + 300, None
    while time.time() < deadline:
        run = _gql(port, RUN, {"r": run_id})["runOrError"]
        if run["status"] in ("SUCCESS", "FAILURE", "CANCELED"):
            break
        time.sleep(1.0)
    assert run["status"] == "SUCCESS", run
    assert {"key": "dagster/partition", "value": "pepper_arm"} in run["tags"]
    assert run["stats"]["stepsSucceeded"] == 2 and run["stats"]["materializations"] == 1  # asset + its check
    (mat,) = [m for m in _gql(port, MATERIALIZATIONS)["assetNodes"][0]["assetMaterializations"] if m["runId"] == run_id]
    meta = {e["label"]: e.get("intValue") for e in mat["metadataEntries"]}
    assert mat["partition"] == "pepper_arm" and meta["episodes"] == 5  # the tiny profile, from XEMBODY_PROFILE
    (check,) = [c for c in _gql(port, CHECKS)["assetCheckExecutions"] if c["runId"] == run_id]
    assert check["status"] == "SUCCEEDED" and check["evaluation"]["success"] is True
    assert len(list((home / "data/recordings/tiny/pepper_arm").glob("*.mcap"))) == 5  # in XEMBODY_DATA
