"""`SimulatedRobot`: a complete robot plugin for saypick's simulated cell, minus the robot.

A simulated backend subclasses it and states only what is its own; the base connects to
pybullet, builds the cell (`workcell.Workcell`), loads the subclass's URDF into it, fits
the suction cup (`suction.SuctionCup`) to its tool link and implements every robot hook:
scenes, camera frames, joint positions, guarded trajectory following with cancellation,
vacuum, pressure and object states. The built-in arm (`backend.PyBulletRobot`) and the
gantry of examples/saypick-gantry are such subclasses; see docs/robot-backends.md.

What a subclass states, as class attributes:

* `name` -- the plugin name YAML selects, also the robot's name in every message;
* `urdf_path` (a file another process can load), `base_pose`, `model_name`;
* `joint_names` in `RobotModel` order, `joint_units` ("rad" or "m", for messages),
  `home`, `motor_forces` (N m or N, one per joint), `tool_link` (the cup face, +z out of
  the cup; default "cup");
* `option_defaults` -- options beyond the shared ones (`SHARED_OPTION_DEFAULTS`), or other
  defaults for those;

and as methods:

* `cup_position(q)` -- the cup face's world position at joints `q` (forward kinematics),
  which caps the cup's speed on straight moves;
* `solve_ik(position, yaw)` -- joints for the cup face at `position` pointing straight
  down (None when out of reach), for tests and tools;
* `joint_speed_limits()` -- optional: each joint's speed limit, by default
  `max_joint_speed` for every joint.

Hooks are inherited with their `@hookimpl` marks, which pluggy finds on subclass
instances; a subclass that overrides a hook must mark its method `@hookimpl` again.
"""

from __future__ import annotations

import math
import os
import sys
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np
import pybullet as p

from orchestrator.hookspecs import hookimpl
from orchestrator.options import reject_unknown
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

# Options every simulated robot takes; a subclass adds its own in `option_defaults`.
SHARED_OPTION_DEFAULTS: dict[str, Any] = {
    "gui": False,
    "image_width": 512,
    "image_height": 512,
    "time_step": 1.0 / 240.0,
    "shadows": False,
    "max_joint_speed": 1.5,  # rad/s or m/s, reported in RobotModel.max_joint_speed
}
ARRIVAL_TOLERANCE = 5e-4  # rad or m: close enough to a trajectory's last waypoint
ARRIVAL_TIMEOUT_S = 0.5
# Straight tool moves go slower than free ones, the guarded approach slowest, so that it
# stops within a fraction of a millimetre of first contact.
LINEAR_SPEED = 0.25  # m/s of the cup face
APPROACH_SPEED = 0.08  # m/s


class SimulatedRobot(ABC):
    """A robot of the subclass's URDF with a suction cup in the simulated cell, headless
    by default (options `gui`, `image_width`, `image_height`, `time_step`, `shadows`,
    `max_joint_speed`, plus the subclass's `option_defaults`).

    Public attributes: `options`, `client` (pybullet), `workcell`, `suction`, `robot` (the
    body id), `joint_indices` (in `joint_names` order), `cup_link`, `model` (RobotModel),
    `joint_speeds` (per joint), `scenario` (the last one loaded, or None).
    """

    kind = "robot"
    # --- what a subclass states ---------------------------------------------------------
    name: ClassVar[str]
    urdf_path: ClassVar[str]
    base_pose: ClassVar[Pose]
    model_name: ClassVar[str]
    joint_names: ClassVar[tuple[str, ...]]
    joint_units: ClassVar[tuple[str, ...]]
    home: ClassVar[tuple[float, ...]]
    motor_forces: ClassVar[tuple[float, ...]]
    tool_link: ClassVar[str] = "cup"
    option_defaults: ClassVar[dict[str, Any]] = {}

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        self._check_declaration()
        self.options = self.check_options(options)
        if self.options["gui"] and sys.platform.startswith("linux") and not os.environ.get(
            "DISPLAY"
        ):
            # pybullet ends the whole process when its window cannot open: refuse first
            raise SimulationError(
                f"{self.name} robot: option 'gui' needs a display (DISPLAY is unset)"
            )
        self.client = p.connect(p.GUI if self.options["gui"] else p.DIRECT)
        if self.client < 0:
            raise SimulationError(f"{self.name} robot: pybullet could not connect")
        camera = CameraSpec(width=self.options["image_width"], height=self.options["image_height"])
        self.workcell = Workcell(self.client, time_step=self.options["time_step"], camera=camera,
                                 shadows=self.options["shadows"])
        self.joint_speeds = np.asarray(self.joint_speed_limits(), dtype=float)
        self.scenario: Scenario | None = None
        self._closed = False
        self._rebuild()
        self.model = self._make_model()

    # --- what a subclass defines ------------------------------------------------------

    @abstractmethod
    def cup_position(self, q: np.ndarray | tuple[float, ...]) -> np.ndarray:
        """World position of the cup face at joints `q` (in `joint_names` order)."""

    @abstractmethod
    def solve_ik(self, position: tuple[float, ...], yaw: float = 0.0) -> tuple[float, ...] | None:
        """Joints for the cup face at `position` pointing straight down, its x axis at `yaw`
        (radians about world z); None when out of reach."""

    def joint_speed_limits(self) -> np.ndarray:
        """Each joint's speed limit (rad/s or m/s) in `joint_names` order; `self.options`
        is set when this is called."""
        return np.full(len(self.joint_names), float(self.options["max_joint_speed"]))

    # --- set-up ----------------------------------------------------------------------

    @classmethod
    def check_options(cls, options: dict[str, Any] | None) -> dict[str, Any]:
        """The options with their defaults filled in; an unknown key or a bad value is
        refused with a message naming it (and, for a key, the allowed ones)."""
        defaults = {**SHARED_OPTION_DEFAULTS, **cls.option_defaults}
        values = dict(defaults)
        reject_unknown(f"{cls.name} robot", options, defaults)
        for key, value in (options or {}).items():
            default = defaults[key]
            if isinstance(default, bool):
                ok = isinstance(value, bool)
            elif isinstance(default, int):
                ok = isinstance(value, int) and not isinstance(value, bool) and 16 <= value <= 4096
            else:
                ok = isinstance(value, int | float) and not isinstance(value, bool) and value > 0
            if not ok:
                raise ValueError(f"{cls.name} robot: option '{key}' has a bad value {value!r} "
                                 f"(default {default!r})")
            values[key] = float(value) if isinstance(default, float) else value
        if values["time_step"] > 0.02:
            raise ValueError(f"{cls.name} robot: option 'time_step' must be at most 0.02 s")
        return values

    @classmethod
    def _check_declaration(cls) -> None:
        """A subclass that forgot one of its class attributes is told which."""
        required = ("name", "urdf_path", "base_pose", "model_name", "joint_names",
                    "joint_units", "home", "motor_forces")
        missing = [attr for attr in required if not hasattr(cls, attr)]
        if missing:
            raise TypeError(f"{cls.__qualname__} must define {', '.join(missing)}")
        n = len(cls.joint_names)
        for attr in ("joint_units", "home", "motor_forces"):
            if len(getattr(cls, attr)) != n:
                raise TypeError(f"{cls.__qualname__}.{attr} must have one entry per joint "
                                f"({n}: {', '.join(cls.joint_names)})")

    def _rebuild(self) -> None:
        """The cell's world, then the robot in it (Workcell.reset() removes every body)."""
        cid = self.client
        self.workcell.reset()
        self.robot = p.loadURDF(str(self.urdf_path), self.base_pose.position,
                                self.base_pose.orientation, useFixedBase=True,
                                physicsClientId=cid)
        self.workcell.mark_robot(self.robot)  # the seal rays must not see the robot
        indices = {}
        for index in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getJointInfo(self.robot, index, physicsClientId=cid)
            indices[info[1].decode()] = index
            indices[info[12].decode()] = index  # child link name -> the same index
        self.joint_indices = tuple(indices[n] for n in self.joint_names)
        self.cup_link = indices[self.tool_link]
        for index, q in zip(self.joint_indices, self.home, strict=True):
            p.resetJointState(self.robot, index, q, 0.0, physicsClientId=cid)
        self._command(np.asarray(self.home), np.zeros(len(self.home)))
        self.suction = SuctionCup(cid, self.robot, self.cup_link, SuctionSpec(),
                                  is_porous=self.workcell.is_porous)
        self.workcell.step_listeners[:] = [self.suction.update]

    def _make_model(self) -> RobotModel:
        """The RobotModel, with the joint limits read from the URDF loaded."""
        lower, upper = [], []
        for index in self.joint_indices:
            info = p.getJointInfo(self.robot, index, physicsClientId=self.client)
            lower.append(float(info[8]))
            upper.append(float(info[9]))
        return RobotModel(
            name=self.model_name,
            urdf_path=str(self.urdf_path),
            base_pose=self.base_pose,
            joint_names=self.joint_names,
            lower_limits=tuple(lower),
            upper_limits=tuple(upper),
            home=self.home,
            tool_link=self.tool_link,
            max_joint_speed=self.options["max_joint_speed"],
            cup_radius=self.suction.spec.cup_radius,
            cup_compliance_m=self.suction.spec.seal_gap_m,
            cup_max_tilt_deg=self.suction.spec.max_tilt_deg,
        )

    def _command(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.robot, list(self.joint_indices), p.POSITION_CONTROL,
            targetPositions=positions.tolist(), targetVelocities=velocities.tolist(),
            forces=list(self.motor_forces), physicsClientId=self.client,
        )

    def _check_open(self) -> None:
        if self._closed:
            raise SimulationError(f"the {self.name} robot was closed; create a new one")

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
        """Follow the waypoints in joint space, each joint at up to its speed limit, the cup
        under LINEAR_SPEED on straight moves; a linear trajectory named `approach` is guarded
        (APPROACH_SPEED) and stops as soon as the cup touches something. A set `cancel`
        holds the robot where it is and returns False."""
        self._check_open()
        waypoints = self._check_trajectory(trajectory)
        guarded = trajectory.linear and trajectory.name == "approach"
        cup_speed = APPROACH_SPEED if guarded else LINEAR_SPEED if trajectory.linear else None
        dt = self.workcell.time_step
        commanded = np.asarray(self.robot_joint_positions())
        for waypoint in waypoints:
            delta = waypoint - commanded
            steps = max(1, math.ceil(float(np.max(np.abs(delta) / (self.joint_speeds * dt)))))
            if cup_speed is not None:
                travel = np.linalg.norm(self.cup_position(waypoint) - self.cup_position(commanded))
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
        for _ in range(int(ARRIVAL_TIMEOUT_S / dt)):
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
        names = self.joint_names
        n = len(names)
        if waypoints.ndim != 2 or waypoints.shape[1] != n or len(waypoints) == 0:
            raise ValueError(f"trajectory '{trajectory.name}': waypoints must be an (N, {n}) "
                             f"array ({', '.join(names)}), got shape {waypoints.shape}")
        if not np.all(np.isfinite(waypoints)):
            raise ValueError(f"trajectory '{trajectory.name}': waypoints must be finite")
        lower = np.asarray(self.model.lower_limits) - 1e-3
        upper = np.asarray(self.model.upper_limits) + 1e-3
        bad = np.argwhere((waypoints < lower) | (waypoints > upper))
        if len(bad):
            row, col = bad[0]
            raise ValueError(
                f"trajectory '{trajectory.name}': waypoint {row} puts {names[col]} at "
                f"{waypoints[row, col]:.3f} {self.joint_units[col]}, outside "
                f"[{lower[col] + 1e-3:.3f}, {upper[col] - 1e-3:.3f}]"
            )
        return waypoints

    def _hold(self) -> None:
        """Stop where the robot is now."""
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
        seal = self.suction.last_seal
        note = seal.reason
        if seal.body is not None and self.workcell.is_porous(seal.body):
            note = "the lip meets a porous surface: the air leaks through"
        return PressureReading(kpa=float(self.suction.pressure_kpa),
                               vacuum_on=self.suction.valve_open, note=note)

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
