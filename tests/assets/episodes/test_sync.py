from pathlib import Path

import numpy as np

from assets.core.types import RawEpisode, TimedArray, TimedImages
from assets.episodes.sync import find_clock_jumps, nearest_within, quality_issues, sync_episode

RATE = 10.0


def _raw(n=30, cam_rate=5.0, **kw) -> RawEpisode:
    t = (np.arange(n) / RATE * 1e9).astype(np.int64)
    q = np.column_stack([np.sin(np.arange(n) / 5.0), np.cos(np.arange(n) / 7.0)])
    a = np.column_stack([q[:, 0] + 0.1, q[:, 1], np.ones(n)])
    tc = (np.arange(int(n / RATE * cam_rate)) / cam_rate * 1e9).astype(np.int64)
    raw = RawEpisode(
        Path("x.mcap"),
        "0" * 64,
        "ep0",
        "ur5",
        RATE,
        "push the cube",
        TimedArray(t, q),
        TimedArray(t, a),
        images={"rgb": TimedImages(tc, [b"jpeg"] * tc.size, "jpeg")},
        declared={"n_ticks": n, "n_frames": int(tc.size)},
    )
    for k, v in kw.items():
        setattr(raw, k, v)
    return raw


def test_nearest_within_tolerance():
    ticks = np.array([0, 100, 200, 300])
    samples = np.array([10, 190, 500])
    assert nearest_within(ticks, samples, 20).tolist() == [0, -1, 1, -1]


def test_sync_matches_slow_camera_to_fast_ticks_and_counts_gaps():
    raw = _raw()
    ep = sync_episode(raw)
    assert ep.n_ticks == 30 and ep.counts["rgb_ticks_without_frame"] == 0
    # 5 Hz camera on 10 Hz ticks: every frame is used, each for about two ticks.
    assert np.unique(ep.image_index["rgb"]).size == raw.images["rgb"].t_ns.size
    # Drop frames 4..9: ticks in that second have nothing within half a camera period.
    imgs = raw.images["rgb"]
    keep = np.r_[0:4, 10 : imgs.t_ns.size]
    raw.images["rgb"] = TimedImages(imgs.t_ns[keep], [imgs.frames[i] for i in keep], "jpeg")
    ep = sync_episode(raw)
    # Frames at 0.6 s and 2.0 s cover ticks up to 0.7 s and from 1.9 s (tolerance 0.1 s).
    assert ep.counts["rgb_ticks_without_frame"] == 11
    assert not ep.image_valid("rgb")[8:19].any() and ep.image_valid("rgb")[[7, 19]].all()


def test_quality_gate_reasons():
    ok = _raw()
    assert quality_issues(ok, {"ur5"}) == []
    reasons = lambda raw: [r for r, _ in quality_issues(raw, {"ur5"})]  # noqa: E731
    bad = _raw()
    bad.state.values[5, 0] = np.nan
    assert reasons(bad) == ["nan_state"]
    const = _raw()
    const.action.values[:] = 1.0
    assert reasons(const) == ["constant_action"]
    assert reasons(_raw(n=5, declared={"n_ticks": 5})) == ["too_short"]
    assert reasons(_raw(robot="robby")) == ["unknown_robot"]
    assert reasons(_raw(declared={"n_ticks": 31, "n_frames": 15})) == ["count_mismatch"]
    jump = _raw()
    jump.state.t_ns[12:] += 2_000_000_000
    assert reasons(jump) == ["clock_jump"] and find_clock_jumps(jump.state.t_ns) == [11]
    assert reasons(_raw(action=None)) == ["missing_modality"]
    msg = quality_issues(_raw(robot="robby"), {"ur5"})[0][1]
    assert msg.startswith("x.mcap [ep0]: robot 'robby'")
