"""The `ompl` planner on a real pybullet scene with a real arm and real OMPL.

The scene is built here with pybullet directly: a table, four open boxes, boxes and
cylinders in them, and a top-down camera. The arm is pybullet_data's xArm 6 on a low pedestal
between the boxes, with a suction cup added at its flange.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pybullet as pb
import pybullet_data
import pytest

from orchestrator.types import (
    BBox,
    BinGeometry,
    CameraFrame,
    CameraModel,
    CancelToken,
    Detection,
    GroundTruth,
    ObjectSpec,
    PlanningFailed,
    PlanRequest,
    Pose,
    RobotDescription,
    RobotModel,
    Scenario,
)
from plugins.planner import ompl_rrt
from plugins.planner.ompl_rrt import OmplPlanner
from plugins.robot.pybullet.backend import PyBulletRobot

FLOOR_Z = 0.01
BIN_CENTRES = {"tl": (-0.25, 0.25), "tr": (0.25, 0.25), "bl": (-0.25, -0.25), "br": (0.25, -0.25)}
BINS = tuple(
    BinGeometry(code, (x, y, FLOOR_Z), (0.26, 0.26), wall_height=0.10, wall_thickness=0.01)
    for code, (x, y) in BIN_CENTRES.items()
)
PEDESTAL_HALF = (0.07, 0.07, 0.05)
HOME = (0.0, -1.0, -1.0, 0.0, 2.0, 0.0)
CUP_RADIUS = 0.015
IMAGE_SIZE = 320


@dataclass(frozen=True)
class Thing:
    """An object of the test scene: a box (half extents) or an upright cylinder."""

    name: str
    shape: str  # box | cylinder | sphere
    size: tuple[float, ...]  # box: half extents; cylinder: radius, height; sphere: radius
    xy: tuple[float, float]
    yaw_deg: float = 0.0
    on: str | None = None  # name of the thing it rests on
    floor: float = FLOOR_Z  # what it stands on when not on another thing

    @property
    def height(self) -> float:
        if self.shape == "box":
            return 2 * self.size[2]
        if self.shape == "cylinder":
            return self.size[1]
        return 2 * self.size[0]


THINGS = (
    Thing("carton", "box", (0.045, 0.032, 0.025), (-0.24, -0.22), yaw_deg=20),
    Thing("can", "cylinder", (0.03, 0.08), (-0.33, -0.31)),
    Thing("book", "box", (0.06, 0.045, 0.015), (-0.22, 0.28)),
    Thing("ball", "sphere", (0.03,), (-0.30, 0.17)),
    Thing("tall_can", "cylinder", (0.035, 0.10), (0.33, 0.33)),
    Thing("tray", "box", (0.07, 0.06, 0.015), (0.26, -0.24)),
    Thing("block", "box", (0.035, 0.03, 0.02), (0.27, -0.23), yaw_deg=-15, on="tray"),
)


def xarm_with_cup(path: Path) -> Path:
    """pybullet_data's xArm 6 with a 6 cm suction cup at its flange; link 'suction_cup' has
    its frame on the cup face, z out of the cup."""
    data = Path(pybullet_data.getDataPath()) / "xarm"
    urdf = (data / "xarm6_robot.urdf").read_text()
    urdf = urdf.replace("package://xarm_description", str(data / "xarm_description"))
    cup = """
  <joint name="cup_mount" type="fixed">
    <parent link="link6"/>
    <child link="suction_cup"/>
    <origin rpy="0 0 0" xyz="0 0 0.06"/>
  </joint>
  <link name="suction_cup">
    <inertial><mass value="0.1"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <collision><origin xyz="0 0 -0.03"/>
      <geometry><cylinder radius="0.015" length="0.06"/></geometry></collision>
    <visual><origin xyz="0 0 -0.03"/>
      <geometry><cylinder radius="0.015" length="0.06"/></geometry></visual>
  </link>
</robot>"""
    path.write_text(urdf.replace("</robot>", cup))
    return path


JOINTS = tuple(f"joint{i}" for i in range(1, 7))
LOWER = (-6.283, -2.059, -3.927, -6.283, -1.692, -6.283)
UPPER = (6.283, 2.094, 0.191, 6.283, 3.141, 6.283)


def robot_model(urdf: Path, base=(0.0, 0.0, 2 * PEDESTAL_HALF[2])) -> RobotModel:
    return RobotModel(
        name="xarm6-test",
        urdf_path=str(urdf),
        base_pose=Pose(base),
        joint_names=JOINTS,
        lower_limits=LOWER,
        upper_limits=UPPER,
        home=HOME,
        tool_link="suction_cup",
        cup_radius=CUP_RADIUS,
    )


class Scene:
    """The physical scene in its own pybullet client: rendered once, then used as the
    independent judge of the planner's trajectories."""

    def __init__(self, urdf: Path, things: tuple[Thing, ...] = THINGS) -> None:
        self.client = pb.connect(pb.DIRECT)
        self.things = {t.name: t for t in things}
        self.bodies: dict[str, int] = {}
        self.poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self.statics: list[int] = []
        self._box((0, 0, -0.025), (1.0, 1.0, 0.025), (0.6, 0.5, 0.4))
        self._box((0, 0, PEDESTAL_HALF[2]), PEDESTAL_HALF, (0.3, 0.3, 0.3))
        for b in BINS:
            self._bin(b)
        for t in things:
            self._thing(t)
        self.camera = self._camera()
        self.frame = self._render()
        self.model = robot_model(urdf)
        self.description = RobotDescription(robot=self.model, bins=BINS, table_height=0.0)
        # The arm joins the scene only after the picture: it stays out of view.
        self.robot = pb.loadURDF(
            str(urdf), self.model.base_pose.position, useFixedBase=True, physicsClientId=self.client
        )
        infos = [
            pb.getJointInfo(self.robot, j, physicsClientId=self.client)
            for j in range(pb.getNumJoints(self.robot, physicsClientId=self.client))
        ]
        by_name = {info[1].decode(): info[0] for info in infos}
        self.joint_ids = [by_name[name] for name in JOINTS]
        self.tool = next(i[0] for i in infos if i[12].decode() == "suction_cup")
        # A serial arm: every link after the first joint moves.
        self.moving_links = set(range(self.joint_ids[0], len(infos)))

    # building --------------------------------------------------------------------------

    def _box(self, centre, half, rgb, yaw=0.0) -> int:
        c = self.client
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half, rgbaColor=(*rgb, 1), physicsClientId=c
        )
        orn = pb.getQuaternionFromEuler((0, 0, yaw))
        body = pb.createMultiBody(0, col, vis, centre, orn, physicsClientId=c)
        self.statics.append(body)
        return body

    def _bin(self, b: BinGeometry) -> None:
        (cx, cy, floor), (sx, sy), t = b.center, b.inner_size, b.wall_thickness
        top = floor + b.wall_height
        colour = (0.2, 0.4, 0.7)
        self._box((cx, cy, floor / 2), (sx / 2 + t, sy / 2 + t, floor / 2), colour)
        for sign in (-1, 1):
            self._box(
                (cx + sign * (sx / 2 + t / 2), cy, top / 2), (t / 2, sy / 2 + t, top / 2), colour
            )
            self._box((cx, cy + sign * (sy / 2 + t / 2), top / 2), (sx / 2, t / 2, top / 2), colour)

    def _thing(self, t: Thing) -> None:
        c = self.client
        below = self.things[t.on].height if t.on else 0.0
        z = (FLOOR_Z if t.on else t.floor) + below + t.height / 2
        if t.shape == "box":
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=t.size, physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_BOX, halfExtents=t.size, rgbaColor=(0.9, 0.5, 0.1, 1), physicsClientId=c
            )
        elif t.shape == "cylinder":
            col = pb.createCollisionShape(
                pb.GEOM_CYLINDER, radius=t.size[0], height=t.size[1], physicsClientId=c
            )
            vis = pb.createVisualShape(
                pb.GEOM_CYLINDER,
                radius=t.size[0],
                length=t.size[1],
                rgbaColor=(0.1, 0.6, 0.2, 1),
                physicsClientId=c,
            )
        else:
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=t.size[0], physicsClientId=c)
            vis = pb.createVisualShape(
                pb.GEOM_SPHERE, radius=t.size[0], rgbaColor=(0.8, 0.1, 0.1, 1), physicsClientId=c
            )
        position = (t.xy[0], t.xy[1], z)
        orn = pb.getQuaternionFromEuler((0, 0, math.radians(t.yaw_deg)))
        self.bodies[t.name] = pb.createMultiBody(0, col, vis, position, orn, physicsClientId=c)
        self.poses[t.name] = (np.array(position), np.array(orn))

    def _camera(self) -> CameraModel:
        view = pb.computeViewMatrix((0, 0, 1.25), (0, 0, 0), (0, 1, 0))
        proj = pb.computeProjectionMatrixFOV(42, 1.0, 0.3, 2.0)
        return CameraModel(IMAGE_SIZE, IMAGE_SIZE, tuple(view), tuple(proj), 0.3, 2.0)

    def _render(self) -> CameraFrame:
        cam = self.camera
        _, _, rgba, buffer, seg = pb.getCameraImage(
            cam.width,
            cam.height,
            cam.view_matrix,
            cam.projection_matrix,
            renderer=pb.ER_TINY_RENDERER,
            physicsClientId=self.client,
        )
        buffer = np.reshape(buffer, (cam.height, cam.width))
        depth = cam.far * cam.near / (cam.far - (cam.far - cam.near) * buffer)
        seg = np.reshape(seg, (cam.height, cam.width))
        names = tuple(self.bodies)
        labels = np.full(seg.shape, -1, dtype=np.int32)
        for i, name in enumerate(names):
            labels[seg == self.bodies[name]] = i
        rgb = np.reshape(rgba, (cam.height, cam.width, 4))[..., :3].astype(np.uint8)
        return CameraFrame(rgb, depth.astype(np.float32), cam, GroundTruth(labels, names))

    # using -----------------------------------------------------------------------------

    def detection(self, name: str) -> Detection:
        truth = self.frame.truth
        rows, cols = np.nonzero(truth.labels == truth.object_ids.index(name))
        box = BBox(cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
        return Detection(box, 1.0, truth_id=name)

    def request(self, target: str, destination: str, **changes) -> PlanRequest:
        fields = dict(
            description=self.description,
            frame=self.frame,
            target=self.detection(target),
            destination=destination,
            start=HOME,
        )
        fields.update(changes)
        return PlanRequest(**fields)

    def set_q(self, q) -> None:
        for j, v in zip(self.joint_ids, q, strict=True):
            pb.resetJointState(self.robot, j, float(v), physicsClientId=self.client)

    def tool_pose(self, q) -> tuple[np.ndarray, np.ndarray]:
        self.set_q(q)
        state = pb.getLinkState(
            self.robot, self.tool, computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.array(state[4]), np.array(state[5])

    def hits(self, q, ignore: set[int] = frozenset()) -> list[str]:
        """Penetrations of the arm (moving links) with anything else in the scene."""
        self.set_q(q)
        found = []
        for body in [*self.statics, *self.bodies.values()]:
            if body in ignore:
                continue
            for pt in pb.getClosestPoints(self.robot, body, 0.0, physicsClientId=self.client):
                if pt[3] in self.moving_links and pt[8] < -1e-4:
                    found.append(f"link {pt[3]} vs body {body} ({pt[8]:.4f} m)")
        return found

    def body_hits(self, body: int, ignore: set[int]) -> list[str]:
        found = []
        for other in [*self.statics, *self.bodies.values()]:
            if other == body or other in ignore:
                continue
            for pt in pb.getClosestPoints(body, other, 0.0, physicsClientId=self.client):
                if pt[8] < -1e-4:
                    found.append(f"held object vs body {other} ({pt[8]:.4f} m)")
        return found

    def move(self, name: str, position, orientation) -> None:
        pb.resetBasePositionAndOrientation(
            self.bodies[name], list(position), list(orientation), physicsClientId=self.client
        )

    def restore(self, name: str) -> None:
        self.move(name, *self.poses[name])


def inside_footprint(scene: Scene, name: str, point: np.ndarray, margin: float = 0.0) -> bool:
    """Whether world point's xy lies on the thing's footprint (shrunk by margin)."""
    t = scene.things[name]
    centre, orn = scene.poses[name]
    rot = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
    local = rot.T @ (point - centre)
    if t.shape == "box":
        return abs(local[0]) <= t.size[0] - margin and abs(local[1]) <= t.size[1] - margin
    return math.hypot(local[0], local[1]) <= t.size[0] - margin


def top_z(scene: Scene, name: str) -> float:
    return float(scene.poses[name][0][2] + scene.things[name].height / 2)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Scene:
    s = Scene(xarm_with_cup(tmp_path_factory.mktemp("robot") / "arm_cup.urdf"))
    yield s
    pb.disconnect(physicsClientId=s.client)


@pytest.fixture(scope="module")
def planner() -> OmplPlanner:
    p = OmplPlanner({"seed": 3})
    yield p
    p.close()


@pytest.fixture(scope="module")
def carton_plan(scene, planner):
    return planner.planner_plan(request=scene.request("carton", "tr"))


def segments(plan):
    return [*plan.pick, *plan.lift, *plan.place, *plan.retreat]


# --- behaviour -------------------------------------------------------------------------


def test_pick_pose_lies_on_the_top_surface_inside_the_footprint(scene, carton_plan):
    pick = np.array(carton_plan.pick_pose.position)
    assert abs(pick[2] - top_z(scene, "carton")) < 0.01
    # The whole cup sits on the carton, not over its edge.
    assert inside_footprint(scene, "carton", pick, margin=CUP_RADIUS)
    # The cup points straight down.
    rot = np.array(pb.getMatrixFromQuaternion(carton_plan.pick_pose.orientation)).reshape(3, 3)
    assert rot[:, 2] @ np.array([0, 0, -1.0]) > math.cos(math.radians(2))


def test_approach_ends_at_the_pick_pose_plus_overtravel(scene, carton_plan):
    approach = carton_plan.pick[1]
    pos_first, _ = scene.tool_pose(approach.waypoints[0])
    pos_last, _ = scene.tool_pose(approach.waypoints[-1])
    pick = np.array(carton_plan.pick_pose.position)
    over = ompl_rrt.DEFAULT_OPTIONS["overtravel_m"]
    assert np.allclose(pos_last, pick - [0, 0, over], atol=0.003)
    assert np.allclose(
        pos_first, pick + [0, 0, ompl_rrt.DEFAULT_OPTIONS["approach_height_m"]], atol=0.003
    )
    # Straight down: every waypoint stays on the vertical line through the pick point.
    for q in approach.waypoints:
        pos, _ = scene.tool_pose(q)
        assert np.hypot(*(pos[:2] - pick[:2])) < 0.004


def test_segments_chain_from_start_to_home(scene, carton_plan):
    segs = segments(carton_plan)
    names = [s.name for s in segs]
    assert names == ["to_pregrasp", "approach", "lift", "to_preplace", "lower", "raise", "home"]
    assert [s.linear for s in segs] == [False, True, True, False, True, True, False]
    assert np.allclose(segs[0].waypoints[0], HOME)
    for before, after in zip(segs[:-1], segs[1:], strict=True):
        assert np.allclose(before.waypoints[-1], after.waypoints[0]), after.name
    assert np.allclose(segs[-1].waypoints[-1], scene.model.home)
    max_step = ompl_rrt.DEFAULT_OPTIONS["max_joint_step"]
    lower, upper = np.array(scene.model.lower_limits), np.array(scene.model.upper_limits)
    for s in segs:
        assert s.waypoints.shape[1] == len(JOINTS)
        assert np.max(np.abs(np.diff(s.waypoints, axis=0))) <= max_step + 1e-9, s.name
        assert np.all(s.waypoints >= lower - 1e-9) and np.all(s.waypoints <= upper + 1e-9)


def test_transit_waypoints_are_collision_free_in_the_real_scene(scene, carton_plan):
    target = scene.bodies["carton"]
    try:
        for q in carton_plan.pick[0].waypoints:
            assert not scene.hits(q), "to_pregrasp"
        # Carrying: the real carton follows the cup as it was grasped, at the pick pose.
        grasp = carton_plan.pick_pose
        inv_pos, inv_orn = pb.invertTransform(grasp.position, grasp.orientation)
        rel = pb.multiplyTransforms(inv_pos, inv_orn, *scene.poses["carton"])
        for q in carton_plan.place[0].waypoints:
            pos, orn = scene.tool_pose(q)
            scene.move("carton", *pb.multiplyTransforms(pos, orn, *rel))
            assert not scene.hits(q, ignore={target}), "to_preplace"
            assert not scene.body_hits(target, ignore=set()), "to_preplace (held object)"
        # Released: the carton lies in the destination under the release pose.
        release = np.array(carton_plan.place_pose.position)
        h = scene.things["carton"].height
        scene.move("carton", (release[0], release[1], FLOOR_Z + h / 2), scene.poses["carton"][1])
        for q in carton_plan.retreat[1].waypoints:
            assert not scene.hits(q), "home"
    finally:
        scene.restore("carton")


def test_straight_segments_touch_nothing_but_the_target(scene, carton_plan):
    target = scene.bodies["carton"]
    for segment in (carton_plan.pick[1], carton_plan.lift[0]):
        for q in segment.waypoints:
            assert not scene.hits(q, ignore={target}), segment.name
    # ...and the approach does reach into it: it ends below the seen surface.
    assert scene.hits(carton_plan.pick[1].waypoints[-1])


def test_transit_goes_around_an_obstacle_seen_only_in_depth(tmp_path):
    # A post between the boxes, in no description: only the depth image shows it.
    post = Thing("post", "box", (0.03, 0.03, 0.3), (0.0, -0.25), floor=0.0)
    scene = Scene(xarm_with_cup(tmp_path / "arm.urdf"), (*THINGS, post))
    planner = OmplPlanner({"seed": 3})
    try:
        plan = planner.planner_plan(request=scene.request("carton", "tr"))
        to_pregrasp = plan.pick[0].waypoints
        straight = ompl_rrt._densify(np.array([to_pregrasp[0], to_pregrasp[-1]]), 0.05)
        # The direct joint-space move would hit the post; the planned one goes around it.
        assert any(scene.hits(q) for q in straight)
        for segment in (plan.pick[0], plan.place[0], plan.retreat[1]):
            hits = [scene.hits(q, ignore={scene.bodies["carton"]}) for q in segment.waypoints]
            assert not any(hits), segment.name
    finally:
        planner.close()
        pb.disconnect(physicsClientId=scene.client)


def test_place_pose_is_above_free_space_inside_the_destination(scene, carton_plan):
    place = np.array(carton_plan.place_pose.position)
    dest = next(b for b in BINS if b.code == "tr")
    carton = scene.things["carton"]
    radius = math.hypot(carton.size[0], carton.size[1])
    for axis in (0, 1):
        assert abs(place[axis] - dest.center[axis]) <= dest.inner_size[axis] / 2 - radius
    # Not on top of the tall can already in that box.
    can = scene.things["tall_can"]
    assert math.dist(place[:2], can.xy) > can.size[0] + radius
    # Dropped from a few centimetres above the floor it lands on.
    drop = place[2] - carton.height - FLOOR_Z
    assert 0.01 < drop < 0.06


def test_release_over_a_pile_stays_above_it(scene, planner):
    # Into 'br', where the tray and the block on it take most of the floor.
    plan = planner.planner_plan(request=scene.request("book", "br"))
    place = np.array(plan.place_pose.position)
    book = scene.things["book"]
    bottom = place[2] - book.height
    for name in ("tray", "block"):
        if inside_footprint(scene, name, place):
            assert bottom > top_z(scene, name) + 0.01
    assert bottom > FLOOR_Z + 0.01


def test_pick_from_the_top_of_a_pile(scene, planner):
    plan = planner.planner_plan(request=scene.request("block", "tl"))
    pick = np.array(plan.pick_pose.position)
    assert abs(pick[2] - top_z(scene, "block")) < 0.01
    assert inside_footprint(scene, "block", pick)


def test_same_seed_gives_the_same_plan(scene, carton_plan):
    again = OmplPlanner({"seed": 3})
    try:
        plan = again.planner_plan(request=scene.request("carton", "tr"))
    finally:
        again.close()
    assert plan.pick_pose == carton_plan.pick_pose
    assert plan.place_pose == carton_plan.place_pose
    for a, b in zip(segments(plan), segments(carton_plan), strict=True):
        assert np.array_equal(a.waypoints, b.waypoints), a.name


def test_unreachable_target_says_so(scene, planner):
    far_away = replace(scene.model, base_pose=Pose((0.0, 2.5, 0.3)))
    request = scene.request("carton", "tr", description=replace(scene.description, robot=far_away))
    with pytest.raises(PlanningFailed, match=r"unreachable.*residual \d"):
        planner.planner_plan(request=request)


def test_target_without_depth_says_so(scene, planner):
    request = scene.request("carton", "tr")
    box = request.target.box
    depth = scene.frame.depth.copy()
    depth[int(box.y) : int(box.y + box.h), int(box.x) : int(box.x + box.w)] = np.nan
    frame = replace(scene.frame, depth=depth)
    with pytest.raises(PlanningFailed, match="no valid depth"):
        planner.planner_plan(request=replace(request, frame=frame))


def test_a_ball_is_picked_on_its_crown(scene, planner):
    # No patch of a 3 cm ball is flat, but a bellows cup seals on its top: the planner
    # goes where the lip meets the surface most evenly and lets the pressure check decide.
    plan = planner.planner_plan(request=scene.request("ball", "br"))
    pick = np.array(plan.pick_pose.position)
    ball = scene.things["ball"]
    assert math.dist(pick[:2], scene.poses["ball"][0][:2]) < 0.006
    assert abs(pick[2] - top_z(scene, "ball")) < 0.004
    assert ball.size[0] > CUP_RADIUS


def test_a_target_narrower_than_the_cup_is_refused(scene, planner):
    request = scene.request("carton", "tr")
    box = request.target.box
    side = 8.0  # pixels: about 2.4 cm at this camera, less than the cup's 3 cm lip
    small = BBox(box.x + box.w / 2 - side / 2, box.y + box.h / 2 - side / 2, side, side)
    with pytest.raises(PlanningFailed, match="no flat patch.*whole lip"):
        planner.planner_plan(request=replace(request, target=replace(request.target, box=small)))


def test_unknown_destination_says_so(scene, planner):
    with pytest.raises(PlanningFailed, match="destination box 'xx'"):
        planner.planner_plan(request=scene.request("carton", "xx"))


def test_unknown_option_is_named_with_the_allowed_ones():
    with pytest.raises(ValueError, match=r"'planing_time_s'.*planning_time_s"):
        OmplPlanner({"planing_time_s": 1.0})
    with pytest.raises(ValueError, match="'max_joint_step' must be > 0"):
        OmplPlanner({"max_joint_step": 0})


def test_module_registers_the_planner_class():
    added = []

    class Register:
        def add(self, cls):
            added.append(cls)

    ompl_rrt.saypick_add_plugins(Register())
    assert added == [OmplPlanner]
    assert (OmplPlanner.name, OmplPlanner.kind) == ("ompl", "planner")


def test_interpreter_exits_without_leak_warnings(tmp_path):
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from pathlib import Path
        from test_planner_ompl import Scene, xarm_with_cup
        from plugins.planner.ompl_rrt import OmplPlanner
        from orchestrator.types import PlanningFailed
        scene = Scene(xarm_with_cup(Path({str(tmp_path)!r}) / "r.urdf"))
        planner = OmplPlanner({{}})
        plan = planner.planner_plan(request=scene.request("carton", "tr"))
        try:
            planner.planner_plan(request=scene.request("ball", "tr"))
        except PlanningFailed:
            pass
        print("planned", len(plan.pick[0].waypoints))
        """
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "planned" in done.stdout
    assert "leaked" not in done.stderr + done.stdout


# --- with the pybullet robot backend -----------------------------------------------------


def test_plan_executes_on_the_pybullet_backend():
    def thing(oid, box, at, size, shape="box"):
        return ObjectSpec(oid, shape, size, 1.0, ("red",), box, at)

    scenario = Scenario(
        name="planner-on-backend",
        seed=5,
        objects=(
            thing("carton", "bl", (0.0, 0.1), (0.12, 0.10, 0.05)),
            thing("can", "bl", (0.3, -0.3), (0.035, 0.12), shape="cylinder"),
            thing("book", "tr", (0.0, 0.0), (0.16, 0.12, 0.03)),
        ),
        instructions=(),
    )
    robot = PyBulletRobot({})
    planner = OmplPlanner({"seed": 1})
    try:
        robot.robot_load_scenario(scenario=scenario)
        plan = planner.planner_plan(request=truth_request(robot, "carton", "tr"))
        cancel = CancelToken()
        carry_and_release(robot, plan, cancel)  # sealed on the carton's top
        for trajectory in plan.retreat:
            assert robot.robot_execute(trajectory=trajectory, cancel=cancel)
        where = {o.id: o.box for o in robot.robot_objects()}
        assert where == {"carton": "tr", "can": "bl", "book": "tr"}
        assert np.allclose(robot.robot_joint_positions(), robot.model.home, atol=0.01)
    finally:
        planner.close()
        robot.robot_close()


def test_a_leaning_top_is_picked_with_the_cup_tilted_along_its_normal():
    # A flat box with one end on a block leans about 20 degrees: a cup pointing down would
    # touch the high side with its body and leave the low side of the lip beyond reach.
    scenario = Scenario(
        name="leaning-board",
        seed=3,
        objects=(
            ObjectSpec("block", "box", (0.04, 0.10, 0.05), 1.0, ("blue",), "bl", (0.2, 0.0)),
            ObjectSpec("board", "box", (0.20, 0.12, 0.02), 1.0, ("red",), "bl", (0.0, 0.0)),
        ),
        instructions=(),
    )
    robot = PyBulletRobot({})
    planner = OmplPlanner({"seed": 1})
    try:
        robot.robot_load_scenario(scenario=scenario)
        plan = planner.planner_plan(request=truth_request(robot, "board", "tr"))
        tool_z = np.asarray(pb.getMatrixFromQuaternion(plan.pick_pose.orientation)).reshape(3, 3)
        lean = math.degrees(math.acos(-tool_z[2, 2]))
        assert 12.0 < lean <= 35.5
        carry_and_release(robot, plan, CancelToken())  # sealed on the leaning top
        where = {o.id: o.box for o in robot.robot_objects()}
        assert where == {"block": "bl", "board": "tr"}
    finally:
        planner.close()
        robot.robot_close()


def truth_request(robot, object_id: str, destination: str) -> PlanRequest:  # type: ignore[no-untyped-def]
    """A plan request for one object of the backend's scene, boxed from ground truth."""
    frame = robot.robot_capture()
    rows, cols = np.nonzero(frame.truth.labels == frame.truth.object_ids.index(object_id))
    box = BBox(cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    return PlanRequest(
        description=robot.robot_describe(),
        frame=frame,
        target=Detection(box, 1.0),
        destination=destination,
        start=robot.robot_joint_positions(),
    )


def carry_and_release(robot, plan, cancel: CancelToken) -> None:  # type: ignore[no-untyped-def]
    """Execute pick, check the seal, carry, release: what the machine's states do."""
    for trajectory in plan.pick:
        assert robot.robot_execute(trajectory=trajectory, cancel=cancel)
    robot.robot_set_vacuum(on=True)
    robot.robot_wait(seconds=0.5)
    assert robot.robot_pressure().kpa < -30
    for trajectory in (*plan.lift, *plan.place):
        assert robot.robot_execute(trajectory=trajectory, cancel=cancel)
    robot.robot_set_vacuum(on=False)
    robot.robot_wait(seconds=0.5)
