"""The training-free retrieval + retargeting baseline in closed loop.

At an empty queue the controller scores every source-platform train window against what the robot
observes now (the instruction's words, the tool position in reach units, the embodiment descriptor;
``retrieval_retarget.scores``), retargets the best item's action chunk onto the robot from its current
joint state (``sim_eval.retarget``), and with the gate on takes the first of the top-k whose retargeted
motion validates in Drake, exactly as ``retrieval_retarget.evaluate`` does for a recorded window. It
then plays the chunk one row per call. The whole memory is searched (the offline evaluation draws a
random 80 % per seed; a closed-loop scene has no seed of its own).
"""

from __future__ import annotations

import numpy as np

from assets.windows.windowing import WindowConfig
from models.baselines.retrieval_retarget import (
    Item,
    RetrievalConfig,
    Vocabulary,
    make_items,
    position_feature,
    retarget_from,
    scores,
    unit,
)
from sim_eval.robots.descriptor import descriptor_for


class RetargetController:
    """See the module docstring. ``memory`` are the items of the source robots' train windows."""

    needs_camera = False

    def __init__(self, memory: list[Item], vocab: Vocabulary, robot: str, cfg: RetrievalConfig, wcfg: WindowConfig):
        if not memory:
            raise ValueError("retargeting in closed loop needs a non-empty memory of source train windows")
        self.memory, self.vocab, self.robot, self.cfg, self.wcfg = memory, vocab, robot, cfg, wcfg
        self.emb = unit(descriptor_for(robot).to_vector().astype(float))
        self.queue: list[np.ndarray] = []

    @classmethod
    def of(cls, episodes, meta: dict[str, dict], robot: str, cfg: RetrievalConfig | None = None, wcfg=None):
        cfg = cfg or RetrievalConfig()
        vocab = Vocabulary([m["instruction"] for m in meta.values()])
        return cls(make_items(episodes, meta, vocab, cfg.memory_stride), vocab, robot, cfg, wcfg or WindowConfig())

    def reset(self) -> None:
        self.queue = []

    def chunk(self, state: np.ndarray, ee_xyz: np.ndarray, instruction: str) -> np.ndarray:
        """(C, action_dim) the retargeted chunk, as retargeted (before the validator's repair)."""
        query = Item(self.robot, "query", 0, self.vocab.vector(instruction), position_feature(self.robot, ee_xyz),
                     self.emb, None, None)  # fmt: skip
        order = np.argsort(-scores(query, self.memory, self.cfg))[: self.cfg.top_k if self.cfg.gate else 1]
        first = None
        for i in order:  # the gate: the first (highest-scoring) item executable on this robot wins
            res = retarget_from(np.asarray(state, float), self.robot, self.memory[int(i)], self.wcfg)
            first = first if first is not None else res
            if not self.cfg.gate or res.raw_executable:
                return res.actions
        return first.actions

    def select_action(self, observation) -> np.ndarray:
        if not self.queue:
            state = np.asarray(observation["observation.state"], float).reshape(-1)
            pose = np.asarray(observation["observation.ee_pose"], float).reshape(-1)
            self.queue = list(self.chunk(state, pose[:3], str(observation["task"])))
        return self.queue.pop(0)
