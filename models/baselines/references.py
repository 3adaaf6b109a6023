"""References every experiment reports beside the learned methods, so a number reads against something.

* ``hold``: nothing learned; the robot keeps its current command for the whole chunk (a
  joint-position robot repeats its current joint state, an end-effector-delta robot commands no
  motion), the gripper as it is (its recorded opening, or the command in force where the state
  records only the joints).
* ``few_shot_ridge``: per robot, a ridge regression from [joint state, tool pose] to the chunk's
  change from ``hold``, fitted on that robot's own windows (the target robots' few-shot share): what
  a little target data buys without any transfer.
* Bounds that see the truth (never eligible as best or champion): ``mean_action`` holds each
  window's own mean action for the chunk, ``tool_ik`` decodes each window's true tool motion
  through the robot's own kinematics (what a policy that got the tool's motion exactly right
  would score after decoding).

All return normalized chunks in the unified layout, as decoded, for ``window_ape``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.windows.prepare import normalizer

RIDGE_LAMBDAS = (0.01, 0.1, 1.0, 10.0, 100.0)  # chosen per robot by leave-one-episode-out on its fit windows


def hold_chunk(e, start: int, chunk_size: int, stats: dict, width: int) -> np.ndarray:
    """(C, W) the current command held: joint position -> the current joint state (+ gripper);
    end-effector delta -> zero motion with the current gripper."""
    n_act = normalizer(stats, e.robot, e.convention, ACTION)
    native, records_gripper = _held_command(e.convention, e.raw.features[OBS_STATE][start], len(e.action_cols))
    out = np.zeros((chunk_size, width), np.float32)
    out[:, e.action_cols] = n_act.normalize(native[None], clip=False)[0]
    if not records_gripper:  # only the joints: keep the gripper command in force (the first one at tick 0)
        out[:, e.action_cols[-1]] = e.actions[max(start - 1, 0), e.action_cols[-1]]
    return out


def _held_command(convention: str, state, dims: int) -> tuple[np.ndarray, bool]:
    """(the held command in the robot's units, whether ``state`` records the gripper): a joint-position
    robot repeats its joint state, an end-effector-delta robot commands no motion; the gripper keeps the
    opening the state records (0 where it records none: the caller puts the command in force there)."""
    state = np.asarray(state, float)
    native = np.zeros(dims)
    if convention == "joint_position":
        native[: dims - 1] = state[: dims - 1]
    records_gripper = state.shape[0] >= dims
    if records_gripper:
        native[dims - 1] = state[dims - 1]
    return native, records_gripper


def hold_chunks(ws, stats: dict) -> np.ndarray:
    C, W = ws.arrays["actions"].shape[1:]
    out = np.zeros((len(ws), C, W), np.float32)
    for r in range(len(ws)):
        out[r] = hold_chunk(ws.episodes[ws.episode[r]], int(ws.start[r]), C, stats, W)
    return out


def mean_action_chunks(ws) -> np.ndarray:
    """Bound: each window's own mean action (over its valid ticks) held for the chunk."""
    a, m = ws.arrays["actions"], ws.arrays["action_mask"]
    mean = (a * m).sum(1, keepdims=True) / np.maximum(m.sum(1, keepdims=True), 1)
    # not masked: a zero past the episode's end would be a jump to mid-range in the robot's units
    return np.broadcast_to(mean, a.shape).astype(np.float32).copy()


def _ridge_inputs(ws) -> np.ndarray:
    s, sm = ws.arrays["state"], ws.arrays["state_mask"]
    return np.column_stack([s * sm, ws.arrays["ee"], np.ones(len(ws))]).astype(float)


def _ridge(X: np.ndarray, Y: np.ndarray, lam: float) -> np.ndarray:
    reg = np.eye(X.shape[1])
    reg[-1, -1] = 0.0  # the intercept is not shrunk
    return np.linalg.solve(X.T @ X + lam * reg, X.T @ Y)


def _loo_ridge(
    X: np.ndarray, Y: np.ndarray, groups: np.ndarray | None = None, lambdas=RIDGE_LAMBDAS
) -> tuple[np.ndarray, float]:
    """(coefficients on all rows, lambda) of the ridge with the lowest leave-one-group-out error
    (``groups``: the episode of each row, since windows of one episode overlap; None: one row a
    group). With a single group every lambda is scored on its training rows; the first of equal
    errors (the smallest lambda) wins."""
    groups = np.arange(len(X)) if groups is None else np.asarray(groups)
    ids = np.unique(groups)
    best: tuple[float, float] | None = None
    for lam in lambdas:
        if len(ids) < 2:
            err = float(((Y - X @ _ridge(X, Y, lam)) ** 2).mean())
        else:
            sq = 0.0
            for g in ids:
                out = groups == g
                B = _ridge(X[~out], Y[~out], lam)
                sq += float(((Y[out] - X[out] @ B) ** 2).sum())
            err = sq / Y.size
        if best is None or err < best[0]:
            best = (err, lam)
    assert best is not None
    return _ridge(X, Y, best[1]), best[1]


@dataclass(frozen=True)
class RidgeFit:
    """The few-shot ridge of each robot fitted: ``coef[robot]`` maps ``[state * mask, tool pose, 1]``
    (``state_width + 7 + 1``) to the chunk's change from ``hold`` (``chunk_size * action_width``, the
    unified layout, normalized)."""

    coef: dict[str, np.ndarray]
    lambdas: dict[str, float]
    chunk_size: int
    action_width: int
    state_width: int

    def save(self, path) -> None:
        np.savez(
            path,
            **{f"coef/{r}": b for r, b in self.coef.items()},
            meta=json.dumps(
                {
                    "lambdas": self.lambdas,
                    "chunk_size": self.chunk_size,
                    "action_width": self.action_width,
                    "state_width": self.state_width,
                }
            ),
        )

    @classmethod
    def load(cls, path) -> RidgeFit:
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            coef = {k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("coef/")}
        return cls(coef, meta["lambdas"], int(meta["chunk_size"]), int(meta["action_width"]), int(meta["state_width"]))


def fit_few_shot_ridge(fit_ws, stats: dict, robots=None) -> RidgeFit:
    """Per robot (of ``robots``, default all) with at least two windows in ``fit_ws``: ridge on [state,
    tool pose] -> change from hold, lambda by leave-one-episode-out."""
    C, W = fit_ws.arrays["actions"].shape[1:]
    fit_hold = hold_chunks(fit_ws, stats) if len(fit_ws) else np.zeros((0, C, W), np.float32)
    fit_robots = np.array(fit_ws.robots)
    coef, lambdas = {}, {}
    for robot in sorted(set(fit_robots) if robots is None else set(robots)):
        f = np.flatnonzero(fit_robots == robot)
        if len(f) < 2:
            continue
        X = _ridge_inputs(fit_ws.subset(f))
        m = fit_ws.arrays["action_mask"][f]
        Y = ((fit_ws.arrays["actions"][f] - fit_hold[f]) * m).reshape(len(f), -1)
        coef[robot], lambdas[robot] = _loo_ridge(X, Y, fit_ws.episode[f])
    return RidgeFit(coef, lambdas, int(C), int(W), int(fit_ws.arrays["state"].shape[1]))


def ridge_chunks(fit: RidgeFit, eval_ws, stats: dict) -> np.ndarray:
    """(N, C, W) chunks for ``eval_ws``: hold plus the robot's ridge prediction (masked like the actions);
    a robot without a fit gets ``hold``."""
    C, W = eval_ws.arrays["actions"].shape[1:]
    out = hold_chunks(eval_ws, stats)
    eval_robots = np.array(eval_ws.robots)
    for robot, B in fit.coef.items():
        ev = np.flatnonzero(eval_robots == robot)
        if len(ev):
            pred = (_ridge_inputs(eval_ws.subset(ev)) @ B).reshape(len(ev), C, W)
            out[ev] = out[ev] + pred.astype(np.float32) * eval_ws.arrays["action_mask"][ev]
    return out


def few_shot_ridge(fit_ws, eval_ws, stats: dict) -> tuple[np.ndarray, dict[str, float]]:
    """(N, C, W) chunks for ``eval_ws``: per robot, ridge on [state, tool pose] -> change from hold,
    fitted on that robot's windows of ``fit_ws``; a robot without fit windows gets ``hold``.
    Returns the chunks and each robot's chosen lambda."""
    fit = fit_few_shot_ridge(fit_ws, stats, robots=eval_ws.robots)
    return ridge_chunks(fit, eval_ws, stats), fit.lambdas


def tool_ik_chunks(ws, stats: dict, orientation: bool = True) -> np.ndarray:
    """Bound: the true tool motion of every window decoded through its robot's own kinematics."""
    from models.ravla.tool_space import decode_tool_chunks, tool_chunks

    return decode_tool_chunks(ws, tool_chunks(ws), stats, orientation)  # past the end: the last pose, held


REFERENCES: Mapping[str, str] = {
    "hold": "Hold (no motion)",
    "few_shot_ridge": "Few-shot ridge (target data)",
    "mean_action": "Bound: window mean action (sees truth)",
    "tool_ik": "Bound: true tool motion + IK (sees truth)",
}
BOUNDS = frozenset({"mean_action", "tool_ik"})


class RidgeController:
    """The few-shot ridge in closed loop: at an empty queue it predicts a chunk from the observed joint
    state and tool pose exactly as ``ridge_chunks`` does from a window (hold plus the robot's ridge),
    unnormalizes it into the robot's units and plays it one row per call (the gripper column as predicted,
    the hold's gripper being the command in force; open at the start)."""

    needs_camera = False

    def __init__(self, fit: RidgeFit, stats: dict, robot: str):
        from models.ravla.windows import action_columns
        from sim_eval.robots.descriptor import descriptor_for

        d = descriptor_for(robot)
        self.fit, self.stats, self.robot = fit, stats, robot
        self.conv, self.reach = d.action_convention, float(d.workspace["p95_reach"])
        self.n_state = normalizer(stats, robot, self.conv, OBS_STATE)
        self.n_act = normalizer(stats, robot, self.conv, ACTION)
        self.cols = action_columns(len(self.n_act.span), fit.action_width)
        self.queue: list[np.ndarray] = []
        self.gripper = 1.0

    def reset(self) -> None:
        self.queue, self.gripper = [], 1.0

    def chunk(self, state: np.ndarray, ee_pose: np.ndarray) -> np.ndarray:
        """(C, action_dim) in the robot's units."""
        C, W, dims = self.fit.chunk_size, self.fit.action_width, len(self.cols)
        s = self.n_state.normalize(np.asarray(state, float)[None], clip=False)[0]
        x_state = np.zeros(self.fit.state_width)
        x_state[: s.shape[0]] = s
        pose = np.asarray(ee_pose, float)
        X = np.concatenate([x_state, pose[:3] / self.reach, pose[3:7], [1.0]])
        native, records_gripper = _held_command(self.conv, state, dims)
        if not records_gripper:
            native[dims - 1] = self.gripper
        hold = np.zeros((C, W))
        hold[:, self.cols] = self.n_act.normalize(native[None], clip=False)[0]
        B = self.fit.coef.get(self.robot)
        pred = hold if B is None else hold + (X @ B).reshape(C, W)
        return self.n_act.unnormalize(pred[:, self.cols], clip=False)

    def select_action(self, observation) -> np.ndarray:
        if not self.queue:
            state = np.asarray(observation["observation.state"], float).reshape(-1)
            self.queue = list(self.chunk(state, np.asarray(observation["observation.ee_pose"], float).reshape(-1)))
        row = self.queue.pop(0)
        self.gripper = float(row[-1])
        return row
