"""The `gantry` robot backend: a Cartesian gantry with a suction cup in saypick's simulated
work cell.

Only the robot is ours: the URDF beside this file, its numbers and its kinematics below.
Everything else comes from saypick, imported as any package that depends on saypick may
import it: `plugins.robot.pybullet.simrobot.SimulatedRobot` connects to pybullet, builds the
cell (table, boxes, camera, scenario objects), fits the suction cup, valve and pressure
sensor, and implements every robot hook.

Joints, in RobotModel order: `x_axis`, `y_axis`, `z_axis` (prismatic, metres: the cup
face's world position) and `yaw` (revolute, radians: the cup's x axis about world z).
"""

from __future__ import annotations

import math
from importlib import resources

import numpy as np

from orchestrator.types import Pose
from plugins.robot.pybullet.simrobot import SimulatedRobot

GANTRY_URDF = str(resources.files("saypick_gantry").joinpath("gantry.urdf"))
JOINT_NAMES = ("x_axis", "y_axis", "z_axis", "yaw")
BASE_POSE = Pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


class GantryRobot(SimulatedRobot):
    """Simulated gantry, boxes, camera and vacuum gripper, headless by default."""

    name = "gantry"
    urdf_path = GANTRY_URDF
    base_pose = BASE_POSE
    model_name = "gantry"
    joint_names = JOINT_NAMES
    joint_units = ("m", "m", "m", "rad")
    # Parked beyond the near edge of the boxes, cup 0.45 m up: the bridge, carriage and ram
    # are all outside the camera's view (tested), so the whole cell is seen at home.
    home = (0.0, -0.65, 0.45, 0.0)
    motor_forces = (1500.0, 3000.0, 1500.0, 50.0)  # N (x, y, z), N m (yaw), as in the URDF
    tool_link = "cup"
    option_defaults = {
        "max_joint_speed": 0.6,  # m/s of the x, y and z axes (RobotModel.max_joint_speed)
        "max_yaw_speed": 3.0,  # rad/s of the wrist
    }

    def joint_speed_limits(self) -> np.ndarray:
        axis, yaw = self.options["max_joint_speed"], self.options["max_yaw_speed"]
        return np.array([axis, axis, axis, yaw])

    # --- kinematics (closed form: the axes are the cup's coordinates) -----------------

    def cup_position(self, q: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """World position of the cup face at joints `q`."""
        return np.asarray(BASE_POSE.position) + np.asarray(q, dtype=float)[:3]

    def solve_ik(self, position: tuple[float, ...], yaw: float = 0.0) -> tuple[float, ...] | None:
        """Joints for the cup face at `position` pointing straight down, its x axis at `yaw`
        (radians); None when outside the axes' travel."""
        q = np.array([*(np.asarray(position, dtype=float) - BASE_POSE.position),
                      math.remainder(yaw, 2.0 * math.pi)])
        lower = np.asarray(self.model.lower_limits)
        upper = np.asarray(self.model.upper_limits)
        if np.all(q >= lower - 1e-9) and np.all(q <= upper + 1e-9):
            return tuple(float(v) for v in q)
        return None
