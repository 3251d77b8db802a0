"""The Cartesian gantry of examples/saypick-gantry, used as a third party ships a robot
backend: pip-installed from its own folder into a temporary directory, found by `saypick`
through its entry point, and running the same instructions as the arm to the same ends.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pybullet as p
import pytest
import yaml

from orchestrator.app import Runner, scenario_instructions
from orchestrator.config import PluginChoice, load_config
from orchestrator.context import Inbox
from orchestrator.hookspecs import REQUIRED_HOOKS
from orchestrator.scenario import load_scenario
from orchestrator.types import CancelToken, Trajectory

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "examples" / "saypick-gantry"
SCENARIOS = ROOT / "examples" / "scenarios"
SAYPICK = [sys.executable, "-m", "orchestrator.cli"]
ROBOT_HOOKS = {*REQUIRED_HOOKS["robot"], "robot_objects", "robot_close"}


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The package installed the way its README says, offline, into a throw-away folder."""
    tmp = tmp_path_factory.mktemp("gantry")
    # pip builds in the source folder (build/, *.egg-info): build a copy, not the tree
    source = tmp / "source"
    shutil.copytree(PACKAGE, source,
                    ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    target = tmp / "site"
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
         "--no-index", "--target", str(target), str(source)],
        capture_output=True, text=True, env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"},
    )
    assert out.returncode == 0, (
        "pip could not install examples/saypick-gantry (building it needs setuptools>=70.1 "
        f"in the venv):\n{out.stdout}\n{out.stderr}"
    )
    assert (target / "saypick_gantry" / "gantry.urdf").is_file()  # package data shipped
    return target


def saypick_env(site: Path) -> dict[str, str]:
    paths = [str(site), *filter(None, [os.environ.get("PYTHONPATH")])]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


# --- discovery -----------------------------------------------------------------------


def test_saypick_plugins_lists_the_installed_gantry(site: Path) -> None:
    out = subprocess.run([*SAYPICK, "plugins", "--json"], capture_output=True, text=True,
                         cwd=ROOT, env=saypick_env(site))
    assert out.returncode == 0, out.stderr
    listing = json.loads(out.stdout)
    assert listing["broken"] == {}
    rows = {(row["kind"], row["name"]): row for row in listing["plugins"]}
    gantry = rows[("robot", "gantry")]
    assert gantry["version"] == "0.1.0"
    assert gantry["origin"].startswith("saypick-gantry")
    assert ROBOT_HOOKS <= set(gantry["hooks"])
    assert ("robot", "pybullet") in rows  # the built-in arm is still there beside it


# --- the same instructions on both robots ---------------------------------------------


def _start(site: Path, config: str, scenario: str, report: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*SAYPICK, "run", "--config", config, "--scenario", str(SCENARIOS / scenario),
         "--no-bus", "--report", str(report)],
        cwd=ROOT, env=saypick_env(site), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture(scope="module")
def runs(site: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict[str, Any]]:
    """`saypick run` of the demo on the arm and on the gantry, and of the porous scene on
    the gantry, side by side (each is a separate process)."""
    tmp = tmp_path_factory.mktemp("reports")
    # both robots with the baseline perception (ground truth + word matching), so any
    # difference comes from the robot; config/gantry.yaml differs from the default only
    # in the robot, which test_the_shipped_gantry_config_swaps_only_the_robot checks
    raw = yaml.safe_load((ROOT / "config" / "baseline.yaml").read_text())
    raw["plugins"]["robot"] = "gantry"
    gantry = tmp / "gantry-baseline.yaml"
    gantry.write_text(yaml.safe_dump(raw))
    jobs = {
        "arm demo": ("config/baseline.yaml", "demo.yaml"),
        "gantry demo": (str(gantry), "demo.yaml"),
        "gantry porous": (str(gantry), "porous.yaml"),
    }
    started = {
        name: (_start(site, config, scenario, tmp / f"{name}.json"), tmp / f"{name}.json")
        for name, (config, scenario) in jobs.items()
    }
    results = {}
    for name, (process, report) in started.items():
        stdout, stderr = process.communicate(timeout=300)
        assert report.is_file(), f"{name}: no report (exit {process.returncode}):\n{stderr}"
        results[name] = {"rc": process.returncode, "stdout": stdout, "stderr": stderr,
                         "report": json.loads(report.read_text())}
    return results


def test_the_shipped_gantry_config_swaps_only_the_robot() -> None:
    default = yaml.safe_load((ROOT / "config" / "default.yaml").read_text())
    gantry = yaml.safe_load((ROOT / "config" / "gantry.yaml").read_text())
    assert gantry["plugins"].pop("robot") == "gantry"
    assert default["plugins"].pop("robot") == "pybullet"
    assert gantry == default


def outcomes(report: dict) -> list[str]:
    return [entry["outcome"] for entry in report["instructions"]]


def final_boxes(report: dict) -> dict[str, str | None]:
    return {o["id"]: o["box"] for o in report["objects"]}


def test_the_demo_ends_the_same_on_the_gantry_as_on_the_arm(runs: dict) -> None:
    arm, gantry = runs["arm demo"], runs["gantry demo"]
    assert arm["rc"] == 0, arm["stderr"]
    assert gantry["rc"] == 0, gantry["stdout"] + gantry["stderr"]
    assert outcomes(gantry["report"]) == outcomes(arm["report"]) == ["placed"] * 3
    assert final_boxes(gantry["report"]) == final_boxes(arm["report"])
    for entry in gantry["report"]["instructions"]:
        assert entry["moved_object"] == entry["expected_target"]
        assert entry["moved_object_box"] == entry["expected_destination"]
    assert "(ambiguous)" in gantry["stdout"]  # it asked about the two green boxes, as the arm does


def test_the_porous_sponge_takes_the_failed_pressure_path_on_the_gantry(runs: dict) -> None:
    run = runs["gantry porous"]
    assert run["rc"] == 1, run["stderr"]  # not every instruction was carried out
    report = run["report"]
    assert outcomes(report) == ["grasp_failed", "placed"]
    assert "above the -30.0 kPa threshold" in report["instructions"][0]["reason"]
    assert "(retry)" in run["stdout"] and "(grasp_failed)" in run["stdout"]
    assert final_boxes(report) == {"sponge": "tl", "carton": "br"}


# --- the backend itself ----------------------------------------------------------------


@pytest.fixture(scope="module")
def gantry(site: Path) -> Iterator[ModuleType]:
    sys.path.insert(0, str(site))
    try:
        import saypick_gantry.backend as backend

        assert Path(backend.__file__).is_relative_to(site)
        yield backend
    finally:
        sys.path.remove(str(site))


@pytest.fixture(scope="module")
def robot(gantry: ModuleType) -> Iterator[Any]:
    backend = gantry.GantryRobot({})
    yield backend
    backend.robot_close()


def test_unknown_or_bad_options_are_refused_by_name(gantry: ModuleType) -> None:
    with pytest.raises(ValueError, match=r"unknown option 'reach'.*allowed: .*max_joint_speed"):
        gantry.GantryRobot({"reach": 2.0})
    with pytest.raises(ValueError, match="option 'max_yaw_speed' has a bad value -1"):
        gantry.GantryRobot({"max_yaw_speed": -1})


def test_the_axes_are_the_cup_coordinates_with_the_cup_pointing_down(robot: Any) -> None:
    model = robot.robot_describe().robot
    assert model.joint_names == ("x_axis", "y_axis", "z_axis", "yaw")
    assert model.tool_link == "cup"
    # loaded on its own, as a planner loads it
    client = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(model.urdf_path, model.base_pose.position, model.base_pose.orientation,
                          useFixedBase=True, physicsClientId=client)
        joints = {p.getJointInfo(body, j, physicsClientId=client)[1].decode(): j
                  for j in range(p.getNumJoints(body, physicsClientId=client))}
        for q in [model.home, (0.4, 0.41, -0.01, 1.0), (-0.45, -0.3, 0.55, -3.0)]:
            for name, value in zip(model.joint_names, q, strict=True):
                p.resetJointState(body, joints[name], value, physicsClientId=client)
            state = p.getLinkState(body, joints["cup_joint"], computeForwardKinematics=True,
                                   physicsClientId=client)
            rot = np.asarray(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            assert np.allclose(state[4], q[:3], atol=1e-6)
            assert np.allclose(rot[:, 2], (0.0, 0.0, -1.0), atol=1e-6)  # +z out of the cup
            assert np.isclose(np.arctan2(rot[1, 0], rot[0, 0]), q[3], atol=1e-6)
    finally:
        p.disconnect(physicsClientId=client)


def test_the_axes_reach_every_box_corner_from_the_floor_up(robot: Any) -> None:
    for b in robot.robot_describe().bins:
        hx, hy = b.inner_size[0] / 2 - 0.03, b.inner_size[1] / 2 - 0.03
        for sx in (-1, 1):
            for sy in (-1, 1):
                for lift in (0.0, 0.02, 0.45):
                    point = (b.center[0] + sx * hx, b.center[1] + sy * hy, b.center[2] + lift)
                    assert robot.solve_ik(point) is not None, (b.code, point)
    assert robot.solve_ik((0.0, 0.9, 0.1)) is None  # beyond the far rail stop


def test_at_home_the_gantry_leaves_the_boxes_in_full_view(robot: Any) -> None:
    robot.robot_load_scenario(scenario=load_scenario(SCENARIOS / "porous.yaml"))
    model = robot.robot_describe().robot
    assert np.allclose(robot.robot_joint_positions(), model.home, atol=1e-3)

    def gantry_pixels() -> int:
        cam = robot.robot_capture().camera
        seg = p.getCameraImage(cam.width, cam.height, cam.view_matrix, cam.projection_matrix,
                               renderer=p.ER_TINY_RENDERER, physicsClientId=robot.client)[4]
        return int(np.sum(np.asarray(seg) == robot.robot))

    assert gantry_pixels() == 0
    # the same check sees the gantry as soon as it stands over the boxes
    over = robot.solve_ik((0.0, 0.0, 0.45))
    assert robot.robot_execute(trajectory=Trajectory("over", np.array([over])),
                               cancel=CancelToken())
    assert gantry_pixels() > 1000


def _object(robot: Any, object_id: str) -> tuple[int, np.ndarray]:
    """Body id and top centre of a scene object."""
    body = robot.workcell.object(object_id).body
    lo, hi = p.getAABB(body, physicsClientId=robot.client)
    return body, np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2]])


def _go(robot: Any, point: np.ndarray, name: str = "move", linear: bool = False) -> bool:
    waypoints = np.array([robot.solve_ik(tuple(point))])
    return robot.robot_execute(trajectory=Trajectory(name, waypoints, linear),
                               cancel=CancelToken())


def test_a_guarded_approach_stops_on_the_carton_which_seals_lifts_and_drops(robot: Any) -> None:
    robot.robot_load_scenario(scenario=load_scenario(SCENARIOS / "porous.yaml"))
    body, top = _object(robot, "carton")
    assert _go(robot, top + (0.0, 0.0, 0.10))
    # aimed 3 cm into the carton: the approach ends on its top instead
    assert _go(robot, top - (0.0, 0.0, 0.03), name="approach", linear=True)
    assert abs(robot.cup_pose()[0][2] - top[2]) < 0.003
    robot.robot_set_vacuum(on=True)
    robot.robot_wait(seconds=0.3)
    assert robot.robot_pressure().kpa <= -30.0 and robot.robot_pressure().vacuum_on
    assert _go(robot, top + (0.0, 0.0, 0.15), name="lift", linear=True)
    held = {o.id: o for o in robot.robot_objects()}["carton"]
    assert held.box is None and held.position[2] > top[2]
    assert robot.suction.held_body == body
    robot.robot_set_vacuum(on=False)
    robot.robot_wait(seconds=0.8)
    assert robot.robot_pressure().kpa > -1.0
    assert {o.id: o.box for o in robot.robot_objects()}["carton"] == "tr"


def test_the_cup_seals_on_the_porous_sponge_but_never_builds_vacuum(robot: Any) -> None:
    robot.robot_load_scenario(scenario=load_scenario(SCENARIOS / "porous.yaml"))
    body, top = _object(robot, "sponge")
    assert _go(robot, top + (0.0, 0.0, 0.10))
    assert _go(robot, top - (0.0, 0.0, 0.03), name="approach", linear=True)
    robot.robot_set_vacuum(on=True)
    robot.robot_wait(seconds=1.0)
    assert robot.suction.last_seal.body == body  # the lip is on the sponge: air leaks through
    assert -10.0 < robot.robot_pressure().kpa < -1.0
    assert robot.suction.held_body is None


def test_cancelling_stops_the_gantry_where_it_is(robot: Any) -> None:
    robot.robot_load_scenario(scenario=load_scenario(SCENARIOS / "porous.yaml"))
    goal = np.array(robot.solve_ik((0.3, 0.3, 0.3)))
    token = CancelToken()
    steps = [0]

    def cancel_after_a_few_steps(dt: float) -> None:
        steps[0] += 1
        if steps[0] == 40:
            token.cancel("operator said stop")

    robot.workcell.step_listeners.append(cancel_after_a_few_steps)
    try:
        finished = robot.robot_execute(trajectory=Trajectory("to_tr", np.array([goal])),
                                       cancel=token)
    finally:
        robot.workcell.step_listeners.remove(cancel_after_a_few_steps)
    assert finished is False and steps[0] == 40  # not one step after the cancel
    stopped = np.asarray(robot.robot_joint_positions())
    assert np.max(np.abs(stopped - goal)) > 0.5  # far from where it was going
    robot.robot_wait(seconds=0.5)
    assert np.max(np.abs(np.asarray(robot.robot_joint_positions()) - stopped)) < 0.05
    # a token already set stops before the first step
    assert robot.robot_execute(trajectory=Trajectory("again", np.array([goal])),
                               cancel=token) is False


def test_an_abort_while_carrying_puts_the_can_back_where_it_was_picked(
    gantry: ModuleType,
) -> None:
    """The machine's safe stop (retracing the trajectories backwards) on the gantry, run
    in this process: the plugin registry finds the package on sys.path like any other."""
    scenario = load_scenario(SCENARIOS / "demo.yaml")
    baseline = load_config(ROOT / "config" / "baseline.yaml")
    plugins = {**baseline.plugins, "robot": PluginChoice("gantry", {})}
    runner = Runner(dataclasses.replace(baseline, plugins=plugins),
                    Inbox(scenario_instructions(scenario)[:1]), use_bus=False)
    robot = runner.plugins.instances["robot"]
    assert isinstance(robot, gantry.GantryRobot)
    steps_carrying: list[int] = []
    held_at_stop: list[bool] = []

    def note_place(channel: str, payload: dict) -> None:
        if channel == "state" and payload["to"] == "place":
            steps_carrying.append(0)

    def stop_while_carrying(dt: float) -> None:
        if steps_carrying:
            steps_carrying[0] += 1
            if steps_carrying[0] == 60:  # 0.25 s into the carry, well short of the box
                held_at_stop.append(robot.suction.held_body is not None)
                runner.machine.request_abort("operator: stop")

    runner.events.listeners.append(note_place)
    try:
        runner.load_scenario(scenario)
        robot.workcell.step_listeners.append(stop_while_carrying)
        final = runner.run()
        report = runner.report()
        joints = robot.robot_joint_positions()
    finally:
        runner.close()
    assert final == "aborted" and held_at_stop == [True]
    assert outcomes(report) == ["aborted"]
    assert final_boxes(report)["red_can"] == "tl"  # put down where it was, in its own box
    assert np.allclose(joints, robot.model.home, atol=2e-3)


def test_bad_trajectories_are_refused_with_the_reason(robot: Any) -> None:
    with pytest.raises(ValueError, match=r"\(N, 4\) array \(x_axis, y_axis, z_axis, yaw\)"):
        robot.robot_execute(trajectory=Trajectory("arm-shaped", np.zeros((3, 6))),
                            cancel=CancelToken())
    low = np.array([robot.robot_describe().robot.home])
    low[0, 2] = -0.2
    with pytest.raises(ValueError, match=r"'low'.*z_axis at -0.200 m"):
        robot.robot_execute(trajectory=Trajectory("low", low), cancel=CancelToken())
    with pytest.raises(ValueError, match="seconds"):
        robot.robot_wait(seconds=-1.0)
