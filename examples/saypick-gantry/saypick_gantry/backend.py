"""The `gantry` robot backend: a Cartesian gantry with a suction cup in saypick's simulated
work cell.

Only the robot is ours: the URDF beside this file and the motion code below. The cell
(table, boxes, camera, scenario objects) comes from `plugins.robot.pybullet.workcell` and
the cup, valve and pressure sensor from `plugins.robot.pybullet.suction`, imported as any
package that depends on saypick may import them.

Joints, in RobotModel order: `x_axis`, `y_axis`, `z_axis` (prismatic, metres: the cup
face's world position) and `yaw` (revolute, radians: the cup's x axis about world z).
"""

from __future__ import annotations

import math
import os
import sys
from importlib import resources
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

GANTRY_URDF = str(resources.files("saypick_gantry").joinpath("gantry.urdf"))
JOINT_NAMES = ("x_axis", "y_axis", "z_axis", "yaw")
UNITS = ("m", "m", "m", "rad")
TOOL_LINK = "cup"
BASE_POSE = Pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
# Parked beyond the near edge of the boxes, cup 0.45 m up: the bridge, carriage and ram
# are all outside the camera's view (tested), so the whole cell is seen at home.
HOME = (0.0, -0.65, 0.45, 0.0)
MOTOR_FORCES = (1500.0, 3000.0, 1500.0, 50.0)  # N (x, y, z), N m (yaw), as in the URDF
ARRIVAL_TOLERANCE = 5e-4  # m or rad: close enough to a trajectory's last waypoint
# Straight tool moves go slower than free ones, the guarded approach slowest, so that it
# stops within a fraction of a millimetre of first contact (the arm's numbers).
LINEAR_SPEED = 0.25  # m/s of the cup face
APPROACH_SPEED = 0.08  # m/s

OPTION_DEFAULTS: dict[str, Any] = {
    "gui": False,
    "image_width": 512,
    "image_height": 512,
    "time_step": 1.0 / 240.0,
    "shadows": False,
    "max_joint_speed": 0.6,  # m/s of the x, y and z axes (RobotModel.max_joint_speed)
    "max_yaw_speed": 3.0,  # rad/s of the wrist
}


def check_options(options: dict[str, Any] | None) -> dict[str, Any]:
    """The options with their defaults filled in; an unknown key or a bad value is refused
    with a message naming it (and, for a key, the allowed ones)."""
    values = dict(OPTION_DEFAULTS)
    allowed = ", ".join(sorted(OPTION_DEFAULTS))
    for key, value in (options or {}).items():
        if key not in OPTION_DEFAULTS:
            raise ValueError(f"gantry robot: unknown option '{key}' (allowed: {allowed})")
        default = OPTION_DEFAULTS[key]
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool) and 16 <= value <= 4096
        else:
            ok = isinstance(value, int | float) and not isinstance(value, bool) and value > 0
        if not ok:
            raise ValueError(f"gantry robot: option '{key}' has a bad value {value!r} "
                             f"(default {default!r})")
        values[key] = float(value) if isinstance(default, float) else value
    if values["time_step"] > 0.02:
        raise ValueError("gantry robot: option 'time_step' must be at most 0.02 s")
    return values


class GantryRobot:
    """Simulated gantry, boxes, camera and vacuum gripper, headless by default."""

    name = "gantry"
    kind = "robot"

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self.options = check_options(options)
        if self.options["gui"] and sys.platform.startswith("linux") and not os.environ.get(
            "DISPLAY"
        ):
            # pybullet ends the whole process when its window cannot open: refuse first
            raise SimulationError("gantry robot: option 'gui' needs a display (DISPLAY is unset)")
        self.client = p.connect(p.GUI if self.options["gui"] else p.DIRECT)
        if self.client < 0:
            raise SimulationError("gantry robot: pybullet could not connect")
        camera = CameraSpec(width=self.options["image_width"], height=self.options["image_height"])
        self.workcell = Workcell(self.client, time_step=self.options["time_step"], camera=camera,
                                 shadows=self.options["shadows"])
        # per-joint speed limits, in JOINT_NAMES order
        axis, yaw = self.options["max_joint_speed"], self.options["max_yaw_speed"]
        self.joint_speeds = np.array([axis, axis, axis, yaw])
        self._closed = False
        self._rebuild()
        self.model = self._make_model()

    # --- set-up ----------------------------------------------------------------------

    def _rebuild(self) -> None:
        """The cell's world, then our robot in it (Workcell.reset() removes every body)."""
        cid = self.client
        self.workcell.reset()
        self.robot = p.loadURDF(GANTRY_URDF, BASE_POSE.position, BASE_POSE.orientation,
                                useFixedBase=True, physicsClientId=cid)
        self.workcell.mark_robot(self.robot)  # the seal rays must not see the gantry
        indices = {}
        for index in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getJointInfo(self.robot, index, physicsClientId=cid)
            indices[info[1].decode()] = index
            indices[info[12].decode()] = index  # child link name -> the same index
        self.joint_indices = tuple(indices[n] for n in JOINT_NAMES)
        self.cup_link = indices[TOOL_LINK]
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
            name="gantry",
            urdf_path=GANTRY_URDF,
            base_pose=BASE_POSE,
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
            raise SimulationError("the gantry robot was closed; create a new one")

    # --- kinematics (closed form: the axes are the cup's coordinates) -----------------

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

    @staticmethod
    def cup_position(q: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """World position of the cup face at joints `q`."""
        return np.asarray(BASE_POSE.position) + np.asarray(q, dtype=float)[:3]

    def cup_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The cup face position and cup frame rotation, as simulated now."""
        return self.suction.cup_pose()

    # --- hooks ---------------------------------------------------------------------------

    @hookimpl
    def robot_load_scenario(self, scenario: Scenario) -> None:
        self._check_open()
        self._rebuild()
        self.workcell.populate(scenario)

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
        """Follow the waypoints in joint space, each joint at up to its speed limit; a linear
        trajectory named `approach` is guarded: it stops as soon as the cup touches
        something. A set `cancel` stops the gantry where it is and returns False."""
        self._check_open()
        waypoints = self._check_trajectory(trajectory)
        guarded = trajectory.linear and trajectory.name == "approach"
        cup_speed = APPROACH_SPEED if guarded else LINEAR_SPEED if trajectory.linear else None
        dt = self.workcell.time_step
        commanded = np.asarray(self.robot_joint_positions())
        for waypoint in waypoints:
            delta = waypoint - commanded
            steps = max(1, math.ceil(float(np.max(np.abs(delta) / self.joint_speeds)) / dt))
            if cup_speed is not None:
                travel = float(np.linalg.norm(delta[:3]))
                steps = max(steps, math.ceil(travel / (cup_speed * dt)))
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
        # let the axes arrive at the last waypoint before reporting done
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
                             f"array ({', '.join(JOINT_NAMES)}), got shape {waypoints.shape}")
        if not np.all(np.isfinite(waypoints)):
            raise ValueError(f"trajectory '{trajectory.name}': waypoints must be finite")
        lower = np.asarray(self.model.lower_limits) - 1e-3
        upper = np.asarray(self.model.upper_limits) + 1e-3
        bad = np.argwhere((waypoints < lower) | (waypoints > upper))
        if len(bad):
            row, col = bad[0]
            raise ValueError(
                f"trajectory '{trajectory.name}': waypoint {row} puts {JOINT_NAMES[col]} at "
                f"{waypoints[row, col]:.3f} {UNITS[col]}, outside [{lower[col] + 1e-3:.3f}, "
                f"{upper[col] - 1e-3:.3f}]"
            )
        return waypoints

    def _hold(self) -> None:
        """Stop where the gantry is now."""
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
