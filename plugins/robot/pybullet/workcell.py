"""The simulated work cell any pybullet robot backend shares: table, four open boxes, the
top-down camera, and the objects a scenario file describes, dropped and settled.

A backend connects a pybullet client, makes a `Workcell` on it, calls `reset()`, loads its
own robot (marking it with `mark_robot`), then `populate(scenario)`. Everything physical
goes through `Workcell.step()`, so listeners such as the suction cup see every step.

World frame: x is image right, y is image up (the far side), z is up, the table top is
z = 0. Box codes are as the camera image shows them: `tl` is at -x, +y.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
import pybullet_data

from orchestrator.scenario import PALETTE
from orchestrator.types import (
    BOX_CODES,
    BinGeometry,
    CameraFrame,
    CameraModel,
    GroundTruth,
    ObjectSpec,
    ObjectState,
    Scenario,
)

# Collision groups: rays of the suction seal check see the scene but not the robot.
SCENE_GROUP = 1
ROBOT_GROUP = 4
ALL_GROUPS = 0xFFFF

GRAVITY = 9.81
DATA_PATH = pybullet_data.getDataPath()

# pybullet_data models behind `mesh:NAME`, and the rotation that sets each on its natural
# resting side (duck.obj is modelled y-up; the domino file stands it on its end).
MESH_FILES: dict[str, tuple[str, tuple[float, float, float]]] = {
    "duck": ("duck_vhacd.urdf", (math.pi / 2, 0.0, 0.0)),
    "teddy": ("teddy_vhacd.urdf", (0.0, 0.0, 0.0)),  # on its back, face to the camera
    "mug": ("objects/mug.urdf", (0.0, 0.0, 0.0)),
    "lego": ("lego/lego.urdf", (0.0, 0.0, 0.0)),
    "jenga": ("jenga/jenga.urdf", (0.0, 0.0, 0.0)),
    "domino": ("domino/domino.urdf", (0.0, 0.0, 0.0)),
    "soccerball": ("soccerball.urdf", (0.0, 0.0, 0.0)),
}
# Block-like meshes follow `pose` the way boxes do; the others always take their rest pose.
BLOCK_MESHES = frozenset({"lego", "jenga", "domino"})

DENSITY = 200.0  # kg/m^3: light household goods (cartons, cans, toys)
MESH_FILL = 0.5  # share of a mesh's bounding box its material fills
MASS_RANGE = (0.02, 1.5)  # kg
FRICTION = 0.8
BAND_SHARE = 0.3  # share of an object's length the secondary-colour band covers
SKIN = 0.0008  # how far decorations stand off the surface they cover, metres
_QUARTER_TURN_Y = (0.0, math.sin(math.pi / 4), 0.0, math.cos(math.pi / 4))  # z axis -> x axis
_Rgba = tuple[float, float, float, float]


class SimulationError(RuntimeError):
    """The simulator cannot do what was asked; the message says what and why."""


@dataclass(frozen=True)
class BinLayout:
    """Four open boxes, 2 x 2, centred on the world origin."""

    inner_x: float = 0.400
    inner_y: float = 0.405
    wall_height: float = 0.12  # above the box floor
    wall_thickness: float = 0.01
    floor_thickness: float = 0.01
    gap: float = 0.02  # between neighbouring outer walls
    # Piles rise above the walls: up to this height above its floor an object inside a
    # box's walls counts as lying in that box (anything higher is in the air).
    pile_height: float = 0.30

    @property
    def floor_z(self) -> float:
        return self.floor_thickness

    @property
    def wall_top_z(self) -> float:
        return self.floor_thickness + self.wall_height

    def center(self, code: str) -> tuple[float, float]:
        if code not in BOX_CODES:
            raise ValueError(f"box code {code!r} is not one of {', '.join(BOX_CODES)}")
        cx = self.inner_x / 2 + self.wall_thickness + self.gap / 2
        cy = self.inner_y / 2 + self.wall_thickness + self.gap / 2
        return (cx if code[1] == "r" else -cx, cy if code[0] == "t" else -cy)

    def half_extent(self) -> tuple[float, float]:
        """Half the size of the whole layout, outer walls included."""
        cx, cy = self.center("tr")
        return (
            cx + self.inner_x / 2 + self.wall_thickness,
            cy + self.inner_y / 2 + self.wall_thickness,
        )

    def bins(self) -> tuple[BinGeometry, ...]:
        return tuple(
            BinGeometry(
                code=code,
                center=(*self.center(code), self.floor_z),
                inner_size=(self.inner_x, self.inner_y),
                wall_height=self.wall_height,
                wall_thickness=self.wall_thickness,
            )
            for code in BOX_CODES
        )

    def bin_at(self, x: float, y: float, z: float) -> str | None:
        """The box whose inside footprint holds (x, y), up to `pile_height`, or None."""
        if z > self.floor_z + self.pile_height:
            return None
        for code in BOX_CODES:
            cx, cy = self.center(code)
            if abs(x - cx) <= self.inner_x / 2 and abs(y - cy) <= self.inner_y / 2:
                return code
        return None


@dataclass(frozen=True)
class CameraSpec:
    """The fixed top-down camera above the origin; image top is +y, image right is +x."""

    width: int = 512
    height: int = 512
    eye_height: float = 1.45  # metres above the table
    view_half_extent: float = 0.50  # half the table area the narrower image side covers
    near: float = 0.3
    far: float = 2.0

    def model(self) -> CameraModel:
        aspect = self.width / self.height
        # pybullet's field of view is vertical; fit the narrower side to the work cell.
        half = self.view_half_extent / min(1.0, aspect)
        fov = math.degrees(2.0 * math.atan(half / self.eye_height))
        view = p.computeViewMatrix(
            cameraEyePosition=[0.0, 0.0, self.eye_height],
            cameraTargetPosition=[0.0, 0.0, 0.0],
            cameraUpVector=[0.0, 1.0, 0.0],
        )
        proj = p.computeProjectionMatrixFOV(fov, aspect, self.near, self.far)
        return CameraModel(
            width=self.width,
            height=self.height,
            view_matrix=tuple(float(v) for v in view),
            projection_matrix=tuple(float(v) for v in proj),
            near=self.near,
            far=self.far,
        )


@dataclass
class SceneObject:
    spec: ObjectSpec
    body: int
    mass: float
    half_extents: tuple[float, float, float]  # in the body frame, as built

    @property
    def id(self) -> str:
        return self.spec.id

    @property
    def porous(self) -> bool:
        return self.spec.material == "porous"


@dataclass
class _Shape:
    """Collision and visual shapes of one object, centred on its bounding box."""

    collision: int
    visual: int
    colors: list[tuple[int, tuple[float, float, float, float], bool]]  # index, rgba, drop texture
    half_extents: tuple[float, float, float]  # bounding box in the body frame at rest
    volume: float
    round_footprint: bool = False
    rolls: bool = False


@dataclass
class Workcell:
    """Table, boxes, camera and scenario objects on one pybullet client."""

    client: int
    time_step: float = 1.0 / 240.0
    layout: BinLayout = field(default_factory=BinLayout)
    camera: CameraSpec = field(default_factory=CameraSpec)
    shadows: bool = False
    solver_iterations: int = 50

    def __post_init__(self) -> None:
        self.objects: list[SceneObject] = []
        self.static_bodies: list[int] = []
        self.step_listeners: list[Callable[[float], None]] = []
        self.sim_time = 0.0
        self._camera_model = self.camera.model()
        self._by_body: dict[int, SceneObject] = {}

    # --- world ---------------------------------------------------------------------

    def reset(self) -> None:
        """Empty the world and build the table and the boxes again."""
        cid = self.client
        p.resetSimulation(physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.time_step,
            numSolverIterations=self.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        p.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=cid)
        self.objects = []
        self._by_body = {}
        self.static_bodies = []
        self.sim_time = 0.0
        self._build_table()
        for code in BOX_CODES:
            self._build_bin(code)

    def step(self, count: int = 1) -> None:
        for _ in range(count):
            p.stepSimulation(physicsClientId=self.client)
            self.sim_time += self.time_step
            for listener in self.step_listeners:
                listener(self.time_step)

    def _build_table(self) -> None:
        cid = self.client
        half = (1.2, 1.4, 0.02)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=(0.33, 0.35, 0.38, 1.0), physicsClientId=cid
        )
        body = p.createMultiBody(0.0, col, vis, (0.0, -0.3, -half[2]), physicsClientId=cid)
        self._finish_static(body)

    def _build_bin(self, code: str) -> None:
        cid = self.client
        lay = self.layout
        t, h, f = lay.wall_thickness, lay.wall_height, lay.floor_thickness
        ox, oy = lay.inner_x / 2 + t, lay.inner_y / 2 + t  # outer half sizes
        zc = f + h / 2
        parts = [
            ((ox, oy, f / 2), (0.0, 0.0, f / 2)),  # floor
            ((ox, t / 2, h / 2), (0.0, oy - t / 2, zc)),  # top wall (+y)
            ((ox, t / 2, h / 2), (0.0, -oy + t / 2, zc)),  # bottom wall
            ((t / 2, lay.inner_y / 2, h / 2), (ox - t / 2, 0.0, zc)),  # right wall
            ((t / 2, lay.inner_y / 2, h / 2), (-ox + t / 2, 0.0, zc)),  # left wall
        ]
        n = len(parts)
        halves = [list(hx) for hx, _ in parts]
        frames = [list(pos) for _, pos in parts]
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * n, halfExtents=halves, collisionFramePositions=frames,
            physicsClientId=cid,
        )
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * n, halfExtents=halves, visualFramePositions=frames,
            physicsClientId=cid,
        )
        cx, cy = lay.center(code)
        body = p.createMultiBody(0.0, col, vis, (cx, cy, 0.0), physicsClientId=cid)
        floor_rgba = (0.55, 0.72, 0.76, 1.0)  # pale teal plastic: no palette colour
        wall_rgba = (0.48, 0.64, 0.68, 1.0)
        for index in range(n):
            rgba = floor_rgba if index == 0 else wall_rgba
            p.changeVisualShape(body, -1, shapeIndex=index, rgbaColor=rgba, physicsClientId=cid)
        self._finish_static(body)

    def _finish_static(self, body: int) -> None:
        p.changeDynamics(body, -1, lateralFriction=FRICTION, restitution=0.0,
                         physicsClientId=self.client)
        p.setCollisionFilterGroupMask(body, -1, SCENE_GROUP, ALL_GROUPS,
                                      physicsClientId=self.client)
        self.static_bodies.append(body)

    def mark_robot(self, body: int) -> None:
        """Put every link of a robot body in ROBOT_GROUP (the seal rays ignore it)."""
        for link in range(-1, p.getNumJoints(body, physicsClientId=self.client)):
            p.setCollisionFilterGroupMask(body, link, ROBOT_GROUP, ALL_GROUPS,
                                          physicsClientId=self.client)

    # --- scenario objects ------------------------------------------------------------

    def populate(self, scenario: Scenario, max_settle_s: float = 2.0) -> None:
        """Drop every object of the scenario at its place, in file order, and let it settle.

        Each object is dropped just above whatever already lies under its footprint, so
        piles form; a seeded jitter of a few millimetres and degrees keeps stacks from
        balancing unnaturally while the same file and seed give the same scene.
        """
        rng = np.random.default_rng(scenario.seed)
        for spec in scenario.objects:
            try:
                shape = self._make_shape(spec)
            except (OSError, p.error, ET.ParseError) as exc:
                raise SimulationError(f"object '{spec.id}' ({spec.shape}): {exc}") from None
            self._drop(spec, shape, rng)
        self.settle(max_settle_s)

    def settle(self, max_seconds: float, speed: float = 0.01, spin: float = 0.1) -> bool:
        """Step until every object is still (or `max_seconds` pass); True when still."""
        for _ in range(max(1, int(round(max_seconds / self.time_step)) // 4)):
            self.step(4)
            if self._all_still(speed, spin):
                return True
        return False

    def _all_still(self, speed: float, spin: float) -> bool:
        for obj in self.objects:
            lin, ang = p.getBaseVelocity(obj.body, physicsClientId=self.client)
            if np.linalg.norm(lin) > speed or np.linalg.norm(ang) > spin:
                return False
        return True

    def _drop(self, spec: ObjectSpec, shape: _Shape, rng: np.random.Generator) -> None:
        cid = self.client
        lay = self.layout
        jitter_xy = rng.uniform(-0.003, 0.003, size=2)
        tilt = np.radians(rng.uniform(-2.0, 2.0, size=2))
        yaw = math.radians(spec.yaw)
        hx, hy, hz = shape.half_extents
        if shape.round_footprint:
            ex = ey = hx
        else:
            c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
            ex, ey = hx * c + hy * s, hx * s + hy * c
        cx, cy = lay.center(spec.box)
        x = _fit(cx, spec.at[0] * lay.inner_x + jitter_xy[0], lay.inner_x / 2 - ex)
        y = _fit(cy, spec.at[1] * lay.inner_y + jitter_xy[1], lay.inner_y / 2 - ey)
        top = lay.floor_z
        for other in self.objects:
            lo, hi = p.getAABB(other.body, physicsClientId=cid)
            if lo[0] < x + ex and hi[0] > x - ex and lo[1] < y + ey and hi[1] > y - ey:
                top = max(top, hi[2])
        z = top + hz + 0.004 + max(ex, ey) * math.sin(max(abs(tilt[0]), abs(tilt[1])))
        orientation = p.getQuaternionFromEuler((float(tilt[0]), float(tilt[1]), yaw))
        mass = float(np.clip(DENSITY * shape.volume, *MASS_RANGE))
        body = p.createMultiBody(
            mass, shape.collision, shape.visual, (x, y, z), orientation, physicsClientId=cid
        )
        for index, rgba, drop_texture in shape.colors:
            kwargs = {"textureUniqueId": -1} if drop_texture else {}
            p.changeVisualShape(body, -1, shapeIndex=index, rgbaColor=rgba,
                                physicsClientId=cid, **kwargs)
        p.changeDynamics(
            body, -1, lateralFriction=FRICTION, restitution=0.0,
            rollingFriction=0.002 if shape.rolls else 0.0005,
            spinningFriction=0.002, physicsClientId=cid,
        )
        p.setCollisionFilterGroupMask(body, -1, SCENE_GROUP, ALL_GROUPS, physicsClientId=cid)
        hx, hy, hz = shape.half_extents
        obj = SceneObject(spec, body, mass, (float(hx), float(hy), float(hz)))
        self.objects.append(obj)
        self._by_body[body] = obj
        self.settle(0.5, speed=0.03, spin=0.3)

    def _make_shape(self, spec: ObjectSpec) -> _Shape:
        if spec.shape == "box":
            return self._box_shape(spec)
        if spec.shape == "cylinder":
            return self._cylinder_shape(spec)
        if spec.shape == "sphere":
            return self._sphere_shape(spec)
        if spec.shape.startswith("mesh:"):
            name = spec.shape[5:]
            if name not in MESH_FILES:
                raise SimulationError(
                    f"object '{spec.id}': unknown mesh '{name}' (known: {', '.join(MESH_FILES)})"
                )
            path, rest = MESH_FILES[name]
            return self._urdf_shape(spec, os.path.join(DATA_PATH, path), rest, name in BLOCK_MESHES)
        if spec.shape.startswith("unknown:"):
            number = spec.shape[8:]
            path = os.path.join(DATA_PATH, "random_urdfs", number, f"{number}.urdf")
            if not os.path.exists(path):
                raise SimulationError(
                    f"object '{spec.id}': pybullet_data has no random_urdfs/{number}/{number}.urdf"
                )
            return self._urdf_shape(spec, path, (0.0, 0.0, 0.0), False)
        raise SimulationError(f"object '{spec.id}': unknown shape '{spec.shape}'")

    def _colors(self, spec: ObjectSpec) -> tuple[_Rgba | None, _Rgba | None]:
        if not spec.color:
            return None, None
        try:
            primary = (*PALETTE[spec.color[0]], 1.0)
            secondary = (*PALETTE[spec.color[1]], 1.0) if len(spec.color) > 1 else None
        except KeyError as exc:
            raise SimulationError(
                f"object '{spec.id}': colour {exc} is not in the palette"
            ) from None
        return primary, secondary

    def _box_shape(self, spec: ObjectSpec) -> _Shape:
        cid = self.client
        size = _require_size(spec, 3)
        half = _oriented_halves(tuple(s / 2 for s in size), spec.pose)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        primary, secondary = self._colors(spec)
        types, halves, frames = [p.GEOM_BOX], [list(half)], [[0.0, 0.0, 0.0]]
        if secondary is not None:
            # a band around the middle, across the shorter horizontal side
            hx, hy, hz = half
            if hx >= hy:
                band = [hx * BAND_SHARE, hy + SKIN, hz + SKIN]
            else:
                band = [hx + SKIN, hy * BAND_SHARE, hz + SKIN]
            types.append(p.GEOM_BOX)
            halves.append(band)
            frames.append([0.0, 0.0, 0.0])
        vis = p.createVisualShapeArray(types, halfExtents=halves, visualFramePositions=frames,
                                       physicsClientId=cid)
        return _Shape(col, vis, _color_list(primary, secondary, len(types)), half,
                      8.0 * half[0] * half[1] * half[2])

    def _cylinder_shape(self, spec: ObjectSpec) -> _Shape:
        cid = self.client
        radius, length = _require_size(spec, 2)
        upright = spec.pose == "upright"
        # lying cylinders roll along their axis, which is the body x axis
        frame = (0.0, 0.0, 0.0, 1.0) if upright else _QUARTER_TURN_Y
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=length,
                                     collisionFrameOrientation=frame, physicsClientId=cid)
        primary, secondary = self._colors(spec)
        types, radii, lengths = [p.GEOM_CYLINDER], [radius], [length]
        positions, orientations = [[0.0, 0.0, 0.0]], [list(frame)]
        if secondary is not None:
            types.append(p.GEOM_CYLINDER)  # the label around the middle
            radii.append(radius + SKIN)
            lengths.append(length * 0.4)
            positions.append([0.0, 0.0, 0.0])
            orientations.append(list(frame))
            if upright:  # and a cap on the top, which is what the camera sees
                types.append(p.GEOM_CYLINDER)
                radii.append(radius * 0.55)
                lengths.append(2 * SKIN)
                positions.append([0.0, 0.0, length / 2 + SKIN])
                orientations.append([0.0, 0.0, 0.0, 1.0])
        n = len(types)
        vis = p.createVisualShapeArray(
            types, radii=radii, lengths=lengths, halfExtents=[[0.0] * 3] * n,
            visualFramePositions=positions, visualFrameOrientations=orientations,
            physicsClientId=cid,
        )
        half = (radius, radius, length / 2) if upright else (length / 2, radius, radius)
        return _Shape(col, vis, _color_list(primary, secondary, n), half,
                      math.pi * radius**2 * length, round_footprint=upright, rolls=not upright)

    def _sphere_shape(self, spec: ObjectSpec) -> _Shape:
        cid = self.client
        (radius,) = _require_size(spec, 1)
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=radius, physicsClientId=cid)
        primary, secondary = self._colors(spec)
        types, radii, lengths = [p.GEOM_SPHERE], [radius], [0.0]
        orientations = [[0.0, 0.0, 0.0, 1.0]]
        if secondary is not None:
            # a band around the ball: a thin disc just wider than the ball
            types.append(p.GEOM_CYLINDER)
            radii.append(radius + SKIN)
            lengths.append(radius * 0.45)
            orientations.append(list(p.getQuaternionFromEuler((0.0, math.pi / 2, 0.0))))
        n = len(types)
        vis = p.createVisualShapeArray(
            types, radii=radii, lengths=lengths, halfExtents=[[0.0] * 3] * n,
            visualFramePositions=[[0.0] * 3] * n, visualFrameOrientations=orientations,
            physicsClientId=cid,
        )
        return _Shape(col, vis, _color_list(primary, secondary, n), (radius,) * 3,
                      4.0 / 3.0 * math.pi * radius**3, round_footprint=True, rolls=True)

    def _urdf_shape(
        self, spec: ObjectSpec, path: str, rest: tuple[float, float, float], block: bool
    ) -> _Shape:
        cid = self.client
        part = read_single_link_urdf(path)
        scale = spec.scale
        rest_q = p.getQuaternionFromEuler(rest)

        def collision(offset: tuple[float, float, float]) -> int:
            pos, orn = _compose(rest_q, part.collision.xyz, part.collision.rpy, scale, offset)
            return _geometry_shape(cid, part.collision, scale, pos, orn, visual=False)

        centre, half = _measure(cid, collision((0.0, 0.0, 0.0)))
        if block:
            # blocks follow `pose` like boxes: turn the wanted axis upright, then re-measure
            turn = _turn_upright(half, spec.pose)
            if turn is not None:
                rest_q = p.multiplyTransforms((0, 0, 0), turn, (0, 0, 0), rest_q)[1]
                centre, half = _measure(cid, collision((0.0, 0.0, 0.0)))
        offset = (-centre[0], -centre[1], -centre[2])
        col = collision(offset)
        primary, secondary = self._colors(spec)
        vpos, vorn = _compose(rest_q, part.visual.xyz, part.visual.rpy, scale, offset)
        kinds = [part.visual]
        positions, orientations = [vpos], [vorn]
        if secondary is not None:
            # a label on top, where the camera sees it
            label = _Geometry("box", size=(half[0] * 0.8, half[1] * 0.8, 2 * SKIN))
            kinds.append(label)
            positions.append((0.0, 0.0, half[2] + SKIN))
            orientations.append((0.0, 0.0, 0.0, 1.0))
        vis = _visual_array(cid, kinds, scale, positions, orientations)
        colors: list[tuple[int, tuple[float, float, float, float], bool]] = []
        if primary is not None:
            colors.append((0, tuple(primary), True))  # type: ignore[arg-type]
        elif part.visual_rgba is not None:
            colors.append((0, part.visual_rgba, False))
        if secondary is not None:
            colors.append((1, tuple(secondary), True))  # type: ignore[arg-type]
        volume = 8.0 * half[0] * half[1] * half[2] * MESH_FILL
        return _Shape(col, vis, colors, half, volume, rolls=spec.shape == "mesh:soccerball")

    # --- queries ---------------------------------------------------------------------

    def object_of_body(self, body: int) -> SceneObject | None:
        return self._by_body.get(body)

    def is_porous(self, body: int) -> bool:
        obj = self._by_body.get(body)
        return obj is not None and obj.porous

    def object(self, object_id: str) -> SceneObject:
        for obj in self.objects:
            if obj.id == object_id:
                return obj
        raise KeyError(f"no object '{object_id}' in the scene")

    def object_states(self, held: set[int] | None = None) -> list[ObjectState]:
        held = held or set()
        states = []
        for obj in self.objects:
            pos, _ = p.getBasePositionAndOrientation(obj.body, physicsClientId=self.client)
            box = None if obj.body in held else self.layout.bin_at(*pos)
            states.append(ObjectState(obj.id, (float(pos[0]), float(pos[1]), float(pos[2])), box))
        return states

    @property
    def camera_model(self) -> CameraModel:
        return self._camera_model

    def capture(self) -> CameraFrame:
        """One RGB + depth frame with its ground-truth object labels."""
        cam = self._camera_model
        _, _, rgba, depth_buffer, seg = p.getCameraImage(
            cam.width, cam.height, cam.view_matrix, cam.projection_matrix,
            lightDirection=(0.35, -0.45, 1.0), shadow=1 if self.shadows else 0,
            renderer=p.ER_TINY_RENDERER, physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3].copy()
        zbuf = np.asarray(depth_buffer, dtype=np.float64).reshape(cam.height, cam.width)
        # the depth buffer is non-linear in [0, 1]; turn it into metres along the axis
        depth = (cam.far * cam.near / (cam.far - (cam.far - cam.near) * zbuf)).astype(np.float32)
        seg = np.asarray(seg, dtype=np.int64).reshape(cam.height, cam.width)
        lut = np.full(max([o.body for o in self.objects] + [0]) + 2, -1, dtype=np.int32)
        for index, obj in enumerate(self.objects):
            lut[obj.body] = index
        valid = (seg >= 0) & (seg < lut.size - 1)
        labels = np.where(valid, lut[np.clip(seg, 0, lut.size - 1)], -1).astype(np.int32)
        truth = GroundTruth(labels=labels, object_ids=tuple(o.id for o in self.objects))
        return CameraFrame(rgb=rgb, depth=depth, camera=cam, truth=truth)


# --- helpers ------------------------------------------------------------------------


def _fit(center: float, offset: float, room: float) -> float:
    """Centre + offset, moved inward just enough to keep a footprint inside the walls."""
    room = max(0.0, room - 0.002)
    return center + float(np.clip(offset, -room, room))


def _require_size(spec: ObjectSpec, length: int) -> tuple[float, ...]:
    if spec.size is None or len(spec.size) != length:
        raise SimulationError(
            f"object '{spec.id}': a {spec.shape} needs a size of {length} numbers"
        )
    return tuple(float(s) for s in spec.size)


def _oriented_halves(half: tuple[float, ...], pose: str) -> tuple[float, float, float]:
    """Half sizes with the vertical one last: lying puts the smallest dimension upright,
    upright the largest; the other two keep their order."""
    pick = int(np.argmax(half)) if pose == "upright" else int(np.argmin(half))
    rest = [h for i, h in enumerate(half) if i != pick]
    return (rest[0], rest[1], half[pick])


def _turn_upright(half: tuple[float, float, float], pose: str) -> tuple[float, ...] | None:
    """The rotation that makes the wanted axis vertical, or None when it already is."""
    pick = int(np.argmax(half)) if pose == "upright" else int(np.argmin(half))
    if pick == 2:
        return None
    if pick == 0:
        return p.getQuaternionFromEuler((0.0, math.pi / 2, 0.0))
    return p.getQuaternionFromEuler((math.pi / 2, 0.0, 0.0))


def _color_list(
    primary: tuple[float, ...] | None, secondary: tuple[float, ...] | None, count: int
) -> list[tuple[int, tuple[float, float, float, float], bool]]:
    out = []
    for index in range(count):
        rgba = primary if index == 0 or secondary is None else secondary
        if rgba is not None:
            out.append((index, tuple(rgba), False))
    return out  # type: ignore[return-value]


def _compose(
    rest_q: tuple[float, ...], xyz: tuple[float, float, float], rpy: tuple[float, float, float],
    scale: float, offset: tuple[float, float, float],
) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """A file's shape frame (scaled), turned to the rest pose and shifted by `offset`."""
    local = tuple(v * scale for v in xyz)
    pos, orn = p.multiplyTransforms((0, 0, 0), rest_q, local, p.getQuaternionFromEuler(rpy))
    return (pos[0] + offset[0], pos[1] + offset[1], pos[2] + offset[2]), orn


def _measure(cid: int, collision: int) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """Centre and half sizes of a collision shape's bounding box, in its own frame."""
    probe = p.createMultiBody(0.0, collision, -1, (0.0, 0.0, -50.0), physicsClientId=cid)
    lo, hi = p.getAABB(probe, physicsClientId=cid)
    p.removeBody(probe, physicsClientId=cid)
    # (mesh boxes include pybullet's collision margin, a millimetre or two: harmless here)
    centre = tuple((a + b) / 2 for a, b in zip(lo, hi, strict=True))
    centre = (centre[0], centre[1], centre[2] + 50.0)
    half = tuple(max(1e-4, (b - a) / 2) for a, b in zip(lo, hi, strict=True))
    return centre, half  # type: ignore[return-value]


@dataclass(frozen=True)
class _Geometry:
    kind: str  # mesh | box | sphere | cylinder
    filename: str = ""
    mesh_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: float = 0.0
    length: float = 0.0
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SingleLinkUrdf:
    visual: _Geometry
    collision: _Geometry
    visual_rgba: tuple[float, float, float, float] | None


def read_single_link_urdf(path: str) -> SingleLinkUrdf:
    """The first visual and collision geometry of a one-link URDF (pybullet_data objects)."""
    root = ET.parse(path).getroot()
    link = root.find("link")
    if link is None:
        raise SimulationError(f"{path}: no <link>")
    folder = os.path.dirname(path)

    def geometry(tag: str) -> _Geometry:
        element = link.find(tag)
        if element is None or element.find("geometry") is None:
            raise SimulationError(f"{path}: the link has no <{tag}> geometry")
        origin = element.find("origin")
        xyz = _floats(origin.get("xyz", "0 0 0")) if origin is not None else (0.0, 0.0, 0.0)
        rpy = _floats(origin.get("rpy", "0 0 0")) if origin is not None else (0.0, 0.0, 0.0)
        geo = element.find("geometry")[0]  # type: ignore[index]
        if geo.tag == "mesh":
            scale = _floats(geo.get("scale", "1 1 1"))
            return _Geometry("mesh", filename=os.path.join(folder, geo.get("filename", "")),
                             mesh_scale=scale, xyz=xyz, rpy=rpy)
        if geo.tag == "box":
            return _Geometry("box", size=_floats(geo.get("size", "0 0 0")), xyz=xyz, rpy=rpy)
        if geo.tag == "sphere":
            return _Geometry("sphere", radius=float(geo.get("radius", "0")), xyz=xyz, rpy=rpy)
        if geo.tag == "cylinder":
            return _Geometry("cylinder", radius=float(geo.get("radius", "0")),
                             length=float(geo.get("length", "0")), xyz=xyz, rpy=rpy)
        raise SimulationError(f"{path}: unsupported <{geo.tag}> geometry")

    rgba = None
    color = link.find("visual/material/color")
    if color is not None and color.get("rgba"):
        values = [float(v) for v in color.get("rgba", "").split()]
        if len(values) == 4:
            rgba = (values[0], values[1], values[2], values[3])
    return SingleLinkUrdf(geometry("visual"), geometry("collision"), rgba)


def _floats(text: str) -> tuple[float, float, float]:
    values = [float(v) for v in text.split()]
    if len(values) != 3:
        raise SimulationError(f"expected three numbers, got {text!r}")
    return (values[0], values[1], values[2])


def _geometry_shape(
    cid: int, geo: _Geometry, scale: float, pos: tuple[float, ...], orn: tuple[float, ...],
    visual: bool,
) -> int:
    create = p.createVisualShape if visual else p.createCollisionShape
    frame = (
        {"visualFramePosition": pos, "visualFrameOrientation": orn}
        if visual
        else {"collisionFramePosition": pos, "collisionFrameOrientation": orn}
    )
    if geo.kind == "mesh":
        mesh_scale = [s * scale for s in geo.mesh_scale]
        return create(p.GEOM_MESH, fileName=geo.filename, meshScale=mesh_scale,
                      physicsClientId=cid, **frame)
    if geo.kind == "box":
        half = [s * scale / 2 for s in geo.size]
        return create(p.GEOM_BOX, halfExtents=half, physicsClientId=cid, **frame)
    if geo.kind == "sphere":
        return create(p.GEOM_SPHERE, radius=geo.radius * scale, physicsClientId=cid, **frame)
    length_key = "length" if visual else "height"
    return create(p.GEOM_CYLINDER, radius=geo.radius * scale,
                  physicsClientId=cid, **{length_key: geo.length * scale}, **frame)


def _visual_array(
    cid: int, kinds: list[_Geometry], scale: float, positions: list[tuple[float, ...]],
    orientations: list[tuple[float, ...]],
) -> int:
    """One visual shape made of several parts (the model plus its decorations)."""
    types, files, mesh_scales, halves, radii, lengths = [], [], [], [], [], []
    for i, geo in enumerate(kinds):
        s = scale if i == 0 else 1.0  # decorations are sized in metres already
        types.append({"mesh": p.GEOM_MESH, "box": p.GEOM_BOX, "sphere": p.GEOM_SPHERE,
                      "cylinder": p.GEOM_CYLINDER}[geo.kind])
        files.append(geo.filename)
        mesh_scales.append([m * s for m in geo.mesh_scale])
        halves.append([v * s / 2 for v in geo.size])
        radii.append(geo.radius * s)
        lengths.append(geo.length * s)
    return p.createVisualShapeArray(
        types, halfExtents=halves, radii=radii, lengths=lengths, fileNames=files,
        meshScales=mesh_scales, visualFramePositions=[list(v) for v in positions],
        visualFrameOrientations=[list(v) for v in orientations], physicsClientId=cid,
    )
