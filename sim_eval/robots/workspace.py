"""Workspace bounds by Monte Carlo forward kinematics (seeded, as in paper 004's analysis)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_eval.robots.plant import Robot


@dataclass(frozen=True)
class Workspace:
    lower: np.ndarray  # axis-aligned bounds of reachable tool points, base frame [m]
    upper: np.ndarray
    reach: float  # largest distance of a tool point from the base origin [m]
    p5_reach: float  # 5th / 95th percentile of horizontal reach, for placing task objects
    p95_reach: float
    samples: int
    seed: int

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        p = np.asarray(p)
        return bool(np.all(p >= self.lower - margin) and np.all(p <= self.upper + margin))

    def to_dict(self) -> dict:
        return {
            "lower": self.lower.round(4).tolist(),
            "upper": self.upper.round(4).tolist(),
            "reach": round(self.reach, 4),
            "p5_reach": round(self.p5_reach, 4),
            "p95_reach": round(self.p95_reach, 4),
            "samples": self.samples,
            "seed": self.seed,
        }


def sample_tool_points(robot: Robot, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    qs = rng.uniform(robot.limits.lower, robot.limits.upper, size=(n, robot.dof))
    return np.array([robot.fk_position(q) for q in qs])


def estimate_workspace(robot: Robot, n: int = 10_000, seed: int = 0) -> Workspace:
    pts = sample_tool_points(robot, n, seed)
    horizontal = np.linalg.norm(pts[:, :2], axis=1)
    return Workspace(
        lower=pts.min(axis=0),
        upper=pts.max(axis=0),
        reach=float(np.linalg.norm(pts, axis=1).max()),
        p5_reach=float(np.percentile(horizontal, 5)),
        p95_reach=float(np.percentile(horizontal, 95)),
        samples=n,
        seed=seed,
    )
