"""The champion gate judges what a policy decoded, before repair, at the real threshold."""

import numpy as np
import pytest

from models.experiment import tracking as T
from models.experiment.validation_runs import validate_policy_run
from sim_eval.robots.plant import load_robot

THRESHOLD = 0.8  # PolicyResource.min_executable_rate


@pytest.fixture(scope="module")
def xarm7():
    return load_robot("xarm7")


def _log_policy(cl, exp, chunks: np.ndarray, q0: np.ndarray, ape: float) -> str:
    with T.tracked_run(cl, exp, f"policy ape {ape}", {T.POLICY_TAG: "policy"}) as rid:
        T.log_metrics(cl, rid, {"target/ape": ape})
        T.log_decoded(cl, rid, {"xarm7": chunks}, {"xarm7": q0})
    return rid


def test_a_run_whose_raw_chunks_break_limits_fails_and_champion_stays(tmp_path, xarm7):
    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    exp = T.experiment_id(cl, "gate", cfg)
    hold = np.column_stack([np.tile(xarm7.home, (8, 1)), np.ones(8)])  # hold still, gripper open
    q0 = np.stack([xarm7.home] * 5)
    good = _log_policy(cl, exp, np.stack([hold] * 5), q0, ape=0.50)
    bad_chunk = hold.copy()
    bad_chunk[3:, 1] = xarm7.limits.upper[1] + 0.3  # joint 2 past its upper limit: the repair would clip it
    bad = _log_policy(cl, exp, np.stack([bad_chunk] * 4 + [hold]), q0, ape=0.10)  # better APE, 1 of 5 executable

    m_good = validate_policy_run(cl, good)
    assert m_good["drake/raw_executable_rate"] == 1.0
    first = T.promote_if_better(
        cl, "policy", good, m_good["drake/raw_executable_rate"], THRESHOLD, rate_name="drake/raw_executable_rate"
    )
    assert first.promoted

    m_bad = validate_policy_run(cl, bad)
    assert m_bad["drake/raw_executable_rate"] == pytest.approx(0.2)
    assert m_bad["drake/raw_joint_position_rate"] == pytest.approx(0.8)
    assert m_bad["drake/raw_mean_repair"] > 0.0
    assert m_bad["drake/executable_rate"] > m_bad["drake/raw_executable_rate"]  # repairing would hide it
    decision = T.promote_if_better(
        cl, "policy", bad, m_bad["drake/raw_executable_rate"], THRESHOLD, rate_name="drake/raw_executable_rate"
    )
    assert not decision.promoted
    assert decision.reason == "drake/raw_executable_rate 0.200 < required 0.800"
    assert cl.get_model_version_by_alias("policy", T.CHAMPION).run_id == good
    logged = cl.get_run(bad).data.metrics
    assert logged["drake/raw_executable_rate"] == pytest.approx(0.2)
