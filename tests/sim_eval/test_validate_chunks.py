"""A chunk whose start state lies past a URDF limit gets its own verdict; the file's other chunks are validated."""

import json
import subprocess
import sys

import numpy as np

from sim_eval.kinematics import kinematics_for
from sim_eval.validation import Q_START_TOLERANCE, START_OUTSIDE_LIMITS, validate_chunks

ROBOT = "panda"  # joint-position control


def _hold(q: np.ndarray, n: int = 16) -> np.ndarray:
    return np.column_stack([np.tile(q, (n, 1)), np.full(n, 1.0)])


def _starts(offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Two chunks holding home; the second starts ``offset`` below joint 0's lower limit."""
    kin = kinematics_for(ROBOT)
    past = kin.home.copy()
    past[0] = kin.lower[0] - offset
    return np.stack([_hold(kin.home), _hold(kin.home)]), np.stack([kin.home, past])


def test_a_start_past_the_limit_is_that_chunks_verdict_and_the_rest_is_validated():
    chunks, starts = _starts(0.014)  # the real WidowX log: shoulder -1.8991 against -1.8850
    res = validate_chunks(ROBOT, chunks, starts)
    assert [r["verdict"] for r in res] == ["executable", START_OUTSIDE_LIMITS]
    assert res[0]["executable"] and not res[1]["executable"]
    assert res[1]["joint"] == 0 and "is outside its limits" in res[1]["detail"]


def test_the_tolerance_boundary_decides_which_side_a_start_is_on():
    inside = validate_chunks(ROBOT, *_starts(Q_START_TOLERANCE * 0.5))  # clipped to the limit, validated
    assert inside[1]["verdict"] != START_OUTSIDE_LIMITS
    outside = validate_chunks(ROBOT, *_starts(Q_START_TOLERANCE * 1.5))
    assert outside[1]["verdict"] == START_OUTSIDE_LIMITS


def test_cli_validate_reports_the_verdict_instead_of_refusing_the_file(tmp_path):
    chunks, starts = _starts(0.014)
    f = tmp_path / "chunks.npz"
    np.savez(f, actions=chunks, q_start=starts)
    out = subprocess.run(
        [sys.executable, "-m", "pipelines.app.cli", "validate", ROBOT, str(f)], capture_output=True, text=True
    )
    assert out.returncode == 1 and "Traceback" not in out.stderr  # not every chunk executable
    doc = json.loads(out.stdout)
    assert doc["chunks"] == 2 and doc["start_outside_limits"] == 1 and doc["executable_rate"] == 0.5
