"""Dagster resources: where the project keeps its data, which dataset profile it builds, MLflow.

Resources hold no environment lookups of their own: ``pipelines.definitions`` binds them to
``dg.EnvVar`` (``XEMBODY_DATA``, ``XEMBODY_PROFILE``, ``XEMBODY_MLFLOW``) where those are set,
and a run may override any field in its run config (``xembody demo`` does). Assets and checks take
``ProjectResource``, which nests ``storage`` and ``dataset``; ``project_resources`` binds the three
so that ``project`` sees what a run configures.
"""

# No ``from __future__ import annotations`` here: Dagster tells a nested resource field (ProjectResource's
# ``storage`` and ``dataset``) by its evaluated annotation.
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from dagster import ConfigurableResource
from pydantic import Field

from assets.core.store import DEFAULT_DATA_ROOT, PushResult, Store
from assets.generator.profiles import DEFAULT_PROFILE, Profile, get_profile
from assets.windows.prepared import PreparedData
from models.experiment.tracking import MLFLOW_DIR


class StorageResource(ConfigurableResource):
    """Root of the project's data: a local folder (relative to the working directory unless absolute), or an
    fsspec URI (``s3://bucket/prefix``, ``file:///mnt/share``, ...) that stages reach through a local cache
    with ``pull`` / ``push`` / ``synced`` (``assets.core.store``, docs/scale-out.md)."""

    root: str = Field(DEFAULT_DATA_ROOT, description="a local folder, or an fsspec URI such as s3://bucket/prefix")
    cache: str = Field(
        "", description="URI roots: the local working copy (empty: .xembody/cache/<protocol>/<bucket>/<prefix>)"
    )
    storage_options: dict[str, Any] = Field(
        {}, description='fsspec options of a URI root, e.g. {"endpoint_url": "http://127.0.0.1:9000"} for S3'
    )

    def store(self) -> Store:
        return Store(self.root or DEFAULT_DATA_ROOT, self.cache, self.storage_options)

    def path(self, *parts: str) -> Path:
        """The local path of ``parts``: under the root folder, or for a URI root under the cache."""
        return self.store().local(*parts)

    def uri(self, *parts: str) -> str:
        """Where ``parts`` live: the local path, or the URI under a remote root."""
        return self.store().uri(*parts)

    def pull(self, *parts: str) -> Path:
        """A URI root: bring ``parts`` (file or folder) into the cache, unchanged files skipped. Local: nothing."""
        return self.store().pull(*parts)

    def push(self, *parts: str) -> PushResult:
        """A URI root: send ``parts`` from the cache to the root, its manifest last. Local: nothing."""
        return self.store().push(*parts)

    @contextmanager
    def synced(self, *parts: str, pull: bool = True, push: bool = True) -> Iterator[Path]:
        """Pull ``parts`` before the block and push them after it (not when it raises); yields the local path."""
        with self.store().synced(*parts, pull=pull, push=push) as p:
            yield p


class DatasetResource(ConfigurableResource):
    """The built-in dataset profile (tiny / small / paper), its seed, and the robots files to register."""

    profile: str = DEFAULT_PROFILE
    seed: int | None = None  # None: the profile's own seed (small-b is small drawn with seed 1)
    robots: list[str] = []  # robots YAML files added to the registry before a stage runs (docs/robots.md)

    def register_robots_and_load_profile(self) -> Profile:
        """Register the robots files (``robots``), then return the profile, with this resource's seed if set."""
        self.register_robots()
        prof = get_profile(self.profile or DEFAULT_PROFILE)
        return prof if self.seed is None else prof.with_overrides(seed=self.seed)

    def register_robots(self) -> None:
        from sim_eval.robots.registry import register_robots_file

        for f in self.robots:
            register_robots_file(f)


class ProjectResource(ConfigurableResource):
    """The project's data as one resource: where it is kept (the nested ``storage``) and which dataset
    profile it builds (the nested ``dataset``). Assets and checks take this one resource; a Dagster UI
    user still configures ``storage`` and ``dataset`` under their own keys (``project_resources``)."""

    storage: StorageResource
    dataset: DatasetResource

    def profile(self) -> Profile:
        """The configured profile (seeded), its robots files registered first."""
        return self.dataset.register_robots_and_load_profile()

    def prepared(self) -> PreparedData:
        """The prepared data of the configured profile (``<data>/prepared/<profile>``). Under an object-store
        root it is pulled into the local cache first (unchanged files are skipped; a no-op for a local root)."""
        name = self.profile().name
        self.storage.pull("prepared", name)
        return PreparedData(self.storage.path("prepared", name))

    def publish(self, *outputs: str) -> None:
        """Push a stage's own outputs (files or folders under ``prepared/<profile>``) to an object-store root;
        a no-op for a local root. A stage pushes only what it wrote, never a folder another stage writes into."""
        name = self.profile().name
        for rel in outputs:
            self.storage.push("prepared", name, *rel.split("/"))


def project_resources(storage: dict[str, Any] | None = None, dataset: dict[str, Any] | None = None) -> dict:
    """``storage`` and ``dataset`` (fields as given, the rest at their defaults) and the ``project`` resource
    that nests them. ``storage`` and ``dataset`` stay configurable at launch under their own keys (the
    Launchpad, a sensor's or the demo's run config), and ``project`` sees what a run configures there."""
    s = StorageResource.configure_at_launch(**(storage or {}))
    d = DatasetResource.configure_at_launch(**(dataset or {}))
    return {"storage": s, "dataset": d, "project": ProjectResource(storage=s, dataset=d)}


class MlflowResource(ConfigurableResource):
    """The MLflow tracking store: a tracking server (``tracking_uri``), or by default a sqlite database and
    local artifacts under ``root`` (``<data>/mlflow``)."""

    root: str = f"{DEFAULT_DATA_ROOT}/{MLFLOW_DIR}"
    experiment: str = "xembody"
    tracking_uri: str = Field(
        "", description="an MLflow tracking server, e.g. http://mlflow:5000 (empty: the sqlite store under root)"
    )

    def config(self):
        from models.experiment.tracking import TrackingConfig

        if self.tracking_uri:
            return TrackingConfig(uri=self.tracking_uri)
        if "://" in (self.root or ""):
            raise ValueError(
                f"mlflow.root '{self.root}' is a URI, but the default store is a sqlite file in a local folder: "
                "set mlflow.tracking_uri to a tracking server instead (docs/scale-out.md)"
            )
        return TrackingConfig(Path(self.root or f"{DEFAULT_DATA_ROOT}/{MLFLOW_DIR}").resolve())

    def client(self):
        from models.experiment.tracking import client

        return client(self.config())

    def experiment_id(self, cl) -> str:
        from models.experiment.tracking import experiment_id

        return experiment_id(cl, self.experiment, self.config())


EXECUTORS = ("multiprocess", "in_process", "dask", "k8s", "celery")


def executor_def(kind: str, dask_scheduler: str = ""):
    """The Dagster executor a deployment names (``XEMBODY_EXECUTOR`` in ``pipelines.definitions``):
    ``dask`` (dagster-dask: each step a task on a ``dask.distributed`` cluster; ``dask_scheduler``, from
    ``XEMBODY_DASK_SCHEDULER``, is the scheduler's address, e.g. ``tcp://10.0.0.5:8786``, else the run config's
    ``execution.config.cluster`` applies, by default a local cluster per run), ``k8s`` (dagster-k8s: each step
    a Kubernetes Job), ``celery`` (dagster-celery: each step a task on a worker), ``multiprocess`` or
    ``in_process``; empty: None, Dagster's default (docs/scale-out.md)."""
    import dagster as dg

    if not kind:
        return None
    if kind == "multiprocess":
        return dg.multiprocess_executor
    if kind == "in_process":
        return dg.in_process_executor
    if kind == "dask":
        from pipelines.defs.dask_executor import run_scoped_dask_executor

        if dask_scheduler:
            address = {"cluster": {"existing": {"address": dask_scheduler}}}
            return run_scoped_dask_executor.configured(address, name="dask")
        return run_scoped_dask_executor
    if kind == "k8s":
        from dagster_k8s import k8s_job_executor

        return k8s_job_executor
    if kind == "celery":
        from dagster_celery import celery_executor

        return celery_executor
    raise ValueError(f"XEMBODY_EXECUTOR '{kind}': expected one of {', '.join(EXECUTORS)} (or unset)")
