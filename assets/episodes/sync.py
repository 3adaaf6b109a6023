"""Align multi-rate streams to control ticks, and the quality gate that decides kept vs quarantined.

Control ticks are the timestamps of the state stream (the control-rate stream of a robot log).
Every other stream is matched to each tick by the nearest sample whose timestamp lies within a
tolerance; samples no tick claims are dropped and counted, ticks left without a camera frame
are masked (``image_valid`` = 0) and counted.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from assets.core.timebase import median_period_ns, nearest_within
from assets.core.types import RawEpisode, TimedArray

CLOCK_JUMP_FACTOR = 5.0  # a step > 5x the median period (or <= 0) is a clock jump
MIN_TICKS = 10
CONSTANT_EPS = 1e-8


@dataclass
class SyncedEpisode:
    raw: RawEpisode
    t: np.ndarray  # (T,) seconds from the first tick
    state: np.ndarray  # (T, S)
    action: np.ndarray  # (T, A)
    extras: dict[str, np.ndarray]  # name -> (T, D), e.g. ee_pose, gripper
    image_index: dict[str, np.ndarray]  # camera -> (T,) index into raw.images[cam].frames (-1: none in tolerance)
    counts: dict[str, int] = field(default_factory=dict)
    flags: list[str] = field(default_factory=list)  # kept, but worth knowing (e.g. joint_limit)

    @property
    def n_ticks(self) -> int:
        return int(self.t.size)

    def image_valid(self, cam: str) -> np.ndarray:
        return self.image_index[cam] >= 0


@dataclass
class Quarantine:
    source: str
    episode_key: str
    reason: str
    detail: str


def find_clock_jumps(t_ns: np.ndarray, factor: float = CLOCK_JUMP_FACTOR) -> list[int]:
    """Indices i where t[i+1] - t[i] is non-positive or more than ``factor`` median periods."""
    if t_ns.size < 3:
        return []
    d = np.diff(t_ns.astype(np.int64))
    med = median_period_ns(t_ns)
    return [int(i) for i in np.where((d <= 0) | (d > factor * med))[0]]


def _align(ticks: np.ndarray, stream: TimedArray, tol_ns: float) -> tuple[np.ndarray, int, int]:
    idx = nearest_within(ticks, stream.t_ns, tol_ns)
    out = np.full((ticks.size, stream.values.shape[1]), np.nan)
    ok = idx >= 0
    out[ok] = stream.values[idx[ok]]
    claimed = np.unique(idx[ok]).size
    return out, int((~ok).sum()), int(stream.t_ns.size - claimed)


def quality_issues(raw: RawEpisode, known_robots: set[str] | None = None) -> list[tuple[str, str]]:
    """Checks on the raw episode that quarantine it: (reason, detail) pairs, empty when fine.

    ``known_robots`` adds an ``unknown_robot`` check for callers that want it; the ingest gate
    passes none: an unregistered robot's episode is kept and flagged (``ingest.registry_flags``)."""
    src = f"{raw.source} [{raw.episode_key}]"
    out: list[tuple[str, str]] = []
    if known_robots is not None and raw.robot not in known_robots:
        out.append(("unknown_robot", f"{src}: robot '{raw.robot}' is not in the embodiment registry"))
    if raw.state is None or raw.state.values.size == 0:
        out.append(("missing_modality", f"{src}: no state stream{_reader_note(raw, 'observation.state')}"))
    if raw.action is None or raw.action.values.size == 0:
        out.append(("missing_modality", f"{src}: no action stream{_reader_note(raw, 'action')}"))
    if out:
        return out
    n = raw.state.values.shape[0]
    if n < MIN_TICKS:
        out.append(("too_short", f"{src}: {n} ticks (< {MIN_TICKS})"))
    declared = raw.declared.get("n_ticks")
    if declared is not None and int(declared) != n:
        out.append(("count_mismatch", f"{src}: metadata declares {declared} ticks, the state stream has {n}"))
    declared_f = raw.declared.get("n_frames")
    if declared_f is not None and raw.images:
        got = max(len(v.frames) for v in raw.images.values())
        if int(declared_f) != got:
            out.append(("count_mismatch", f"{src}: metadata declares {declared_f} camera frames, found {got}"))
    jumps = find_clock_jumps(raw.state.t_ns)
    if jumps:
        d = np.diff(raw.state.t_ns)[jumps[0]] / 1e9
        out.append(("clock_jump", f"{src}: state timestamps step by {d:.3f}s after tick {jumps[0]}"))
    for name, arr in (("state", raw.state.values), ("action", raw.action.values)):
        bad = ~np.isfinite(arr)
        if bad.any():
            rows = np.where(bad.any(axis=1))[0]
            out.append((f"nan_{name}", f"{src}: non-finite {name} at {rows.size} ticks (first {int(rows[0])})"))
        elif n >= 2 and np.all(np.ptp(arr, axis=0) < CONSTANT_EPS):
            out.append((f"constant_{name}", f"{src}: {name} never changes over {n} ticks"))
    return out


def _reader_note(raw: RawEpisode, feature: str) -> str:
    """The reader's own note on why a feature is missing (a ROS 2 mapping without it), after a colon."""
    note = next((p for p in raw.problems if p.startswith(f"no topic mapped to {feature}")), None)
    return f": {note}" if note else ""


def sync_episode(raw: RawEpisode, tolerance_s: float | None = None) -> SyncedEpisode:
    """Resample every stream onto the state stream's ticks (nearest valid sample within tolerance)."""
    assert raw.state is not None and raw.action is not None
    ticks = raw.state.t_ns.astype(np.int64)
    period = median_period_ns(ticks)
    tol = (tolerance_s * 1e9) if tolerance_s is not None else 0.5 * period + 1e6
    action, a_missing, a_dropped = _align(ticks, raw.action, tol)
    counts = {"ticks": int(ticks.size), "action_ticks_missing": a_missing, "action_samples_dropped": a_dropped}
    extras = {}
    for name, stream in raw.extras.items():
        extras[name], miss, drop = _align(ticks, stream, tol)
        counts[f"{name}_ticks_missing"], counts[f"{name}_samples_dropped"] = miss, drop
    image_index = {}
    for cam, imgs in raw.images.items():
        cam_period = median_period_ns(imgs.t_ns)
        cam_tol = tol if tolerance_s is not None else max(tol, 0.5 * cam_period + 1e6)
        idx = nearest_within(ticks, imgs.t_ns.astype(np.int64), cam_tol)
        image_index[cam] = idx
        counts[f"{cam}_ticks_without_frame"] = int((idx < 0).sum())
        counts[f"{cam}_frames_dropped"] = int(imgs.t_ns.size - np.unique(idx[idx >= 0]).size)
    return SyncedEpisode(
        raw=raw,
        t=(ticks - ticks[0]) / 1e9,
        state=raw.state.values.astype(float),
        action=action,
        extras=extras,
        image_index=image_index,
        counts=counts,
    )


def post_sync_issues(ep: SyncedEpisode, max_missing_share: float = 0.2) -> list[tuple[str, str]]:
    """Checks after alignment: actions or frames missing at too many ticks."""
    src = f"{ep.raw.source} [{ep.raw.episode_key}]"
    out = []
    if ep.counts["action_ticks_missing"] > 0:
        out.append(
            ("missing_modality", f"{src}: no action within tolerance at {ep.counts['action_ticks_missing']} ticks")
        )
    for cam in ep.image_index:
        miss = ep.counts[f"{cam}_ticks_without_frame"]
        if miss > max_missing_share * ep.n_ticks:
            out.append(
                ("dropped_frames", f"{src}: camera {cam} has no frame within tolerance at {miss}/{ep.n_ticks} ticks")
            )
    return out
