"""Trajectory-level splits (70/15/15, seeded) and the source / held-out target platform split.

Source robots are cut 70/15/15 into train / val / test. Held-out target robots are test data:
only a small few-shot share (``target_few_shot``, 10 % by default, at least one episode when
the robot has two or more) is marked ``train``; it gives the target its normalization
statistics and is what the target-fine-tuning baseline may train on. Nothing else of a
target robot is ever trained on, retrieved from or used for model selection.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SplitConfig:
    fractions: tuple[float, float, float] = (0.70, 0.15, 0.15)
    seed: int = 0
    target_robots: tuple[str, ...] = ("pepper_arm", "so101")
    target_few_shot: float = 0.10  # share of each target robot's episodes marked "train" (few-shot)

    def __post_init__(self) -> None:
        if len(self.fractions) != 3 or abs(sum(self.fractions) - 1.0) > 1e-9 or min(self.fractions) < 0:
            raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {self.fractions}")
        if not 0.0 <= self.target_few_shot < 1.0:
            raise ValueError(f"target_few_shot must lie in [0, 1), got {self.target_few_shot}")


def _stable_int(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def assign_splits(episodes: list[tuple[str, str]], cfg: SplitConfig) -> dict[str, dict[str, str]]:
    """episodes: (robot, episode_uid) pairs -> {uid: {"split", "platform", "robot"}}.

    Each robot's episodes are shuffled by a seeded permutation of their sorted uids and cut
    70/15/15, so every robot is represented in every split and the assignment of an episode
    does not depend on the order the episodes were read in.
    """
    by_robot: dict[str, list[str]] = {}
    for robot, uid in episodes:
        by_robot.setdefault(robot, []).append(uid)
    out: dict[str, dict[str, str]] = {}
    for robot, uids in sorted(by_robot.items()):
        uids = sorted(set(uids))
        rng = np.random.default_rng([cfg.seed, _stable_int(robot) % (2**32)])
        order = rng.permutation(len(uids))
        n = len(uids)
        platform = "target" if robot in cfg.target_robots else "source"
        if platform == "target":  # held out: a few-shot share, the rest is test
            n_train = int(round(cfg.target_few_shot * n))
            if cfg.target_few_shot > 0 and n >= 2:
                n_train = min(max(n_train, 1), n - 1)
            n_val = 0
        else:
            n_train = int(round(cfg.fractions[0] * n))
            n_val = int(round(cfg.fractions[1] * n))
            if n >= 3:  # keep val and test non-empty when there is anything to split
                n_val = max(n_val, 1)
                n_train = min(n_train, n - n_val - 1)
        for rank, i in enumerate(order):
            split = "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
            out[uids[i]] = {"split": split, "platform": platform, "robot": robot}
    return out


@dataclass(frozen=True)
class SplitAudit:
    """What ``audit_splits`` found; ``ok`` when nothing."""

    overlap: int  # episodes listed under two or more splits
    unassigned: int  # kept episodes with no split
    not_kept: int  # split entries of episodes that were not kept (quarantined, or gone)
    unknown_split: int  # entries whose split is not one of SPLITS

    @property
    def ok(self) -> bool:
        return self.overlap == self.unassigned == self.not_kept == self.unknown_split == 0


def audit_splits(assignments: Iterable[tuple[str, str]], kept: Iterable[str]) -> SplitAudit:
    """Check (episode uid, split) pairs against the kept episodes: no episode in two splits, every
    kept episode in one, no entry for an episode that was not kept, and only the splits in SPLITS.
    (A split file read into one dict cannot list an episode twice; a merged list of pairs can.)"""
    splits_of: dict[str, set[str]] = {}
    for uid, split in assignments:
        splits_of.setdefault(uid, set()).add(split)
    kept_set, assigned = set(kept), set(splits_of)
    return SplitAudit(
        overlap=sum(len(s) > 1 for s in splits_of.values()),
        unassigned=len(kept_set - assigned),
        not_kept=len(assigned - kept_set),
        unknown_split=sum(1 for s in splits_of.values() for x in s if x not in SPLITS),
    )
