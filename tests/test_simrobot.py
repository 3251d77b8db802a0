"""SimulatedRobot as a toolkit: a subclass that states only its robot is a complete robot
plugin, found and called through pluggy; an incomplete one is refused naming what it lacks."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from orchestrator.hookspecs import REQUIRED_HOOKS
from orchestrator.registry import PluginError, Plugins, Register
from orchestrator.types import CancelToken, Pose, Trajectory
from plugins.robot.pybullet.backend import PyBulletRobot
from plugins.robot.pybullet.simrobot import SimulatedRobot
from plugins.robot.pybullet.workcell import SimulationError


class CopyArm(SimulatedRobot):
    """The built-in arm's URDF at another home, declared from scratch."""

    name = "copy-arm"
    urdf_path = PyBulletRobot.urdf_path
    base_pose = Pose((0.0, -0.80, 0.0), (0.0, 0.0, 0.0, 1.0))
    model_name = "arm6-copy"
    joint_names = PyBulletRobot.joint_names
    joint_units = ("rad",) * 6
    home = (0.0, -0.3, -0.8, 0.0, 1.1, 0.0)
    motor_forces = PyBulletRobot.motor_forces
    option_defaults = {"max_joint_speed": 0.8, "payload_kg": 2.0}

    def cup_position(self, q: np.ndarray | tuple[float, ...]) -> np.ndarray:
        raise AssertionError("only straight moves need the cup's position")

    def solve_ik(self, position: tuple[float, ...], yaw: float = 0.0) -> tuple[float, ...] | None:
        return None


def install(options: dict) -> Plugins:
    register = Register(version="0", origin="tests")
    register.add(CopyArm)
    plugins = Plugins()
    plugins.install(register.added[0], options, "plugins.robot")
    return plugins


@pytest.fixture(scope="module")
def plugins() -> Iterator[Plugins]:
    installed = install({"time_step": 0.01})
    yield installed
    installed.close()


def test_a_subclass_inherits_every_hook_and_pluggy_calls_them(plugins: Plugins) -> None:
    info = plugins.infos["robot"]
    assert set(REQUIRED_HOOKS["robot"]) | {"robot_objects", "robot_close"} <= set(info.hooks)
    model = plugins.robot.robot_describe().robot
    assert (model.name, model.max_joint_speed, model.home) == ("arm6-copy", 0.8, CopyArm.home)
    assert np.allclose(plugins.robot.robot_joint_positions(), CopyArm.home, atol=1e-6)
    target = np.array(CopyArm.home) + np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])
    done = plugins.robot.robot_execute(
        trajectory=Trajectory("turn", np.array([target]), linear=False), cancel=CancelToken())
    assert done is True
    assert np.allclose(plugins.robot.robot_joint_positions(), target, atol=1e-3)


def test_options_of_a_subclass_are_its_own_plus_the_shared_ones() -> None:
    with pytest.raises(PluginError, match=r"copy-arm robot: unknown option 'reach' "
                                          r"\(allowed: .*max_joint_speed, payload_kg, shadows"):
        install({"reach": 1.0})
    with pytest.raises(PluginError, match="copy-arm robot: option 'payload_kg' has a bad value"):
        install({"payload_kg": -1})


def test_a_closed_subclass_names_itself() -> None:
    robot = CopyArm({})
    robot.robot_close()
    with pytest.raises(SimulationError, match="the copy-arm robot was closed"):
        robot.robot_capture()


def test_an_incomplete_subclass_is_refused_naming_what_it_lacks() -> None:
    declared = {k: v for k, v in vars(CopyArm).items()
                if not k.startswith("__") and k != "joint_units"}
    no_units = type("NoUnits", (SimulatedRobot,), declared)
    with pytest.raises(TypeError, match="NoUnits must define joint_units"):
        no_units({})

    class ShortHome(CopyArm):
        home = (0.0, 0.0)

    with pytest.raises(TypeError, match=r"ShortHome.home must have one entry per joint \(6"):
        ShortHome({})

    class NoKinematics(SimulatedRobot):
        name = "half"

    with pytest.raises(TypeError, match="cup_position"):
        NoKinematics({})
