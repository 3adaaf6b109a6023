"""Dagster resources: where the project keeps its data, which dataset profile it builds, MLflow.

Resources hold no environment lookups of their own: ``pipelines.definitions`` binds them to
``dg.EnvVar`` (``XEMBODY_DATA``, ``XEMBODY_PROFILE``, ``XEMBODY_MLFLOW``) where those are set,
and a run may override any field in its run config (``xembody demo`` does).
"""

from __future__ import annotations

from pathlib import Path

from dagster import ConfigurableResource

from assets.generator.profiles import Profile, get_profile
from assets.windows.prepared import PreparedData


class StorageResource(ConfigurableResource):
    """Root of the project's data (a local folder, relative to the working directory unless absolute)."""

    root: str = "data"

    def path(self, *parts: str) -> Path:
        return Path(self.root or "data").resolve().joinpath(*parts)


class DatasetResource(ConfigurableResource):
    """The built-in dataset profile (tiny / small / paper), its seed, and the robots files to register."""

    profile: str = "small"
    seed: int = 0
    robots: list[str] = []  # robots YAML files added to the registry before a stage runs (docs/robots.md)

    def get(self) -> Profile:
        self.register_robots()
        return get_profile(self.profile or "small").with_overrides(seed=self.seed)

    def register_robots(self) -> None:
        from sim_eval.robots.registry import register_robots_file

        for f in self.robots:
            register_robots_file(f)


def prepared(storage: StorageResource, dataset: DatasetResource) -> PreparedData:
    """The prepared data of the configured profile (``<data>/prepared/<profile>``)."""
    return PreparedData(storage.path("prepared", dataset.get().name))


class MlflowResource(ConfigurableResource):
    """The MLflow tracking store: sqlite database and local artifacts (default ``<data>/mlflow``)."""

    root: str = "data/mlflow"
    experiment: str = "xembody"

    def config(self):
        from sim_eval.tracking import TrackingConfig

        return TrackingConfig(Path(self.root or "data/mlflow").resolve())

    def client(self):
        from sim_eval.tracking import client

        return client(self.config())

    def experiment_id(self, cl) -> str:
        from sim_eval.tracking import experiment_id

        return experiment_id(cl, self.experiment, self.config())
