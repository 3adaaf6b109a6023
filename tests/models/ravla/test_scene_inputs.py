"""Body-independent inputs: the instruction's code (direction, toward-the-base flag, task kind), the
instructed object's and plate's table positions from colour keypoints through a straight-down camera in
units of the robot's reach, and the tool's last motion (velocity, angular velocity, gripper command)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RotationMatrix
from scipy.spatial.transform import Rotation

from assets.core.feature_keys import EE_POSE
from models.encoders.scene import COLOURS, MIN_SHARE, OBJECT_HEIGHT_M, PLATE_HEIGHT_M, TASK_KINDS
from models.ravla.configuration_ravla import MOTION_DIM, SCENE_DIM, RAVLAConfig
from models.ravla.scene_inputs import instruction_code, motion_inputs, scene_inputs, scene_vector
from models.ravla.windows import Features, episode_tensors, texts_needed, window_set

CFG = RAVLAConfig()
W = CFG.action_width


def _code(direction, toward: bool, kind: str) -> np.ndarray:
    out = np.zeros(3 + len(TASK_KINDS), np.float32)
    out[:2] = direction
    out[2] = float(toward)
    out[3 + TASK_KINDS.index(kind)] = 1.0
    return out


@pytest.mark.parametrize(
    "text, direction, toward, kind",
    [
        ("push the red cube to the left", (0, 1), False, "push"),
        ("pull the blue block toward the robot", (0, 0), True, "pull"),
        ("use the stick to push the green cube forward", (1, 0), False, "tool"),
        ("Slide the yellow box to the RIGHT", (0, -1), False, "push"),
        ("move the red cube back", (-1, 0), False, "move"),
        ("bring the blue cube closer", (0, 0), True, "pull"),  # "closer": toward the base, no direction
        ("put the red cube on the green plate", (0, 0), False, "place"),
        ("", (0, 0), False, "move"),
    ],
)
def test_instruction_code(text, direction, toward, kind):
    code = instruction_code(text)
    assert code.shape == (8,) and code.dtype == np.float32 and TASK_KINDS == ("tool", "place", "pull", "push", "move")
    np.testing.assert_array_equal(code, _code(direction, toward, kind))


# --- positions from keypoints --------------------------------------------------------------------
F, WIDTH, HEIGHT = 400.0, 640, 480
CAM = np.array([0.4, 0.1, 1.0])
R_BC = np.column_stack([[0, -1, 0], [-1, 0, 0], [0, 0, -1]]).astype(float)  # straight down: +z_C = -z_B


def _calibration() -> dict:
    q = RotationMatrix(R_BC).ToQuaternion()
    K = [[F, 0, WIDTH / 2], [0, F, HEIGHT / 2], [0, 0, 1]]
    return {"K": K, "X_BC": [*CAM, q.w(), q.x(), q.y(), q.z()], "width": WIDTH, "height": HEIGHT}


def _on_table(u: float, v: float, height: float) -> np.ndarray:
    """Where pixel (u, v) of the straight-down camera meets z = height: right is -y, down is -x."""
    depth = CAM[2] - height
    return np.array([CAM[0] - (v - HEIGHT / 2) / F * depth, CAM[1] - (u - WIDTH / 2) / F * depth])


def _keypoints(**pixels) -> np.ndarray:
    kp = np.tile([0.5, 0.5, 0.0], len(COLOURS)).astype(np.float32)
    for colour, (u, v) in pixels.items():
        j = COLOURS.index(colour)
        kp[3 * j : 3 * j + 3] = (u / WIDTH, v / HEIGHT, 10 * MIN_SHARE)
    return kp


INSTRUCTION = "put the red cube on the blue plate"


def _episode(kinematic_data, calibration, instruction: str = INSTRUCTION):
    ep = next(e for e in kinematic_data["episodes"] if e.uid == "so101/kin0")
    info = {ep.uid: {"instruction": instruction, "calibration": calibration}}
    return episode_tensors(ep, info, kinematic_data["stats"], CFG)


def test_scene_inputs_in_units_of_reach(kinematic_data):
    calib = _calibration()
    e = _episode(kinematic_data, calib)
    assert e.calibration == calib and e.reach == pytest.approx(0.4108)
    kp = _keypoints(red=(360.0, 200.0), blue=(250.0, 300.0), green=(10.0, 10.0))  # green: not instructed
    tick = 5
    tool = e.raw.features[EE_POSE][tick, :2]
    obj, plate = _on_table(360.0, 200.0, OBJECT_HEIGHT_M), _on_table(250.0, 300.0, PLATE_HEIGHT_M)
    out = scene_inputs(e, tick, kp, calib)
    assert out.shape == (SCENE_DIM,) == (18,) and out.dtype == np.float32
    np.testing.assert_allclose(out[0:2], obj / e.reach, atol=1e-6)
    np.testing.assert_allclose(out[3:5], plate / e.reach, atol=1e-6)
    assert out[2] == 1.0 and out[5] == 1.0
    np.testing.assert_allclose(out[6:8], (obj - tool) / e.reach, atol=1e-6)
    np.testing.assert_allclose(out[8:10], (plate - tool) / e.reach, atol=1e-6)
    np.testing.assert_array_equal(out[10:], _code((0, 0), False, "place"))
    # scene_vector gives the same in metres; the flags and the code are not scaled
    metres = scene_vector(kp, calib, INSTRUCTION, tool)
    scaled = metres.copy()
    scaled[[0, 1, 3, 4, 6, 7, 8, 9]] /= e.reach
    np.testing.assert_allclose(out, scaled, atol=1e-7)
    np.testing.assert_allclose(metres[0:2], obj, atol=1e-6)


def test_scene_inputs_missing_pieces(kinematic_data):
    calib = _calibration()
    e = _episode(kinematic_data, calib)
    code = _code((0, 0), False, "place")
    kp = _keypoints(red=(360.0, 200.0))  # the plate's colour is absent from the frame
    out = scene_inputs(e, 0, kp, calib)
    assert out[2] == 1.0 and out[5] == 0.0
    np.testing.assert_array_equal(out[[3, 4, 8, 9]], 0.0)
    # no keypoints (no camera), or no calibration: only the instruction code
    for keypoints, calibration in ((None, calib), (_keypoints(red=(1.0, 1.0), blue=(2.0, 2.0)), None)):
        out = scene_inputs(e, 3, keypoints, calibration)
        np.testing.assert_array_equal(out[:10], 0.0)
        np.testing.assert_array_equal(out[10:], code)
    # an instruction that names no colour finds nothing even with every colour in the frame
    e = _episode(kinematic_data, calib, "push it to the left")
    out = scene_inputs(e, 3, _keypoints(red=(1.0, 1.0), blue=(2.0, 2.0)), calib)
    np.testing.assert_array_equal(out[:10], 0.0)
    np.testing.assert_array_equal(out[10:], _code((0, 1), False, "push"))


# --- the tool's last motion ----------------------------------------------------------------------
def test_motion_inputs(kinematic_data):
    e = _episode(kinematic_data, None)
    pose = e.raw.features[EE_POSE]
    rate = e.rate_hz
    assert rate == 30.0
    at0 = motion_inputs(e, 0, rate)
    assert at0.shape == (MOTION_DIM,) == (7,) and at0.dtype == np.float32
    np.testing.assert_array_equal(at0[:6], 0.0)
    assert at0[6] == e.actions[0, W - 1]
    for t in (1, 7, e.n_ticks - 1):
        out = motion_inputs(e, t, rate)
        np.testing.assert_allclose(out[:3], (pose[t, :3] - pose[t - 1, :3]) / e.reach * rate, rtol=1e-5, atol=1e-6)
        R = Rotation.from_quat(pose[[t, t - 1]][:, [4, 5, 6, 3]])  # scipy: x, y, z, w
        omega = (R[0] * R[1].inv()).as_rotvec() * rate
        assert np.linalg.norm(omega) > 0.1
        np.testing.assert_allclose(out[3:6], omega, rtol=1e-5, atol=1e-5)
        assert out[6] == e.actions[t - 1, W - 1]  # the command in force at tick t
        if t < e.n_ticks - 1:  # (the last action row repeats the one before it)
            assert out[6] != e.actions[t, W - 1]
    # the rate only scales the velocities
    np.testing.assert_allclose(motion_inputs(e, 4, 10.0)[:6] * 3, motion_inputs(e, 4, 30.0)[:6], rtol=1e-6)


def test_window_set_reads_the_same_inputs(kinematic_data):
    calib = _calibration()
    e = _episode(kinematic_data, calib)
    kp = _keypoints(red=(360.0, 200.0), blue=(250.0, 300.0))
    feats = Features(
        visual={},
        text={t: np.zeros(384, np.float32) for t in texts_needed([e.raw], {e.uid: {"instruction": INSTRUCTION}})},
        scene={e.uid: {t: kp for t in range(0, e.n_ticks, 4)}},
    )
    ws = window_set([e], 4, feats, CFG, kinematic_map=False)
    for r, s in enumerate(ws.start):
        np.testing.assert_array_equal(ws.arrays["scene"][r], scene_inputs(e, int(s), kp, calib))
        np.testing.assert_array_equal(ws.arrays["motion_in"][r], motion_inputs(e, int(s), 30.0))
    assert ws.arrays["scene"][:, 2].all() and ws.arrays["scene"][:, 5].all()
