"""One registry robot in a Drake diagram with a VTK render engine and one RGB-D camera.

``build_robot_scene`` is the construction that the robot renderer (``sim_eval/render.py``: the
robot alone) and the dataset generator's table-top scene (``assets/generator/scene.py``: the robot
with a table and task objects, which ``add_geometry`` registers) share: plant and scene graph, the
robot model, the render engine, the camera (clipping ``NEAR_M``..``FAR_M``, depth range inside it)
and the diagram with its contexts. Nothing is stepped: poses are set on the plant's context.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from sim_eval.robots.plant import Robot, add_robot, load_robot
from sim_eval.robots.registry import RobotSpec, get_spec

NEAR_M, FAR_M = 0.01, 10.0  # the cameras' clipping range [m]; depth is measured within 2 NEAR_M .. 0.9 FAR_M


def vtk_engine():
    """Drake's VTK render engine on the backend ``XEMBODY_VTK_BACKEND`` names (default EGL: headless)."""
    return MakeRenderEngineVtk(RenderEngineVtkParams(backend=os.environ.get("XEMBODY_VTK_BACKEND", "EGL")))


def render_cameras(renderer: str, info: CameraInfo) -> tuple[ColorRenderCamera, DepthRenderCamera]:
    """The colour (and label) and depth cameras of intrinsics ``info`` on the render engine ``renderer``."""
    core = RenderCameraCore(renderer, info, ClippingRange(NEAR_M, FAR_M), RigidTransform())
    return ColorRenderCamera(core, False), DepthRenderCamera(core, DepthRange(NEAR_M * 2, FAR_M * 0.9))


@dataclass
class RobotScene:
    """A built scene: the robot's model instance in ``plant``, the camera ``sensor``, and contexts."""

    spec: RobotSpec
    robot: Robot  # the robot's own plant (its full joint vector: arm and gripper)
    plant: MultibodyPlant
    model: ModelInstanceIndex
    sensor: RgbdSensor
    diagram: Diagram
    context: Context
    plant_context: Context
    sensor_context: Context
    extra: object = None  # what ``add_geometry`` returned

    def set_robot_positions(self, q_full: np.ndarray) -> None:
        """Put the robot at ``q_full`` (``Robot.full_q``: arm and gripper joints)."""
        self.plant.SetPositions(
            self.plant_context, self.model, self.robot.plant.GetPositionsFromArray(self.robot.model, q_full)
        )


def build_robot_scene(
    robot_name: str,
    renderer: str,
    camera: CameraInfo,
    X_WC: RigidTransform,
    add_geometry: Callable[[MultibodyPlant], object] | None = None,
) -> RobotScene:
    """Registry robot ``robot_name`` at the world origin, with one ``RgbdSensor`` at ``X_WC`` of
    intrinsics ``camera`` on a VTK engine named ``renderer``. ``add_geometry(plant)`` runs before
    the plant is finalized (to add more bodies or visuals); its result is ``RobotScene.extra``."""
    spec = get_spec(robot_name)
    robot = load_robot(robot_name)
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.0)
    model = add_robot(plant, spec)
    extra = add_geometry(plant) if add_geometry is not None else None
    plant.Finalize()
    scene_graph.AddRenderer(renderer, vtk_engine())
    color, depth = render_cameras(renderer, camera)
    sensor = builder.AddSystem(RgbdSensor(scene_graph.world_frame_id(), X_WC, color, depth))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return RobotScene(
        spec=spec,
        robot=robot,
        plant=plant,
        model=model,
        sensor=sensor,
        diagram=diagram,
        context=context,
        plant_context=plant.GetMyMutableContextFromRoot(context),
        sensor_context=sensor.GetMyMutableContextFromRoot(context),
        extra=extra,
    )
