"""`xembody ingest` from the shell: the report is written first, then the exit status says whether it worked."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # servers and subprocesses: the whole suite, not the fast lane

BRIDGE = ("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")


def _ingest(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipelines.app.cli", "ingest", *args, "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.shared
def test_exit_status_after_the_report(tmp_path, shared_data):
    bridge = shared_data(*BRIDGE)
    out = tmp_path / "out"
    # No control rate: every episode is unreadable, so nothing is kept; the report still says why.
    res = _ingest(str(bridge), "--out", str(out))
    assert res.returncode == 1, res.stderr
    assert "no episode was kept (25 quarantined" in res.stderr and "Traceback" not in res.stderr
    rep = json.loads((out / "ingest_report.json").read_text())
    assert rep["episodes_kept"] == 0 and rep["quarantine_reasons"] == {"no_control_rate": 25}
    # A path that does not exist fails the run even when another input is kept.
    missing = tmp_path / "nowhere.mcap"
    res = _ingest(str(bridge), str(missing), "--out", str(out), "--control-rate", "5")
    assert res.returncode == 1 and f"input path does not exist: {missing}" in res.stderr
    summary = json.loads(res.stdout)
    assert summary["episodes_kept"] == 25 and summary["flag_counts"] == {"unregistered_robot": 25}
    rep = json.loads((out / "ingest_report.json").read_text())
    assert rep["episodes_in"] == 26 and [q["source"] for q in rep["quarantined"]] == [str(missing)]
    # All inputs there and something kept: success.
    res = _ingest(str(bridge), "--out", str(out), "--control-rate", "5")
    assert res.returncode == 0, res.stderr


def test_a_bad_control_rate_or_mapping_is_a_clear_error(tmp_path):
    res = _ingest(str(tmp_path), "--out", str(tmp_path / "o"), "--control-rate", "0")
    assert res.returncode == 2 and "control_rate_hz must be a positive number, got 0" in res.stderr
    mapping = tmp_path / "map.yaml"
    mapping.write_text("control_rate_hz: 100\ntopics:\n  /joint_states: {feature: observation.state}\n")
    res = _ingest(str(tmp_path), "--out", str(tmp_path / "o"), "--mapping", str(mapping))
    assert res.returncode == 2 and str(mapping) in res.stderr and "'robot'" in res.stderr
    assert "Traceback" not in res.stderr
    assert not (tmp_path / "o").exists() or not any(Path(tmp_path / "o").iterdir())
