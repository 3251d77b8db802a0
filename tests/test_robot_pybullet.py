"""The pybullet backend in a real (headless) simulation: scenes from scenario objects, the
camera convention, reach, the suction cup's seal and pressure, guarded moves and abort."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

import plugins.robot.pybullet as pybullet_plugin
from orchestrator.hookspecs import REQUIRED_HOOKS
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.types import BOX_CODES, CancelToken, ObjectSpec, Scenario, Trajectory
from plugins.robot.pybullet.backend import PyBulletRobot
from plugins.robot.pybullet.workcell import SimulationError
from training.scenes import sample_scene

CARTON = (0.12, 0.10, 0.05)


def obj(oid: str, box: str, at: tuple[float, float] = (0.0, 0.0), shape: str = "box",
        size: tuple[float, ...] | None = CARTON, color: tuple[str, ...] | None = ("red",),
        **kw: object) -> ObjectSpec:
    if not shape.startswith(("box", "cylinder", "sphere")):
        size = None
    return ObjectSpec(id=oid, shape=shape, size=size, scale=float(kw.pop("scale", 1.0)),  # type: ignore[arg-type]
                      color=color, box=box, at=at, **kw)  # type: ignore[arg-type]


def scene(*objects: ObjectSpec, seed: int = 1) -> Scenario:
    return Scenario(name="test", seed=seed, objects=objects, instructions=())


@pytest.fixture(scope="module")
def robot() -> Iterator[PyBulletRobot]:
    backend = PyBulletRobot({})
    yield backend
    backend.robot_close()


def positions(robot: PyBulletRobot) -> dict[str, np.ndarray]:
    return {o.id: np.asarray(o.position) for o in robot.robot_objects()}


def move(robot: PyBulletRobot, target: np.ndarray, name: str = "move", linear: bool = False,
         cancel: CancelToken | None = None) -> bool:
    """Go to `target` with the cup down: in one joint-space step, or along a straight line."""
    if linear:
        start, _ = robot.cup_pose()
        points = [start + (target - start) * t for t in np.linspace(0.0, 1.0, 25)]
    else:
        points = [target]
    waypoints = np.array([robot.solve_ik(tuple(pt)) for pt in points])
    return robot.robot_execute(trajectory=Trajectory(name, waypoints, linear),
                               cancel=cancel or CancelToken())


def press_and_suck(robot: PyBulletRobot, xy: tuple[float, float], top: float) -> float:
    """From above, approach a surface at height `top` (aiming 3 cm into it), open the
    valve and wait up to a second for the vacuum; returns the pressure reached."""
    move(robot, np.array([xy[0], xy[1], top + 0.15]))
    move(robot, np.array([xy[0], xy[1], top - 0.03]), "approach", linear=True)
    robot.robot_set_vacuum(on=True)
    for _ in range(20):
        robot.robot_wait(seconds=0.05)
        if robot.robot_pressure().kpa <= -30.0:
            break
    return robot.robot_pressure().kpa


def lift(robot: PyBulletRobot, height: float = 0.15) -> None:
    here, _ = robot.cup_pose()
    assert move(robot, here + np.array([0.0, 0.0, height]), "lift", linear=True)


# --- plugin and options ------------------------------------------------------------------


def test_registers_through_its_module_and_implements_every_robot_hook() -> None:
    registry = PluginRegistry()
    registry.add_provider(pybullet_plugin, origin="tests")
    info = registry.get("robot", "pybullet", "plugins.robot")
    plugins = Plugins()
    plugins.install(info, {}, "plugins.robot")  # checks the hooks against the spec
    try:
        assert set(REQUIRED_HOOKS["robot"]) | {"robot_objects", "robot_close"} <= set(info.hooks)
    finally:
        plugins.close()


def test_an_unknown_option_is_refused_naming_it_and_the_allowed_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown option 'camera'.*image_width"):
        PyBulletRobot({"camera": "front"})
    with pytest.raises(ValueError, match="image_width"):
        PyBulletRobot({"image_width": "wide"})


def test_a_gui_without_a_display_is_refused_instead_of_ending_the_process(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(SimulationError, match="display"):
        PyBulletRobot({"gui": True})


def test_the_image_size_is_an_option(robot: PyBulletRobot) -> None:
    other = PyBulletRobot({"image_width": 640, "image_height": 480})
    try:
        frame = other.robot_capture()
        assert frame.rgb.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
        assert (frame.camera.width, frame.camera.height) == (640, 480)
    finally:
        other.robot_close()
    with pytest.raises(SimulationError, match="closed"):
        other.robot_capture()


def test_describe_gives_a_complete_robot_model_and_the_four_boxes(robot: PyBulletRobot) -> None:
    desc = robot.robot_describe()
    model = desc.robot
    assert Path(model.urdf_path).is_absolute() and Path(model.urdf_path).is_file()
    assert len(model.joint_names) == len(model.lower_limits) == len(model.upper_limits) == 6
    assert all(lo <= h <= hi for lo, h, hi in
               zip(model.lower_limits, model.home, model.upper_limits, strict=True))
    assert model.tool_link == "cup" and model.max_joint_speed > 0 and model.cup_radius > 0
    centers = {b.code: b.center for b in desc.bins}
    assert set(centers) == set(BOX_CODES)
    assert centers["tl"][0] < 0 < centers["tl"][1] and centers["br"][0] > 0 > centers["br"][1]
    for b in desc.bins:
        assert b.inner_size == (0.400, 0.405)
    # boxes do not overlap: neighbours are further apart than a box is wide
    assert centers["tr"][0] - centers["tl"][0] > 0.400 + 2 * desc.bins[0].wall_thickness


# --- scenes --------------------------------------------------------------------------


MIXED = scene(
    obj("tissue", "tl", (0.5, 0.5), size=(0.12, 0.22, 0.08), yaw=30.0),  # pushed in from the corner
    obj("book", "tl", (0.45, 0.45), size=(0.15, 0.2, 0.03), color=("blue", "white")),  # on top
    obj("can", "tr", (-0.5, 0.0), shape="cylinder", size=(0.033, 0.12), pose="upright"),
    obj("tube", "tr", (0.2, -0.5), shape="cylinder", size=(0.02, 0.18), pose="lying",
        color=("yellow", "black"), yaw=90.0),
    obj("ball", "bl", (0.0, 0.0), shape="sphere", size=(0.04,), color=("green", "white")),
    obj("bottle", "bl", (-0.3, 0.3), size=(0.05, 0.06, 0.2), pose="upright"),
    obj("duck", "br", (-0.3, -0.3), shape="mesh:duck", scale=1.2, color=("orange", "gray")),
    obj("mug", "br", (0.3, 0.3), shape="mesh:mug", scale=0.95, color=None),
    obj("bear", "bl", (0.3, -0.3), shape="mesh:teddy", scale=1.4, color=("brown",)),
    obj("block", "tl", (-0.3, -0.3), shape="mesh:jenga", color=None),
    obj("tile", "tr", (0.3, 0.3), shape="mesh:domino", scale=2.0, color=("black",)),
    obj("thing", "br", (0.3, -0.3), shape="unknown:013", color=None),
    obj("sponge", "br", (-0.5, 0.5), size=(0.1, 0.07, 0.04), color=("yellow",), material="porous"),
)


def test_every_object_settles_inside_the_box_its_file_names(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=MIXED)
    states = {o.id: o for o in robot.robot_objects()}
    assert set(states) == {o.id for o in MIXED.objects}
    for spec in MIXED.objects:
        assert states[spec.id].box == spec.box, (spec.id, states[spec.id])
    # the book was dropped over the tissue box: it rests on it, not beside it
    assert states["book"].position[2] > states["tissue"].position[2] + 0.04


def test_the_same_file_and_seed_give_the_same_settled_scene(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=MIXED)
    first = positions(robot)
    robot.robot_load_scenario(scenario=MIXED)
    again = positions(robot)
    other = PyBulletRobot({})
    try:
        other.robot_load_scenario(scenario=MIXED)
        elsewhere = positions(other)
        other.robot_load_scenario(scenario=scene(*MIXED.objects, seed=2))
        reseeded = positions(other)
    finally:
        other.robot_close()
    for oid in first:
        assert np.array_equal(first[oid], again[oid]), oid
        assert np.array_equal(first[oid], elsewhere[oid]), oid
    assert any(np.linalg.norm(first[o] - reseeded[o]) > 1e-4 for o in first)


def test_a_scene_object_that_cannot_be_built_is_named(robot: PyBulletRobot) -> None:
    with pytest.raises(SimulationError, match=r"'odd'.*random_urdfs/9999"):
        robot.robot_load_scenario(scenario=scene(obj("odd", "tl", shape="unknown:9999")))


def test_crowded_piled_scenes_build_with_every_object_in_its_box(robot: PyBulletRobot) -> None:
    # the most crowded of the first generated scenes: up to 30 objects, piles on purpose
    sampled = [sample_scene("train", 0, i).scenario for i in range(40)]
    for scenario in sorted(sampled, key=lambda s: -len(s.objects))[:2]:
        robot.robot_load_scenario(scenario=scenario)
        boxes = {o.id: o.box for o in robot.robot_objects()}
        assert boxes == {o.id: o.box for o in scenario.objects}, scenario.name


# --- camera --------------------------------------------------------------------------


def test_each_box_appears_in_its_image_quadrant_and_the_camera_model_matches(
    robot: PyBulletRobot,
) -> None:
    robot.robot_load_scenario(scenario=scene(*(obj(c, c, (0.2, 0.2)) for c in BOX_CODES)))
    frame = robot.robot_capture()
    height, width = frame.rgb.shape[:2]
    assert frame.depth.shape == (height, width) and frame.depth.dtype == np.float32
    assert frame.truth is not None
    cam = frame.camera
    for state in robot.robot_objects():
        ys, xs = np.nonzero(frame.truth.labels == frame.truth.object_ids.index(state.id))
        assert len(xs) > 500
        left, top = xs.mean() < width / 2, ys.mean() < height / 2
        assert (left, top) == (state.id[1] == "l", state.id[0] == "t"), state.id
        # the box's top centre projects inside its pixels, and its depth leads back to it
        top_center = np.asarray(state.position) + [0.0, 0.0, CARTON[2] / 2]
        u, v = cam.world_to_pixel(top_center)
        assert xs.min() <= u <= xs.max() and ys.min() <= v <= ys.max()
        back = cam.pixel_to_world(round(u), round(v), float(frame.depth[round(v), round(u)]))
        assert np.linalg.norm(back - top_center) < 0.004


def test_the_arm_at_home_leaves_the_boxes_in_full_view(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=scene(obj("a", "bl")))
    assert np.allclose(robot.robot_joint_positions(), robot.robot_describe().robot.home,
                       atol=1e-3)
    cam = robot.robot_capture().camera
    seg = p.getCameraImage(cam.width, cam.height, cam.view_matrix, cam.projection_matrix,
                           renderer=p.ER_TINY_RENDERER, physicsClientId=robot.client)[4]
    assert not np.any(np.asarray(seg) == robot.robot)


# --- reach ---------------------------------------------------------------------------


def test_ik_reaches_corners_and_centres_of_every_box_with_the_cup_down(
    robot: PyBulletRobot,
) -> None:
    """Checked on the URDF alone, as a planner would load it from the RobotModel."""
    desc = robot.robot_describe()
    model = desc.robot
    cid = p.connect(p.DIRECT)
    try:
        arm = p.loadURDF(model.urdf_path, model.base_pose.position, model.base_pose.orientation,
                         useFixedBase=True, physicsClientId=cid)
        index = {p.getJointInfo(arm, i, physicsClientId=cid)[1].decode(): i
                 for i in range(p.getNumJoints(arm, physicsClientId=cid))}
        cup = {p.getJointInfo(arm, i, physicsClientId=cid)[12].decode(): i
               for i in range(p.getNumJoints(arm, physicsClientId=cid))}[model.tool_link]
        inset = 0.03  # cup centre this far from the walls
        for b in desc.bins:
            cx, cy, floor = b.center
            hx, hy = b.inner_size[0] / 2 - inset, b.inner_size[1] / 2 - inset
            for (dx, dy), dz in itertools.product(
                [(0.0, 0.0), (-hx, -hy), (-hx, hy), (hx, -hy), (hx, hy)], (0.02, 0.25)
            ):
                target = np.array([cx + dx, cy + dy, floor + dz])
                q = robot.solve_ik(tuple(target))
                assert q is not None, (b.code, target)
                assert all(lo <= v <= hi for lo, v, hi in
                           zip(model.lower_limits, q, model.upper_limits, strict=True))
                for name, value in zip(model.joint_names, q, strict=True):
                    p.resetJointState(arm, index[name], value, physicsClientId=cid)
                state = p.getLinkState(arm, cup, computeForwardKinematics=True,
                                       physicsClientId=cid)
                axis = np.asarray(p.getMatrixFromQuaternion(state[5])).reshape(3, 3)[:, 2]
                assert np.linalg.norm(np.asarray(state[4]) - target) < 0.002, (b.code, target)
                assert axis[2] < -0.9995, (b.code, target)  # within 2 degrees of straight down
    finally:
        p.disconnect(physicsClientId=cid)


def test_the_simulated_arm_follows_a_trajectory_to_a_far_corner(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=scene(obj("a", "br")))
    tl = robot.robot_describe().bin("tl")
    target = np.array([tl.center[0] - 0.17, tl.center[1] + 0.17, tl.center[2] + 0.25])
    assert move(robot, target)
    cup, rot = robot.cup_pose()
    assert np.linalg.norm(cup - target) < 0.003 and rot[2, 2] < -0.999


# --- suction -------------------------------------------------------------------------


def test_a_rigid_top_seals_lifts_and_falls_back_when_the_valve_closes(
    robot: PyBulletRobot,
) -> None:
    robot.robot_load_scenario(scenario=scene(obj("carton", "bl")))
    start = positions(robot)["carton"]
    top = start[2] + CARTON[2] / 2
    kpa = press_and_suck(robot, (start[0], start[1]), top)
    assert kpa <= -30.0
    # the guarded approach stopped at the surface instead of pushing 3 cm into it
    cup, _ = robot.cup_pose()
    assert top - 0.002 < cup[2] < top + 0.004
    assert abs(positions(robot)["carton"][2] - start[2]) < 0.002
    lift(robot, 0.15)
    state = robot.robot_objects()[0]
    assert state.box is None and state.position[2] > start[2] + 0.14
    assert robot.robot_pressure().kpa < -60.0 and robot.robot_pressure().vacuum_on
    robot.robot_set_vacuum(on=False)
    robot.robot_wait(seconds=1.0)
    state = robot.robot_objects()[0]
    assert state.box == "bl" and abs(state.position[2] - start[2]) < 0.01
    assert robot.robot_pressure().kpa > -1.0 and not robot.robot_pressure().vacuum_on


def test_a_porous_object_never_builds_vacuum_and_stays(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=scene(obj("sponge", "tr", material="porous")))
    start = positions(robot)["sponge"]
    kpa = press_and_suck(robot, (start[0], start[1]), start[2] + CARTON[2] / 2)
    assert -10.0 < kpa <= 0.0
    lift(robot)
    state = robot.robot_objects()[0]
    assert state.box == "tr" and abs(state.position[2] - start[2]) < 0.005


def test_a_cup_half_over_an_edge_does_not_seal(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=scene(obj("carton", "br")))
    start = positions(robot)["carton"]
    edge = (start[0] + CARTON[0] / 2, start[1])  # cup centre right on the long edge
    kpa = press_and_suck(robot, edge, start[2] + CARTON[2] / 2)
    assert kpa > -10.0
    assert robot.suction.last_seal.body is None
    lift(robot)
    assert robot.robot_objects()[0].box == "br"


def test_a_thin_tube_is_too_curved_to_seal_but_a_fat_one_seals(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=scene(
        obj("straw", "tl", shape="cylinder", size=(0.012, 0.2), pose="lying"),
        obj("roll", "tr", shape="cylinder", size=(0.05, 0.15), pose="lying"),
    ))
    pos = positions(robot)
    kpa = press_and_suck(robot, (pos["straw"][0], pos["straw"][1]), pos["straw"][2] + 0.012)
    assert kpa > -10.0 and robot.suction.last_seal.body is None
    robot.robot_set_vacuum(on=False)
    lift(robot)
    kpa = press_and_suck(robot, (pos["roll"][0], pos["roll"][1]), pos["roll"][2] + 0.05)
    assert kpa <= -30.0


# --- execution control ---------------------------------------------------------------


def test_cancelling_mid_trajectory_stops_early_and_returns_false(robot: PyBulletRobot) -> None:
    robot.robot_load_scenario(scenario=scene(obj("a", "bl")))
    tr = robot.robot_describe().bin("tr")
    target = np.array([tr.center[0], tr.center[1], 0.3])
    goal = robot.solve_ik(tuple(target))
    token = CancelToken()
    steps = [0]

    def cancel_after_a_few_steps(dt: float) -> None:
        steps[0] += 1
        if steps[0] == 40:
            token.cancel("operator said stop")

    robot.workcell.step_listeners.append(cancel_after_a_few_steps)
    try:
        finished = robot.robot_execute(
            trajectory=Trajectory("to_tr", np.array([goal])), cancel=token
        )
    finally:
        robot.workcell.step_listeners.remove(cancel_after_a_few_steps)
    assert finished is False
    stopped = np.asarray(robot.robot_joint_positions())
    assert np.max(np.abs(stopped - np.asarray(goal))) > 0.3  # far from where it was going
    robot.robot_wait(seconds=0.5)
    assert np.max(np.abs(np.asarray(robot.robot_joint_positions()) - stopped)) < 0.05
    # a token already set stops before the first step
    assert robot.robot_execute(trajectory=Trajectory("again", np.array([goal])),
                               cancel=token) is False


def test_bad_trajectories_are_refused_with_the_reason(robot: PyBulletRobot) -> None:
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        robot.robot_execute(trajectory=Trajectory("short", np.zeros((3, 4))),
                            cancel=CancelToken())
    far = np.array([robot.robot_describe().robot.home])
    far[0, 1] = 3.0
    with pytest.raises(ValueError, match="joint_2"):
        robot.robot_execute(trajectory=Trajectory("wild", far), cancel=CancelToken())
    with pytest.raises(ValueError, match="seconds"):
        robot.robot_wait(seconds=-1.0)
