"""Sync and quality-gate decisions on cases built to sit on their thresholds.

Each test pins the exact value a decision must produce just inside and just outside a bound
(tolerance, clock-gap limit in control ticks, minimum length, constant epsilon, missing share), on a tie, and
for both directions of a clock step.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from assets.core.types import RawEpisode, TimedArray, TimedImages
from assets.episodes.sync import (
    CONSTANT_EPS,
    MAX_CLOCK_GAP_TICKS,
    MIN_TICKS,
    find_clock_jumps,
    median_period_ns,
    nearest_within,
    post_sync_issues,
    quality_issues,
    sync_episode,
)

PERIOD = 100_000_000  # 10 Hz ticks [ns]
MS = 1_000_000


def ticks(n: int) -> np.ndarray:
    return np.arange(n, dtype=np.int64) * PERIOD


def episode(n: int = 12, *, action_t: np.ndarray | None = None, cams: dict | None = None, **kw) -> RawEpisode:
    t = ticks(n)
    q = np.column_stack([np.arange(n, dtype=float), np.arange(n, dtype=float) ** 2])
    at = t if action_t is None else action_t
    m = np.arange(at.size, dtype=float)
    a = np.column_stack([m * 0.5, np.ones(at.size), m])
    raw = RawEpisode(
        Path("rec.mcap"), "0" * 64, "ep7", "ur5", 10.0, "push", TimedArray(t, q), TimedArray(at, a), images=cams or {}
    )
    for k, v in kw.items():
        setattr(raw, k, v)
    return raw


def reasons(raw: RawEpisode, known=("ur5",)) -> list[str]:
    return [r for r, _ in quality_issues(raw, None if known is None else set(known))]


def details(raw: RawEpisode) -> list[str]:
    return [d for _, d in quality_issues(raw, {"ur5"})]


# --- median period and clock jumps ---------------------------------------------------------
def test_median_period_ignores_non_positive_steps():
    # Steps 10, 0, 20, -5: only 10 and 20 count, median 15 (with the zero step it would be 10).
    assert median_period_ns(np.array([0, 10, 10, 30, 25])) == 15.0
    assert np.isnan(median_period_ns(np.array([5, 5, 5])))
    assert np.isnan(median_period_ns(np.array([5])))


def test_clock_jump_limit_boundary_forward():
    # Without a control tick given, the stream's median period is the tick (as for a stream at its control rate).
    assert MAX_CLOCK_GAP_TICKS == 5.0
    base = np.cumsum([0] + [100] * 8).astype(np.int64)
    at_bound = np.concatenate([base, base[-1] + np.array([500, 600])])  # a step of exactly 5 periods
    assert find_clock_jumps(at_bound) == []
    past = np.concatenate([base, base[-1] + np.array([501, 601])])  # one ns more
    assert find_clock_jumps(past) == [8]
    assert find_clock_jumps(past, max_gap_ticks=5.01) == []  # the limit is honoured
    assert find_clock_jumps(past, max_gap_ticks=5.0) == [8]
    assert find_clock_jumps(past, tick_ns=200) == []  # ... in the control ticks given: 2.5 ticks of 200 ns


def test_clock_jump_backward_and_zero_steps():
    back = np.array([0, 100, 200, 199, 300, 400], dtype=np.int64)  # one ns backwards
    assert find_clock_jumps(back) == [2]
    repeat = np.array([0, 100, 200, 200, 300, 400], dtype=np.int64)  # a repeated timestamp
    assert find_clock_jumps(repeat) == [2]
    both = np.array([0, 100, 50, 150, 10_000, 10_100], dtype=np.int64)
    assert find_clock_jumps(both) == [1, 3]


def test_clock_jumps_need_three_timestamps():
    assert find_clock_jumps(np.array([0, -5], dtype=np.int64)) == []
    assert find_clock_jumps(np.array([0, 10, 0], dtype=np.int64)) == [1]  # three: checked


def test_clock_jump_detail_reports_the_signed_step_in_seconds():
    fwd = episode(12)
    fwd.state.t_ns[6:] += 2_000_000_000
    assert reasons(fwd) == ["clock_jump"]
    assert details(fwd) == [
        "rec.mcap [ep7]: state timestamps step by 2.100s after tick 5 (t=0.500s; 21.00 control ticks of 100 ms): "
        "more than 5 control ticks"
    ]
    back = episode(12)
    back.state.t_ns[6:] -= 2 * PERIOD  # tick 6 lands 0.1 s before tick 5
    assert reasons(back) == ["clock_jump"]
    assert details(back) == [
        "rec.mcap [ep7]: state timestamps step by -0.100s after tick 5 (t=0.500s; -1.00 control ticks of 100 ms): "
        "backwards"
    ]


# --- nearest sample within tolerance ---------------------------------------------------------
def test_nearest_within_boundary_is_inclusive():
    samples = np.array([0, 100], dtype=np.int64)
    assert nearest_within(np.array([20]), samples, 20).tolist() == [0]  # exactly the tolerance
    assert nearest_within(np.array([21]), samples, 20).tolist() == [-1]
    assert nearest_within(np.array([79]), samples, 21).tolist() == [1]  # from the sample above
    assert nearest_within(np.array([78]), samples, 21).tolist() == [-1]


def test_nearest_within_tie_goes_to_the_earlier_sample():
    samples = np.array([0, 100, 200], dtype=np.int64)
    assert nearest_within(np.array([50, 150]), samples, 60).tolist() == [0, 1]
    assert nearest_within(np.array([51, 149]), samples, 60).tolist() == [1, 1]


def test_nearest_within_outside_the_sample_range_and_empty():
    samples = np.array([100, 200], dtype=np.int64)
    assert nearest_within(np.array([0, 90, 200, 205, 400]), samples, 10).tolist() == [-1, 0, 1, 1, -1]
    assert nearest_within(np.array([0, 1, 2]), np.array([], dtype=np.int64), 1e9).tolist() == [-1, -1, -1]
    assert nearest_within(np.array([0, 1, 2]), np.array([], dtype=np.int64), 1e9).dtype == np.int64


# --- sync tolerance: half a period (+1 ms) by default ---------------------------------------
def test_default_tolerance_is_half_a_period_plus_a_millisecond():
    # Actions every third tick, late by the offset: tick 3k sees its sample at the offset,
    # tick 3k+1 at 100 ms - offset, tick 3k+2 at 100 ms + offset or more (always too far).
    n = 12
    half = PERIOD // 2 + MS
    ep = sync_episode(episode(n, action_t=ticks(n)[::3] + half))  # exactly the tolerance
    assert ep.counts["action_ticks_missing"] == 4 and ep.counts["action_samples_dropped"] == 0
    assert np.isfinite(ep.action[[0, 1, 3, 4]]).all() and np.isnan(ep.action[[2, 5]]).all()
    ep = sync_episode(episode(n, action_t=ticks(n)[::3] + half + 1))  # one ns later
    assert ep.counts["action_ticks_missing"] == 8 and ep.counts["action_samples_dropped"] == 0
    assert np.isnan(ep.action[[0, 2, 3, 5]]).all() and np.isfinite(ep.action[[1, 4]]).all()
    raw = episode(n)
    ep = sync_episode(raw)
    np.testing.assert_array_equal(ep.state, raw.state.values)
    np.testing.assert_array_equal(ep.action, raw.action.values)


def test_explicit_tolerance_replaces_the_default():
    n = 12
    late = episode(n, action_t=ticks(n) + 20 * MS)
    assert sync_episode(late, tolerance_s=0.02).counts["action_ticks_missing"] == 0
    ep = sync_episode(late, tolerance_s=0.019)
    assert ep.counts["action_ticks_missing"] == n and ep.counts["action_samples_dropped"] == n


def test_unclaimed_samples_are_dropped_and_missing_ticks_are_nan():
    n = 12
    at = np.sort(np.concatenate([ticks(n)[:8], ticks(n)[:8] + 10 * MS]))  # two samples per tick, none after 0.7 s
    raw = episode(n, action_t=at)
    ep = sync_episode(raw)
    assert ep.counts == {"ticks": n, "action_ticks_missing": 4, "action_samples_dropped": 8}
    assert np.isnan(ep.action[8:]).all() and np.isfinite(ep.action[:8]).all()
    np.testing.assert_array_equal(ep.action[:8], raw.action.values[0:16:2])  # the exact sample wins
    np.testing.assert_allclose(ep.t, np.arange(n) * 0.1)
    assert ep.state.dtype == float and ep.n_ticks == n


def test_extras_are_aligned_and_counted_by_name():
    n = 12
    raw = episode(n)
    raw.extras["gripper"] = TimedArray(ticks(n)[::2] + 3 * MS, np.arange(6, dtype=float)[:, None])
    ep = sync_episode(raw)
    assert ep.counts["gripper_ticks_missing"] == 6 and ep.counts["gripper_samples_dropped"] == 0
    assert ep.extras["gripper"][::2, 0].tolist() == [0, 1, 2, 3, 4, 5]
    assert np.isnan(ep.extras["gripper"][1::2]).all()


def test_camera_tolerance_is_at_least_half_its_own_period():
    n = 12
    cam_t = ticks(n)[::2]  # 5 Hz: odd ticks lie 0.1 s from a frame, half a camera period
    cam = {"rgb": TimedImages(cam_t, [b"f"] * cam_t.size, "jpeg")}
    ep = sync_episode(episode(n, cams=cam))
    assert ep.counts["rgb_ticks_without_frame"] == 0 and ep.counts["rgb_frames_dropped"] == 0
    assert ep.image_index["rgb"].tolist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5]  # ties: the earlier frame
    assert ep.image_valid("rgb").all()
    # An explicit tolerance applies to cameras as given: the odd ticks lose their frame.
    ep = sync_episode(episode(n, cams=cam), tolerance_s=0.05)
    assert ep.counts["rgb_ticks_without_frame"] == 6 and ep.counts["rgb_frames_dropped"] == 0
    assert ep.image_index["rgb"].tolist() == [0, -1, 1, -1, 2, -1, 3, -1, 4, -1, 5, -1]
    # Past half a camera period (+1 ms) from the last frame a tick has none.
    short = {"rgb": TimedImages(cam_t[:3], [b"f"] * 3, "jpeg")}  # frames at 0, 0.2, 0.4 s
    ep = sync_episode(episode(n, cams=short))
    assert ep.image_index["rgb"].tolist() == [0, 0, 1, 1, 2, 2] + [-1] * 6


def test_camera_frames_no_tick_claims_are_dropped():
    n = 12
    cam_t = np.sort(np.concatenate([ticks(n), ticks(n) + 40 * MS]))  # 2 frames per tick, the exact one wins
    cam = {"rgb": TimedImages(cam_t, [b"f"] * cam_t.size, "jpeg")}
    ep = sync_episode(episode(n, cams=cam))
    assert ep.counts["rgb_frames_dropped"] == n and ep.counts["rgb_ticks_without_frame"] == 0


# --- quality gate thresholds ---------------------------------------------------------------------
def test_min_ticks_boundary():
    assert MIN_TICKS == 10
    assert reasons(episode(MIN_TICKS)) == []
    assert reasons(episode(MIN_TICKS - 1)) == ["too_short"]
    assert details(episode(MIN_TICKS - 1)) == ["rec.mcap [ep7]: 9 ticks (< 10)"]


def test_constant_eps_boundary_and_per_column_rule():
    assert CONSTANT_EPS == 1e-8
    raw = episode()
    raw.state.values[:] = 3.0
    raw.state.values[4, 1] += 0.9e-8  # spread just under the epsilon: still constant
    assert reasons(raw) == ["constant_state"]
    assert details(raw) == ["rec.mcap [ep7]: state never changes over 12 ticks"]
    raw.state.values[4, 1] = 3.0 + 1.1e-8  # just over: it moves
    assert reasons(raw) == []
    raw.state.values[:, 1] = 0.0
    raw.state.values[4, 1] = 1e-8  # a spread of exactly the epsilon is a change
    assert reasons(raw) == []
    one_moves = episode()
    one_moves.action.values[:, :2] = 1.0  # two constant columns, the third moves: not constant
    assert reasons(one_moves) == []


def test_two_ticks_can_be_constant_one_cannot():
    two = episode(2)
    two.state.values[:] = 1.0
    two.action.values[:] = 1.0
    assert reasons(two) == ["too_short", "constant_state", "constant_action"]
    assert reasons(episode(1)) == ["too_short"]


def test_non_finite_values_beat_the_constant_check_and_name_the_first_row():
    raw = episode()
    raw.action.values[:] = 1.0
    raw.action.values[[3, 8], 0] = [np.inf, np.nan]
    assert reasons(raw) == ["nan_action"]
    assert details(raw) == ["rec.mcap [ep7]: non-finite action at 2 ticks (first 3)"]
    raw = episode()
    raw.state.values[0, 1] = -np.inf
    assert details(raw) == ["rec.mcap [ep7]: non-finite state at 1 ticks (first 0)"]


def test_declared_counts_must_match_exactly():
    assert reasons(episode(12, declared={"n_ticks": 12})) == []
    assert reasons(episode(12, declared={"n_ticks": 11})) == ["count_mismatch"]
    assert details(episode(12, declared={"n_ticks": 13})) == [
        "rec.mcap [ep7]: metadata declares 13 ticks, the state stream has 12"
    ]
    cams = {"a": TimedImages(ticks(4), [b"f"] * 4, "jpeg"), "b": TimedImages(ticks(6), [b"f"] * 6, "jpeg")}
    assert reasons(episode(12, cams=cams, declared={"n_frames": 6})) == []  # the larger camera counts
    assert details(episode(12, cams=cams, declared={"n_frames": 4})) == [
        "rec.mcap [ep7]: metadata declares 4 camera frames, found 6"
    ]
    assert reasons(episode(12, declared={"n_frames": 4})) == []  # no camera: nothing to compare


def test_robot_check_only_with_a_registry_and_missing_streams_stop_the_gate():
    assert reasons(episode(robot="atlas"), known=None) == []
    assert reasons(episode(robot="atlas")) == ["unknown_robot"]
    assert details(episode(robot="atlas")) == ["rec.mcap [ep7]: robot 'atlas' is not in the embodiment registry"]
    # Without a stream the rest is not checked (no too_short for the 3 remaining ticks either).
    no_state = episode(3, state=None, robot="atlas")
    assert reasons(no_state) == ["unknown_robot", "missing_modality"]
    assert details(no_state)[1] == "rec.mcap [ep7]: no state stream"
    empty_action = episode(3, action=TimedArray(np.zeros(0, np.int64), np.zeros((0, 3))))
    assert reasons(empty_action) == ["missing_modality"]
    assert details(empty_action) == ["rec.mcap [ep7]: no action stream"]
    empty_state = episode(3, state=TimedArray(np.zeros(0, np.int64), np.zeros((0, 2))), action=None)
    assert reasons(empty_state) == ["missing_modality", "missing_modality"]


def test_an_unknown_robot_stops_the_gate():
    raw = episode(5, robot="atlas")
    raw.action.values[:] = 0.0
    assert reasons(raw) == ["unknown_robot"]


def test_gate_reports_every_issue_in_order():
    raw = episode(5, declared={"n_ticks": 6})
    raw.state.t_ns[3:] -= 3 * PERIOD
    raw.state.values[2, 0] = np.nan
    raw.action.values[:] = 0.0
    assert reasons(raw) == ["too_short", "count_mismatch", "clock_jump", "nan_state", "constant_action"]


# --- after sync: missing actions and the share of ticks without a frame ---------------------------
def _synced_with_frames(n_frames_missing: int, n: int = 10):
    cam_t = ticks(n)[n_frames_missing:]
    cam = {"rgb": TimedImages(cam_t, [b"f"] * cam_t.size, "jpeg")}
    return sync_episode(episode(n, cams=cam), tolerance_s=0.01)


def test_dropped_frames_share_boundary():
    assert post_sync_issues(_synced_with_frames(2)) == []  # 2/10 = exactly the share
    issues = post_sync_issues(_synced_with_frames(3))
    assert issues == [("dropped_frames", "rec.mcap [ep7]: camera rgb has no frame within tolerance at 3/10 ticks")]
    assert post_sync_issues(_synced_with_frames(3), max_missing_share=0.3) == []


def test_any_missing_action_is_a_missing_modality():
    n = 12
    ep = sync_episode(episode(n, action_t=ticks(n)[:-1]), tolerance_s=0.01)
    assert post_sync_issues(ep) == [("missing_modality", "rec.mcap [ep7]: no action within tolerance at 1 ticks")]
    assert post_sync_issues(sync_episode(episode(n), tolerance_s=0.01)) == []


def test_one_nanosecond_steps_are_a_period_not_a_jump():
    t = np.arange(6, dtype=np.int64)  # a 1 GHz clock: every step is 1 ns
    assert median_period_ns(t) == 1.0
    assert find_clock_jumps(t) == []


def test_constant_columns_at_different_levels_are_constant():
    raw = episode()
    raw.state.values[:, 0], raw.state.values[:, 1] = 1.0, 5.0
    assert reasons(raw) == ["constant_state"]


def test_epoch_nanosecond_timestamps_keep_their_resolution():
    # Real logs carry ~1.7e18 ns since the epoch, beyond float64's 2^53: a float would lose 1 ns steps.
    t0 = 1_700_000_000_000_000_000
    n = 12
    raw = episode(n, action_t=t0 + ticks(n)[::3] + PERIOD // 2 + MS + 1)
    raw.state.t_ns = raw.state.t_ns + t0
    ep = sync_episode(raw)
    assert ep.counts["action_ticks_missing"] == 8  # one ns past the tolerance, as at t0 = 0
    np.testing.assert_allclose(ep.t, np.arange(n) * 0.1, rtol=1e-12)
    cam_t = t0 + ticks(n)[:3] * 2 + 1  # 5 Hz frames 1 ns after the even ticks
    raw.images = {"rgb": TimedImages(cam_t, [b"f"] * 3, "jpeg")}
    assert sync_episode(raw).image_index["rgb"].tolist() == [0, 0, 1, 1, 2, 2] + [-1] * 6
    jumps = t0 + np.cumsum([0] + [100] * 8 + [501, 100]).astype(np.int64)
    assert find_clock_jumps(jumps) == [8]


def test_a_long_explicit_tolerance_is_exact_to_the_nanosecond():
    n = 12
    late = episode(n, action_t=ticks(n) + 10 * 1_000_000_000 + 5)  # the first sample 10 s + 5 ns after tick 0
    ep = sync_episode(late, tolerance_s=10.0)
    assert ep.counts["action_ticks_missing"] == 1 and ep.image_index == {}  # only tick 0 is 5 ns too far


def test_a_missing_stream_says_what_the_reader_knows():
    import numpy as np

    from assets.core.types import RawEpisode, TimedArray

    t = np.arange(10, dtype=np.int64) * 10_000_000
    raw = RawEpisode(
        source=Path("bag.mcap"),
        source_sha256="0",
        episode_key="bag",
        robot="panda",
        control_rate_hz=100.0,
        instruction="",
        state=TimedArray(t, np.random.default_rng(0).normal(size=(10, 7))),
        action=None,
        problems=["no topic mapped to action; no mapping given: pass --mapping FILE (docs/ingestion.md)"],
    )
    assert quality_issues(raw) == [
        (
            "missing_modality",
            "bag.mcap [bag]: no action stream: no topic mapped to action; no mapping given: pass --mapping FILE "
            "(docs/ingestion.md)",
        )
    ]
    raw.problems = []
    assert quality_issues(raw) == [("missing_modality", "bag.mcap [bag]: no action stream")]
