"""The `pybullet` robot backend: a six-axis arm with a suction cup in the simulated cell.

The arm (assets/arm6.urdf) has the link lengths of a FANUC M-10iA, the arm of the system
this project reproduces, and stands beyond the near (bottom) edge of the boxes, so that
at home it is out of the camera's view. Everything but the arm's own numbers and its
closed-form kinematics is `simrobot.SimulatedRobot`. See docs/pybullet-backend.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from orchestrator.types import Pose
from plugins.robot.pybullet.simrobot import SimulatedRobot

ARM_URDF = Path(__file__).resolve().parent / "assets" / "arm6.urdf"
JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
TOOL_LINK = "cup"
# Upper arm leaning back, forearm raised, cup pointing forward and down: clear of the view.
HOME = (0.0, -0.35, -0.75, 0.0, 1.2, 0.0)
MOTOR_FORCES = (2000.0, 2000.0, 1500.0, 300.0, 300.0, 100.0)  # N m, as in the URDF


@dataclass(frozen=True)
class ArmGeometry:
    """Link lengths of assets/arm6.urdf (metres) and where its base stands in the world."""

    a1: float = 0.15  # J1 axis to J2, horizontal
    d1: float = 0.45  # base to J2, vertical
    a2: float = 0.60  # upper arm, J2 to J3
    a3: float = 0.20  # elbow offset, J3 to the forearm axis
    d4: float = 0.64  # forearm, to the wrist centre
    d6: float = 0.10  # wrist centre to the flange
    tool: float = 0.20  # flange to the cup face
    base_position: tuple[float, float, float] = (0.0, -0.80, 0.0)
    # joint_1's zero faces world +y. The turn is built into joint_1's origin, not the base
    # pose: pybullet's calculateJacobian answers in the base frame, so an unrotated base
    # keeps planners that use it right.
    mount_yaw: float = math.pi / 2
    base_orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Arm6Kinematics:
    """Closed-form kinematics of the arm (spherical wrist), cup face in world coordinates."""

    def __init__(self, geometry: ArmGeometry, lower: tuple[float, ...], upper: tuple[float, ...]):
        self.g = geometry
        self.lower = np.asarray(lower, dtype=float)
        self.upper = np.asarray(upper, dtype=float)
        mount = np.asarray(p.getMatrixFromQuaternion(geometry.base_orientation)).reshape(3, 3)
        self._base_rot = mount @ _rz(geometry.mount_yaw)
        self._base_pos = np.asarray(geometry.base_position, dtype=float)

    def forward(self, q: tuple[float, ...] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cup face position and cup frame rotation (columns x, y, z) in the world."""
        g = self.g
        q1, q2, q3, q4, q5, q6 = (float(v) for v in q)
        rot = self._base_rot @ _rz(q1)
        pos = self._base_pos + rot @ np.array([g.a1, 0.0, g.d1])
        rot = rot @ _ry(q2 + q3)
        pos = pos + self._base_rot @ _rz(q1) @ _ry(q2) @ np.array([0.0, 0.0, g.a2])
        pos = pos + rot @ np.array([0.0, 0.0, g.a3])
        rot = rot @ _rx(q4)
        pos = pos + rot @ np.array([g.d4, 0.0, 0.0])
        rot = rot @ _ry(q5)
        pos = pos + rot @ np.array([g.d6, 0.0, 0.0])
        rot = rot @ _rx(q6)
        pos = pos + rot @ np.array([g.tool, 0.0, 0.0])
        return pos, rot @ _ry(math.pi / 2)

    def inverse(
        self, position: tuple[float, ...] | np.ndarray, yaw: float = 0.0
    ) -> tuple[float, ...] | None:
        """Joints that put the cup face at `position`, pointing straight down, its x axis at
        `yaw` (radians, about world z) -- elbow up, within the joint limits; None if out of
        reach. The cup is round, so callers may try yaw + k * pi/2 freely."""
        g = self.g
        cup_x = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        cup_z = np.array([0.0, 0.0, -1.0])
        world_rot = np.column_stack([cup_x, np.cross(cup_z, cup_x), cup_z])
        base_rot = self._base_rot.T @ world_rot
        target = self._base_rot.T @ (np.asarray(position, dtype=float) - self._base_pos)
        wrist = target - base_rot[:, 2] * (g.d6 + g.tool)
        q1 = math.atan2(wrist[1], wrist[0])
        r = math.hypot(wrist[0], wrist[1]) - g.a1
        s = wrist[2] - g.d1
        dist = math.hypot(r, s)
        forearm = math.hypot(g.a3, g.d4)
        cos_shoulder = (g.a2**2 + dist**2 - forearm**2) / (2.0 * g.a2 * dist) if dist > 0 else 2.0
        if abs(cos_shoulder) > 1.0:
            return None
        upper_arm_angle = math.atan2(s, r) + math.acos(cos_shoulder)  # elbow up
        q2 = math.pi / 2 - upper_arm_angle
        elbow = np.array([g.a2 * math.sin(q2), g.a2 * math.cos(q2)])
        fr, fs = (np.array([r, s]) - elbow) / forearm
        pitch = math.atan2(-fs, fr) + math.atan2(g.a3, g.d4)
        q3 = pitch - q2
        wrist_rot = (_rz(q1) @ _ry(pitch)).T @ base_rot @ _ry(math.pi / 2).T
        best: tuple[float, ...] | None = None
        for q4, q5, q6 in _xyx_angles(wrist_rot):
            for turn in (0.0, 2.0 * math.pi, -2.0 * math.pi):
                q = np.array([q1, q2, q3, q4, q5, q6 + turn])
                if np.all(q >= self.lower - 1e-9) and np.all(q <= self.upper + 1e-9):
                    cost = abs(q4) + abs(q6 + turn)
                    if best is None or cost < best[0]:
                        best = (cost, *q)
        return None if best is None else tuple(float(v) for v in best[1:])


def _xyx_angles(m: np.ndarray) -> list[tuple[float, float, float]]:
    """Both (a, b, c) with Rx(a) Ry(b) Rx(c) = m."""
    b = math.acos(max(-1.0, min(1.0, m[0, 0])))
    if abs(math.sin(b)) < 1e-9:  # wrist straight: only a + c (or a - c) is defined
        c = math.atan2(m[2, 1], m[1, 1])
        return [(0.0, b, _wrap(c))]
    a = math.atan2(m[1, 0], -m[2, 0])
    c = math.atan2(m[0, 1], m[0, 2])
    return [(a, b, c), (_wrap(a + math.pi), -b, _wrap(c + math.pi))]


GEOMETRY = ArmGeometry()


class PyBulletRobot(SimulatedRobot):
    """Simulated arm, boxes, camera and vacuum gripper, headless by default."""

    name = "pybullet"
    urdf_path = str(ARM_URDF)
    base_pose = Pose(GEOMETRY.base_position, GEOMETRY.base_orientation)
    model_name = "arm6"
    joint_names = JOINT_NAMES
    joint_units = ("rad",) * len(JOINT_NAMES)
    home = HOME
    motor_forces = MOTOR_FORCES
    tool_link = TOOL_LINK

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.geometry = GEOMETRY
        super().__init__(options)
        self.kinematics = Arm6Kinematics(self.geometry, self.model.lower_limits,
                                         self.model.upper_limits)

    def cup_position(self, q: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """World position of the cup face at joints `q` (closed-form forward kinematics)."""
        return self.kinematics.forward(q)[0]

    def solve_ik(self, position: tuple[float, ...], yaw: float = 0.0) -> tuple[float, ...] | None:
        """Joints for the cup face at `position` pointing straight down (None: out of reach)."""
        return self.kinematics.inverse(position, yaw)
