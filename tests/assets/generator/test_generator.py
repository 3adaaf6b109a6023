import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from assets.core import mcap_schema as S
from assets.generator.build import TIMINGS_FILE, generate_robot, verify_manifest
from assets.generator.expert import UnreachableTargetError, Waypoint, plan_waypoints
from assets.generator.generator import episode_to_mcap, generate_episode
from assets.generator.outcome import outcome
from assets.generator.profiles import DefectRates, Profile, UnknownProfileError, get_profile
from assets.generator.tasks import TASK_FAMILIES
from assets.readers.own_mcap import RecordingError, read_recording
from sim_eval.robots.plant import load_robot
from sim_eval.robots.registry import UnknownRobotError, get_spec

CLEAN = DefectRates(0, 0, 0, 0, 0, 0)
DOCUMENTED_TOPICS = {
    S.TOPIC_JOINT_STATE,
    S.TOPIC_ACTION,
    S.TOPIC_EE_POSE,
    S.TOPIC_OBJECTS,
    S.TOPIC_CAMERA,
    S.TOPIC_CALIBRATION,
    S.TOPIC_EMBODIMENT,
    S.TOPIC_INSTRUCTION,
}


def _files(root: Path):
    return sorted(root.glob("*/*.mcap"))


def test_tiny_profile_covers_every_task_family(tiny_dataset, tiny_labels):
    files = _files(tiny_dataset)
    prof = get_profile("tiny")
    assert len(files) == prof.n_episodes == 15
    labels = tiny_labels
    assert {v["task_family"] for v in labels.values()} == set(TASK_FAMILIES)
    manifest = json.loads((tiny_dataset / "ur5" / "manifest.json").read_text())
    assert manifest["summary"]["by_task"] == {f: 1 for f in TASK_FAMILIES}


def test_files_open_with_mcap_reader_and_have_documented_topics_at_their_rates(tiny_dataset, tiny_labels):
    labels = tiny_labels
    checked = 0
    for path in _files(tiny_dataset):
        lab = labels[path.stem]
        if "truncated" in lab["defects"]:
            continue
        with open(path, "rb") as f:
            reader = make_reader(f, validate_crcs=True)
            summary = reader.get_summary()
            assert reader.get_header().profile == "xembody"
            topics = {c.topic for c in summary.channels.values()}
            assert topics == DOCUMENTED_TOPICS
            assert all(ci.compression == "zstd" for ci in summary.chunk_indexes)
        rec = read_recording(path)
        spec = get_spec(rec.episode["robot"])
        if "clock_jump" not in lab["defects"]:
            dt = np.diff(rec.stream(S.TOPIC_JOINT_STATE).log_time_ns) / 1e9
            assert np.median(dt) == pytest.approx(1 / spec.control_rate_hz, rel=1e-3)
            assert np.diff(rec.stream(S.TOPIC_ACTION).log_time_ns).min() > 0
            if "dropped_frames" not in lab["defects"]:
                cam_dt = np.diff(rec.stream(S.TOPIC_CAMERA).log_time_ns) / 1e9
                assert np.median(cam_dt) == pytest.approx(1 / spec.camera.rate_hz, rel=1e-3)
                assert len(rec.stream(S.TOPIC_CAMERA).messages) == int(rec.episode["n_frames"])
        assert len(rec.stream(S.TOPIC_JOINT_STATE).messages) == int(rec.episode["n_ticks"])
        assert rec.embodiment["robot"] == spec.name
        assert rec.instruction["task_family"] == rec.episode["task_family"]
        hdr, jpeg = rec.stream(S.TOPIC_CAMERA).messages[0]
        assert (hdr["width"], hdr["height"]) == (spec.camera.width, spec.camera.height) and jpeg[:2] == b"\xff\xd8"
        checked += 1
    assert checked >= 10


def test_expert_trajectories_respect_joint_and_velocity_limits(tiny_dataset):
    for path in _files(tiny_dataset):
        try:
            rec = read_recording(path)
        except RecordingError:
            continue  # truncated on purpose
        robot = load_robot(rec.episode["robot"])
        q = rec.array(S.TOPIC_JOINT_STATE, "position")
        finite = np.all(np.isfinite(q), axis=1)
        if "nan_state" not in rec.labels["defects"]:
            assert finite.all(), path.name
        qf = q[finite]
        assert np.all(qf >= robot.limits.lower - 1e-6) and np.all(qf <= robot.limits.upper + 1e-6), path.name
        qd = rec.array(S.TOPIC_JOINT_STATE, "velocity")
        assert np.all(np.abs(qd) <= robot.limits.velocity * 0.6 + 1e-6), path.name
        # Finite differences at the control rate agree with the recorded velocities' bound.
        rate = robot.spec.control_rate_hz
        both = finite[1:] & finite[:-1]
        fd = np.abs(np.diff(q, axis=0)[both]) * rate
        assert np.all(fd <= robot.limits.velocity + 1e-6), path.name


def test_actions_follow_the_robot_convention(tiny_dataset):
    for path in _files(tiny_dataset):
        try:
            rec = read_recording(path)
        except RecordingError:
            continue
        spec = get_spec(rec.episode["robot"])
        a = rec.array(S.TOPIC_ACTION, "action")
        assert a.shape[1] == spec.action_dim
        if spec.action_convention == "joint_position" and "nan_state" not in rec.labels["defects"]:
            q = rec.array(S.TOPIC_JOINT_STATE, "position")
            np.testing.assert_allclose(a[:-1, :-1], q[1:], atol=1e-6)  # target = next tick's position
        if spec.action_convention == "ee_delta":
            p = rec.array(S.TOPIC_EE_POSE, "position")
            np.testing.assert_allclose(a[:-1, :3], np.diff(p, axis=0), atol=1e-5)


@pytest.fixture(scope="module")
def defect_profile():
    return Profile(
        "defects",
        ("pepper_arm",),
        ("pick_place", "relocate"),
        3,
        seed=5,
        defects=DefectRates(
            task_failure=1.0, miscalibration=1.0, nan_state=1.0, dropped_frames=1.0, truncated=0.0, clock_jump=1.0
        ),
    )


def test_labels_match_injected_defects(defect_profile):
    seen_failures = set()
    for family in defect_profile.families:
        for i in range(defect_profile.episodes_per_pair):
            ep = generate_episode("pepper_arm", family, i, defect_profile)
            lab = ep.labels
            assert {"miscalibration", "nan_state", "dropped_frames", "clock_jump"} <= set(lab.defects)
            assert lab.failure in ("missed_grasp", "wrong_place", "stall") and not lab.success
            seen_failures.add(lab.failure)
            # miscalibration: recorded extrinsics differ from the true camera pose by the labelled offset
            off = ep.X_BC_true.inverse() @ ep.X_BC_recorded
            np.testing.assert_allclose(off.translation(), lab.details["calibration_offset"]["xyz_m"], atol=1e-4)
            # nan state exactly on the labelled ticks
            a, b = lab.details["nan_ticks"]
            bad = np.where(~np.all(np.isfinite(ep.q), axis=1))[0]
            assert bad.min() == a and bad.max() == b - 1
            # dropped frames: the labelled range is missing
            s, e = lab.details["dropped_frames"]
            assert not set(range(s, e)) & set(ep.frame_index.tolist())
            assert len(ep.frames) == ep.n_frames_expected - (e - s)
            # clock jump: the recorded times step by the labelled amount
            jump = lab.details["clock_jump"]["jump_ns"]
            assert set(np.unique(ep.tick_offset_ns).tolist()) == {0, jump}
            # failures
            obj_final = np.array(ep.objects[-1][ep.layout.obj][:2])
            goal = np.array(lab.details["goal_xy"])
            if lab.failure == "missed_grasp":
                assert all(att is None for att in ep.attached)
                np.testing.assert_allclose(obj_final, ep.layout.obj_xy, atol=1e-6)  # stored with 6 decimals
            # every label is what its recording shows (assets/generator/outcome.py)
            plate = goal if ep.layout.target else None
            seen = outcome(ep.layout.obj_xy, goal, obj_final, plate).as_dict()
            got = dict(lab.details["outcome"])
            assert (got.pop("success"), got.pop("reason")) == (seen.pop("success"), seen.pop("reason"))
            assert got == pytest.approx(seen, rel=1e-3, abs=2e-4)  # positions are stored rounded
            if lab.failure == "wrong_place":
                assert lab.details["outcome"]["success"] is False
                assert lab.details["outcome"]["reason"] in ("ends off the plate", "moved the wrong way", "hardly moved")
            if lab.failure == "stall":
                t_stall = lab.details["stall_at_s"]
                later = ep.t > t_stall
                assert np.allclose(ep.qd[later], 0.0)
                held = ep.q[later][np.all(np.isfinite(ep.q[later]), axis=1)]
                assert np.ptp(held, axis=0).max() < 1e-9
    assert len(seen_failures) >= 2


def test_clean_episodes_succeed():
    prof = Profile("clean", ("xarm7",), TASK_FAMILIES, 1, seed=1, defects=CLEAN)
    for family in TASK_FAMILIES:
        ep = generate_episode("xarm7", family, 0, prof)
        assert ep.labels.defects == [] and ep.labels.failure is None
        assert ep.labels.success, (family, ep.labels.details)
        assert ep.labels.details["outcome"]["success"] is True


def test_truncated_file_is_reported_with_its_name(tmp_path):
    prof = Profile("trunc", ("pepper_arm",), ("push",), 1, defects=DefectRates(0, 0, 0, 0, 1.0, 0))
    ep = generate_episode("pepper_arm", "push", 0, prof)
    p = tmp_path / "cut.mcap"
    p.write_bytes(episode_to_mcap(ep, prof))
    with pytest.raises(RecordingError, match="cut.mcap: corrupt or truncated"):
        read_recording(p)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(RecordingError, match="empty.mcap: empty file"):
        read_recording(tmp_path / "empty.mcap")


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    prof = Profile("det", ("pepper_arm",), ("pick_place", "push"), 1, seed=11)
    a = generate_robot(prof, "pepper_arm", tmp_path / "a")
    b = generate_robot(prof, "pepper_arm", tmp_path / "b", force=True)
    ma = json.loads((tmp_path / "a/det/pepper_arm/manifest.json").read_text())
    mb = json.loads((tmp_path / "b/det/pepper_arm/manifest.json").read_text())
    assert [e["sha256"] for e in ma["episodes"]] == [e["sha256"] for e in mb["episodes"]]
    assert a.fingerprint == b.fingerprint
    generate_robot(prof.with_overrides(seed=12), "pepper_arm", tmp_path / "c")
    mc = json.loads((tmp_path / "c/det/pepper_arm/manifest.json").read_text())
    assert [e["sha256"] for e in mc["episodes"]] != [e["sha256"] for e in ma["episodes"]]
    # Re-running is idempotent: nothing regenerated, files untouched.
    mtimes = {p: p.stat().st_mtime_ns for p in (tmp_path / "a/det/pepper_arm").iterdir()}
    again = generate_robot(prof, "pepper_arm", tmp_path / "a")
    assert again.skipped and {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    # A tampered file is noticed and regenerated.
    victim = tmp_path / "a/det/pepper_arm" / ma["episodes"][0]["file"]
    victim.write_bytes(b"garbage")
    assert not generate_robot(prof, "pepper_arm", tmp_path / "a").skipped
    assert victim.read_bytes()[:8] == b"\x89MCAP0\r\n"


def test_regenerating_a_robot_of_tiny_gives_a_byte_identical_manifest(tiny_dataset, tmp_path):
    """The manifest (and the labels) are reproducible: timings go to timings.json only."""
    prof = get_profile("tiny")
    res = generate_robot(prof, "pepper_arm", tmp_path)
    first, again = tiny_dataset / "pepper_arm", tmp_path / "tiny" / "pepper_arm"
    for name in ("manifest.json", "labels.jsonl"):
        assert (again / name).read_bytes() == (first / name).read_bytes(), name
    assert not res.skipped and verify_manifest(again) == (len(prof.families), [])
    assert "seconds" not in (again / "manifest.json").read_text()
    timings = json.loads((again / TIMINGS_FILE).read_text())
    assert set(timings) == {"seconds", "render_seconds"} and timings["render_seconds"] == res.render_seconds
    # An up-to-date folder reports the render time of the run that wrote it, and rewrites nothing.
    mtimes = {p: p.stat().st_mtime_ns for p in again.iterdir()}
    skipped = generate_robot(prof, "pepper_arm", tmp_path)
    assert skipped.skipped and skipped.render_seconds == res.render_seconds
    assert {p: p.stat().st_mtime_ns for p in again.iterdir()} == mtimes


def test_bad_profile_and_robot_are_named():
    with pytest.raises(UnknownProfileError, match="unknown profile 'huge'.*tiny, small, small-b, paper"):
        get_profile("huge")
    with pytest.raises(UnknownRobotError, match="robby"):
        Profile("x", ("robby",), ("push",), 1)
    with pytest.raises(ValueError, match="unknown task family 'juggle'"):
        Profile("x", ("ur5",), ("juggle",), 1)
    with pytest.raises(ValueError, match="defect rate 'nan_state'"):
        DefectRates(nan_state=1.5)


def test_unreachable_target_is_never_an_expert():
    robot = load_robot("so101")
    far = np.array([1.5, 0.0, 0.05])
    with pytest.raises(
        UnreachableTargetError, match=r"robot 'so101' cannot reach waypoint 'grasp' at \[1.5, 0.0, 0.05\]"
    ):
        plan_waypoints(robot, [Waypoint(far, 1.0, "grasp")], robot.home)


def test_profiles_sizes():
    assert get_profile("small").n_episodes >= 200
    assert get_profile("paper").n_episodes >= 1000
    assert set(get_profile("small").robots) == set(get_profile("paper").robots)
    assert len(get_profile("small").robots) >= 6
