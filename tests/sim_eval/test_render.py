"""The robot alone rendered from a given camera: silhouettes, camera changes per call, conventions."""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw

from sim_eval.render import RenderError, camera_info, robot_renderer
from sim_eval.robots.descriptor import intrinsic_matrix, look_at, pose_to_list
from sim_eval.robots.registry import get_spec

ROBOT = "ur5"


def _camera():
    cam = get_spec(ROBOT).camera
    return look_at(cam.eye, cam.target), cam.width, cam.height, intrinsic_matrix(cam)


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


def test_silhouette_is_the_robot_and_moves_with_the_camera():
    r = robot_renderer(ROBOT)
    assert robot_renderer(ROBOT) is r  # one per robot
    X, w, h, K = _camera()
    q = r.robot.home
    mask = r.silhouette(q, 1.0, X, w, h, K)
    assert mask.shape == (h, w) and mask.dtype == bool
    assert 300 < mask.sum() < 0.5 * w * h  # the robot, not the whole image
    # The same pose as a list or a 4x4 matrix gives the same image.
    np.testing.assert_array_equal(r.silhouette(q, 1.0, pose_to_list(X), w, h, K), mask)
    np.testing.assert_array_equal(r.silhouette(q, 1.0, X.GetAsMatrix4(), w, h, K), mask)
    # 3 cm to the camera's right: the robot moves left in the image.
    right = r.silhouette(q, 1.0, X @ RigidTransform([0.03, 0.0, 0.0]), w, h, K)
    assert (right ^ mask).sum() > 50
    assert _centroid(right)[0] < _centroid(mask)[0] - 1.0
    # 3 degrees about the camera's x axis (its optical axis turns towards -y, up): the robot moves down.
    tilted = r.silhouette(q, 1.0, X @ RigidTransform(RollPitchYaw(np.radians(3.0), 0.0, 0.0), [0, 0, 0]), w, h, K)
    assert _centroid(tilted)[1] > _centroid(mask)[1] + 1.0
    # Back to the first camera: the same image again (the pose is a per-call setting).
    np.testing.assert_array_equal(r.silhouette(q, 1.0, X, w, h, K), mask)


def test_joint_state_and_intrinsics_change_the_image():
    r = robot_renderer(ROBOT)
    X, w, h, K = _camera()
    q = r.robot.home
    mask = r.silhouette(q, 1.0, X, w, h, K)
    moved = q.copy()
    moved[0] += 0.4  # shoulder pan
    assert (r.silhouette(moved, 1.0, X, w, h, K) ^ mask).sum() > 50
    half = np.diag([0.5, 0.5, 1.0]) @ K
    half[:2, 2] = (K[:2, 2] + 0.5) * 0.5 - 0.5
    small = r.silhouette(q, 1.0, X, w // 2, h // 2, half)
    assert small.shape == (h // 2, w // 2) and abs(small.sum() - mask.sum() / 4) < 0.25 * mask.sum() / 4
    depth = r.depth(q, 1.0, X, w, h, K)
    np.testing.assert_array_equal(np.isfinite(depth), mask)
    assert 0.3 < float(np.nanmin(np.where(mask, depth, np.nan))) < 3.0


def test_silhouette_matches_the_generators_scene():
    """The robot's pixels in the built-in scene (label image, objects hidden) are the silhouette."""
    from assets.generator.scene import scene_for

    scene = scene_for(ROBOT)
    r = robot_renderer(ROBOT)
    X, w, h, K = _camera()
    q = r.robot.home.copy()
    q[1] -= 0.3
    scene.render(q, 0.5, {})
    labels = np.array(scene.sensor.label_image_output_port().Eval(scene.sensor_context).data[:, :, 0])
    robot_labels = [int(b) for b in scene.plant.GetBodyIndices(scene.model)]
    in_scene = np.isin(labels, robot_labels)
    mask = r.silhouette(q, 0.5, X, w, h, K)
    assert mask.sum() > 300 and (in_scene ^ mask).sum() <= 0.02 * mask.sum()


def test_bad_requests_name_the_problem():
    r = robot_renderer(ROBOT)
    X, w, h, K = _camera()
    with pytest.raises(RenderError, match="fx, fy > 0"):
        camera_info(w, h, np.zeros((3, 3)))
    with pytest.raises(RenderError, match="not positive"):
        camera_info(0, h, K)
    with pytest.raises(RenderError, match="6 finite joint positions"):
        r.silhouette(np.zeros(5), 1.0, X, w, h, K)
    with pytest.raises(RenderError, match="6 finite joint positions"):
        r.silhouette(np.full(6, np.nan), 1.0, X, w, h, K)
    with pytest.raises(RenderError, match="shape"):
        r.silhouette(r.robot.home, 1.0, [0.0, 0.0, 1.0], w, h, K)


def test_robot_silhouette_renders_on_one_thread_and_reuses_a_render(monkeypatch):
    import threading

    from sim_eval import render

    X, w, h, K = _camera()
    q = robot_renderer(ROBOT).robot.home
    direct = robot_renderer(ROBOT).silhouette(q, 1.0, X, w, h, K)
    threads, real = [], render.RobotRenderer.silhouette

    def counted(self, *a, **kw):
        threads.append(threading.current_thread().name)
        return real(self, *a, **kw)

    monkeypatch.setattr(render.RobotRenderer, "silhouette", counted)
    render._silhouettes.clear()
    first = render.robot_silhouette(ROBOT, q, 1.0, X, w, h, K)
    again = render.robot_silhouette(ROBOT, q + 1e-6, 1.0, pose_to_list(X), w, h, K)  # same frame, to 1e-4 rad
    np.testing.assert_array_equal(first, direct)  # the render thread's renderer draws what this thread's does
    np.testing.assert_array_equal(again, first)
    assert len(threads) == 1 and threads[0].startswith("drake-render")
    moved = render.robot_silhouette(ROBOT, q + 1e-3, 1.0, X, w, h, K)  # another joint state: a new render
    assert len(threads) == 2 and moved.shape == first.shape


def test_a_process_that_rendered_exits_without_vtk_warnings():
    """The cached renderers are released at shutdown each on the thread that made it (the render thread's
    and the main thread's): destroyed on another thread, each printed 'Unable to eglMakeCurrent' two
    hundred times as the process exited."""
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from sim_eval.render import robot_renderer, robot_silhouette\n"
        "from sim_eval.robots.descriptor import intrinsic_matrix, look_at\n"
        "from sim_eval.robots.registry import get_spec\n"
        "s = get_spec('so101'); c = s.camera\n"
        "m = robot_silhouette('so101', np.zeros(s.dof), 1.0, look_at(np.array(c.eye), np.array(c.target)),"
        " c.width, c.height, intrinsic_matrix(c))\n"
        "r = robot_renderer('panda')\n"  # one made on the main thread as well
        "m2 = r.silhouette(r.robot.home, 1.0, look_at(np.array(c.eye), np.array(c.target)), 64, 48, intrinsic_matrix(c))\n"
        "print('robot pixels', int(m.sum()))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert int(done.stdout.split()[-1]) > 0  # it did render the robot
    assert "eglMakeCurrent" not in done.stderr and "vtkEGLRenderWindow" not in done.stderr
