"""How fast a body moves its tool, from its kinematics and joint velocity limits, and a clock of its own.

A tool-space policy predicts where the tool goes; *when* it gets there depends on the body. The
demonstrations of a body with slow joints or long links move the tool slower (in units of its reach)
than those of a body with fast joints: on the `small` profile's sources the median tool speed while
moving ranges from 0.14 reach/s (kinova) to 0.47 reach/s (z1). A policy that predicts the sources'
average pace on a slow target overshoots every motion.

``speed_capability`` is the tool speed, in reach per second, at which the body's binding joint
reaches its velocity limit, the median over a fixed set of directions, at a configuration: a
property of the robot model and its descriptor, computed for a new body without any of its data.
``SpeedModel`` maps it to the pace of demonstrations (a line in log-log space fitted on the source
bodies' measured speeds), and ``SpeedModel.time_factor`` turns that into a *body clock*: the policy
predicts the tool's motion on a time grid in reference seconds, and a body whose demonstrations
move ``f`` times faster than the reference runs that grid ``f`` times faster
(``models.ravla.tool_space.at_ticks`` at ``rate_hz / f``).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from assets.core.feature_keys import EE_POSE

MOVING_REACH_PER_S = 0.02  # a tick whose tool moves slower than this (reach/s) is at rest


def _directions() -> np.ndarray:
    """(26, 3) unit vectors towards the faces, edges and corners of a cube: a fixed, symmetric set."""
    g = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)])
    return g / np.linalg.norm(g, axis=1, keepdims=True)


DIRECTIONS = _directions()


def speed_capability(robot: str, q_arm: np.ndarray, reach: float) -> float:
    """The tool speed [reach/s] at which the first joint reaches its velocity limit, the median over
    ``DIRECTIONS``, for a tool motion solved by the Jacobian's pseudo-inverse at ``q_arm``."""
    from sim_eval.kinematics import kinematics_for

    kin = kinematics_for(robot)
    J = kin.jacobian(np.asarray(q_arm, float))[3:]  # translational rows
    dq = np.linalg.pinv(J) @ DIRECTIONS.T  # joint rates per metre per second, one column a direction
    seconds_per_metre = (np.abs(dq) / kin.velocity[:, None]).max(0)
    return float(np.median(1.0 / np.maximum(seconds_per_metre, 1e-9))) / reach


@functools.lru_cache(maxsize=64)
def body_capability(robot: str) -> float:
    """``speed_capability`` at the robot's home configuration, in units of its descriptor's p95 reach:
    the body's own number, known before any of its data is."""
    from sim_eval.kinematics import kinematics_for
    from sim_eval.robots.descriptor import descriptor_for

    reach = float(descriptor_for(robot).workspace["p95_reach"])
    return speed_capability(robot, kinematics_for(robot).home, reach)


def moving_speed(episodes: Iterable) -> dict[str, float]:
    """Per robot, the median tool speed [reach/s] over the ticks at which the tool moves, of prepared
    episodes (``EpisodeArrays``, or ``EpisodeTensors`` through their ``raw``)."""
    from sim_eval.robots.descriptor import descriptor_for

    speeds: dict[str, list[np.ndarray]] = {}
    for e in episodes:
        ep = getattr(e, "raw", e)
        d = descriptor_for(ep.robot)
        p = np.asarray(ep.features[EE_POSE][:, :3], float)
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) * d.control_rate_hz / float(d.workspace["p95_reach"])
        speeds.setdefault(ep.robot, []).append(v[v > MOVING_REACH_PER_S])
    return {r: float(np.median(np.concatenate(v))) for r, v in speeds.items() if sum(map(len, v))}


@dataclass(frozen=True)
class SpeedModel:
    """log(pace) = intercept + slope * log(capability), fitted on source bodies; ``measured`` keeps the
    sources' own paces (a body with data uses its own), ``reference`` is the pace of the reference clock
    (the geometric mean of the sources'). ``clamp`` keeps a predicted pace inside the sources' range."""

    slope: float
    intercept: float
    reference: float
    measured: dict[str, float]
    clamp: bool = False

    @classmethod
    def fit(cls, measured: dict[str, float], capability: dict[str, float], clamp: bool = False) -> SpeedModel:
        robots = sorted(measured)
        if not robots:
            raise ValueError("a speed model needs at least one source body whose tool moves")
        # one body, or bodies of equal capability, give no slope: every body gets their mean pace
        x = np.log([capability[r] for r in robots])
        y = np.log([measured[r] for r in robots])
        slope, intercept = np.polyfit(x, y, 1) if np.ptp(x) > 0 else (0.0, float(y.mean()))
        return cls(float(slope), float(intercept), float(np.exp(y.mean())), dict(measured), clamp)

    def pace(self, robot: str, capability: float | None = None) -> float:
        """The demonstrations' median moving tool speed [reach/s]: measured for a source body, predicted
        from its capability (``body_capability`` unless given) for any other."""
        if robot in self.measured:
            return self.measured[robot]
        c = body_capability(robot) if capability is None else capability
        p = float(np.exp(self.intercept + self.slope * np.log(c)))
        if self.clamp:
            p = float(np.clip(p, min(self.measured.values()), max(self.measured.values())))
        return p

    def time_factor(self, robot: str, capability: float | None = None) -> float:
        """How many reference seconds pass in one of the body's seconds (> 1: a faster body)."""
        return self.pace(robot, capability) / self.reference

    def to_dict(self) -> dict:
        return {
            "slope": self.slope,
            "intercept": self.intercept,
            "reference": self.reference,
            "measured": dict(self.measured),
            "clamp": self.clamp,
        }

    @classmethod
    def from_dict(cls, d: dict) -> SpeedModel:
        return cls(
            float(d["slope"]), float(d["intercept"]), float(d["reference"]), dict(d["measured"]), bool(d["clamp"])
        )


BODY_CLOCK_KEY = "body_clock"  # where the normalization statistics carry the sources' SpeedModel


def with_body_clock(stats: dict, source_train: Iterable) -> dict:
    """A copy of the normalization statistics that also carries the ``SpeedModel`` of the source robots'
    train episodes (``source_train``): what a tool-space policy's body clock reads at training, evaluation
    and serving time, saved with the model like the statistics. Nothing of a target robot is in it."""
    measured = moving_speed(list(source_train))
    if not measured:  # no source tool ever moves: nothing to set a clock by, every body runs on wall seconds
        return dict(stats)
    model = SpeedModel.fit(measured, {r: body_capability(r) for r in measured})
    return {**stats, BODY_CLOCK_KEY: model.to_dict()}


def clock_factor(stats: dict, robot: str) -> float:
    """``SpeedModel.time_factor`` of ``robot`` from statistics made by ``with_body_clock`` (1: none there)."""
    d = stats.get(BODY_CLOCK_KEY)
    return 1.0 if d is None else SpeedModel.from_dict(d).time_factor(robot)
