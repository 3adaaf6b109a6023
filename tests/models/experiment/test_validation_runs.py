"""``log_recorded_validation``: recorded actions replayed in Drake, logged as one MLflow run."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from models.experiment import tracking as T
from models.experiment.validation_runs import RECORDED_VALIDATION_FILE, log_recorded_validation
from sim_eval.robots.registry import get_spec


class Client:
    """The few MlflowClient calls a tracked run with metrics and artifacts makes."""

    def __init__(self):
        self.runs: dict[str, dict] = {}

    def create_run(self, experiment_id, run_name=None, tags=None):
        rid = f"run{len(self.runs)}"
        self.runs[rid] = {"name": run_name, "tags": dict(tags or {}), "metrics": {}, "artifacts": [], "status": None}
        return SimpleNamespace(info=SimpleNamespace(run_id=rid))

    def log_batch(self, rid, metrics=()):
        self.runs[rid]["metrics"] |= {m.key: m.value for m in metrics}

    def log_artifact(self, rid, local_path, artifact_path=None):
        self.runs[rid]["artifacts"].append((artifact_path, Path(local_path).name))

    def set_terminated(self, rid, status="FINISHED"):
        self.runs[rid]["status"] = status


def _episode(uid: str, robot: str, ticks: int = 8, dof: int = 7):
    home = np.array(get_spec("panda").home_q) if robot == "panda" else np.zeros(dof)
    state = np.tile(home, (ticks, 1))
    action = np.column_stack([state, np.zeros(ticks)])  # hold the start pose, gripper open
    return SimpleNamespace(uid=uid, robot=robot, features={OBS_STATE: state, ACTION: action}, state_names=())


def test_one_run_with_metrics_report_and_plot_and_the_unregistered_robot_skipped():
    cl = Client()
    episodes = [_episode("panda/ep0", "panda"), _episode("robby/ep0", "robby")]
    rec = log_recorded_validation(cl, "1", "recorded-data/tiny", episodes, 4, "v1", tags={"dagster.run_id": "d"})
    (rid,) = cl.runs
    run = cl.runs[rid]
    assert rec.run_id == rid and run["name"] == "recorded-data/tiny" and run["status"] == "FINISHED"
    assert run["tags"] == {T.POLICY_TAG: "recorded_validation", "xembody.dataset_version": "v1", "dagster.run_id": "d"}
    assert rec.robots == ("panda",)
    assert list(rec.skipped) == ["robby/ep0"] and rec.skipped["robby/ep0"].startswith("unregistered_robot")
    assert rec.metrics["drake/chunks"] == 2  # 8 ticks in chunks of 4
    assert "drake/executable_rate" in rec.metrics and "drake/panda/executable_rate" in rec.metrics
    assert run["metrics"] == {k: v for k, v in rec.metrics.items() if np.isfinite(v)}
    assert set(rec.report) == {"dataset_version", "chunk_size", "metrics", "episodes", "skipped"}
    assert rec.report["chunk_size"] == 4 and list(rec.report["episodes"]) == ["panda/ep0"]
    assert run["artifacts"] == [(None, RECORDED_VALIDATION_FILE), ("plots", "recorded_validation.png")]
