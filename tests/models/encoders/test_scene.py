"""Colour keypoints: the centroid and pixel share of each task colour in synthetic frames (the
``MIN_SHARE`` boundary counted in whole pixels), the frame checks, and the cast of a keypoint onto the
table through a straight-down camera (``table_point``'s convention: +z forward, +x right, +y down)."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RotationMatrix

from models.encoders.scene import (
    COLOR_HUES,
    COLOURS,
    KEYPOINT_DIM,
    MIN_SHARE,
    ColourKeypoints,
    color_mask,
    keypoint_uv,
    largest_region,
    table_point,
    table_xy,
    without_robot,
)

RED, BLUE, GREEN, GREY = (230, 20, 20), (20, 40, 230), (20, 200, 40), (128, 128, 128)


def _frame(h: int, w: int, fill=GREY) -> np.ndarray:
    f = np.empty((h, w, 3), np.uint8)
    f[:] = fill
    return f


def _kp(out: np.ndarray, colour: str) -> np.ndarray:
    j = COLOURS.index(colour)
    return out[KEYPOINT_DIM * j : KEYPOINT_DIM * (j + 1)]


# --- the encoder ----------------------------------------------------------------------------------
def test_name_dim_and_colours():
    enc = ColourKeypoints()
    assert COLOURS == ("red", "yellow", "green", "blue") == tuple(COLOR_HUES)
    assert enc.name == "colour-keypoints-v3" and enc.dim == 12 and KEYPOINT_DIM == 3
    assert ColourKeypoints(("blue",)).dim == 3
    assert enc.encode([]).shape == (0, 12)


def test_a_red_square_gives_its_centre_and_share():
    f = _frame(100, 200)
    f[20:30, 40:50] = RED  # rows 20..29, columns 40..49
    f[60:64, 150:155] = BLUE
    out = ColourKeypoints().encode([f])
    assert out.shape == (1, 12) and out.dtype == np.float32
    np.testing.assert_allclose(_kp(out[0], "red"), [(44.5 + 0.5) / 200, (24.5 + 0.5) / 100, 100 / 20000], rtol=1e-6)
    np.testing.assert_allclose(_kp(out[0], "blue"), [(152 + 0.5) / 200, (61.5 + 0.5) / 100, 20 / 20000], rtol=1e-6)
    # absent colours: zero share, centroid at the image centre
    for c in ("yellow", "green"):
        np.testing.assert_array_equal(_kp(out[0], c), [0.5, 0.5, 0.0])


def test_min_share_boundary_in_whole_pixels():
    h, w = 200, 250  # MIN_SHARE * 50000 = 10 pixels exactly
    assert MIN_SHARE * h * w == pytest.approx(10.0, abs=1e-9)
    enc = ColourKeypoints(("green",))
    at, below, above = _frame(h, w), _frame(h, w), _frame(h, w)
    at.reshape(-1, 3)[:10] = GREEN  # ten pixels of the first row: exactly the threshold share counts
    below.reshape(-1, 3)[:9] = GREEN
    above.reshape(-1, 3)[:11] = GREEN
    out = enc.encode([at, below, above])
    np.testing.assert_allclose(out[0], [(4.5 + 0.5) / w, 0.5 / h, 10 / 50000], rtol=1e-6)
    np.testing.assert_array_equal(out[1], [0.5, 0.5, 0.0])  # one pixel fewer: absent
    np.testing.assert_allclose(out[2], [(5 + 0.5) / w, 0.5 / h, 11 / 50000], rtol=1e-6)


def test_largest_region_ties_go_to_the_first_in_raster_order():
    m = np.zeros((10, 10), bool)
    assert not largest_region(m).any()
    m[1:3, 1:3] = True  # 4 px
    np.testing.assert_array_equal(largest_region(m), m)  # one region: itself
    m[6:8, 6:8] = True  # another 4 px: a tie, the first (top-left) one wins
    assert largest_region(m).sum() == 4 and largest_region(m)[1, 1] and not largest_region(m)[6, 6]
    m[6:9, 6:8] = True  # now 6 px
    assert largest_region(m).sum() == 6 and largest_region(m)[8, 7]
    d = np.zeros((4, 4), bool)
    d[0, 0] = d[1, 1] = True  # diagonal neighbours are one region (8-connected)
    np.testing.assert_array_equal(largest_region(d), d)


def test_stray_pixels_of_a_hue_do_not_move_its_keypoint():
    f = _frame(100, 200)
    f[20:30, 40:50] = RED
    f[90, 190] = f[5, 5] = RED  # two stray pixels, far apart
    out = ColourKeypoints().encode([f])
    np.testing.assert_allclose(_kp(out[0], "red"), [(44.5 + 0.5) / 200, (24.5 + 0.5) / 100, 100 / 20000], rtol=1e-6)


def _frame_calibration(w: int, h: int) -> dict:
    return {
        "width": w,
        "height": h,
        "K": [[50.0, 0, w / 2], [0, 50.0, h / 2], [0, 0, 1]],
        "X_BC": [0, 0, 1, 1, 0, 0, 0],
    }


def test_without_robot_blacks_out_the_robots_own_paint_only(monkeypatch):
    from models.encoders import scene
    from sim_eval import render

    calls = []

    def robot_silhouette(robot, q, grip, X_BC, width, height, K):
        calls.append((robot, np.asarray(q).tolist(), grip, width, height))
        m = np.zeros((height, width), bool)
        m[:, :2] = True  # the robot: the two left columns, grown by ROBOT_MARGIN_PX to four
        return m

    monkeypatch.setattr(render, "robot_silhouette", robot_silhouette)
    assert scene.painted_colours("ur5") == ("blue",) and scene.ROBOT_MARGIN_PX == 2
    f = _frame(8, 10, BLUE)  # ur5's steel blue where the robot is, a blue cube elsewhere
    f[3, 1] = RED  # a red cube in front of the robot
    q = np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6], [0.0] * 6])
    out = without_robot([f, f], "ur5", q, None, _frame_calibration(10, 8))
    assert calls == [("ur5", q[0].tolist(), 1.0, 10, 8), ("ur5", q[1].tolist(), 1.0, 10, 8)]  # no gripper: open
    assert (out[0][:, :4][~color_mask(out[0], "red")[:, :4]] == 0).all()  # the grown robot's blue: gone
    assert (out[0][3, 1] == RED).all()  # another colour under the robot stays in sight
    assert (out[0][:, 4:] == BLUE).all() and (f[:, 4:] == BLUE).all() and (f[0, 0] == BLUE).all()  # a copy
    assert without_robot([f], "ur5", q, np.array([0.25]), _frame_calibration(10, 8)) and calls[-1][2] == 0.25
    kp = ColourKeypoints().encode(out)[0]  # the blue robot no longer reads as the blue object
    assert _kp(kp, "blue")[0] == pytest.approx((4 + 9) / 2 / 10 + 0.05)
    n = len(calls)
    for args in (
        ([f], "ur5", q, None, None),  # no calibration
        ([f], "no-such-robot", q, None, _frame_calibration(10, 8)),  # not in the registry
        ([f], "ur5", q, None, _frame_calibration(20, 16)),  # the frame is not the calibration's size
        ([f], "panda", np.zeros((1, 7)), None, _frame_calibration(10, 8)),  # painted no task colour
    ):
        back = without_robot(*args)
        assert len(back) == 1 and back[0] is f
    assert len(calls) == n  # none of them rendered


def test_painted_colours_of_the_built_in_robots():
    from models.encoders.scene import painted_colours

    assert painted_colours("so101") == ("yellow",) and painted_colours("ur5") == ("blue",)
    for robot in ("panda", "xarm7", "kinova", "z1", "pepper_arm"):
        assert painted_colours(robot) == (), robot
    assert painted_colours("no-such-robot") == ()


@pytest.mark.parametrize(
    "n_blue, saturation, painted",
    [(10, 0.30, True), (9, 0.30, False), (10, 0.26, False), (10, 0.60, True)],
)
def test_painted_colours_boundaries(monkeypatch, n_blue, saturation, painted):
    """PAINTED_MODEL_SHARE (10 of 100 silhouette pixels) and PAINTED_SATURATION (0.275) on their boundaries."""
    import types

    from models.encoders import scene
    from sim_eval import render

    assert scene.PAINTED_MODEL_SHARE == 0.1 and scene.PAINTED_SATURATION == pytest.approx(0.275)
    rgb = _frame(10, 20, GREY)
    value = 200
    rgb[0, :n_blue] = (round(value * (1 - saturation)), round(value * (1 - saturation)), value)  # hue 240
    sil = np.zeros((10, 20), bool)
    sil[:, :10] = True  # 100 pixels
    fake = types.SimpleNamespace(
        robot=types.SimpleNamespace(home=np.zeros(6)),
        color=lambda *a: rgb,
        silhouette=lambda *a: sil,
    )
    monkeypatch.setattr(render, "robot_renderer", lambda name: fake)
    scene.painted_colours.cache_clear()
    try:
        assert scene.painted_colours("ur5") == (("blue",) if painted else ())
    finally:
        scene.painted_colours.cache_clear()


def test_without_robot_keeps_a_frame_whose_state_cannot_be_rendered():
    f = _frame(8, 10, RED)
    back = without_robot([f], "ur5", np.zeros((1, 3)), None, _frame_calibration(10, 8))  # 3 values for a 6-DoF arm
    assert back[0] is f


@pytest.mark.parametrize(
    "frame, what",
    [
        (np.zeros((8, 8, 3), np.float32), "dtype float32"),
        (np.zeros((8, 8), np.uint8), "shape (8, 8)"),
        (np.zeros((8, 8, 4), np.uint8), "shape (8, 8, 4)"),
        (np.zeros((8, 8, 3), np.uint16), "dtype uint16"),
    ],
)
def test_a_bad_frame_is_named(frame, what):
    with pytest.raises(ValueError, match=r"colour-keypoints-v3: frame 1 must be HxWx3 uint8 RGB") as exc:
        ColourKeypoints().encode([_frame(8, 8), frame])
    assert what in str(exc.value)


# --- keypoints onto the table -------------------------------------------------------------------
F, WIDTH, HEIGHT = 400.0, 640, 480
CAM = np.array([0.4, 0.1, 1.0])  # the camera's position in the base frame
# Camera axes in the base frame: +z (forward) = -z of the base, +x (right) = -y, +y (down) = -x.
R_BC = np.column_stack([[0, -1, 0], [-1, 0, 0], [0, 0, -1]]).astype(float)


def _calibration() -> dict:
    q = RotationMatrix(R_BC).ToQuaternion()
    K = [[F, 0, WIDTH / 2], [0, F, HEIGHT / 2], [0, 0, 1]]
    return {"K": K, "X_BC": [*CAM, q.w(), q.x(), q.y(), q.z()], "width": WIDTH, "height": HEIGHT}


def _keypoints(colour: str, u: float, v: float, share: float) -> np.ndarray:
    kp = np.tile([0.5, 0.5, 0.0], len(COLOURS))  # float64: the share exactly as given
    j = COLOURS.index(colour)
    kp[3 * j : 3 * j + 3] = (u / WIDTH, v / HEIGHT, share)
    return kp


def test_straight_down_camera_maps_the_image_centre_below_itself():
    calib = _calibration()
    assert np.linalg.det(R_BC) == pytest.approx(1.0)
    np.testing.assert_allclose(table_point(np.array([320.0, 240.0]), calib, 0.02), CAM[:2], atol=1e-9)
    # 40 px right of centre (0.1 of the focal length) is -y of the base; 40 px down is -x.
    np.testing.assert_allclose(table_point(np.array([360.0, 240.0]), calib, 0.0), [0.4, 0.1 - 0.1], atol=1e-9)
    np.testing.assert_allclose(table_point(np.array([320.0, 280.0]), calib, 0.0), [0.4 - 0.1, 0.1], atol=1e-9)
    np.testing.assert_allclose(table_point(np.array([360.0, 240.0]), calib, 0.5), [0.4, 0.1 - 0.05], atol=1e-9)
    assert table_point(np.array([320.0, 240.0]), calib, 1.2) is None  # the plane is behind the camera
    assert table_point(np.array([320.0, 240.0]), calib, 1.0) is None  # ... or through its centre (s = 0)


def test_keypoint_uv_and_table_xy():
    calib = _calibration()
    kp = _keypoints("red", 320.0, 240.0, 0.01)
    np.testing.assert_allclose(keypoint_uv(kp, "red", WIDTH, HEIGHT), [320.0, 240.0], rtol=1e-6)
    np.testing.assert_allclose(table_xy(kp, "red", calib, 0.02), CAM[:2], atol=1e-6)
    kp = _keypoints("blue", 360.0, 280.0, MIN_SHARE)  # exactly the threshold share (float64): present
    np.testing.assert_allclose(table_xy(kp, "blue", calib, 0.0), [0.3, 0.0], atol=1e-6)
    below = _keypoints("blue", 360.0, 280.0, np.nextafter(MIN_SHARE, 0))
    assert keypoint_uv(below, "blue", WIDTH, HEIGHT) is None and table_xy(below, "blue", calib, 0.0) is None
    assert keypoint_uv(kp, "red", WIDTH, HEIGHT) is None  # absent colour
    assert keypoint_uv(kp, None, WIDTH, HEIGHT) is None  # the instruction names none
    assert keypoint_uv(kp, "purple", WIDTH, HEIGHT) is None  # not a known colour
    assert table_xy(kp, None, calib, 0.0) is None
    assert table_xy(kp, "blue", None, 0.0) is None and table_xy(kp, "blue", {}, 0.0) is None  # no calibration


def test_encoded_frame_casts_onto_the_table():
    calib = _calibration()
    f = _frame(HEIGHT, WIDTH)
    f[230:250, 350:370] = RED  # centred on pixel (360, 240): 0.1 focal lengths right of the image centre
    kp = ColourKeypoints().encode([f])[0]
    np.testing.assert_allclose(table_xy(kp, "red", calib, 0.02), [0.4, 0.1 - 0.1 * 0.98], atol=1e-6)


def test_the_judge_finds_colours_with_the_same_functions():
    from models.judge import evidence

    assert evidence.color_mask is color_mask and evidence.table_point is table_point
    px = np.array([[RED, GREEN, BLUE, GREY]], np.uint8)
    np.testing.assert_array_equal(color_mask(px, "red"), [[True, False, False, False]])
    np.testing.assert_array_equal(color_mask(px, "blue"), [[False, False, True, False]])


def test_a_colour_at_exactly_min_share_stays_present_after_encoding():
    """The share is stored as float32 (float32(2e-4) < 2e-4 as a float64); keypoint_uv compares it in
    float32 (NumPy 2's weak Python scalars), so the encoded threshold share still counts."""
    f = _frame(200, 250)  # 10 pixels = MIN_SHARE of the frame
    f.reshape(-1, 3)[:10] = RED
    kp = ColourKeypoints().encode([f])[0]
    assert _kp(kp, "red")[2] == np.float32(MIN_SHARE) and _kp(kp, "red")[0] != 0.5
    np.testing.assert_allclose(keypoint_uv(kp, "red", 250, 200), [5.0, 0.5], rtol=1e-6)
    g = _frame(200, 250)
    g.reshape(-1, 3)[:9] = RED
    assert keypoint_uv(ColourKeypoints().encode([g])[0], "red", 250, 200) is None
