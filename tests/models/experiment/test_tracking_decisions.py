"""Tracking decisions without a database: an in-memory stand-in for the few MlflowClient calls used.

The champion alias (``promote_if_better``) is decided on its boundaries here: the executable
rate exactly at the threshold, a tie with the champion, either metric direction, a champion
without the metric. ``test_tracking.py`` runs the same logic against a real sqlite store.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from mlflow.exceptions import MlflowException

from models.experiment import tracking as T


class FakeClient:
    """Runs, experiments, a model registry with aliases, and artifacts copied into a folder."""

    def __init__(self, artifacts: Path | None = None):
        self.runs: dict[str, SimpleNamespace] = {}
        self.experiments: dict[str, str] = {}
        self.models: dict[str, list[SimpleNamespace]] = {}
        self.aliases: dict[tuple[str, str], str] = {}
        self.artifacts = artifacts
        self.logged: list[tuple[str, str, str | None]] = []
        self.created_experiments: list[tuple[str, str]] = []

    # runs
    def add_run(self, metrics=None, tags=None, start=0, run_id=None) -> str:
        rid = run_id or f"run{len(self.runs)}"
        info = SimpleNamespace(run_id=rid, start_time=start, artifact_uri=f"file:///art/{rid}", status="RUNNING")
        self.runs[rid] = SimpleNamespace(
            info=info, data=SimpleNamespace(metrics=dict(metrics or {}), tags=dict(tags or {}))
        )
        return rid

    def get_run(self, rid):
        return self.runs[rid]

    def create_run(self, experiment_id, run_name=None, tags=None):
        return self.runs[self.add_run(tags=tags)]

    def set_terminated(self, rid, status):
        self.runs[rid].info.status = status

    def log_metric(self, rid, key, value):
        self.runs[rid].data.metrics[key] = value

    def log_batch(self, rid, metrics=()):
        for m in metrics:
            self.runs[rid].data.metrics[m.key] = m.value

    def search_runs(self, experiment_ids, filter_string="", max_results=1000):
        assert filter_string == "tags.`xembody.kind` = 'policy'" and max_results == 5000
        return [r for r in self.runs.values() if r.data.tags.get(T.POLICY_TAG) == "policy"]

    # experiments
    def get_experiment_by_name(self, name):
        eid = self.experiments.get(name)
        return None if eid is None else SimpleNamespace(experiment_id=eid)

    def create_experiment(self, name, artifact_location=None):
        self.experiments[name] = f"exp{len(self.experiments)}"
        self.created_experiments.append((name, artifact_location))
        return self.experiments[name]

    # registry
    def get_registered_model(self, name):
        if name not in self.models:
            raise MlflowException(f"no model {name}")
        return name

    def create_registered_model(self, name):
        self.models[name] = []

    def create_model_version(self, name, source, run_id):
        mv = SimpleNamespace(version=str(len(self.models[name]) + 1), source=source, run_id=run_id)
        self.models[name].append(mv)
        return mv

    def set_registered_model_alias(self, name, alias, version):
        self.aliases[(name, alias)] = version

    def get_model_version_by_alias(self, name, alias):
        if (name, alias) not in self.aliases:
            raise MlflowException(f"no alias {alias}")
        return self.models[name][int(self.aliases[(name, alias)]) - 1]

    # artifacts
    def log_artifact(self, rid, local_path, artifact_path=None):
        self.logged.append((rid, Path(local_path).name, artifact_path))
        if self.artifacts is not None:
            dest = self.artifacts / rid / (artifact_path or "")
            dest.mkdir(parents=True, exist_ok=True)
            (dest / Path(local_path).name).write_bytes(Path(local_path).read_bytes())

    def download_artifacts(self, rid, path, dst):
        return str(self.artifacts / rid / path)


def champion(cl: FakeClient, model="pol") -> str | None:
    v = cl.aliases.get((model, T.CHAMPION))
    return None if v is None else cl.models[model][int(v) - 1].run_id


# --- promotion ----------------------------------------------------------------------------------------
def test_executable_rate_exactly_at_the_threshold_promotes():
    cl = FakeClient()
    rid = cl.add_run({"target/ape": 0.3})
    d = T.promote_if_better(cl, "pol", rid, executable_rate=0.8, min_executable_rate=0.8)
    assert d.promoted and d.version == "1" and d.previous is None
    assert d.reason == "target/ape 0.3000, executable rate 0.800"
    assert champion(cl) == rid
    assert cl.models["pol"][0].source == f"file:///art/{rid}/policy"


def test_executable_rate_just_below_or_not_finite_never_promotes():
    cl = FakeClient()
    rid = cl.add_run({"target/ape": 0.1})
    d = T.promote_if_better(cl, "pol", rid, executable_rate=0.7999, min_executable_rate=0.8)
    assert not d.promoted and d.reason == "drake/executable_rate 0.800 < required 0.800"
    assert d.version is None and d.previous is None
    for bad in (math.nan, math.inf, -math.inf):
        assert not T.promote_if_better(cl, "pol", rid, bad, 0.0).promoted
    assert champion(cl) is None and "pol" not in cl.models


def test_a_tie_with_the_champion_does_not_move_the_alias():
    cl = FakeClient()
    first = cl.add_run({"target/ape": 0.25})
    assert T.promote_if_better(cl, "pol", first, 1.0, 0.5).promoted
    tie = cl.add_run({"target/ape": 0.25})
    d = T.promote_if_better(cl, "pol", tie, 1.0, 0.5)
    assert not d.promoted and d.previous == "1"
    assert d.reason == "target/ape 0.2500 does not beat champion v1 (0.2500)"
    assert champion(cl) == first and len(cl.models["pol"]) == 1  # no version registered for a loser
    better = cl.add_run({"target/ape": 0.2499})
    d = T.promote_if_better(cl, "pol", better, 1.0, 0.5)
    assert d.promoted and (d.version, d.previous) == ("2", "1") and champion(cl) == better


def test_higher_is_better_metrics_flip_the_comparison():
    cl = FakeClient()
    low = cl.add_run({"target/rcs": 0.4})
    assert T.promote_if_better(cl, "pol", low, 1.0, 0.5, metric="target/rcs", lower_is_better=False).promoted
    lower = cl.add_run({"target/rcs": 0.3})
    assert not T.promote_if_better(cl, "pol", lower, 1.0, 0.5, metric="target/rcs", lower_is_better=False).promoted
    tie = cl.add_run({"target/rcs": 0.4})
    assert not T.promote_if_better(cl, "pol", tie, 1.0, 0.5, metric="target/rcs", lower_is_better=False).promoted
    higher = cl.add_run({"target/rcs": 0.5})
    d = T.promote_if_better(cl, "pol", higher, 1.0, 0.5, metric="target/rcs", lower_is_better=False)
    assert d.promoted and champion(cl) == higher


def test_a_run_without_a_finite_metric_is_not_promoted():
    cl = FakeClient()
    for metrics in ({}, {"target/ape": math.nan}, {"target/ape": math.inf}, {"other": 0.1}):
        rid = cl.add_run(metrics)
        d = T.promote_if_better(cl, "pol", rid, 1.0, 0.5)
        assert not d.promoted and d.reason == f"run {rid} has no finite 'target/ape' metric"
    assert champion(cl) is None


def test_a_champion_without_the_metric_is_replaced():
    cl = FakeClient()
    old = cl.add_run({"other": 1.0})
    T.promote_if_better(cl, "pol", old, 1.0, 0.5, metric="other")
    new = cl.add_run({"target/ape": 9.0})
    d = T.promote_if_better(cl, "pol", new, 1.0, 0.5)
    assert d.promoted and d.previous == "1" and champion(cl) == new


def test_register_version_creates_the_model_once_and_uses_the_artifact_path():
    cl = FakeClient()
    rid = cl.add_run()
    assert T.register_version(cl, "m", rid, "weights") == "1"
    assert T.register_version(cl, "m", rid) == "2"
    assert [mv.source for mv in cl.models["m"]] == [f"file:///art/{rid}/weights", f"file:///art/{rid}/policy"]
    assert all(mv.run_id == rid for mv in cl.models["m"])


# --- which runs make the tables -------------------------------------------------------------------------------
def policy(cl, method, seed, parent, start, table="baselines", **metrics):
    tags = {T.POLICY_TAG: "policy", T.METHOD_TAG: method, T.SEED_TAG: str(seed), "mlflow.parentRunId": parent}
    if table is not None:
        tags[T.TABLE_TAG] = table
    return cl.add_run(metrics, tags, start)


def test_policy_runs_default_to_the_latest_parent():
    cl = FakeClient()
    cl.experiments["e"] = "exp0"
    old = policy(cl, "A", 0, "p1", start=10)
    new1 = policy(cl, "A", 0, "p2", start=20)
    new2 = policy(cl, "B", 0, "p2", start=5)  # older than the p1 run, but its parent made the newest run
    cl.add_run({}, {T.POLICY_TAG: "other", "mlflow.parentRunId": "p3"}, start=99)  # not a policy run
    assert [r.info.run_id for r in T.policy_runs(cl, "e")] == [new1, new2]
    assert [r.info.run_id for r in T.policy_runs(cl, "e", run_ids=[old, new2])] == [old, new2]
    assert T.policy_runs(cl, "e", run_ids=[]) == []
    with pytest.raises(KeyError, match="no MLflow experiment named 'missing'"):
        T.policy_runs(cl, "missing")
    empty = FakeClient()
    empty.experiments["e"] = "exp0"
    assert T.policy_runs(empty, "e") == []


def test_policy_metric_values_tables_seeds_and_missing_tags():
    cl = FakeClient()
    cl.experiments["e"] = "exp0"
    policy(cl, "BC", 0, "p", 1, **{"target/ape": 0.5})
    policy(cl, "BC", 1, "p", 2, table=None, **{"target/ape": 0.7, "target/rcs": 0.1})  # no table tag: baselines
    policy(cl, "Ours", 3, "p", 3, table="both", **{"target/ape": 0.25})
    policy(cl, "NoGate", 3, "p", 4, table="ablations", **{"target/ape": 0.35})
    cl.add_run({"target/ape": 1.0}, {T.POLICY_TAG: "policy", T.SEED_TAG: "0", "mlflow.parentRunId": "p"}, 5)
    cl.add_run({"target/ape": 1.0}, {T.POLICY_TAG: "policy", T.METHOD_TAG: "X", "mlflow.parentRunId": "p"}, 6)
    out = T.policy_metric_values(cl, "e", ["target/ape", "target/rcs"])
    assert out == {
        "baselines": {
            "BC": {"target/ape": {0: 0.5, 1: 0.7}, "target/rcs": {1: 0.1}},
            "Ours": {"target/ape": {3: 0.25}},
        },
        "ablations": {"Ours": {"target/ape": {3: 0.25}}, "NoGate": {"target/ape": {3: 0.35}}},
    }
    empty = FakeClient()
    empty.experiments["e"] = "exp0"
    assert T.policy_metric_values(empty, "e", ["m"]) == {"baselines": {}, "ablations": {}}


# --- runs, metrics, artifacts ------------------------------------------------------------------------------
def test_tracked_run_ends_finished_or_failed():
    cl = FakeClient()
    with T.tracked_run(cl, "exp0", "ok", {"k": "v"}, parent_run_id="parent") as rid:
        assert cl.runs[rid].info.status == "RUNNING"
    assert cl.runs[rid].info.status == "FINISHED"
    assert cl.runs[rid].data.tags == {"k": "v", "mlflow.parentRunId": "parent"}
    with pytest.raises(KeyboardInterrupt), T.tracked_run(cl, "exp0", "stop", {}) as stopped:
        raise KeyboardInterrupt
    assert cl.runs[stopped].info.status == "FAILED" and cl.runs[stopped].data.tags == {}


def test_log_metrics_keeps_only_finite_values():
    cl = FakeClient()
    rid = cl.add_run()
    logged = T.log_metrics(cl, rid, {"a": 1, "b": math.nan, "c": -math.inf, "d": np.float32(2.5)})
    assert logged == {"a": 1.0, "d": 2.5} and cl.runs[rid].data.metrics == logged
    assert all(type(v) is float for v in logged.values())


def test_json_artifact_is_sorted_and_converts_numpy(tmp_path):
    cl = FakeClient(tmp_path)
    rid = cl.add_run()
    T.log_json_artifact(cl, rid, {"b": np.float64(0.5), "a": np.arange(3), "c": np.int64(4)}, "x.json", "reports")
    text = (tmp_path / rid / "reports" / "x.json").read_text()
    assert json.loads(text) == {"a": [0, 1, 2], "b": 0.5, "c": 4}
    assert text.index('"a"') < text.index('"b"') and text.startswith('{\n "a"')  # sorted, indent 1
    T.log_json_artifact(cl, rid, {"k": 1}, "top.json")
    assert cl.logged[-1] == (rid, "top.json", None)
    with pytest.raises(TypeError):
        T.log_json_artifact(cl, rid, {"s": {1, 2}}, "bad.json")


def test_decoded_round_trip_keeps_robots_apart(tmp_path):
    cl = FakeClient(tmp_path)
    rid = cl.add_run()
    acts = {"ur5": np.ones((2, 3, 7)), "so101": np.zeros((1, 3, 6))}
    q0 = {"ur5": np.full((2, 6), 0.5), "so101": np.full((1, 5), -0.5)}
    T.log_decoded(cl, rid, acts, q0)
    assert cl.logged == [(rid, "decoded_actions.npz", "policy")]
    back = T.load_decoded(cl, rid)
    assert list(back) == ["so101", "ur5"]
    for rb in acts:
        np.testing.assert_array_equal(back[rb][0], acts[rb])
        np.testing.assert_array_equal(back[rb][1], q0[rb])


def test_figure_is_logged_under_plots(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cl = FakeClient(tmp_path)
    rid = cl.add_run()
    fig, _ = plt.subplots()
    T.log_figure(cl, rid, fig, "f.png")
    assert cl.logged == [(rid, "f.png", "plots")]
    assert (tmp_path / rid / "plots" / "f.png").read_bytes()[:4] == b"\x89PNG"
    assert not plt.fignum_exists(fig.number)  # closed after saving


def test_experiment_is_created_once_with_its_artifact_folder(tmp_path):
    cfg = T.TrackingConfig(tmp_path)
    cl = FakeClient()
    eid = T.experiment_id(cl, "xp", cfg)
    assert T.experiment_id(cl, "xp", cfg) == eid
    assert cl.created_experiments == [("xp", f"{cfg.artifact_root}/xp")]


def test_tracking_config_and_default_root(tmp_path, monkeypatch):
    cfg = T.TrackingConfig(tmp_path / "ml")
    assert cfg.tracking_uri == f"sqlite:///{(tmp_path / 'ml' / 'mlflow.db').resolve()}"
    assert cfg.artifact_root == (tmp_path / "ml" / "artifacts").resolve().as_uri()
    monkeypatch.delenv("XEMBODY_MLFLOW", raising=False)
    monkeypatch.delenv("XEMBODY_DATA", raising=False)
    assert T.default_tracking_root() == Path("data") / "mlflow"
    monkeypatch.setenv("XEMBODY_DATA", str(tmp_path / "d"))
    assert T.default_tracking_root() == tmp_path / "d" / "mlflow"
    monkeypatch.setenv("XEMBODY_MLFLOW", str(tmp_path / "m"))
    assert T.default_tracking_root() == tmp_path / "m"


def test_client_prepares_the_folders_and_points_mlflow_at_the_store(tmp_path, monkeypatch):
    import mlflow
    import mlflow.tracking

    seen = {}
    monkeypatch.setattr(mlflow, "set_tracking_uri", lambda uri: seen.setdefault("tracking", uri))
    monkeypatch.setattr(mlflow, "set_registry_uri", lambda uri: seen.setdefault("registry", uri))
    monkeypatch.setattr(mlflow.tracking, "MlflowClient", lambda **kw: SimpleNamespace(**kw))
    cfg = T.TrackingConfig(tmp_path / "a" / "b")
    cl = T.client(cfg)
    assert (tmp_path / "a" / "b" / "artifacts").is_dir()
    assert seen == {"tracking": cfg.tracking_uri, "registry": cfg.tracking_uri}
    assert cl.tracking_uri == cfg.tracking_uri and cl.registry_uri == cfg.tracking_uri
    T.client(cfg)  # the folders may exist already
