"""The logged policy model as a robot calls it: raw rows in, action chunks in the robot's units out.

``models.ravla.pyfunc.log_policy_model`` names this module as the MLflow pyfunc loader of the model it
logs, so ``mlflow.pyfunc.load_model`` and ``mlflow models serve`` build a :class:`RobotPolicy` from the
model's data folder (the policy folder and the encoders' copies; nothing downloads). A prediction
checks and completes the raw rows (``models.deploy.observation``), runs the frozen encoders on the
frames and instructions (instruction features cached per text), and hands the feature rows to the
policy engine (``models.ravla.pyfunc.predict_frame``), which returns ``actions`` (as decoded) and
``actions_clipped`` (clipped to the joint limits) per row. ``last_timing`` says where the time went.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE

from models.deploy.encoders import Encoders, load_encoders
from models.deploy.observation import Observation, feature_row, parse_observations
from models.ravla.pyfunc import ENCODERS, MODEL_DATA, POLICY, PolicyFolder
from models.ravla.windows import PolicyInputError

TEXT_CACHE_SIZE = 512  # instructions whose features a model keeps (a robot repeats its instruction every tick)


class RobotInputError(PolicyInputError, MlflowException):
    """A bad raw row, as the pyfunc face raises it: a ``PolicyInputError`` to Python callers, and an
    ``MlflowException`` (INVALID_PARAMETER_VALUE) so that ``mlflow models serve`` answers 400 with the
    message rather than 500 "unexpected error"."""

    def __init__(self, message: str):
        MlflowException.__init__(self, message, error_code=INVALID_PARAMETER_VALUE)


class RobotPolicy:
    """The policy engine behind the bundled encoders: ``predict`` raw rows (see the module docstring)."""

    def __init__(self, policy: PolicyFolder, encoders: Encoders):
        self.policy = policy
        self.encoders = encoders
        self.last_timing: dict[str, float] = {}
        self._text: OrderedDict[str, np.ndarray] = OrderedDict()
        # one prediction at a time: the Drake kinematics (forward kinematics, Jacobians, IK) mutate a
        # shared context, and a server may call from several threads
        self._lock = threading.Lock()

    @classmethod
    def load(cls, data_dir: Path, warm_up: bool = True) -> RobotPolicy:
        """The model of a data folder (``MODEL_DATA``: ``POLICY`` and ``ENCODERS``); ``warm_up``: load the
        encoders' weights now rather than on the first request."""
        data_dir = Path(data_dir)
        if not (data_dir / POLICY).is_dir():
            raise FileNotFoundError(f"{data_dir}: no '{POLICY}' folder; not a robot policy model's data folder")
        out = cls(PolicyFolder.load(data_dir / POLICY), load_encoders(data_dir / ENCODERS))
        if warm_up:
            out.encoders.warm_up()
        return out

    @classmethod
    def from_model_dir(cls, model_dir: Path, warm_up: bool = True) -> RobotPolicy:
        """The model of a local MLflow model folder (the one holding ``MLmodel``)."""
        from mlflow.models import Model

        model_dir = Path(model_dir)
        if not (model_dir / "MLmodel").is_file():
            raise FileNotFoundError(f"{model_dir}: no MLmodel file; not an MLflow model folder")
        data = Model.load(str(model_dir / "MLmodel")).flavors.get("python_function", {}).get("data", MODEL_DATA)
        return cls.load(model_dir / data, warm_up)

    @property
    def robots(self) -> list[str]:
        """The robots this model has embodiment prompts for."""
        return sorted(self.policy.prompts)

    @property
    def chunk_size(self) -> int:
        return int(self.policy.cfg.chunk_size)

    def text_features(self, texts: list[str]) -> np.ndarray:
        """(len(texts), 384) instruction features, each text encoded once while it stays in the cache."""
        new = list(dict.fromkeys(t for t in texts if t not in self._text))
        if new:
            for t, f in zip(new, self.encoders.text.encode(new)):
                self._text[t] = f
        for t in texts:
            self._text.move_to_end(t)
        while len(self._text) > TEXT_CACHE_SIZE:
            self._text.popitem(last=False)
        return np.stack([self._text[t] for t in texts]) if texts else np.zeros((0, self.encoders.text.dim))

    def observations(self, df) -> list[Observation]:
        """The checked, completed raw rows of ``df`` (``models.deploy.observation.parse_observations``)."""
        return parse_observations(df, self.policy.stats, self.policy.prompts)

    def features(self, obs: list[Observation]):
        """The engine's feature rows (a DataFrame) of checked observations; times the encoders."""
        import pandas as pd

        t0 = time.perf_counter()
        frames = [o.frame for o in obs]
        image = self.encoders.image.encode(frames)
        text = self.text_features([o.instruction for o in obs])
        from models.encoders.scene import without_robot

        kp = self.encoders.keypoints.encode(
            [without_robot([o.frame], o.robot, o.state[None], None, o.calibration)[0] for o in obs]
        )
        t1 = time.perf_counter()
        rows = [feature_row(o, image[i], text[i], kp[i], self.policy.stats) for i, o in enumerate(obs)]
        self.last_timing = {"encoders": t1 - t0, "features": time.perf_counter() - t1}
        return pd.DataFrame(rows)

    def predict_chunks(self, df) -> dict[str, list]:
        """``{"actions": [...], "actions_clipped": [...]}``, one (C, action_dim) chunk per raw row.
        ``last_timing`` (seconds): ``inputs`` (checking rows, decoding frames, forward kinematics),
        ``encoders`` (image, text, colour keypoints), ``features`` (scene and motion vectors),
        ``policy`` (the engine, decoding included) and ``total``."""
        with self._lock:
            t0 = time.perf_counter()
            obs = self.observations(df)
            t1 = time.perf_counter()
            feats = self.features(obs)
            timing = dict(self.last_timing)
            t2 = time.perf_counter()
            out = self.policy.predict(feats)
            t3 = time.perf_counter()
            self.last_timing = {"inputs": t1 - t0, **timing, "policy": t3 - t2, "total": t3 - t0}
            return out

    def predict(self, model_input, params=None):
        """The pyfunc face: a DataFrame of ``actions`` and ``actions_clipped``; a bad row raises
        ``RobotInputError``."""
        import pandas as pd

        try:
            return pd.DataFrame(self.predict_chunks(model_input))
        except RobotInputError:
            raise
        except PolicyInputError as exc:
            raise RobotInputError(str(exc)) from None


def _load_pyfunc(data_path: str, model_config=None) -> RobotPolicy:
    """MLflow's loader-module entry point (``mlflow.pyfunc.load_model``, ``mlflow models serve``)."""
    return RobotPolicy.load(Path(data_path))
