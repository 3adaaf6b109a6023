"""The robot alone (no table, no objects) rendered by Drake (RenderEngineVtk) from a given camera.

``RobotRenderer(robot).silhouette(q, gripper, X_BC, width, height, K)`` returns the boolean
mask of the pixels the robot covers, seen by a pinhole camera with intrinsics ``K`` at pose
``X_BC`` in the robot base frame (Drake's camera axes: +z forward, +x right, +y down). One
``RgbdSensor`` serves every pose and intrinsics: both are parameters stored in the sensor's
context (``RgbdSensor.SetX_PB``, ``SetColorRenderCamera``), set per call, so one renderer per
robot (``robot_renderer``, cached) draws any camera. The mask is the label image's non-empty
pixels (every robot body has its own render label; nothing else is in the scene). The diagram
is ``sim_eval.scene.build_robot_scene``'s, the one the dataset generator's table-top scene uses.
"""

from __future__ import annotations

import atexit
import collections
import concurrent.futures
import gc
import threading

import numpy as np
from pydrake.geometry import ColorRenderCamera, DepthRenderCamera, RenderLabel
from pydrake.math import RigidTransform
from pydrake.systems.sensors import CameraInfo

from sim_eval.robots.descriptor import intrinsic_matrix, look_at, pose_from_list
from sim_eval.robots.registry import RobotSpec, get_spec
from sim_eval.scene import build_robot_scene, render_cameras

RENDERER = "xembody_robot_vtk"


class RenderError(ValueError):
    """A render request is malformed (intrinsics, pose, joint vector); names the robot and the problem."""


def camera_info(width: int, height: int, K) -> CameraInfo:
    """Drake ``CameraInfo`` from a pinhole K (fx, fy, cx, cy; skew must be zero)."""
    k = np.asarray(K, dtype=float)
    if k.shape != (3, 3) or k[0, 0] <= 0 or k[1, 1] <= 0 or abs(k[0, 1]) > 1e-9:
        raise RenderError(f"K must be a 3x3 pinhole matrix with fx, fy > 0 and no skew, got {k.tolist()}")
    if int(width) <= 0 or int(height) <= 0:
        raise RenderError(f"image size {width}x{height} is not positive")
    return CameraInfo(int(width), int(height), float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]))


def as_transform(X) -> RigidTransform:
    """A ``RigidTransform`` from a RigidTransform, a 4x4 matrix or a [x y z qw qx qy qz] list."""
    if isinstance(X, RigidTransform):
        return X
    a = np.asarray(X, dtype=float)
    if a.shape == (4, 4):
        return RigidTransform(a)
    if a.shape == (7,):
        return pose_from_list(a)
    raise RenderError(f"a pose must be a RigidTransform, a 4x4 matrix or [x y z qw qx qy qz], got shape {a.shape}")


class RobotRenderer:
    """One registry robot in an otherwise empty scene, with one camera whose pose and intrinsics are set per call."""

    def __init__(self, robot_name: str):
        cam = get_spec(robot_name).camera
        info = camera_info(cam.width, cam.height, intrinsic_matrix(cam))
        scene = build_robot_scene(robot_name, RENDERER, info, look_at(np.array(cam.eye), np.array(cam.target)))
        self.scene = scene
        self.spec, self.robot, self.model, self.plant = scene.spec, scene.robot, scene.model, scene.plant
        self.sensor, self.diagram, self.context = scene.sensor, scene.diagram, scene.context
        self.plant_context, self.sensor_context = scene.plant_context, scene.sensor_context
        self._intrinsics: tuple | None = None

    @staticmethod
    def _cameras(info: CameraInfo) -> tuple[ColorRenderCamera, DepthRenderCamera]:
        return render_cameras(RENDERER, info)

    def _set_camera(self, X_BC, width: int, height: int, K) -> None:
        key = (int(width), int(height), *np.round(np.asarray(K, dtype=float).ravel(), 9))
        if key != self._intrinsics:  # a new render camera invalidates VTK's cached one: only when it changes
            color, depth = self._cameras(camera_info(width, height, K))
            self.sensor.SetColorRenderCamera(self.sensor_context, color)
            self.sensor.SetDepthRenderCamera(self.sensor_context, depth)
            self._intrinsics = key
        self.sensor.SetX_PB(self.sensor_context, as_transform(X_BC))

    def _set_robot(self, q_arm, gripper: float) -> None:
        q_arm = np.asarray(q_arm, dtype=float).ravel()
        if q_arm.shape != (self.spec.dof,) or not np.all(np.isfinite(q_arm)):
            raise RenderError(
                f"robot '{self.spec.name}': q must be {self.spec.dof} finite joint positions, got {q_arm.tolist()}"
            )
        g = float(gripper) if np.isfinite(gripper) else 1.0
        self.scene.set_robot_positions(self.robot.full_q(q_arm, float(np.clip(g, 0.0, 1.0))))

    def label_image(self, q_arm, gripper: float, X_BC, width: int, height: int, K) -> np.ndarray:
        """(H, W) int render labels: one per robot body, ``RenderLabel.kEmpty`` where nothing is."""
        self._set_robot(q_arm, gripper)
        self._set_camera(X_BC, width, height, K)
        image = self.sensor.label_image_output_port().Eval(self.sensor_context)
        return np.array(image.data[:, :, 0], dtype=np.int32, copy=True)

    def silhouette(self, q_arm, gripper: float, X_BC, width: int, height: int, K) -> np.ndarray:
        """(H, W) bool: where the robot is, seen from ``X_BC`` (base frame) with intrinsics ``K``."""
        labels = self.label_image(q_arm, gripper, X_BC, width, height, K)
        return labels != int(RenderLabel.kEmpty)

    def color(self, q_arm, gripper: float, X_BC, width: int, height: int, K) -> np.ndarray:
        """(H, W, 3) uint8 RGB image of the robot alone (the colours of its model) from ``X_BC``."""
        self._set_robot(q_arm, gripper)
        self._set_camera(X_BC, width, height, K)
        image = self.sensor.color_image_output_port().Eval(self.sensor_context)
        return np.array(image.data[:, :, :3], dtype=np.uint8, copy=True)

    def depth(self, q_arm, gripper: float, X_BC, width: int, height: int, K) -> np.ndarray:
        """(H, W) float32 depth along the optical axis [m]; +inf where nothing is."""
        self._set_robot(q_arm, gripper)
        self._set_camera(X_BC, width, height, K)
        image = self.sensor.depth_image_32F_output_port().Eval(self.sensor_context)
        return np.array(image.data[:, :, 0], dtype=np.float32, copy=True)


_renderers: dict[tuple[RobotSpec, int], RobotRenderer] = {}


def robot_renderer(robot_name: str) -> RobotRenderer:
    """The renderer of a registry robot, built once per thread (VTK's EGL context works only on the
    thread that made it; the curation stages render through ``on_render_thread``, one thread)."""
    key = (get_spec(robot_name), threading.get_ident())
    if key not in _renderers:
        _renderers[key] = RobotRenderer(robot_name)
    return _renderers[key]


def _drop_own_renderers() -> None:
    """Destroys the renderers the calling thread made, where their EGL context can be made current."""
    me = threading.get_ident()
    mine = [k for k in _renderers if k[1] == me]
    for key in mine:
        del _renderers[key]
    if mine:
        gc.collect()


# Every render of the process runs on this one thread: a renderer is not thread-safe, and VTK's EGL
# context belongs to the thread that made it, while the curation stages that render (judge training,
# the engine's decode stage, the judge answering requests, the evaluation) run on different threads.
_RENDER_THREAD = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="drake-render")


RELEASE_TIMEOUT_S = 10.0  # the longest ``release_renderers`` waits for the render thread at shutdown


def on_render_thread(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` run on the process's render thread; returns its result."""
    if threading.current_thread().name.startswith("drake-render"):
        return fn(*args, **kwargs)
    return _RENDER_THREAD.submit(fn, *args, **kwargs).result()


def release_renderers() -> None:
    """Destroys the cached renderers, each on the thread that made it: the render thread's there, the
    calling thread's here. Run at interpreter shutdown: a renderer destroyed later, on another thread than
    its own, cannot make its EGL context current, and VTK prints two hundred warnings as the process exits.
    A process that never rendered (a Dagster code server importing the definitions) does nothing here: no
    thread is started and nothing collected while its other threads shut down. It never waits more than
    ``RELEASE_TIMEOUT_S`` for the render thread."""
    if not _renderers:
        return
    if any(k[1] != threading.get_ident() for k in _renderers):  # some made on another thread, the render thread's
        try:
            _RENDER_THREAD.submit(_drop_own_renderers).result(timeout=RELEASE_TIMEOUT_S)
        except (RuntimeError, concurrent.futures.TimeoutError):  # shut down already, or busy: let it go
            pass
    _drop_own_renderers()


# Before the executor's own shutdown hook (threading runs these in reverse order of registration, and
# concurrent.futures registered its hook when it was imported above): the render thread still takes work.
getattr(threading, "_register_atexit", atexit.register)(release_renderers)


SILHOUETTE_CACHE = 256  # renders kept: the residual and the judge ask for the same frames' robot
_silhouettes: collections.OrderedDict = collections.OrderedDict()


def robot_silhouette(robot_name: str, q_arm, gripper: float, X_BC, width: int, height: int, K) -> np.ndarray:
    """``RobotRenderer.silhouette`` of a registry robot, rendered on the render thread; the last
    ``SILHOUETTE_CACHE`` renders are kept (keyed by robot, joints to 1e-4 rad, gripper, pose and
    intrinsics), so a second caller asking for the same frame's robot costs no render."""
    X = as_transform(X_BC).GetAsMatrix4()
    key = (
        robot_name,
        (np.round(np.asarray(q_arm, float), 4) + 0.0).tobytes(),  # + 0.0: -0.0 keys as 0.0
        round(float(gripper), 4) if np.isfinite(gripper) else None,
        (np.round(X, 6) + 0.0).tobytes(),
        int(width),
        int(height),
        (np.round(np.asarray(K, float), 6) + 0.0).tobytes(),
    )

    def render() -> np.ndarray:
        hit = _silhouettes.get(key)
        if hit is None:
            hit = robot_renderer(robot_name).silhouette(q_arm, gripper, X_BC, width, height, K)
            _silhouettes[key] = hit
            while len(_silhouettes) > SILHOUETTE_CACHE:
                _silhouettes.popitem(last=False)
        else:
            _silhouettes.move_to_end(key)
        return hit.copy()

    return on_render_thread(render)
