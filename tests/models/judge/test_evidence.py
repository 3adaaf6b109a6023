"""The embedded judge's evidence (instruction grounding, colour blobs, table geometry) and its heads."""

from __future__ import annotations

import numpy as np
import pytest

from assets.curation.backend import BackendError, JudgeRequest
from assets.curation.queries import LIBRARY
from assets.curation.sampling import layout_images, tile
from models.encoders.scene import (
    COLOR_HUES,
    OBJECT_HEIGHT_M,
    PLATE_HEIGHT_M,
    color_mask,
    ground_instruction,
    table_point,
)
from models.judge.evidence import EVIDENCE_NAMES, MISSING, blob_center, evidence, split_tiles
from models.judge.model import (
    CRITERIA,
    DEFAULT_PLATE_TOL_M,
    HARDLY_MOVED,
    JUDGE_VERSION,
    MIN_GROUP,
    PLATE_SLACK,
    STALL_CHANGE,
    TEMPERATURE,
    WRONG_WAY_DEG,
    Criteria,
    EmbeddedJudge,
    Measured,
)

TABLE = (158, 128, 97)  # the brown table
RED = (217, 31, 26)  # the scene's red, (0.85, 0.12, 0.1) * 255
YELLOW = (242, 217, 26)
H = W = 64
FX = FY = 100.0
CX = CY = 32.0
CAM_XY = (0.5, 0.0)
CAM_Z = 1.0


def _down_calibration(x: float = CAM_XY[0], y: float = CAM_XY[1], z: float = CAM_Z) -> dict:
    """A camera at height z looking straight down: a rotation of pi about x turns its +z (forward) to -z.

    In the base frame its image +u is +x and its image +v is -y."""
    qw, qx = np.cos(np.pi / 2), np.sin(np.pi / 2)
    return {
        "K": [[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]],
        "X_BC": [x, y, z, qw, qx, 0.0, 0.0],
        "width": W,
        "height": H,
    }


def _expected_xy(u: float, v: float, height: float) -> np.ndarray:
    """Where the downward camera's pixel (u, v) meets the plane z = height, by hand."""
    s = CAM_Z - height
    return np.array([CAM_XY[0] + (u - CX) / FX * s, CAM_XY[1] - (v - CY) / FY * s])


def _scene(cube_uv: tuple[int, int] | None, plate_uv: tuple[int, int] | None = None) -> np.ndarray:
    """A table frame with a red 3x3 cube whose top-left pixel is cube_uv (u = column, v = row) and
    optionally a yellow 5x5 plate."""
    f = np.empty((H, W, 3), np.uint8)
    f[:] = TABLE
    if plate_uv is not None:
        u, v = plate_uv
        f[v : v + 5, u : u + 5] = YELLOW
    if cube_uv is not None:
        u, v = cube_uv
        f[v : v + 3, u : u + 3] = RED
    return f


def _request(frames, instruction: str, layout: str = "tile", calibration: dict | None = None, **ctx) -> JudgeRequest:
    images, lay = layout_images(frames, layout)
    context = {"calibration": _down_calibration() if calibration is None else calibration, **ctx, **lay}
    return JudgeRequest(LIBRARY["task_success"].question, "yesno", instruction, layout, images, context)


def _ev(req: JudgeRequest) -> dict[str, float]:
    v = evidence(req)
    assert v.shape == (len(EVIDENCE_NAMES),)
    return dict(zip(EVIDENCE_NAMES, v.tolist()))


# -- ground_instruction ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, obj, plate, direction, toward",
    [
        ("put the red cube on the yellow plate", "red", "yellow", None, False),
        ("pick up the blue block and place it on the green plate", "blue", "green", None, False),
        ("push the blue block to the left", "blue", None, (0.0, 1.0), False),
        ("slide the red cube to the right along the table", "red", None, (0.0, -1.0), False),
        ("nudge the yellow cube backward", "yellow", None, (-1.0, 0.0), False),
        ("shove the green block forward", "green", None, (1.0, 0.0), False),
        ("move the red cube to the front", "red", None, (1.0, 0.0), False),
        ("relocate the red cube a little to the back", "red", None, (-1.0, 0.0), False),
        ("pull the green cube toward the robot", "green", None, None, True),
        ("pull the red block back toward the base", "red", None, None, True),  # "back" ignored
        ("drag the blue cube closer", "blue", None, None, True),
        ("Push The RED Cube Forward", "red", None, (1.0, 0.0), False),
        ("wave at the camera", None, None, None, False),
        ("push the orange cube to the left", None, None, (0.0, 1.0), False),  # colour outside the vocabulary
    ],
)
def test_ground_instruction(text, obj, plate, direction, toward):
    g = ground_instruction(text)
    assert g.object_color == obj
    assert g.plate_color == plate
    assert g.toward_base is toward
    if direction is None:
        assert g.direction is None
    else:
        np.testing.assert_array_equal(g.direction, direction)


def test_ground_every_generator_template():
    from assets.generator.tasks import DIRECTION_ADV, DIRECTIONS, INSTRUCTIONS, OBJECT_WORDS

    colors = list(COLOR_HUES)
    n = 0
    for family, templates in INSTRUCTIONS.items():
        for template in templates:
            for c_obj in colors:
                c_tgt = next(c for c in colors if c != c_obj)
                for word in OBJECT_WORDS:
                    for direction, vec in DIRECTIONS.items():
                        text = template.format(
                            obj=f"{c_obj} {word}",
                            target=f"{c_tgt} plate",
                            direction=direction,
                            direction_adv=DIRECTION_ADV[direction],
                        )
                        g = ground_instruction(text)
                        assert g.object_color == c_obj, text
                        assert g.plate_color == (c_tgt if "{target}" in template else None), text
                        assert g.toward_base is (family == "pull"), text
                        if "{direction" in template:
                            np.testing.assert_array_equal(g.direction, vec, err_msg=text)
                        else:
                            assert g.direction is None, text
                        n += 1
    assert n > 100


# -- color_mask / blob_center ---------------------------------------------------------------------


def _px(rgb) -> np.ndarray:
    return np.array(rgb, np.uint8).reshape(1, 1, 3)


SCENE_COLORS = {
    "red": (217, 31, 26),
    "green": (26, 179, 51),
    "blue": (26, 64, 217),
    "yellow": (242, 217, 26),
}


@pytest.mark.parametrize("name", list(SCENE_COLORS))
def test_color_mask_scene_colours_only_their_own(name):
    for color in COLOR_HUES:
        assert bool(color_mask(_px(SCENE_COLORS[name]), color)[0, 0]) is (color == name), (name, color)


@pytest.mark.parametrize("rgb", [TABLE, (255, 255, 255), (0, 0, 0), (128, 128, 128), (120, 60, 60)])
def test_color_mask_unsaturated_never(rgb):
    for color in COLOR_HUES:
        assert not color_mask(_px(rgb), color).any(), (rgb, color)


def test_color_mask_boundaries():
    # value: max channel 60/255 < 0.25 is too dark, 64/255 >= 0.25 is not
    assert not color_mask(_px((60, 5, 5)), "red")[0, 0]
    assert color_mask(_px((64, 5, 5)), "red")[0, 0]
    # saturation: 111/200 = 0.555 passes, 109/200 = 0.545 does not
    assert color_mask(_px((200, 89, 89)), "red")[0, 0]
    assert not color_mask(_px((200, 91, 91)), "red")[0, 0]
    # hue: 59/255*60 = 13.9 deg is red, 68/255*60 = 16 deg is in no range
    assert color_mask(_px((255, 59, 0)), "red")[0, 0]
    assert not any(color_mask(_px((255, 68, 0)), c)[0, 0] for c in COLOR_HUES)
    # the red range wraps: 357 deg (b slightly above g) is red
    assert color_mask(_px((255, 0, 12)), "red")[0, 0]
    # blue reaches 270 deg (half-open): a recorded blue cube's pixel (55, 42, 110) lies at 251 deg
    assert color_mask(_px((55, 42, 110)), "blue")[0, 0]
    assert color_mask(_px((119, 0, 255)), "blue")[0, 0]  # 268 deg
    assert not any(color_mask(_px((100, 0, 200)), c)[0, 0] for c in COLOR_HUES)  # exactly 270 deg


def test_color_mask_shape_and_blob_center():
    f = _scene((10, 20))
    m = color_mask(f, "red")
    assert m.shape == (H, W) and m.dtype == bool
    assert int(m.sum()) == 9
    c, n = blob_center(f, "red")
    assert n == 9
    np.testing.assert_allclose(c, [10 + 1.5, 20 + 1.5])  # pixel centres: the 3x3 block's middle
    assert blob_center(f, "blue") == (None, 0)
    assert blob_center(f, None) == (None, 0)


# -- table_point ----------------------------------------------------------------------------------


def test_principal_point_maps_under_the_camera():
    cal = _down_calibration()
    for h in (0.0, OBJECT_HEIGHT_M, 0.5):
        np.testing.assert_allclose(table_point(np.array([CX, CY]), cal, h), CAM_XY, atol=1e-12)


def test_off_centre_pixels_scale_with_depth():
    cal = _down_calibration()
    # 10 px right: +x by 10/100 * depth; 10 px down: -y by the same
    np.testing.assert_allclose(table_point(np.array([CX + 10, CY]), cal, 0.0), [0.6, 0.0], atol=1e-12)
    np.testing.assert_allclose(table_point(np.array([CX, CY + 10]), cal, 0.0), [0.5, -0.1], atol=1e-12)
    np.testing.assert_allclose(table_point(np.array([CX - 20, CY - 5]), cal, 0.5), [0.4, 0.025], atol=1e-12)
    np.testing.assert_allclose(table_point(np.array([7.0, 51.0]), cal, 0.02), _expected_xy(7.0, 51.0, 0.02))


def test_table_point_normalises_the_quaternion():
    cal = _down_calibration()
    scaled = {**cal, "X_BC": cal["X_BC"][:3] + [2.0 * q for q in cal["X_BC"][3:]]}
    uv = np.array([40.0, 12.0])
    np.testing.assert_allclose(table_point(uv, scaled, 0.0), table_point(uv, cal, 0.0), atol=1e-12)


def test_table_point_never_meets_the_plane():
    up = {**_down_calibration(), "X_BC": [0.5, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]}  # identity: looks up
    assert table_point(np.array([CX, CY]), up, 0.0) is None
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    level = {**_down_calibration(), "X_BC": [0.5, 0.0, 1.0, c, s, 0.0, 0.0]}  # looks horizontally
    assert table_point(np.array([CX, CY]), level, 0.0) is None
    below = _down_calibration(z=0.0)  # the plane above a downward camera
    assert table_point(np.array([CX, CY]), below, 0.5) is None


# -- split_tiles ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 5, 6, 10])
def test_split_tiles_inverts_tile(n):
    rng = np.random.default_rng(n)
    frames = [rng.integers(1, 255, (6, 8, 3), dtype=np.uint8) for _ in range(n)]
    req = _request(frames, "push the red cube forward", "tile")
    grid, shape = tile(frames)
    np.testing.assert_array_equal(req.images[0], grid)
    assert req.context["grid"] == list(shape)
    out = split_tiles(req)
    assert len(out) == n
    for a, b in zip(out, frames):
        np.testing.assert_array_equal(a, b)


def test_split_tiles_stream_returns_the_images():
    frames = [np.full((6, 8, 3), i, np.uint8) for i in range(3)]
    out = split_tiles(_request(frames, "x", "stream"))
    assert len(out) == 3
    for a, b in zip(out, frames):
        np.testing.assert_array_equal(a, b)


# -- evidence -------------------------------------------------------------------------------------

DU = 10  # pixels the cube moves
MOVED_M = DU / FX * (CAM_Z - OBJECT_HEIGHT_M)  # 0.098 m


@pytest.mark.parametrize("layout", ["tile", "stream"])
def test_evidence_push_forward(layout):
    frames = [_scene((20, 30)), _scene((20 + DU, 30))]  # +u: +x in the base frame (forward)
    e = _ev(_request(frames, "push the red cube forward", layout))
    assert e["object_seen_first"] == 1.0 and e["object_seen_last"] == 1.0
    assert e["object_moved_m"] == pytest.approx(MOVED_M)
    assert e["moved_along_m"] == pytest.approx(MOVED_M)
    assert e["moved_sideways_m"] == pytest.approx(0.0, abs=1e-12)
    assert e["plate_distance_m"] == MISSING
    assert e["has_plate"] == 0.0
    assert e["object_area_ratio"] == 1.0
    # two frames: the tail compares first and last; the 3x3 cube left 9 pixels and covered 9 others
    assert e["tail_change"] == pytest.approx(18 / (H * W))
    assert e["half_to_end_change"] == pytest.approx(18 / (H * W))  # two frames: the first is the only earlier one


def test_evidence_push_left_moves_up_the_image():
    frames = [_scene((20, 30)), _scene((20, 30 - DU))]  # -v: +y in the base frame (left)
    e = _ev(_request(frames, "push the red block to the left"))
    assert e["object_moved_m"] == pytest.approx(MOVED_M)
    assert e["moved_along_m"] == pytest.approx(MOVED_M)
    assert e["moved_along_m"] > 0
    e_wrong = _ev(_request(frames, "push the red block to the right"))
    assert e_wrong["moved_along_m"] == pytest.approx(-MOVED_M)
    e_side = _ev(_request(frames, "push the red block forward"))
    assert e_side["moved_along_m"] == pytest.approx(0.0, abs=1e-12)
    assert e_side["moved_sideways_m"] == pytest.approx(MOVED_M)


def test_evidence_diagonal_move_splits_along_and_sideways():
    frames = [_scene((20, 30)), _scene((26, 22))]  # du = 6 (forward), dv = -8 (left)
    e = _ev(_request(frames, "nudge the red cube forward"))
    s = CAM_Z - OBJECT_HEIGHT_M
    assert e["object_moved_m"] == pytest.approx(10 / FX * s)
    assert e["moved_along_m"] == pytest.approx(6 / FX * s)
    assert e["moved_sideways_m"] == pytest.approx(8 / FX * s)


def test_evidence_pull_toward_the_base():
    frames = [_scene((40, 30)), _scene((40 - DU, 30))]  # the base is at x = 0 behind the camera's x = 0.5
    e = _ev(_request(frames, "pull the red cube toward the robot"))
    p0 = _expected_xy(41.5, 31.5, OBJECT_HEIGHT_M)
    want = -p0 / np.linalg.norm(p0)
    d = np.array([-MOVED_M, 0.0])
    assert e["moved_along_m"] == pytest.approx(float(d @ want))
    assert e["moved_along_m"] > 0
    assert e["moved_sideways_m"] == pytest.approx(abs(d[0] * want[1] - d[1] * want[0]))


def test_evidence_place_on_plate():
    frames = [_scene((10, 30), plate_uv=(40, 29)), _scene((30, 30), plate_uv=(40, 29))]
    e = _ev(_request(frames, "put the red cube on the yellow plate"))
    cube0, cube1 = _expected_xy(11.5, 31.5, OBJECT_HEIGHT_M), _expected_xy(31.5, 31.5, OBJECT_HEIGHT_M)
    plate = _expected_xy(42.5, 31.5, PLATE_HEIGHT_M)
    assert e["has_plate"] == 1.0
    assert e["object_moved_m"] == pytest.approx(float(np.linalg.norm(cube1 - cube0)))
    assert e["moved_along_m"] > 0
    assert e["moved_along_m"] == pytest.approx(e["object_moved_m"])  # straight at the plate
    assert e["plate_distance_m"] == pytest.approx(float(np.linalg.norm(cube1 - plate)))


def test_evidence_tail_change_zero_for_identical_last_frames():
    frames = [_scene((20, 30)), _scene((30, 30)), _scene((30, 30))]
    e = _ev(_request(frames, "push the red cube forward"))
    assert e["tail_change"] == 0.0
    assert e["half_to_end_change"] == 0.0  # frames[3 // 2] is the (identical) middle frame
    assert e["moved_along_m"] == pytest.approx(MOVED_M)


def test_evidence_object_not_found_or_no_calibration():
    frames = [_scene((20, 30)), _scene((30, 30))]
    e = _ev(_request(frames, "push the blue cube forward"))
    assert (e["object_seen_first"], e["object_seen_last"]) == (0.0, 0.0)
    assert e["object_moved_m"] == e["moved_along_m"] == e["moved_sideways_m"] == MISSING
    assert e["object_area_ratio"] == 0.0

    e = _ev(_request([_scene((20, 30)), _scene(None)], "push the red cube forward"))
    assert (e["object_seen_first"], e["object_seen_last"]) == (1.0, 0.0)
    assert e["object_moved_m"] == MISSING and e["object_area_ratio"] == 0.0

    req = _request(frames, "push the red cube forward")
    req.context["calibration"] = None
    e = _ev(req)
    assert e["object_seen_first"] == 1.0 and e["object_moved_m"] == MISSING


def test_evidence_no_direction_measures_motion_only():
    frames = [_scene((20, 30)), _scene((30, 30))]
    e = _ev(_request(frames, "do something with the red cube"))
    assert e["object_moved_m"] == pytest.approx(MOVED_M)
    assert e["moved_along_m"] == MISSING and e["moved_sideways_m"] == MISSING


# -- judge: what it measures and the success criteria ---------------------------------------------


def test_measured_divides_by_reach_and_keeps_the_angle_signless():
    frames = [_scene((20, 30)), _scene((30, 30))]
    ev = evidence(_request(frames, "push the red cube forward"))
    m1 = Measured.of(ev, None, "push the red cube forward")
    m2 = Measured.of(ev, 0.5, "push the red cube forward")
    assert m1.kind == "push" and m1.seen and m1.plate_m is None
    assert m1.moved_per_reach == pytest.approx(MOVED_M)  # no reach: divided by 1
    assert m2.moved_per_reach == pytest.approx(MOVED_M / 0.5)
    assert m1.angle_deg == pytest.approx(0.0, abs=3.0)  # moved forward, as instructed
    backward = Measured.of(evidence(_request(frames[::-1], "push the red cube forward")), None, "push it forward")
    assert abs(backward.angle_deg) == pytest.approx(180.0, abs=3.0)
    gone = Measured.of(evidence(_request([frames[0], _scene(None)], "push the red cube forward")), 0.5, "push")
    assert not gone.seen and gone.moved_per_reach is None and gone.angle_deg is None


def test_measured_place_task_reads_the_plate_not_the_direction():
    start, end = _scene((10, 30), plate_uv=(40, 30)), _scene((41, 31), plate_uv=(40, 30))
    text = "put the red cube on the yellow plate"
    m = Measured.of(evidence(_request([start, end], text)), 0.8, text)
    assert m.kind == "place" and m.angle_deg is None
    assert m.plate_m == pytest.approx(0.0, abs=0.002)  # the cube's centre on the plate's centre


def _m(kind="push", moved=0.15, angle=0.0, plate=None, tail=0.05, seen=True):
    return Measured(kind, seen, moved if seen else None, angle if seen else None, plate, tail)


def test_criteria_fit_learns_typical_distances_from_successes_only():
    share = [_m(moved=0.14), _m(moved=0.16), _m(moved=0.15), _m(moved=0.01)]  # three pushes and a failed one
    share += [_m("pull", moved=0.30), _m("pull", moved=0.50)]  # 2 < MIN_GROUP pulls: all successes' median
    share += [_m("place", moved=0.9, angle=None, plate=0.04), _m("place", moved=0.9, angle=None, plate=0.06)]
    share += [_m("move", moved=5.0, seen=False)]  # an object not found never shapes what is typical
    success = [True, True, True, False, True, True, True, True, True]
    c = Criteria.fit(share, success)
    assert MIN_GROUP == 3
    assert c.typical["push"] == pytest.approx(0.15)
    assert c.typical["pull"] == pytest.approx(np.median([0.14, 0.16, 0.15, 0.30, 0.50]))  # places left out
    assert c.typical["tool"] == c.typical["pull"] == c.typical["move"]
    assert c.plate_tol_m == pytest.approx(PLATE_SLACK * 0.06)
    no_place = Criteria.fit(share[:3], [True] * 3)
    assert no_place.plate_tol_m == DEFAULT_PLATE_TOL_M
    with pytest.raises(ValueError, match="no directional success"):
        Criteria.fit([_m("place", plate=0.01, angle=None), _m(moved=0.2)], [True, False])


def test_criteria_boundaries():
    c = Criteria({k: 0.15 for k in ("tool", "place", "pull", "push", "move")}, plate_tol_m=0.1)
    assert c.prob(_m()) > 0.98  # the typical distance, straight: every margin 1 or more
    # a third of the typical distance: a margin of exactly 0, which passes; just below it fails
    assert c.margins(_m(moved=0.15 * HARDLY_MOVED))[1] == pytest.approx(0.0, abs=1e-12)
    assert c.prob(_m(moved=0.15 * HARDLY_MOVED * 1.0000001)) >= 0.5
    assert c.prob(_m(moved=0.15 * HARDLY_MOVED * 0.999)) < 0.5
    # exactly 60 degrees off is the wrong way (the labels' rule), either side; 59.9 is not
    assert c.prob(_m(angle=WRONG_WAY_DEG)) < 0.5 and c.prob(_m(angle=-WRONG_WAY_DEG)) < 0.5
    assert c.prob(_m(angle=WRONG_WAY_DEG - 0.1)) >= 0.5
    # a stall: exactly STALL_CHANGE passes, below it fails, whatever the object did
    assert c.prob(_m(tail=STALL_CHANGE)) == pytest.approx(0.5) and c.prob(_m(tail=STALL_CHANGE)) >= 0.5
    assert c.prob(_m(tail=STALL_CHANGE * 0.99)) < 0.5
    # the plate: exactly the tolerance passes; the direction and distance do not vote for a place task
    place = dict(kind="place", moved=0.001, angle=None)
    assert c.prob(_m(**place, plate=0.1)) >= 0.5 and c.prob(_m(**place, plate=0.1001)) < 0.5
    # an object not found: only the stall criterion votes
    assert np.isnan(c.margins(_m(seen=False))[1:]).all() and c.prob(_m(seen=False)) > 0.5
    assert c.prob(_m(seen=False, tail=0.0)) < 0.5
    assert CRITERIA == ("stall", "progress", "direction", "plate")
    z = np.log(0.15 / 0.15 / HARDLY_MOVED) / np.log(1 / HARDLY_MOVED)
    assert c.prob(_m(angle=0.0, tail=1.0)) == pytest.approx(1 / (1 + np.exp(-z / TEMPERATURE)))  # the least margin


def _training_requests():
    """Two successes (the cube moves forward) and two failures (it stays) of 'push ... forward'."""
    moves = [(20, 30, 12), (15, 40, 8), (20, 30, 0), (25, 20, 0)]
    reqs = []
    for u, v, du in moves:
        frames = [_scene((u, v)), _scene((u + du // 2, v)), _scene((u + du, v))]
        reqs.append(_request(frames, "push the red cube forward", reach_m=0.8))
    return reqs, [True, True, False, False]


def test_embedded_judge_fit_save_load_round_trip(tmp_path):
    reqs, success = _training_requests()
    judge = EmbeddedJudge().fit(reqs, success, ["panda/b", "panda/a", "ur5/c", "ur5/d"])
    assert judge.trained_on == ["panda/a", "panda/b", "ur5/c", "ur5/d"]
    probs = [judge.success_prob(r) for r in reqs]
    assert probs[0] > 0.5 and probs[1] > 0.5
    assert probs[2] < 0.5 and probs[3] < 0.5

    path = judge.save(tmp_path / "judge")
    assert path.name == "judge.json" and path.is_file()
    loaded = EmbeddedJudge.load(tmp_path / "judge")
    assert loaded.trained_on == judge.trained_on
    assert (loaded.name, loaded.model) == (judge.name, judge.model)
    assert [loaded.success_prob(r) for r in reqs] == probs
    assert loaded.success == judge.success


def test_embedded_judge_storage_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        EmbeddedJudge.load(tmp_path / "nothing")
    path = EmbeddedJudge(Criteria({"push": 0.1}, 0.1)).save(tmp_path)
    path.write_text(path.read_text().replace(f'"version": "{JUDGE_VERSION}"', '"version": "0"'))
    with pytest.raises(ValueError, match="version"):
        EmbeddedJudge.load(tmp_path)


# -- judge: routing and refusals ------------------------------------------------------------------


@pytest.fixture
def no_text_encoder(monkeypatch):
    import models.encoders.frozen

    def refuse():
        raise AssertionError("the text encoder must not be loaded for an exact library question")

    monkeypatch.setattr(models.encoders.frozen, "text_encoder", refuse)


@pytest.mark.parametrize("name", list(LIBRARY))
def test_route_exact_library_questions(name, no_text_encoder):
    judge = EmbeddedJudge()
    c = LIBRARY[name]
    assert judge.route(c.question) == name
    assert judge.route(f"  {c.question.lower()} ") == name
    assert judge.route(name) == name


class _FakeEncoder:
    """One axis per library question; any other text lies on a chosen axis or on none."""

    def __init__(self, extra: dict[str, np.ndarray]):
        self.extra = extra
        self.dim = len(LIBRARY) + 1

    def encode(self, texts):
        out = []
        for t in texts:
            v = np.zeros(self.dim)
            names = [n for n in LIBRARY if LIBRARY[n].question == t]
            if names:
                v[list(LIBRARY).index(names[0])] = 1.0
            else:
                v = self.extra[t]
            out.append(v)
        return np.array(out)


def test_route_nearest_and_refusal_threshold(monkeypatch):
    import models.encoders.frozen

    dim = len(LIBRARY) + 1
    i = list(LIBRARY).index("task_success")
    near, far = np.zeros(dim), np.zeros(dim)
    near[i], near[-1] = 0.61, np.sqrt(1 - 0.61**2)  # cosine 0.61 >= 0.6
    far[i], far[-1] = 0.59, np.sqrt(1 - 0.59**2)  # cosine 0.59 < 0.6
    enc = _FakeEncoder({"was it done?": near, "what colour is the sky?": far})
    monkeypatch.setattr(models.encoders.frozen, "text_encoder", lambda: enc)
    judge = EmbeddedJudge()
    assert judge.route("was it done?") == "task_success"
    with pytest.raises(BackendError) as e:
        judge.route("what colour is the sky?")
    assert e.value.kind == "unsupported"
    assert "task_success" in str(e.value)


def test_judge_refuses_calibration_question(no_text_encoder):
    frames = [_scene((20, 30)), _scene((30, 30))]
    req = _request(frames, "push the red cube forward")
    req.question = LIBRARY["calibration_correct"].question
    with pytest.raises(BackendError) as e:
        EmbeddedJudge(Criteria({"push": 0.1}, 0.1)).answer(req)
    assert e.value.kind == "unsupported"


def test_untrained_judge_refuses_success(no_text_encoder):
    req = _request([_scene((20, 30)), _scene((30, 30))], "push the red cube forward")
    with pytest.raises(BackendError) as e:
        EmbeddedJudge().answer(req)
    assert e.value.kind == "untrained"


def test_trained_judge_answers_success_yes_no(no_text_encoder):
    reqs, success = _training_requests()
    judge = EmbeddedJudge().fit(reqs, success, ["a", "b", "c", "d"])
    yes = judge.answer(reqs[0])
    no = judge.answer(reqs[2])
    assert yes.value > 0.5 and yes.text.startswith("Yes")
    assert no.value < 0.5 and no.text.startswith("No")


def test_task_kind_from_the_instruction_verbs():
    from models.encoders.scene import task_kind

    assert task_kind("with the stick, push the red cube to the left") == "tool"
    assert task_kind("put the red cube on the yellow plate") == "place"
    assert task_kind("drag the green cube closer") == "pull"
    assert task_kind("nudge the blue block backward") == "push"
    assert task_kind("shift the yellow cube toward the front") == "move"


def test_motion_cues_compare_the_same_stretch_of_time_at_any_frame_count():
    from models.judge.evidence import _before_end

    def req(ticks):
        return JudgeRequest("q", "yesno", "push the red cube forward", "stream", [], {"ticks": ticks})

    six = [0, 11, 23, 35, 47, 59]  # sample_ticks(60, 6)
    ten = [0, 6, 13, 19, 26, 32, 39, 45, 52, 59]  # sample_ticks(60, 10)
    assert six[_before_end(req(six), 6, 0.8)] == 47 and ten[_before_end(req(ten), 10, 0.8)] == 45  # ~80 %
    assert six[_before_end(req(six), 6, 0.5)] == 35 and ten[_before_end(req(ten), 10, 0.5)] == 32  # ~50 %
    assert _before_end(req([0, 59]), 2, 0.8) == 0  # two frames: the first is the only earlier one
    assert _before_end(req([59]), 1, 0.8) == 0


# -- boundaries the mutation run found unpinned ----------------------------------------------------


def test_color_mask_hue_ranges_are_half_open_and_use_the_channel_spread():
    assert not any(color_mask(_px((64, 16, 0)), c)[0, 0] for c in COLOR_HUES)  # exactly 15 deg: not red
    assert color_mask(_px((96, 64, 0)), "yellow")[0, 0]  # exactly 40 deg: yellow
    assert not color_mask(_px((80, 96, 0)), "yellow")[0, 0]  # exactly 70 deg: not yellow
    assert color_mask(_px((200, 150, 0)), "yellow")[0, 0]  # (g - b) / spread = 0.75: 45 deg
    assert color_mask(_px((50, 200, 100)), "green")[0, 0]  # (b - r) / spread + 2 = 2.33: 140 deg
    assert not color_mask(_px((150, 200, 50)), "green")[0, 0]  # 1.33: 80 deg, below green
    assert not color_mask(_px((0, 150, 200)), "blue")[0, 0]  # (r - g) / spread + 4 = 3.25: 195 deg


def test_blob_center_leaves_the_excluded_pixels_out():
    f = _scene((10, 20))
    f[40:43, 50:53] = RED  # a second red blob, e.g. a red robot link
    exclude = np.zeros((H, W), bool)
    exclude[38:45, 48:55] = True
    c, n = blob_center(f, "red", exclude)
    assert n == 9
    np.testing.assert_allclose(c, [11.5, 21.5])
    c_all, n_all = blob_center(f, "red")  # two regions of 9: the largest counts (a tie: the first in raster order)
    assert n_all == 9 and np.allclose(c_all, [11.5, 21.5])


def test_blob_center_takes_the_largest_region_not_every_pixel_of_the_hue():
    f = _scene((10, 20))
    f[50, 60] = f[51, 61] = RED  # two stray pixels, diagonal neighbours: one region of 2
    c, n = blob_center(f, "red")
    assert n == 9 and np.allclose(c, [11.5, 21.5])
    f[40:44, 40:44] = RED  # a larger red region (16 px) wins
    c, n = blob_center(f, "red")
    assert n == 16 and np.allclose(c, [42.0, 42.0])


def test_table_point_of_an_oblique_camera():
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_euler("xyz", [160.0, 12.0, 35.0], degrees=True)
    x, y, z, w = rot.as_quat()
    cal = {**_down_calibration(), "X_BC": [0.3, -0.2, 0.9, w, x, y, z]}
    K = np.array(cal["K"])
    for uv in ([CX, CY], [5.0, 60.0], [50.0, 9.0]):
        ray = rot.as_matrix() @ np.linalg.solve(K, [uv[0], uv[1], 1.0])
        s = (0.02 - 0.9) / ray[2]
        assert s > 0
        want = (np.array([0.3, -0.2, 0.9]) + s * ray)[:2]
        np.testing.assert_allclose(table_point(np.array(uv), cal, 0.02), want, atol=1e-12)


def test_table_point_at_the_cameras_own_height_is_none():
    assert table_point(np.array([CX, CY]), _down_calibration(z=0.3), 0.3) is None  # s = 0: no ray forward


def test_change_counts_pixels_differing_by_more_than_24_either_way():
    from models.judge.evidence import _change

    a = np.zeros((1, 4, 3), np.uint8)
    a[0, :, 0] = [100, 100, 100, 100]
    b = a.copy()
    b[0, :, 0] = [124, 125, 76, 90]  # +24, +25, -24, -10: only the +25 differs clearly
    assert _change(a, b) == 0.25 and _change(b, a) == 0.25
    b[0, 3, 0] = 75  # -25
    assert _change(a, b) == 0.5


def test_before_end_measures_time_from_the_first_sampled_tick():
    from models.judge.evidence import _before_end

    def req(ticks):
        return JudgeRequest("q", "yesno", "push the red cube", "stream", [], {"ticks": ticks})

    assert _before_end(req([100, 110, 120, 130, 140]), 5, 0.8) == 3  # 75 % of 100..140
    assert _before_end(req([100, 110, 120, 130, 140]), 5, 0.3) == 1
    assert _before_end(req([0, 1, 1]), 3, 0.5) == 0  # a span of one tick: rel 0, 1 (a tie: the first)
    assert _before_end(req(None), 4, 0.4) == 1  # no ticks: frame order (rel 0, 1/3, 2/3)


def _silhouettes(monkeypatch, shape=(H, W)):
    """robot_silhouette stood in: one pixel at (row 30, col 40); returns the calls it saw."""
    from sim_eval import render

    calls = []

    def robot_silhouette(robot, q, grip, X_BC, width, height, K):
        calls.append((robot, np.asarray(q).tolist(), grip, X_BC, width, height, K))
        m = np.zeros(shape, bool)
        m[30, 40] = True
        return m

    monkeypatch.setattr(render, "robot_silhouette", robot_silhouette)
    return calls


def test_robot_mask_renders_the_recorded_state_from_the_recorded_camera(monkeypatch):
    from models.judge.evidence import ROBOT_MARGIN_PX, robot_mask

    calls = _silhouettes(monkeypatch)
    cal = _down_calibration()
    joints = [[0.1, 0.2], [0.3, 0.4]]
    req = _request([_scene(None)] * 2, "push the red cube", "stream", robot="so101", joints=joints, gripper=[0.7, 0.9])
    m = robot_mask(req, 1)
    assert calls == [("so101", [0.3, 0.4], 0.9, cal["X_BC"], W, H, cal["K"])]
    assert ROBOT_MARGIN_PX == 2 and m.dtype == bool
    assert int(m.sum()) == 13 and m[30, 38] and m[28, 40] and m[31, 41] and not m[29, 38]  # a radius-2 diamond
    no_grip = _request([_scene(None)] * 2, "push the red cube", "stream", robot="so101", joints=joints)
    robot_mask(no_grip, 0)
    assert calls[-1][1:3] == ([0.1, 0.2], 0.0)  # no gripper recorded: closed
    for missing in ("calibration", "joints", "robot"):
        ctx = {k: v for k, v in no_grip.context.items() if k != missing}
        bare = JudgeRequest(no_grip.question, "yesno", no_grip.instruction, "stream", no_grip.images, ctx)
        assert robot_mask(bare, 0) is None, missing
    assert len(calls) == 2


def test_evidence_leaves_a_robot_painted_the_objects_colour_out(monkeypatch):
    from models.judge import evidence as ev_mod

    seen = []
    robot = np.zeros((H, W), bool)
    robot[0:8, 0:8] = True  # a robot link in the corner of every frame, a quarter of it red

    def robot_pixels(request, i):
        seen.append(i)
        return robot

    monkeypatch.setattr(ev_mod, "robot_pixels", robot_pixels)
    frames = [_scene((20, 30)), _scene((25, 30)), _scene((30, 30))]
    for f in frames:
        f[0:4, 0:5] = RED  # 20 px: larger than the cube, so only leaving the robot out finds the cube
    e = _ev(_request(frames, "push the red cube forward", "stream"))
    assert seen == [0, 1, 2]  # every frame's robot decides whether it is painted red
    assert e["object_moved_m"] == pytest.approx(10 / FX * (CAM_Z - OBJECT_HEIGHT_M))  # the cube, not the link
    assert e["moved_along_m"] == pytest.approx(e["object_moved_m"]) and e["object_area_ratio"] == 1.0


def test_painted_needs_the_colour_on_a_share_of_the_robot_in_the_median_frame():
    from models.judge.evidence import PAINTED_SHARE, painted

    robot = np.zeros((H, W), bool)
    robot[0:10, 0:10] = True  # 100 px
    frames = [_scene(None) for _ in range(3)]
    frames[0][0, 0] = RED  # 1 % of the robot in one frame only: the median frame shows none
    assert PAINTED_SHARE == 0.01 and not painted(frames, [robot] * 3, "red")
    frames[1][0, 0] = RED  # 1 % in two of three frames: exactly the share, painted
    assert painted(frames, [robot] * 3, "red")
    assert painted(frames, [robot, None, None], "red")  # frames without a robot are skipped: 1 % of one frame
    assert painted(frames, [robot, robot, None], "red")  # median of 1 %, 1 %
    assert not painted(frames, [None] * 3, "red") and not painted(frames, [robot] * 3, None)


def test_evidence_finds_the_cube_under_a_robot_of_another_colour(monkeypatch):
    from models.judge import evidence as ev_mod

    robot = np.zeros((H, W), bool)
    robot[28:36, 28:36] = True  # the gripper right over where the cube ends (a grown mask would hide it)
    monkeypatch.setattr(ev_mod, "robot_pixels", lambda request, i: robot)
    # the cube under the gripper is 14 % of the robot's pixels in the last frame, none in the others:
    # the median frame decides, so the robot is not taken for painted red
    frames = [_scene((20, 30)), _scene((25, 40)), _scene((30, 30))]
    e = _ev(_request(frames, "push the red cube forward", "stream"))
    assert e["object_seen_last"] == 1.0
    assert e["object_moved_m"] == pytest.approx(10 / FX * (CAM_Z - OBJECT_HEIGHT_M))


def test_evidence_plate_distance_is_to_where_the_plate_ends():
    start, end = _scene((10, 30), plate_uv=(40, 30)), _scene((38, 30), plate_uv=(45, 30))  # the plate is pushed
    e = _ev(_request([start, end], "put the red cube on the yellow plate", "stream"))
    depth_c, depth_p = CAM_Z - OBJECT_HEIGHT_M, CAM_Z - PLATE_HEIGHT_M
    cube_end = _expected_xy(38 + 1.5, 30 + 1.5, OBJECT_HEIGHT_M)
    plate_end = _expected_xy(45 + 2.5, 30 + 2.5, PLATE_HEIGHT_M)
    assert e["plate_distance_m"] == pytest.approx(float(np.linalg.norm(cube_end - plate_end)))
    assert depth_c != depth_p and e["has_plate"] == 1.0
    gone = _scene((38, 30))  # the plate no longer seen at the end: the distance to where it started
    e = _ev(_request([start, gone], "put the red cube on the yellow plate", "stream"))
    plate_start = _expected_xy(40 + 2.5, 30 + 2.5, PLATE_HEIGHT_M)
    assert e["plate_distance_m"] == pytest.approx(float(np.linalg.norm(cube_end - plate_start)))


def test_evidence_sideways_toward_a_diagonal_plate():
    # The plate lies diagonally from the cube: the cube moves 10 px along +u and 4 px along +v.
    start, end = _scene((10, 10), plate_uv=(40, 40)), _scene((20, 14), plate_uv=(40, 40))
    e = _ev(_request([start, end], "put the red cube on the yellow plate", "stream"))
    p0 = _expected_xy(11.5, 11.5, OBJECT_HEIGHT_M)
    p1 = _expected_xy(21.5, 15.5, OBJECT_HEIGHT_M)
    u = _expected_xy(42.5, 42.5, PLATE_HEIGHT_M) - p0
    u /= np.linalg.norm(u)
    d = p1 - p0
    assert e["moved_along_m"] == pytest.approx(float(d @ u))
    assert e["moved_sideways_m"] == pytest.approx(abs(d[0] * u[1] - d[1] * u[0]))
    assert e["moved_sideways_m"] > 0.01


def test_evidence_late_and_mid_frames_at_80_and_50_percent():
    # Ten frames 0..9: 80 % is frame 7, 50 % is frame 4 (ticks in frame order); each changed frame
    # differs from the last in a different share of pixels.
    last = _scene((30, 30))
    frames = [last.copy() for _ in range(10)]
    frames[7][0:8, :] = 0  # 8 rows of 64 differ: 1/8
    frames[8][0:16, :] = 0
    frames[4][0:32, :] = 0  # 1/2
    frames[5][0:24, :] = 0
    e = _ev(_request(frames, "push the red cube forward", "stream"))
    assert e["tail_change"] == pytest.approx(1 / 8) and e["half_to_end_change"] == pytest.approx(1 / 2)
    one = _ev(_request([last], "push the red cube forward", "stream"))
    assert one["tail_change"] == 0.0 and one["half_to_end_change"] == 0.0
