"""Generation profiles of the built-in dataset and the defect rates they inject."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace

from assets.generator.tasks import TASK_FAMILIES
from sim_eval.robots.registry import builtin_robot_names, get_spec


class UnknownProfileError(ValueError):
    """Raised for a profile name that does not exist; lists the known ones."""


@dataclass(frozen=True)
class DefectRates:
    """Probability per episode of each injected defect (ground truth is always recorded)."""

    task_failure: float = 0.12  # one of missed_grasp / wrong_place / stall
    miscalibration: float = 0.08
    nan_state: float = 0.04
    dropped_frames: float = 0.05
    truncated: float = 0.03
    clock_jump: float = 0.04

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"defect rate '{k}' must lie in [0, 1], got {v}")


@dataclass(frozen=True)
class Profile:
    name: str
    robots: tuple[str, ...]
    families: tuple[str, ...]
    episodes_per_pair: int  # episodes per (robot, task family)
    seed: int = 0
    defects: DefectRates = field(default_factory=DefectRates)

    def __post_init__(self) -> None:
        for r in self.robots:
            get_spec(r)  # raises UnknownRobotError naming the robot
        for f in self.families:
            if f not in TASK_FAMILIES:
                raise ValueError(f"profile '{self.name}': unknown task family '{f}'; known: {', '.join(TASK_FAMILIES)}")
        if self.episodes_per_pair < 1:
            raise ValueError(f"profile '{self.name}': episodes_per_pair must be >= 1")

    @property
    def n_episodes(self) -> int:
        return len(self.robots) * len(self.families) * self.episodes_per_pair

    def fingerprint(self, generator_version: str) -> str:
        """Hash of everything that determines the files: same fingerprint, same bytes."""
        blob = json.dumps({"profile": asdict(self), "generator": generator_version}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def with_overrides(self, **kw) -> Profile:
        return replace(self, **kw)


DEFAULT_PROFILE = "small"  # what every command, resource and the demo build unless told otherwise

PROFILES: dict[str, Profile] = {
    # Every defect kind appears in tiny, and its held-out target (pepper_arm) keeps all five episodes:
    # one few-shot, four test (the policy stage needs both).
    "tiny": Profile(
        "tiny", ("pepper_arm", "xarm7", "ur5"), TASK_FAMILIES, 1, defects=DefectRates(0.2, 0.2, 0.1, 0.2, 0.1, 0.1)
    ),
    "small": Profile("small", tuple(builtin_robot_names()), TASK_FAMILIES, 6),
    # small drawn again with another seed: other layouts, instructions, defects and failures, for
    # measuring what was designed on small (the curation judge) on data it has not seen
    "small-b": Profile("small-b", tuple(builtin_robot_names()), TASK_FAMILIES, 6, seed=1),
    "paper": Profile("paper", tuple(builtin_robot_names()), TASK_FAMILIES, 30),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise UnknownProfileError(f"unknown profile '{name}'; known profiles: {', '.join(PROFILES)}") from None
