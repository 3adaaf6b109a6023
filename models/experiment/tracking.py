"""MLflow tracking for xembody: the tracking store, validation metrics, and the `champion` alias.

Everything here talks to a real MLflow tracking store: by default a local one (``sqlite:///...``
with a local artifact folder), or a tracking server (``TrackingConfig(uri="http://host:5000")``,
e.g. ``mlflow server --backend-store-uri ... --artifacts-destination ... --serve-artifacts``), which
then decides where artifacts go. The Dagster layer wraps it in a resource; notebooks and the CLI
call it directly.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from assets.core.store import DEFAULT_DATA_ROOT
from models.ravla.pyfunc import MODEL_URI_TAG  # the tag the policy model's logger sets

DEFAULT_EXPERIMENT = "xembody"
CHAMPION = "champion"


@dataclass(frozen=True)
class TrackingConfig:
    """A local store (``root`` holds mlflow.db and artifacts/) or, when ``uri`` is set, that tracking URI."""

    root: Path | None = None
    uri: str = ""  # e.g. http://127.0.0.1:5000; the server's own artifact store takes the artifacts

    def __post_init__(self) -> None:
        if self.root is None and not self.uri:
            raise ValueError("TrackingConfig needs a local store folder (root) or a tracking URI (uri), got neither")

    @property
    def local(self) -> bool:
        """True for the local sqlite store under ``root``."""
        return not self.uri

    @property
    def tracking_uri(self) -> str:
        if self.uri:
            return self.uri
        return f"sqlite:///{(self.root / 'mlflow.db').resolve()}"

    @property
    def artifact_root(self) -> str | None:
        """The local store's artifact folder as a URI; None for a tracking URI (its server decides)."""
        if self.uri:
            return None
        return (self.root / "artifacts").resolve().as_uri()


MLFLOW_DIR = "mlflow"  # the tracking store's folder inside the data folder


def default_tracking_root() -> Path:
    data = os.environ.get("XEMBODY_DATA", DEFAULT_DATA_ROOT)
    return Path(os.environ.get("XEMBODY_MLFLOW", Path(data) / MLFLOW_DIR))


def client(cfg: TrackingConfig):
    """An MlflowClient on the store; a local store's database is created once (before any parallel step)."""
    import mlflow
    from mlflow.tracking import MlflowClient

    if cfg.local:
        cfg.root.mkdir(parents=True, exist_ok=True)
        (cfg.root / "artifacts").mkdir(exist_ok=True)
    mlflow.set_tracking_uri(cfg.tracking_uri)
    mlflow.set_registry_uri(cfg.tracking_uri)
    return MlflowClient(tracking_uri=cfg.tracking_uri, registry_uri=cfg.tracking_uri)


def experiment_id(cl, name: str, cfg: TrackingConfig) -> str:
    """The id of experiment ``name``, created if missing: with its artifacts under the local store's folder,
    or wherever a tracking server puts them (``--artifacts-destination``)."""
    exp = cl.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    if cfg.artifact_root is None:
        return cl.create_experiment(name)
    return cl.create_experiment(name, artifact_location=f"{cfg.artifact_root}/{name}")


@contextmanager
def tracked_run(
    cl, experiment_id: str, run_name: str, tags: Mapping[str, str], parent_run_id: str | None = None
) -> Iterator[str]:
    """Open an MLflow run and yield its id; it ends FINISHED, or FAILED if the body raises.

    No exception (not even KeyboardInterrupt) leaves a run RUNNING in the store.
    """
    tags = dict(tags)
    if parent_run_id is not None:
        tags["mlflow.parentRunId"] = parent_run_id
    run_id = cl.create_run(experiment_id, run_name=run_name, tags=tags).info.run_id
    try:
        yield run_id
    except BaseException:
        cl.set_terminated(run_id, status="FAILED")
        raise
    cl.set_terminated(run_id, status="FINISHED")


def log_metrics(cl, run_id: str, metrics: Mapping[str, float], step: int = 0) -> dict[str, float]:
    """Log the finite values of ``metrics`` at ``step`` in one batch (MLflow stores NaN, but a missing
    metric reads better in its tables than a NaN); returns what was logged."""
    import time

    from mlflow.entities import Metric

    logged = {k: float(v) for k, v in metrics.items() if np.isfinite(v)}
    if logged:
        now = int(time.time() * 1000)
        cl.log_batch(run_id, metrics=[Metric(k, v, now, int(step)) for k, v in logged.items()])
    return logged


DECODED_ARTIFACT = "policy/decoded_actions.npz"


def log_decoded(cl, run_id: str, decoded: Mapping[str, np.ndarray], q_start: Mapping[str, np.ndarray]) -> None:
    """Store a policy run's decoded target action chunks and their start states, per robot."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / Path(DECODED_ARTIFACT).name
        arrays = {f"{rb}__actions": a for rb, a in decoded.items()} | {f"{rb}__q_start": q for rb, q in q_start.items()}
        np.savez(p, **arrays)
        cl.log_artifact(run_id, str(p), str(Path(DECODED_ARTIFACT).parent))


def load_decoded(cl, run_id: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """robot -> (action chunks, start states) of a policy run, as ``log_decoded`` stored them."""
    with tempfile.TemporaryDirectory() as d:
        local = cl.download_artifacts(run_id, DECODED_ARTIFACT, d)
        with np.load(local) as z:
            robots = sorted({k.split("__")[0] for k in z.files})
            return {rb: (z[f"{rb}__actions"], z[f"{rb}__q_start"]) for rb in robots}


def log_json_artifact(cl, run_id: str, obj, name: str, artifact_path: str | None = None) -> None:
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_text(json.dumps(obj, indent=1, sort_keys=True, default=_jsonable))
        cl.log_artifact(run_id, str(p), artifact_path)


def _jsonable(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def log_figure(cl, run_id: str, fig, name: str) -> None:
    import matplotlib.pyplot as plt

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        cl.log_artifact(run_id, str(p), "plots")


@dataclass
class PromotionDecision:
    promoted: bool
    reason: str
    version: str | None = None
    previous: str | None = None


def register_version(cl, model_name: str, run_id: str, artifact_path: str = "policy") -> str:
    from mlflow.exceptions import MlflowException

    try:
        cl.get_registered_model(model_name)
    except MlflowException:
        cl.create_registered_model(model_name)
    run = cl.get_run(run_id)
    # A run that logged an MLflow model says where (MLflow 3 keeps logged models beside runs, not in them).
    source = run.data.tags.get(MODEL_URI_TAG) or f"{run.info.artifact_uri}/{artifact_path}"
    mv = cl.create_model_version(model_name, source=source, run_id=run_id)
    return mv.version


def promote_if_better(
    cl,
    model_name: str,
    run_id: str,
    executable_rate: float,
    min_executable_rate: float,
    metric: str = "target/ape",
    lower_is_better: bool = True,
    artifact_path: str = "policy",
    rate_name: str = "drake/executable_rate",
) -> PromotionDecision:
    """Give ``run_id`` the `champion` alias only if its actions are executable enough on the target
    robot *and* its target metric beats the current champion's (``champion.alias_verdict`` decides);
    the alias never moves otherwise."""
    from mlflow.exceptions import MlflowException

    from models.experiment.champion import alias_verdict, gate_passes

    if not gate_passes(executable_rate, min_executable_rate):  # decided without asking the store
        verdict = alias_verdict(run_id, executable_rate, min_executable_rate, None, rate_name=rate_name)
        return PromotionDecision(False, verdict.reason)
    mine = cl.get_run(run_id).data.metrics.get(metric)
    try:
        current = cl.get_model_version_by_alias(model_name, CHAMPION)
    except MlflowException:
        current = None
    theirs = cl.get_run(current.run_id).data.metrics.get(metric) if current is not None else None
    previous = current.version if current is not None else None
    verdict = alias_verdict(
        run_id, executable_rate, min_executable_rate, mine, previous, theirs, metric, lower_is_better, rate_name
    )
    if not verdict.move:
        # A candidate without a finite metric is turned away before the champion is named.
        named = previous if mine is not None and np.isfinite(mine) else None
        return PromotionDecision(False, verdict.reason, previous=named)
    version = register_version(cl, model_name, run_id, artifact_path)
    cl.set_registered_model_alias(model_name, CHAMPION, version)
    return PromotionDecision(True, verdict.reason, version, previous)


POLICY_TAG = "xembody.kind"
METHOD_TAG = "xembody.method"
TABLE_TAG = "xembody.table"  # "baselines" | "ablations" | "both"
SEED_TAG = "xembody.seed"
REFERENCE_TAG = "xembody.reference"  # "reference" (nothing learned) or "bound" (sees the truth): never best or champion
PROPOSED = "Proposed Method"


# The curation comparison (models.experiment.curation_payoff): one run per arm x seed, under its own parent.
CURATION_ARM_TAG = "xembody.curation_arm"  # CURATED_ARM | MIXED_ARM
CURATED_ARM, MIXED_ARM = "curated", "mixed"
CURATION_ARMS = (CURATED_ARM, MIXED_ARM)
# POLICY_TAG of an arm run: not "policy", so Tables 1 and 2, the Drake validation and the champion never read it.
CURATION_RUN = "curation_arm"
CURATION_PARENT = "curation_parent"


def _runs_of_kind(cl, experiment: str, kind: str, run_ids: list[str] | None):
    """The runs tagged ``POLICY_TAG = kind``: those of ``run_ids``, or by default those of the latest parent run."""
    exp = cl.get_experiment_by_name(experiment)
    if exp is None:
        raise KeyError(f"no MLflow experiment named '{experiment}'")
    runs = cl.search_runs([exp.experiment_id], filter_string=f"tags.`{POLICY_TAG}` = '{kind}'", max_results=5000)
    if run_ids is not None:
        wanted = set(run_ids)
        runs = [r for r in runs if r.info.run_id in wanted]
    elif runs:  # default: the latest materialization (one parent run) only
        latest = max(runs, key=lambda r: r.info.start_time).data.tags.get("mlflow.parentRunId")
        runs = [r for r in runs if r.data.tags.get("mlflow.parentRunId") == latest]
    return runs


def policy_runs(cl, experiment: str, run_ids: list[str] | None = None):
    return _runs_of_kind(cl, experiment, "policy", run_ids)


def curation_arm_values(
    cl, experiment: str, metrics: list[str], run_ids: list[str] | None = None
) -> tuple[str | None, dict[str, dict[str, dict[int, float]]]]:
    """(the method, {arm: {metric: {seed: value}}}) of the curation comparison's arm runs: those of
    ``run_ids``, by default the latest comparison's. The method is None when there is no run.

    Raises:
        ValueError: the runs are of more than one method (``run_ids`` mixes two comparisons).
    """
    runs = _runs_of_kind(cl, experiment, CURATION_RUN, run_ids)
    methods = sorted({r.data.tags.get(METHOD_TAG, "?") for r in runs})
    if len(methods) > 1:
        raise ValueError(
            f"curation comparison runs of several methods ({', '.join(methods)}): pass one comparison's runs"
        )
    out: dict[str, dict[str, dict[int, float]]] = {}
    for r in runs:
        arm, seed = r.data.tags.get(CURATION_ARM_TAG), r.data.tags.get(SEED_TAG)
        if arm is None or seed is None:
            continue
        row = out.setdefault(arm, {})
        for m in metrics:
            if m in r.data.metrics:
                row.setdefault(m, {})[int(seed)] = float(r.data.metrics[m])
    return (methods[0] if methods else None), out


def policy_metric_values(cl, experiment: str, metrics: list[str], run_ids: list[str] | None = None) -> dict[str, dict]:
    """{table: {method: {metric: {seed: value}}}} from the policy runs of an experiment."""
    runs = policy_runs(cl, experiment, run_ids)
    out: dict[str, dict] = {"baselines": {}, "ablations": {}}
    for r in runs:
        method = r.data.tags.get(METHOD_TAG)
        seed = r.data.tags.get(SEED_TAG)
        if method is None or seed is None:
            continue
        tables = (
            {"baselines", "ablations"}
            if r.data.tags.get(TABLE_TAG) == "both"
            else {r.data.tags.get(TABLE_TAG, "baselines")}
        )
        for t in tables:
            row = out.setdefault(t, {}).setdefault(method, {})
            for m in metrics:
                if m in r.data.metrics:
                    row.setdefault(m, {})[int(seed)] = float(r.data.metrics[m])
    return out
