"""Drake-validated compatibility of a retrieved experience with the body that would execute it.

A memory item is compatible with a query window when its action chunk, retargeted from the
item's robot onto the query's robot through end-effector space (``sim_eval.retarget``) and
starting from the query's state, reaches every tool target and passes validation as it is
(before any repair). The same oracle supervises the gate in training (a positive is a retrieved
item that validates) and scores RCS on the targets (with the task-family ground truth, which
only evaluation reads). Answers are cached on disk by the pair of windows, so re-materializing
an unchanged experiment calls Drake for nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.core.files import atomic_write_bytes
from models.ravla.windows import EpisodeTensors


class CompatibilityOracle:
    def __init__(self, chunk_size: int, cache_path: Path | None = None):
        self.chunk_size = chunk_size
        self.cache_path = cache_path
        self.cache: dict[str, bool] = {}
        self.calls = 0  # Drake retargets actually run (cache misses)
        if cache_path is not None and cache_path.is_file():
            try:
                self.cache = {k: bool(v) for k, v in json.loads(cache_path.read_text()).items()}
            except (json.JSONDecodeError, AttributeError) as exc:
                raise ValueError(
                    f"{cache_path}: unreadable compatibility cache ({exc}); delete it to recompute"
                ) from exc

    def key(self, query: EpisodeTensors, q_start: int, item: EpisodeTensors, i_start: int) -> str:
        return f"{query.uid}@{q_start}|{item.uid}@{i_start}|C{self.chunk_size}"

    def __call__(self, query: EpisodeTensors, q_start: int, item: EpisodeTensors, i_start: int) -> bool:
        from sim_eval.retarget import retarget

        k = self.key(query, q_start, item, i_start)
        if k not in self.cache:
            ticks = np.minimum(np.arange(i_start, i_start + self.chunk_size), item.n_ticks - 1)
            a_src = item.raw.features[ACTION][ticks]
            res = retarget(
                a_src,
                item.robot,
                query.robot,
                item.raw.features[OBS_STATE][i_start],
                query.raw.features[OBS_STATE][q_start],
                fit_workspace=item.robot != query.robot,
            )
            self.cache[k] = bool(not res.ik_failures and res.validation.executable)
            self.calls += 1
        return self.cache[k]

    def save(self) -> None:
        if self.cache_path is not None:
            atomic_write_bytes(self.cache_path, json.dumps(self.cache, sort_keys=True).encode())
