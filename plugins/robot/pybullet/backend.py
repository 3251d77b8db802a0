"""The `pybullet` robot backend: a six-axis arm with a suction cup in the simulated cell.

The arm (assets/arm6.urdf) has the link lengths of a FANUC M-10iA, the arm of the system
this project reproduces, and stands beyond the near (bottom) edge of the boxes, so that
at home it is out of the camera's view. See docs/pybullet-backend.md.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as p

from orchestrator.hookspecs import hookimpl
from orchestrator.types import (
    CameraFrame,
    CancelToken,
    ObjectState,
    Pose,
    PressureReading,
    RobotDescription,
    RobotModel,
    Scenario,
    Trajectory,
)
from plugins.robot.pybullet.suction import SuctionCup, SuctionSpec
from plugins.robot.pybullet.workcell import CameraSpec, SimulationError, Workcell

ARM_URDF = Path(__file__).resolve().parent / "assets" / "arm6.urdf"
JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
TOOL_LINK = "cup"
# Upper arm leaning back, forearm raised, cup pointing forward and down: clear of the view.
HOME = (0.0, -0.35, -0.75, 0.0, 1.2, 0.0)
MOTOR_FORCES = (2000.0, 2000.0, 1500.0, 300.0, 300.0, 100.0)  # N m, as in the URDF
ARRIVAL_TOLERANCE = 5e-4  # rad: close enough to a trajectory's last waypoint
# Straight tool moves go slower than free ones, the guarded approach slowest, so that
# it stops within a fraction of a millimetre of first contact.
LINEAR_SPEED = 0.25  # m/s of the cup face
APPROACH_SPEED = 0.08  # m/s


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


OPTION_DEFAULTS: dict[str, Any] = {
    "gui": False,
    "image_width": 512,
    "image_height": 512,
    "time_step": 1.0 / 240.0,
    "shadows": False,
    "max_joint_speed": 1.5,
}


def _check_options(options: dict[str, Any] | None) -> dict[str, Any]:
    values = dict(OPTION_DEFAULTS)
    allowed = ", ".join(sorted(OPTION_DEFAULTS))
    for key, value in (options or {}).items():
        if key not in OPTION_DEFAULTS:
            raise ValueError(f"pybullet robot: unknown option '{key}' (allowed: {allowed})")
        default = OPTION_DEFAULTS[key]
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool) and 16 <= value <= 4096
        else:
            ok = isinstance(value, int | float) and not isinstance(value, bool) and value > 0
        if not ok:
            raise ValueError(f"pybullet robot: option '{key}' has a bad value {value!r} "
                             f"(default {default!r})")
        values[key] = float(value) if isinstance(default, float) else value
    if values["time_step"] > 0.02:
        raise ValueError("pybullet robot: option 'time_step' must be at most 0.02 s")
    return values


class PyBulletRobot:
    """Simulated arm, boxes, camera and vacuum gripper, headless by default."""

    name = "pybullet"
    kind = "robot"

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.options = _check_options(options)
        headless = sys.platform.startswith("linux") and not os.environ.get("DISPLAY")
        if self.options["gui"] and headless:
            # pybullet ends the whole process when its window cannot open: refuse first
            raise SimulationError("pybullet robot: option 'gui' needs a display (DISPLAY is unset)")
        mode = p.GUI if self.options["gui"] else p.DIRECT
        self.client = p.connect(mode)
        if self.client < 0:
            raise SimulationError("pybullet could not connect (a GUI needs a display)")
        camera = CameraSpec(width=self.options["image_width"], height=self.options["image_height"])
        self.workcell = Workcell(self.client, time_step=self.options["time_step"], camera=camera,
                                 shadows=self.options["shadows"])
        self.geometry = ArmGeometry()
        self.scenario: Scenario | None = None
        self._closed = False
        self._rebuild()
        self.model = self._make_model()
        self.kinematics = Arm6Kinematics(self.geometry, self.model.lower_limits,
                                         self.model.upper_limits)

    # --- set-up ----------------------------------------------------------------------

    def _rebuild(self) -> None:
        cid = self.client
        self.workcell.reset()
        self.robot = p.loadURDF(
            str(ARM_URDF), self.geometry.base_position, self.geometry.base_orientation,
            useFixedBase=True, physicsClientId=cid,
        )
        self.workcell.mark_robot(self.robot)
        names = {}
        for index in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getJointInfo(self.robot, index, physicsClientId=cid)
            names[info[1].decode()] = index
            names[info[12].decode()] = index  # child link name -> the same index
        self.joint_indices = tuple(names[n] for n in JOINT_NAMES)
        self.cup_link = names[TOOL_LINK]
        for index, q in zip(self.joint_indices, HOME, strict=True):
            p.resetJointState(self.robot, index, q, 0.0, physicsClientId=cid)
        self._command(np.asarray(HOME), np.zeros(len(HOME)))
        self.suction = SuctionCup(cid, self.robot, self.cup_link, SuctionSpec(),
                                  is_porous=self.workcell.is_porous)
        self.workcell.step_listeners[:] = [self.suction.update]

    def _make_model(self) -> RobotModel:
        lower, upper = [], []
        for index in self.joint_indices:
            info = p.getJointInfo(self.robot, index, physicsClientId=self.client)
            lower.append(float(info[8]))
            upper.append(float(info[9]))
        return RobotModel(
            name="arm6",
            urdf_path=str(ARM_URDF),
            base_pose=Pose(self.geometry.base_position, self.geometry.base_orientation),
            joint_names=JOINT_NAMES,
            lower_limits=tuple(lower),
            upper_limits=tuple(upper),
            home=HOME,
            tool_link=TOOL_LINK,
            max_joint_speed=self.options["max_joint_speed"],
            cup_radius=self.suction.spec.cup_radius,
            cup_compliance_m=self.suction.spec.seal_gap_m,
            cup_max_tilt_deg=self.suction.spec.max_tilt_deg,
        )

    def _command(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.robot, list(self.joint_indices), p.POSITION_CONTROL,
            targetPositions=positions.tolist(), targetVelocities=velocities.tolist(),
            forces=list(MOTOR_FORCES), physicsClientId=self.client,
        )

    def _check_open(self) -> None:
        if self._closed:
            raise SimulationError("the pybullet robot was closed; create a new one")

    # --- helpers others may call (tests, tools) -------------------------------------------

    def solve_ik(self, position: tuple[float, ...], yaw: float = 0.0) -> tuple[float, ...] | None:
        """Joints for the cup face at `position` pointing straight down (None: out of reach)."""
        return self.kinematics.inverse(position, yaw)

    def cup_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The cup face position and cup frame rotation, as simulated now."""
        return self.suction.cup_pose()

    # --- hooks ---------------------------------------------------------------------------

    @hookimpl
    def robot_load_scenario(self, scenario: Scenario) -> None:
        self._check_open()
        self._rebuild()
        self.workcell.populate(scenario)
        self.scenario = scenario

    @hookimpl
    def robot_describe(self) -> RobotDescription:
        return RobotDescription(robot=self.model, bins=self.workcell.layout.bins(),
                                table_height=0.0)

    @hookimpl
    def robot_capture(self) -> CameraFrame:
        self._check_open()
        return self.workcell.capture()

    @hookimpl
    def robot_joint_positions(self) -> tuple[float, ...]:
        self._check_open()
        states = p.getJointStates(self.robot, list(self.joint_indices), physicsClientId=self.client)
        return tuple(float(s[0]) for s in states)

    @hookimpl
    def robot_execute(self, trajectory: Trajectory, cancel: CancelToken) -> bool:
        """Follow the waypoints in joint space at up to max_joint_speed; a linear
        `approach` stops as soon as the cup touches something."""
        self._check_open()
        waypoints = self._check_trajectory(trajectory)
        guarded = trajectory.linear and trajectory.name == "approach"
        speed = self.model.max_joint_speed
        cup_speed = APPROACH_SPEED if guarded else LINEAR_SPEED if trajectory.linear else None
        dt = self.workcell.time_step
        commanded = np.asarray(self.robot_joint_positions())
        for waypoint in waypoints:
            delta = waypoint - commanded
            steps = max(1, math.ceil(float(np.max(np.abs(delta))) / (speed * dt)))
            if cup_speed is not None:
                travel = np.linalg.norm(self.kinematics.forward(waypoint)[0]
                                        - self.kinematics.forward(commanded)[0])
                steps = max(steps, math.ceil(float(travel) / (cup_speed * dt)))
            velocity = delta / (steps * dt)
            for i in range(1, steps + 1):
                if cancel.cancelled:
                    self._hold()
                    return False
                self._command(commanded + delta * (i / steps), velocity)
                self.workcell.step()
                if guarded and self.suction.touching():
                    self._hold()
                    return True
            commanded = waypoint
        # let the joints arrive at the last waypoint before reporting done
        self._command(commanded, np.zeros_like(commanded))
        for _ in range(int(0.5 / dt)):
            if cancel.cancelled:
                self._hold()
                return False
            error = np.asarray(self.robot_joint_positions()) - commanded
            if np.max(np.abs(error)) < ARRIVAL_TOLERANCE:
                break
            self.workcell.step()
            if guarded and self.suction.touching():
                self._hold()
                break
        return True

    def _check_trajectory(self, trajectory: Trajectory) -> np.ndarray:
        waypoints = np.asarray(trajectory.waypoints, dtype=float)
        n = len(JOINT_NAMES)
        if waypoints.ndim != 2 or waypoints.shape[1] != n or len(waypoints) == 0:
            raise ValueError(f"trajectory '{trajectory.name}': waypoints must be an (N, {n}) "
                             f"array, got shape {waypoints.shape}")
        if not np.all(np.isfinite(waypoints)):
            raise ValueError(f"trajectory '{trajectory.name}': waypoints must be finite")
        lower = np.asarray(self.model.lower_limits) - 1e-3
        upper = np.asarray(self.model.upper_limits) + 1e-3
        bad = np.argwhere((waypoints < lower) | (waypoints > upper))
        if len(bad):
            row, col = bad[0]
            raise ValueError(
                f"trajectory '{trajectory.name}': waypoint {row} puts {JOINT_NAMES[col]} at "
                f"{waypoints[row, col]:.3f} rad, outside [{lower[col] + 1e-3:.3f}, "
                f"{upper[col] - 1e-3:.3f}]"
            )
        return waypoints

    def _hold(self) -> None:
        """Stop where the arm is now."""
        here = np.asarray(self.robot_joint_positions())
        self._command(here, np.zeros_like(here))

    @hookimpl
    def robot_set_vacuum(self, on: bool) -> None:
        self._check_open()
        self.suction.set_valve(on)

    @hookimpl
    def robot_wait(self, seconds: float) -> None:
        self._check_open()
        if not math.isfinite(seconds) or seconds < 0:
            raise ValueError(f"robot_wait: seconds must be a finite number >= 0, not {seconds!r}")
        self.workcell.step(int(round(seconds / self.workcell.time_step)))

    @hookimpl
    def robot_pressure(self) -> PressureReading:
        self._check_open()
        return PressureReading(kpa=float(self.suction.pressure_kpa),
                               vacuum_on=self.suction.valve_open)

    @hookimpl
    def robot_objects(self) -> list[ObjectState]:
        self._check_open()
        held = {self.suction.held_body} if self.suction.held_body is not None else set()
        return self.workcell.object_states(held)

    @hookimpl
    def robot_close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass  # already gone
