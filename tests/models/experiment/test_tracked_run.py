"""Every MLflow run that a stage opens ends FINISHED or FAILED, never RUNNING."""

import numpy as np
import pytest

from models.experiment import tracking as T


@pytest.fixture()
def store(tmp_path):
    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    return cl, T.experiment_id(cl, "runs", cfg)


def test_run_finishes_and_fails_with_the_body(store):
    cl, exp = store
    with T.tracked_run(cl, exp, "ok", {"k": "v"}) as ok:
        T.log_metrics(cl, ok, {"a": 1.0, "b": float("nan")})
    with pytest.raises(RuntimeError, match="boom"), T.tracked_run(cl, exp, "bad", {}, parent_run_id=ok) as bad:
        raise RuntimeError("boom")
    with pytest.raises(KeyboardInterrupt), T.tracked_run(cl, exp, "interrupted", {}) as stopped:
        raise KeyboardInterrupt
    assert cl.get_run(ok).info.status == "FINISHED"
    assert cl.get_run(ok).data.metrics == {"a": 1.0}  # NaN is not logged
    assert cl.get_run(bad).info.status == "FAILED"
    assert cl.get_run(bad).data.tags["mlflow.parentRunId"] == ok
    assert cl.get_run(stopped).info.status == "FAILED"


def test_decoded_actions_round_trip(store):
    cl, exp = store
    acts = {"ur5": np.arange(24.0).reshape(2, 3, 4)}
    q0 = {"ur5": np.ones((2, 6))}
    with T.tracked_run(cl, exp, "decoded", {}) as rid:
        T.log_decoded(cl, rid, acts, q0)
    back = T.load_decoded(cl, rid)
    assert list(back) == ["ur5"]
    np.testing.assert_array_equal(back["ur5"][0], acts["ur5"])
    np.testing.assert_array_equal(back["ur5"][1], q0["ur5"])
