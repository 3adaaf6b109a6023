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

from collections.abc import Mapping

import numpy as np

from assets.core.feature_keys import ACTION, OBS_STATE
from assets.windows.prepare import normalizer

RIDGE_LAMBDAS = (0.01, 0.1, 1.0, 10.0, 100.0)  # chosen per robot by leave-one-episode-out on its fit windows


def hold_chunk(e, start: int, chunk_size: int, stats: dict, width: int) -> np.ndarray:
    """(C, W) the current command held: joint position -> the current joint state (+ gripper);
    end-effector delta -> zero motion with the current gripper."""
    n_act = normalizer(stats, e.robot, e.convention, ACTION)
    dims = len(e.action_cols)
    state = np.asarray(e.raw.features[OBS_STATE][start], float)
    native = np.zeros(dims)
    if e.convention == "joint_position":
        native[: dims - 1] = state[: dims - 1]
    if state.shape[0] >= dims:  # the state records the gripper: keep its opening
        native[dims - 1] = state[dims - 1]
    out = np.zeros((chunk_size, width), np.float32)
    out[:, e.action_cols] = n_act.normalize(native[None], clip=False)[0]
    if state.shape[0] < dims:  # only the joints: keep the gripper command in force (the first one at tick 0)
        out[:, e.action_cols[-1]] = e.actions[max(start - 1, 0), e.action_cols[-1]]
    return out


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


def few_shot_ridge(fit_ws, eval_ws, stats: dict) -> tuple[np.ndarray, dict[str, float]]:
    """(N, C, W) chunks for ``eval_ws``: per robot, ridge on [state, tool pose] -> change from hold,
    fitted on that robot's windows of ``fit_ws``; a robot without fit windows gets ``hold``.
    Returns the chunks and each robot's chosen lambda."""
    C, W = eval_ws.arrays["actions"].shape[1:]
    out = hold_chunks(eval_ws, stats)
    fit_hold = hold_chunks(fit_ws, stats) if len(fit_ws) else np.zeros((0, C, W), np.float32)
    fit_robots, eval_robots = np.array(fit_ws.robots), np.array(eval_ws.robots)
    lambdas: dict[str, float] = {}
    for robot in sorted(set(eval_robots)):
        f = np.flatnonzero(fit_robots == robot)
        ev = np.flatnonzero(eval_robots == robot)
        if len(f) < 2:
            continue
        X = _ridge_inputs(fit_ws.subset(f))
        m = fit_ws.arrays["action_mask"][f]
        Y = ((fit_ws.arrays["actions"][f] - fit_hold[f]) * m).reshape(len(f), -1)
        B, lambdas[robot] = _loo_ridge(X, Y, fit_ws.episode[f])
        pred = (_ridge_inputs(eval_ws.subset(ev)) @ B).reshape(len(ev), C, W)
        out[ev] = out[ev] + pred.astype(np.float32) * eval_ws.arrays["action_mask"][ev]
    return out, lambdas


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
