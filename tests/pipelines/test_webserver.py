"""The Dagster UI really serves the code location (dagster-webserver bound to 127.0.0.1)."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
QUERY = "{ assetNodes { assetKey { path } partitionKeys } }"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_webserver_lists_assets(tmp_path):
    port = _free_port()
    env = {
        **os.environ,
        "DAGSTER_HOME": str(tmp_path),
        "XEMBODY_DATA": str(tmp_path / "data"),
        "XEMBODY_PROFILE": "tiny",
        "HF_HUB_OFFLINE": "1",
    }
    exe = Path(sys.executable).parent / "dagster-webserver"
    proc = subprocess.Popen(
        [str(exe), "-w", "workspace.yaml", "-h", "127.0.0.1", "-p", str(port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        deadline, nodes = time.time() + 180, None
        while time.time() < deadline and nodes is None:
            if proc.poll() is not None:
                raise AssertionError(f"webserver exited: {proc.stderr.read().decode()[-2000:]}")
            try:
                req = urllib.request.Request(
                    f"http://127.0.0.1:{port}/graphql",
                    data=json.dumps({"query": QUERY}).encode(),
                    headers={"Content-Type": "application/json"},
                )
                body = json.loads(urllib.request.urlopen(req, timeout=5).read())
                nodes = body["data"]["assetNodes"] or None
            except (OSError, KeyError, TypeError, ValueError):
                time.sleep(1.0)
        assert nodes, "webserver never listed the assets"
        by_key = {"/".join(n["assetKey"]["path"]): n for n in nodes}
        assert "raw_recordings" in by_key
        assert "pepper_arm" in by_key["raw_recordings"]["partitionKeys"]
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
