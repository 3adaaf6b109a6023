"""Align multi-rate streams to control ticks, and the quality gate that decides kept vs quarantined.

Control ticks are the timestamps of the state stream (the control-rate stream of a robot log).
Every other stream is matched to each tick by the nearest sample whose timestamp lies within a
tolerance; samples no tick claims are dropped and counted, ticks left without a camera frame
are masked (``image_valid`` = 0) and counted.

Clock steps of the state stream are measured in control ticks (``control_tick_ns``: the period of
the episode's control rate). A step backwards (or a repeated timestamp), or a forward step longer
than ``MAX_CLOCK_GAP_TICKS`` ticks, is a ``clock_jump`` and quarantines the episode; a forward step
longer than ``CLOCK_GAP_FLAG_TICKS`` but within the limit is a ``clock_gap`` flag on the kept
episode, giving its size (seconds and ticks) and place (tick index and time).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from assets.core.timebase import median_period_ns, nearest_within
from assets.core.types import RawEpisode, TimedArray

# A forward step of the state timestamps of at most this many control ticks is a gap: the episode is
# kept, flagged ``clock_gap`` (a middleware hiccup costs a few ticks); longer, or any step <= 0, is a
# ``clock_jump`` and quarantines it. ``IngestConfig.max_clock_gap_ticks`` defaults to it.
MAX_CLOCK_GAP_TICKS = 5.0
# A forward step longer than this many control ticks is flagged: a control tick inside it lies more
# than half a tick (the default sync tolerance at the control rate) from any sample. Shorter: jitter.
CLOCK_GAP_FLAG_TICKS = 1.5
CLOCK_GAP_FLAGS_MAX = 5  # gaps flagged one by one; the rest are summed up in one more flag
CLOCK_GAP = "clock_gap"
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


@dataclass(frozen=True)
class ClockStep:
    """One irregular step of the state timestamps, from tick ``index`` to tick ``index + 1``."""

    index: int  # the tick before the step (a tick index of the synced episode too)
    at_ns: int  # time of that tick from the first tick
    step_ns: int  # the step, signed
    tick_ns: float  # the control tick it is measured in (nan: none could be told)

    @property
    def at_s(self) -> float:
        return self.at_ns / 1e9

    @property
    def step_s(self) -> float:
        return self.step_ns / 1e9

    @property
    def ticks(self) -> float:
        """The step in control ticks."""
        return self.step_ns / self.tick_ns

    def is_jump(self, max_gap_ticks: float = MAX_CLOCK_GAP_TICKS) -> bool:
        """Backwards (or zero), or forward by more than ``max_gap_ticks`` control ticks."""
        return self.step_ns <= 0 or not self.step_ns <= max_gap_ticks * self.tick_ns

    def describe(self) -> str:
        """``state timestamps step by 0.064s after tick 5231 (t=52.310s; 1.60 control ticks of 40 ms)``."""
        where = f"after tick {self.index} (t={self.at_s:.3f}s"
        if np.isfinite(self.tick_ns) and self.tick_ns > 0:
            where += f"; {self.ticks:.2f} control ticks of {self.tick_ns / 1e6:.4g} ms"
        return f"state timestamps step by {self.step_s:.3f}s {where})"


def control_tick_ns(t_ns: np.ndarray, control_rate_hz: float | None) -> float:
    """The control tick clock steps are measured in [ns]: the period of ``control_rate_hz``, or the
    state stream's median period when no rate is recorded or the stream is slower than its rate (so
    the stream's ordinary steps are never gaps)."""
    med = median_period_ns(t_ns)
    rate = control_rate_hz
    if rate is None or isinstance(rate, bool) or not np.isfinite(rate) or rate <= 0:
        return med
    period = 1e9 / float(rate)
    return max(period, med) if np.isfinite(med) else period


def clock_steps(
    t_ns: np.ndarray,
    tick_ns: float | None = None,
    flag_ticks: float = CLOCK_GAP_FLAG_TICKS,
) -> list[ClockStep]:
    """Steps of ``t_ns`` that are <= 0 or longer than ``flag_ticks`` control ticks of ``tick_ns``
    (None: the median period of ``t_ns``), in time order. Fewer than three timestamps: none."""
    if t_ns.size < 3:
        return []
    t = t_ns.astype(np.int64)
    tick = median_period_ns(t) if tick_ns is None else float(tick_ns)
    d = np.diff(t)
    bad = d <= 0
    if np.isfinite(tick) and tick > 0:  # else (every step <= 0): only the steps <= 0
        bad |= d > flag_ticks * tick
    idx = np.where(bad)[0]
    return [ClockStep(int(i), int(t[i] - t[0]), int(d[i]), tick) for i in idx]


def find_clock_jumps(
    t_ns: np.ndarray, tick_ns: float | None = None, max_gap_ticks: float = MAX_CLOCK_GAP_TICKS
) -> list[int]:
    """Indices i where t[i+1] - t[i] is non-positive or more than ``max_gap_ticks`` control ticks of
    ``tick_ns`` (None: the median period of ``t_ns``)."""
    return [s.index for s in clock_steps(t_ns, tick_ns, max_gap_ticks) if s.is_jump(max_gap_ticks)]


def find_clock_gaps(
    t_ns: np.ndarray,
    tick_ns: float | None = None,
    max_gap_ticks: float = MAX_CLOCK_GAP_TICKS,
    flag_ticks: float = CLOCK_GAP_FLAG_TICKS,
) -> list[ClockStep]:
    """Forward steps longer than ``flag_ticks`` and at most ``max_gap_ticks`` control ticks: the gaps
    a kept episode is flagged for."""
    return [s for s in clock_steps(t_ns, tick_ns, min(flag_ticks, max_gap_ticks)) if not s.is_jump(max_gap_ticks)]


def clock_gap_flags(raw: RawEpisode, max_gap_ticks: float = MAX_CLOCK_GAP_TICKS) -> list[str]:
    """``clock_gap`` flags of a kept episode: one per forward gap of its state timestamps (size in
    seconds and control ticks, place as tick index and time), the first ``CLOCK_GAP_FLAGS_MAX``
    one by one and one more line for the rest."""
    if raw.state is None or raw.state.t_ns.size == 0:
        return []
    t = raw.state.t_ns
    gaps = find_clock_gaps(t, control_tick_ns(t, raw.control_rate_hz), max_gap_ticks)
    out = [
        f"{CLOCK_GAP}: {g.describe()}; a gap of at most {max_gap_ticks:g} ticks: kept"
        for g in gaps[:CLOCK_GAP_FLAGS_MAX]
    ]
    rest = gaps[CLOCK_GAP_FLAGS_MAX:]
    if rest:
        big = max(rest, key=lambda g: g.step_s)
        out.append(f"{CLOCK_GAP}: {len(rest)} more forward gaps, the longest: {big.describe()}")
    return out


def _align(ticks: np.ndarray, stream: TimedArray, tol_ns: float) -> tuple[np.ndarray, int, int]:
    idx = nearest_within(ticks, stream.t_ns, tol_ns)
    out = np.full((ticks.size, stream.values.shape[1]), np.nan)
    ok = idx >= 0
    out[ok] = stream.values[idx[ok]]
    claimed = np.unique(idx[ok]).size
    return out, int((~ok).sum()), int(stream.t_ns.size - claimed)


def quality_issues(
    raw: RawEpisode, known_robots: set[str] | None = None, max_gap_ticks: float = MAX_CLOCK_GAP_TICKS
) -> list[tuple[str, str]]:
    """Checks on the raw episode that quarantine it: (reason, detail) pairs, empty when fine.

    ``known_robots`` adds an ``unknown_robot`` check for callers that want it; the ingest gate
    passes none: an unregistered robot's episode is kept and flagged (``ingest.registry_flags``).
    ``max_gap_ticks``: the longest forward clock step, in control ticks, that is a gap (flagged by
    ``clock_gap_flags``) rather than a ``clock_jump``."""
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
    t = raw.state.t_ns
    tick = control_tick_ns(t, raw.control_rate_hz)
    jumps = [s for s in clock_steps(t, tick, max_gap_ticks) if s.is_jump(max_gap_ticks)]
    if jumps:
        j = jumps[0]
        if j.step_ns < 0:
            why = "backwards"
        elif j.step_ns == 0:
            why = "a repeated timestamp"
        else:
            why = f"more than {max_gap_ticks:g} control ticks"
        more = f" (+{len(jumps) - 1} more clock jumps)" if len(jumps) > 1 else ""
        out.append(("clock_jump", f"{src}: {j.describe()}: {why}{more}"))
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
