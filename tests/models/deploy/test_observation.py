"""A raw robot row becomes exactly the feature row training computes for the same frame and poses."""

import json

import numpy as np
import pytest

from assets.core.feature_keys import ACTION, EE_POSE, OBS_STATE
from models.deploy.observation import (
    decode_image,
    default_calibration,
    encode_image,
    feature_row,
    parse_observations,
    tool_pose,
)
from models.ravla.windows import PolicyInputError

INSTRUCTION = "put the red cube on the blue plate"


@pytest.fixture(scope="module")
def episode(kin_tools):
    """An so101 episode (arm-only state, tool poses by FK), its statistics, tensors and rendered frames."""
    from pydrake.math import RigidTransform

    from assets.generator.scene import scene_for
    from assets.windows.prepare import build_stats
    from models.ravla.configuration_ravla import RAVLAConfig
    from models.ravla.windows import episode_tensors

    q, g = kin_tools.sine_path("so101", 8, seed=3)
    ep = kin_tools.from_path("so101", 0, q, g)
    ep.features[OBS_STATE] = q  # the dataset records the arm joints only
    stats = build_stats([ep], {ep.uid: {"split": "train", "platform": "source", "robot": "so101"}}, "v0")
    cal = default_calibration("so101")
    cal["X_BC"] = [v + 0.003 for v in cal["X_BC"][:3]] + cal["X_BC"][3:]  # a recording's calibration differs
    info = {ep.uid: {"instruction": INSTRUCTION, "calibration": cal}}
    e = episode_tensors(ep, info, stats, RAVLAConfig())
    poses = {"cube_red": RigidTransform([0.22, 0.06, 0.02]), "target_blue": RigidTransform([0.24, -0.08, 0.002])}
    frames = [scene_for("so101").render(q[t], float(g[t]), poses) for t in range(len(q))]
    return e, stats, frames


def _row(e, frames, t, with_pose: bool):
    f = e.raw.features
    return {
        "robot": "so101",
        "image": encode_image(frames[t]),
        "instruction": INSTRUCTION,
        "state": f[OBS_STATE][t].tolist(),
        "ee_pose": f[EE_POSE][t].tolist() if with_pose else None,
        "previous_ee_pose": f[EE_POSE][t - 1].tolist() if t > 0 else None,
        # the command in force: the previous tick's; at tick 0 training reads the first one
        "gripper_command": float(f[ACTION][max(t - 1, 0), -1]),
        "calibration": json.dumps(e.calibration),
    }


def test_scene_and_motion_features_equal_the_training_ones(episode):
    import pandas as pd

    from models.encoders.scene import ColourKeypoints
    from models.ravla.scene_inputs import motion_inputs, scene_inputs

    e, stats, frames = episode
    rows = pd.DataFrame([_row(e, frames, t, with_pose=t % 2 == 0) for t in range(e.n_ticks)])
    obs = parse_observations(rows, stats, ["so101"])
    kp = ColourKeypoints().encode(frames)
    for t, o in enumerate(obs):
        assert np.array_equal(o.frame, frames[t])  # PNG is lossless
        assert np.allclose(o.ee_pose, e.raw.features[EE_POSE][t], atol=1e-12)  # FK where the row gave none
        row = feature_row(o, np.zeros(1280), np.zeros(384), kp[t], stats)
        scene = scene_inputs(e, t, kp[t], e.calibration)
        assert scene[2] == 1.0 and scene[5] == 1.0  # the cube and the plate are found in the frame
        assert np.array_equal(row["scene_features"], scene)
        assert np.array_equal(row["motion_features"], motion_inputs(e, t, e.rate_hz))
        assert np.array_equal(row["state"], e.raw.features[OBS_STATE][t])
    # no previous pose: no motion yet; no gripper command: open
    bare = parse_observations(
        rows.drop(columns=["previous_ee_pose", "gripper_command", "calibration"]), stats, ["so101"]
    )
    assert bare[3].previous_ee_pose is None and bare[3].gripper_command == 1.0
    assert bare[3].calibration == default_calibration("so101")
    row = feature_row(bare[3], np.zeros(1280), np.zeros(384), kp[3], stats)
    assert np.array_equal(row["motion_features"][:6], np.zeros(6))


def test_default_calibration_looks_at_the_registered_target():
    from models.encoders.scene import table_point
    from sim_eval.robots.registry import get_spec

    cal = default_calibration("so101")
    cam = get_spec("so101").camera
    assert (cal["width"], cal["height"]) == (cam.width, cam.height) and len(cal["X_BC"]) == 7
    centre = np.array([cal["K"][0][2], cal["K"][1][2]])
    assert np.allclose(table_point(centre, cal, cam.target[2]), cam.target[:2], atol=1e-5)


def test_frames_round_trip_png_exactly_and_jpeg_closely(episode):
    _, _, frames = episode
    f = frames[0]
    assert np.array_equal(decode_image(encode_image(f)), f)
    assert np.array_equal(decode_image("data:image/png;base64," + encode_image(f)), f)
    j = decode_image(encode_image(f, "jpeg"))
    assert j.shape == f.shape and np.abs(j.astype(int) - f).mean() < 8
    assert decode_image(f) is f


def test_tool_pose_is_the_forward_kinematics(episode):
    e, _, _ = episode
    q = e.raw.features[OBS_STATE][2]
    assert np.allclose(tool_pose("so101", q), e.raw.features[EE_POSE][2], atol=1e-12)


def test_bad_rows_are_named(episode):
    import pandas as pd

    e, stats, frames = episode
    good = _row(e, frames, 1, with_pose=True)

    def fails(match, robots=("so101",), **change):
        row = {**good, **change}
        row = {k: v for k, v in row.items() if v is not _DROP}
        with pytest.raises(PolicyInputError, match=match):
            parse_observations(pd.DataFrame([row]), stats, robots)

    fails(r"missing column\(s\) \['image'\]", image=_DROP)
    fails(r"row 0, column 'robot': unknown robot 'r2d2'", robot="r2d2")
    fails(r"column 'robot': this model has no normalization statistics .* robot 'panda'", robot="panda")
    fails(r"column 'image': not a base64 string", image="not base64!")
    fails(r"column 'image': the bytes are not an image", image="aGVsbG8=")
    fails(r"column 'image': missing value", image=None)
    fails(r"column 'state': robot 'so101' records 5 joint positions, got 4", state=[0.0] * 4)
    fails(r"column 'ee_pose': expected 7 numbers, got 3", ee_pose=[0.0] * 3)
    fails(r"column 'instruction': expected a str", instruction=3)
    fails(r"column 'gripper_command': expected a finite number", gripper_command="open")
    fails(r"column 'calibration': not JSON", calibration="{nope")
    fails(r"column 'calibration': lacks \['K'\]", calibration=json.dumps({"width": 1, "height": 1, "X_BC": [0] * 7}))
    fails(
        r"column 'joint_log': expected finite rows of 5 arm joint positions, got shape \(2, 4\)",
        joint_log=[[0.0] * 4] * 2,
    )
    fails(r"column 'joint_log': its last row is not the row's joint state", joint_log=[[0.0] * 5, [9.0] * 5])


def test_the_rest_features_are_what_training_reads(episode):
    """The last rest a joint log confirms, as a keypose policy's windows read it (``rest_inputs`` of the
    recording's events): the same tick, seconds since and joints; the offset from the FK of those joints."""
    import pandas as pd

    from models.encoders.scene import ColourKeypoints
    from models.ravla.keypose import episode_events, gripper_commands, rest_inputs

    e, stats, frames = episode
    kp = ColourKeypoints().encode(frames[:1])[0]
    ev = episode_events(e)
    grip = gripper_commands(e.actions, int(e.action_cols[-1]))
    q = e.raw.features[OBS_STATE]
    for t in (0, 3, len(q) - 1):
        row = {**_row(e, frames, t, with_pose=True), "joint_log": q[: t + 1].tolist()}
        (obs,) = parse_observations(pd.DataFrame([row]), stats, ("so101",))
        got = feature_row(obs, np.zeros(1280), np.zeros(384), kp, stats)
        phase, tick = rest_inputs(ev, t, e.raw.features[EE_POSE][:, :3], grip, e.reach, e.rate_hz)
        assert got["rest_features"][3] == pytest.approx(phase[3])  # seconds since the rest
        np.testing.assert_allclose(got["rest_state"], q[tick])
        np.testing.assert_allclose(got["rest_features"][:3], phase[:3], atol=1e-6)  # the poses are the FK here
    no_log = feature_row(parse_observations(pd.DataFrame([_row(e, frames, 3, True)]), stats, ("so101",))[0],
                         np.zeros(1280), np.zeros(384), kp, stats)  # fmt: skip
    np.testing.assert_allclose(no_log["rest_features"][:4], 0.0)  # no log: the arm rests now
    np.testing.assert_allclose(no_log["rest_state"], q[3])


_DROP = object()
