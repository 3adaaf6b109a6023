"""Dagster resources: where the project keeps its data, and which dataset profile it builds."""

from __future__ import annotations

import os
from pathlib import Path

from dagster import ConfigurableResource

from assets.generator.profiles import Profile, get_profile


def default_data_dir() -> str:
    return os.environ.get("XEMBODY_DATA", str(Path.cwd() / "data"))


class StorageResource(ConfigurableResource):
    """Root of the project's data (a local folder; an object-store URI is the scale-out seam)."""

    root: str = ""

    def path(self, *parts: str) -> Path:
        base = Path(self.root or default_data_dir())
        return base.joinpath(*parts)


class DatasetResource(ConfigurableResource):
    """The built-in dataset profile (tiny / small / paper) and its seed."""

    profile: str = ""  # empty: $XEMBODY_PROFILE, else "small"
    seed: int = 0

    def get(self) -> Profile:
        return get_profile(self.profile or os.environ.get("XEMBODY_PROFILE", "small")).with_overrides(seed=self.seed)


class MlflowResource(ConfigurableResource):
    """The MLflow tracking store: sqlite database and local artifacts under ``<data>/mlflow``."""

    root: str = ""
    experiment: str = "xembody"

    def config(self):
        from sim_eval.tracking import TrackingConfig, default_tracking_root

        return TrackingConfig(Path(self.root) if self.root else default_tracking_root())

    def client(self):
        from sim_eval.tracking import client

        return client(self.config())

    def experiment_id(self, cl) -> str:
        from sim_eval.tracking import experiment_id

        return experiment_id(cl, self.experiment, self.config())
