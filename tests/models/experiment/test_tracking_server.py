"""The project's tracking functions against a real `mlflow server` process (its own artifact store)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from models.experiment import tracking as T
from pipelines.app.ui import free_port, group_alive, stop_groups
from pipelines.defs.resources import MlflowResource

pytestmark = pytest.mark.slow


def _stop(proc: subprocess.Popen) -> None:
    """End the server's whole process group, then check that no process of it is left."""
    stop_groups([proc], timeout_s=30)
    assert not group_alive(proc.pid), f"process group {proc.pid} outlived the MLflow server"


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    """(tracking URI, artifacts destination) of `mlflow server` on a free 127.0.0.1 port."""
    d = tmp_path_factory.mktemp("mlflow-server")
    port, artifacts = free_port(), d / "artifacts"
    cmd = [
        str(Path(sys.executable).with_name("mlflow")),
        "server",
        "--backend-store-uri",
        f"sqlite:///{d / 'mlflow.db'}",
        "--artifacts-destination",
        str(artifacts),
        "--serve-artifacts",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}  # no job runner: one process fewer
    log = d / "server.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        t0, deadline = time.monotonic(), time.monotonic() + 240
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"mlflow server did not start: {log.read_text()[-3000:]}") from None
                time.sleep(0.2)
        print(f"\nmlflow server up in {time.monotonic() - t0:.1f} s")
        yield f"http://127.0.0.1:{port}", artifacts
    finally:
        _stop(proc)


def test_runs_metrics_and_artifacts_through_the_server(mlflow_server, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mlflow.tracking import MlflowClient

    uri, artifacts = mlflow_server
    monkeypatch.chdir(tmp_path)  # anything written locally by mistake would land here
    res = MlflowResource(root=str(tmp_path / "unused"), tracking_uri=uri, experiment="scale-out")
    cfg = res.config()
    assert (cfg.tracking_uri, cfg.artifact_root, cfg.local) == (uri, None, False)
    cl = res.client()
    exp = res.experiment_id(cl)
    assert res.experiment_id(cl) == exp
    assert cl.get_experiment(exp).artifact_location.startswith("mlflow-artifacts:")  # the server's store

    report = {"target/ape": 0.125, "per_robot": np.array([0.1, 0.15])}
    tags = {T.POLICY_TAG: "policy", T.METHOD_TAG: "BC-VLA", T.SEED_TAG: "0"}
    with T.tracked_run(cl, exp, "policy", tags) as rid:
        T.log_metrics(cl, rid, {"train/loss": 0.5, "val/loss": float("nan")}, step=0)
        T.log_metrics(cl, rid, {"train/loss": 0.25, "target/ape": 0.125}, step=1)
        T.log_json_artifact(cl, rid, report, "report.json", "reports")
        fig, ax = plt.subplots()
        ax.plot([0, 1], [0.5, 0.25])
        T.log_figure(cl, rid, fig, "loss.png")
        T.log_decoded(cl, rid, {"ur5": np.arange(6.0).reshape(1, 2, 3)}, {"ur5": np.zeros((1, 6))})
    with pytest.raises(RuntimeError), T.tracked_run(cl, exp, "broken", {}) as bad:
        raise RuntimeError("stage failed")

    # Read back through the server by a client of its own.
    other = MlflowClient(tracking_uri=uri)
    run = other.get_run(rid)
    assert run.info.status == "FINISHED" and other.get_run(bad).info.status == "FAILED"
    assert run.data.metrics == {"train/loss": 0.25, "target/ape": 0.125}  # NaN not logged
    assert [(m.step, m.value) for m in other.get_metric_history(rid, "train/loss")] == [(0, 0.5), (1, 0.25)]
    assert {a.path for a in other.list_artifacts(rid)} == {"plots", "policy", "reports"}
    got = Path(other.download_artifacts(rid, "reports/report.json", str(tmp_path)))
    assert json.loads(got.read_text()) == {"per_robot": [0.1, 0.15], "target/ape": 0.125}
    back = T.load_decoded(other, rid)
    np.testing.assert_array_equal(back["ur5"][0], np.arange(6.0).reshape(1, 2, 3))

    # The bytes are in the server's artifacts destination, and nothing went to a local store.
    stored = {p.name: p for p in artifacts.rglob("*") if p.is_file() and rid in p.parts}
    assert set(stored) == {"report.json", "loss.png", "decoded_actions.npz"}
    assert stored["report.json"].read_bytes() == got.read_bytes()
    assert stored["loss.png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (tmp_path / "unused").exists() and not (tmp_path / "mlruns").exists()
    values = T.policy_metric_values(other, "scale-out", ["target/ape"])  # the comparison tables' reader
    assert values == {"baselines": {"BC-VLA": {"target/ape": {0: 0.125}}}, "ablations": {}}
