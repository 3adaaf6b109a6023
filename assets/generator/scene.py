"""The table-top scene of the built-in dataset, rendered headless by Drake (RenderEngineVtk).

Everything is expressed in the robot base frame: the table surface is z = 0. Task objects are
free bodies whose poses are set kinematically for each frame; there is no physics stepping,
the scripted expert decides where objects are (attached to the gripper while grasped).
"""

from __future__ import annotations

import functools
import logging

import numpy as np
from pydrake.geometry import Box, Cylinder
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import RigidBody, SpatialInertia, UnitInertia
from pydrake.systems.sensors import CameraInfo

from sim_eval.robots.descriptor import look_at
from sim_eval.robots.registry import get_spec
from sim_eval.scene import build_robot_scene

COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (0.85, 0.12, 0.1, 1.0),
    "green": (0.1, 0.7, 0.2, 1.0),
    "blue": (0.1, 0.25, 0.85, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
}
CUBE_SIZE = 0.04
TARGET_RADIUS = 0.05
TOOL_LENGTH = 0.22
HIDDEN = RigidTransform([0.0, 0.0, -10.0])
RENDERER = "xembody_vtk"

OBJECTS = [f"cube_{c}" for c in COLORS] + [f"target_{c}" for c in COLORS] + ["tool"]


def add_table_and_objects(plant: MultibodyPlant) -> dict[str, RigidBody]:
    """The table, the floor and every task object (free bodies, in ``OBJECTS`` order) added to ``plant``."""
    # Table: top surface at z = 0, in front of the robot.
    plant.RegisterVisualGeometry(
        plant.world_body(),
        RigidTransform([0.3, 0.0, -0.03]),
        Box(1.8, 1.6, 0.06),
        "table",
        np.array([0.62, 0.5, 0.38, 1.0]),
    )
    plant.RegisterVisualGeometry(
        plant.world_body(),
        RigidTransform([0.3, 0.0, -1.0]),
        Box(6.0, 6.0, 0.05),
        "floor",
        np.array([0.35, 0.35, 0.38, 1.0]),
    )
    inertia = SpatialInertia(0.1, np.zeros(3), UnitInertia.SolidBox(0.04, 0.04, 0.04))
    bodies = {}
    objects = plant.AddModelInstance("objects")
    for name in OBJECTS:
        body = plant.AddRigidBody(name, objects, inertia)
        if name.startswith("cube_"):
            shape, color = Box(CUBE_SIZE, CUBE_SIZE, CUBE_SIZE), COLORS[name[5:]]
        elif name.startswith("target_"):
            shape, color = Cylinder(TARGET_RADIUS, 0.004), COLORS[name[7:]]
        else:
            shape, color = Box(TOOL_LENGTH, 0.02, 0.02), (0.55, 0.3, 0.1, 1.0)
        plant.RegisterVisualGeometry(body, RigidTransform(), shape, name, np.array(color))
        bodies[name] = body
    return bodies


class SceneRenderer:
    """One robot on the table with every task object; renders RGB frames from the robot's camera."""

    def __init__(self, robot_name: str, X_WC: RigidTransform | None = None):
        cam = get_spec(robot_name).camera
        self.X_WC = X_WC if X_WC is not None else look_at(np.array(cam.eye), np.array(cam.target))
        info = CameraInfo(cam.width, cam.height, np.radians(cam.fov_y_deg))
        scene = build_robot_scene(robot_name, RENDERER, info, self.X_WC, add_table_and_objects)
        self.scene = scene
        self.spec, self.robot, self.model, self.plant = scene.spec, scene.robot, scene.model, scene.plant
        self.sensor, self.diagram, self.context = scene.sensor, scene.diagram, scene.context
        self.plant_context, self.sensor_context = scene.plant_context, scene.sensor_context
        self.bodies: dict[str, RigidBody] = scene.extra
        self._robot_q0 = self.plant.GetPositions(self.plant_context, self.model).copy()

    def render(self, q_arm: np.ndarray, gripper: float, poses: dict[str, RigidTransform]) -> np.ndarray:
        """RGB uint8 image (H, W, 3) of the robot at ``q_arm`` with the given object poses."""
        self.scene.set_robot_positions(self.robot.full_q(np.asarray(q_arm, float), gripper))
        for name, body in self.bodies.items():
            self.plant.SetFreeBodyPose(self.plant_context, body, poses.get(name, HIDDEN))
        image = self.sensor.color_image_output_port().Eval(self.sensor_context)
        return np.array(image.data[:, :, :3], dtype=np.uint8, copy=True)


@functools.cache
def scene_for(robot_name: str) -> SceneRenderer:
    logging.getLogger(__name__).debug("building render scene for %s", robot_name)
    return SceneRenderer(robot_name)
