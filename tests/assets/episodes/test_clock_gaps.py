"""Clock steps in control ticks: a short forward gap is a flag on the kept episode, a long one or a
step backwards quarantines it (``clock_jump``).

The limit is ``MAX_CLOCK_GAP_TICKS`` control ticks (``IngestConfig.max_clock_gap_ticks``), the
tick being the period of the episode's control rate; a forward step longer than
``CLOCK_GAP_FLAG_TICKS`` ticks but within the limit is flagged ``clock_gap`` with its size
(seconds, ticks) and place (tick index, time).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from assets.core.types import RawEpisode, TimedArray
from assets.episodes.ingest import IngestConfig, flag_kind, gate_and_sync
from assets.episodes.sync import (
    CLOCK_GAP_FLAG_TICKS,
    CLOCK_GAP_FLAGS_MAX,
    MAX_CLOCK_GAP_TICKS,
    clock_gap_flags,
    control_tick_ns,
    find_clock_gaps,
    quality_issues,
)
from sim_eval.robots.registry import builtin_robot_names, get_spec

MS = 1_000_000
STREAM_HZ = 100.0  # the real log: joint states at 100 Hz ...
CONTROL_HZ = 25.0  # ... ingested at a 25 Hz control rate: a control tick is 40 ms
TICK = 40 * MS


def _raw(t_ns: np.ndarray, control_rate_hz: float | None = CONTROL_HZ, robot: str = "ur5") -> RawEpisode:
    n = t_ns.size
    k = np.arange(n, dtype=float)
    q = np.column_stack([np.sin(k / 50.0), np.cos(k / 70.0)])
    a = np.column_stack([q[:, 0] + 0.1, q[:, 1], np.ones(n)])
    return RawEpisode(
        Path("joint_states.mcap"),
        "0" * 64,
        "log",
        robot,
        control_rate_hz,
        "",
        TimedArray(t_ns.copy(), q),
        TimedArray(t_ns.copy(), a),
    )


def _stream(n: int = 200, gap_after: int | None = None, step_ns: int = 0, hz: float = STREAM_HZ) -> np.ndarray:
    """``n`` timestamps at ``hz``; the step after index ``gap_after`` is ``step_ns`` long."""
    t = np.arange(n, dtype=np.int64) * int(round(1e9 / hz))
    if gap_after is not None:
        t[gap_after + 1 :] += step_ns - (t[gap_after + 1] - t[gap_after])
    return t


def _reasons(raw: RawEpisode, **kw) -> list[str]:
    return [r for r, _ in quality_issues(raw, **kw)]


def _gaps(flags: list[str]) -> list[str]:
    return [f for f in flags if flag_kind(f) == "clock_gap"]


def test_the_limit_is_five_control_ticks_of_the_control_rate():
    assert MAX_CLOCK_GAP_TICKS == 5.0 and CLOCK_GAP_FLAG_TICKS == 1.5
    assert IngestConfig().max_clock_gap_ticks == MAX_CLOCK_GAP_TICKS
    t = _stream()
    assert control_tick_ns(t, CONTROL_HZ) == TICK  # the control period, not the stream's 10 ms
    assert control_tick_ns(t, None) == 10 * MS  # no rate recorded: the stream's median period
    assert control_tick_ns(_stream(hz=10.0), 100.0) == 100 * MS  # a stream slower than its rate: its own period


def test_exactly_at_the_limit_is_a_flagged_gap():
    raw = _raw(_stream(gap_after=120, step_ns=5 * TICK))  # 200 ms = exactly 5 control ticks
    assert _reasons(raw) == []
    assert clock_gap_flags(raw) == [
        "clock_gap: state timestamps step by 0.200s after tick 120 (t=1.200s; 5.00 control ticks of 40 ms); "
        "a gap of at most 5 ticks: kept"
    ]


@pytest.mark.parametrize("step_ns", [5 * TICK + 1, int(5.1 * TICK), 6 * TICK])
def test_past_the_limit_is_a_clock_jump(step_ns):
    raw = _raw(_stream(gap_after=120, step_ns=step_ns))  # 1 ns, a tenth of a tick, a whole tick past
    issues = quality_issues(raw)
    assert [r for r, _ in issues] == ["clock_jump"]
    assert issues[0][1].startswith("joint_states.mcap [log]: state timestamps step by ")
    assert "after tick 120 (t=1.200s; " in issues[0][1] and issues[0][1].endswith("more than 5 control ticks")
    assert clock_gap_flags(raw) == []  # a jump is no gap


def test_the_limit_is_a_config_field():
    raw = _raw(_stream(gap_after=120, step_ns=int(5.1 * TICK)))
    assert _reasons(raw, max_gap_ticks=5.1) == [] and len(clock_gap_flags(raw, 5.1)) == 1
    kept, quarantined = gate_and_sync([raw], IngestConfig(max_clock_gap_ticks=6.0))
    assert quarantined == [] and len(_gaps(kept[0].flags)) == 1
    kept, quarantined = gate_and_sync([raw], IngestConfig())
    assert kept == [] and [q.reason for q in quarantined] == ["clock_jump"]
    for bad in (0, -1.0, float("nan"), True, "5"):
        with pytest.raises(ValueError, match="max_clock_gap_ticks must be a positive number"):
            IngestConfig(max_clock_gap_ticks=bad)


@pytest.mark.parametrize("step_ns", [-1, 0, -TICK // 2, -3 * TICK])
def test_a_step_backwards_or_a_repeated_timestamp_always_quarantines(step_ns):
    raw = _raw(_stream(gap_after=80, step_ns=step_ns))
    issues = quality_issues(raw)
    assert [r for r, _ in issues] == ["clock_jump"]
    assert "after tick 80 (t=0.800s; " in issues[0][1]
    assert issues[0][1].endswith("backwards" if step_ns < 0 else "a repeated timestamp")
    assert clock_gap_flags(raw) == []
    kept, quarantined = gate_and_sync([raw], IngestConfig(max_clock_gap_ticks=100.0))  # no limit helps
    assert kept == [] and [q.reason for q in quarantined] == ["clock_jump"]


def test_real_100hz_log_at_25hz_with_one_64ms_gap_is_kept_and_flagged():
    # 106 s of 100 Hz joint states (10,600 messages) with one 64 ms middleware hiccup after message 5231.
    n, at = 10_600, 5231
    t = _stream(n, gap_after=at, step_ns=64 * MS)
    raw = _raw(t)
    assert _reasons(raw) == []  # the old rule (5 stream periods = 50 ms) quarantined it whole
    kept, quarantined = gate_and_sync([raw], IngestConfig())
    assert quarantined == [] and len(kept) == 1
    ep = kept[0]
    (flag,) = _gaps(ep.flags)
    assert flag == (
        "clock_gap: state timestamps step by 0.064s after tick 5231 (t=52.310s; 1.60 control ticks of 40 ms); "
        "a gap of at most 5 ticks: kept"
    )
    (gap,) = find_clock_gaps(t, control_tick_ns(t, CONTROL_HZ))
    assert (gap.index, gap.at_ns, gap.step_ns, gap.tick_ns) == (5231, 52_310 * MS, 64 * MS, TICK)
    assert gap.ticks == pytest.approx(1.6) and gap.step_s == pytest.approx(0.064) and gap.at_s == pytest.approx(52.31)
    # The place is a tick of the synced episode: the gap lies between its ticks 5231 and 5232.
    assert ep.n_ticks == n and ep.t[at + 1] - ep.t[at] == pytest.approx(0.064)
    assert ep.counts["action_ticks_missing"] == 0


def test_jitter_within_one_and_a_half_ticks_is_not_flagged():
    raw = _raw(_stream(gap_after=50, step_ns=60 * MS))  # 1.5 ticks: the default tolerance still bridges it
    assert _reasons(raw) == [] and clock_gap_flags(raw) == []
    raw = _raw(_stream(gap_after=50, step_ns=60 * MS + 1))
    assert len(clock_gap_flags(raw)) == 1


def test_without_a_control_rate_the_stream_period_is_the_tick():
    # The old rule for a stream at its control rate: 5 of its periods.
    at_limit = _raw(_stream(gap_after=60, step_ns=50 * MS), control_rate_hz=None)
    assert _reasons(at_limit) == [] and "5.00 control ticks of 10 ms" in clock_gap_flags(at_limit)[0]
    past = _raw(_stream(gap_after=60, step_ns=64 * MS), control_rate_hz=None)
    assert _reasons(past) == ["clock_jump"]


def test_a_stream_slower_than_its_control_rate_has_no_gaps():
    raw = _raw(_stream(hz=10.0), control_rate_hz=100.0)  # every step is 10 control ticks of the rate
    assert _reasons(raw) == [] and clock_gap_flags(raw) == []


def test_many_gaps_are_flagged_one_by_one_then_summed_up():
    t = np.arange(300, dtype=np.int64) * 10 * MS
    gaps_after = list(range(20, 20 + 30 * 8, 30))  # 8 gaps, the longest (3 ticks) the sixth
    for i, after in enumerate(gaps_after):
        t[after + 1 :] += (120 * MS if i == 5 else 64 * MS) - 10 * MS
    raw = _raw(t)
    assert _reasons(raw) == []
    flags = clock_gap_flags(raw)
    assert len(flags) == CLOCK_GAP_FLAGS_MAX + 1
    assert [f"after tick {a} " in f for a, f in zip(gaps_after, flags[:-1])] == [True] * CLOCK_GAP_FLAGS_MAX
    assert flags[-1].startswith("clock_gap: 3 more forward gaps, the longest: state timestamps step by 0.120s")
    assert f"after tick {gaps_after[5]} " in flags[-1] and "3.00 control ticks of 40 ms" in flags[-1]


@pytest.mark.parametrize("robot", builtin_robot_names())
def test_the_generators_shortest_clock_jump_still_quarantines(robot):
    # The generator injects jumps of 0.5-3.0 s (assets/generator/generator.py) on top of a period.
    rate = get_spec(robot).control_rate_hz
    period = int(round(1e9 / rate))
    t = np.arange(60, dtype=np.int64) * period
    t[30:] += 500 * MS  # the shortest injected jump
    raw = _raw(t, control_rate_hz=rate)
    assert _reasons(raw) == ["clock_jump"], (robot, rate)
    assert (500 * MS + period) / period > MAX_CLOCK_GAP_TICKS
