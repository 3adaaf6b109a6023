"""``mlflow models serve`` of a logged policy model on a free localhost port, as a context manager.

Used by the served-model test and ``benchmarks/serving.py``: it starts the environment's own ``mlflow``
executable (what ``uv run mlflow`` runs, without a re-sync) in a process group of its own, waits for
``/ping``, yields the base URL and the seconds the server took to come up, and always stops the whole
group (SIGTERM, then SIGKILL after ``stop_timeout_s``), so no process outlives it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def served_model(
    model_uri: str, log_path: Path, tracking_uri: str | None = None, start_timeout_s: float = 300.0,
    stop_timeout_s: float = 20.0,
) -> Iterator[tuple[str, float]]:  # fmt: skip
    """``(base URL, start-up seconds)`` of ``model_uri`` served on 127.0.0.1; the server's output goes to
    ``log_path``. Raises ``RuntimeError`` with the log's tail if the server exits or does not answer in time."""
    port = free_port()
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    if tracking_uri:
        env["MLFLOW_TRACKING_URI"] = tracking_uri
    cmd = [str(Path(sys.executable).parent / "mlflow"), "models", "serve", "-m", model_uri, "--env-manager", "local"]
    base = f"http://127.0.0.1:{port}"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [*cmd, "-h", "127.0.0.1", "-p", str(port)],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            t0 = time.monotonic()
            while True:
                if proc.poll() is not None:
                    raise RuntimeError("the server exited:\n" + Path(log_path).read_text()[-3000:])
                try:
                    with urllib.request.urlopen(base + "/ping", timeout=2) as r:
                        if r.status == 200:
                            break
                except OSError:
                    pass
                if time.monotonic() - t0 > start_timeout_s:
                    raise RuntimeError(f"no /ping within {start_timeout_s:g} s:\n" + Path(log_path).read_text()[-3000:])
                time.sleep(0.5)
            yield base, time.monotonic() - t0
        finally:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=stop_timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def post_json(url: str, payload: dict, timeout: float = 300.0) -> tuple[int, dict]:
    """(HTTP status, decoded JSON body) of a POST; an HTTP error's status and body are returned, not raised."""
    req = urllib.request.Request(
        url, data=json.dumps(payload).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())
