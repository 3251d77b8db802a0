"""The typed messages plugins exchange.

Plugins never reach into each other: everything that crosses a plugin boundary is one of
these small data classes. Arrays are numpy; poses are world-frame metres and xyzw
quaternions (pybullet's convention).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

BoxCode = Literal["tl", "tr", "bl", "br"]
BOX_CODES: tuple[str, ...] = ("tl", "tr", "bl", "br")
BOX_NAMES: dict[str, str] = {
    "tl": "top left",
    "tr": "top right",
    "bl": "bottom left",
    "br": "bottom right",
}

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


# --- scenarios (format 1, see docs/scenarios.md) -------------------------------------


@dataclass(frozen=True)
class ObjectSpec:
    """One object of a scenario file, validated."""

    id: str
    shape: str  # box | cylinder | sphere | mesh:NAME | unknown:NNN
    size: tuple[float, ...] | None  # metres; None for mesh:/unknown: shapes
    scale: float  # for mesh:/unknown: shapes, 1.0 otherwise
    color: tuple[str, ...] | None  # (primary,) or (primary, secondary); None keeps the mesh look
    box: str  # tl | tr | bl | br
    at: tuple[float, float]  # (u, v) in [-0.5, 0.5]
    yaw: float = 0.0  # degrees
    pose: Literal["lying", "upright"] = "lying"
    material: Literal["rigid", "porous"] = "rigid"


@dataclass(frozen=True)
class InstructionSpec:
    text: str
    target: str
    destination: str
    answers: tuple[str, ...] = ()


@dataclass(frozen=True)
class Scenario:
    name: str
    seed: int
    objects: tuple[ObjectSpec, ...]
    instructions: tuple[InstructionSpec, ...]
    source: str = "<memory>"

    def object(self, object_id: str) -> ObjectSpec:
        for obj in self.objects:
            if obj.id == object_id:
                return obj
        raise KeyError(object_id)


# --- speech -------------------------------------------------------------------------


@dataclass(frozen=True)
class Utterance:
    """What the operator said: typed text, or audio samples (mono float32 in [-1, 1])."""

    text: str | None = None
    audio: np.ndarray | None = None
    sample_rate: int | None = None


@dataclass(frozen=True)
class Transcript:
    text: str
    confidence: float = 1.0


# --- perception ---------------------------------------------------------------------


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera: pybullet view/projection matrices plus their pixel intrinsics."""

    width: int
    height: int
    view_matrix: tuple[float, ...]  # 16 floats, column-major (pybullet)
    projection_matrix: tuple[float, ...]  # 16 floats, column-major (pybullet)
    near: float
    far: float

    def pixel_to_world(self, u: float, v: float, depth_m: float) -> np.ndarray:
        """World point seen at pixel (u, v) at metric depth (distance along the optical axis)."""
        proj = np.asarray(self.projection_matrix, dtype=float).reshape(4, 4, order="F")
        view = np.asarray(self.view_matrix, dtype=float).reshape(4, 4, order="F")
        x_ndc = (2.0 * (u + 0.5) / self.width) - 1.0
        y_ndc = 1.0 - (2.0 * (v + 0.5) / self.height)
        x_cam = x_ndc * depth_m / proj[0, 0]
        y_cam = y_ndc * depth_m / proj[1, 1]
        cam = np.array([x_cam, y_cam, -depth_m, 1.0])
        return (np.linalg.inv(view) @ cam)[:3]

    def world_to_pixel(self, point: Vec3 | np.ndarray) -> tuple[float, float]:
        proj = np.asarray(self.projection_matrix, dtype=float).reshape(4, 4, order="F")
        view = np.asarray(self.view_matrix, dtype=float).reshape(4, 4, order="F")
        clip = proj @ view @ np.array([*point, 1.0])
        ndc = clip[:3] / clip[3]
        u = (ndc[0] + 1.0) * 0.5 * self.width - 0.5
        v = (1.0 - ndc[1]) * 0.5 * self.height - 0.5
        return float(u), float(v)


@dataclass
class GroundTruth:
    """Simulator-only truth. Used for scoring and by the oracle detector, never by models."""

    labels: np.ndarray  # (H, W) int32: index into object_ids, -1 for background
    object_ids: tuple[str, ...]


@dataclass
class CameraFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the optical axis
    camera: CameraModel
    truth: GroundTruth | None = None


@dataclass(frozen=True)
class BBox:
    """Axis-aligned image box in pixels: top-left corner plus width and height."""

    x: float
    y: float
    w: float
    h: float

    @property
    def center(self) -> tuple[float, float]:
        return (self.x + self.w / 2.0, self.y + self.h / 2.0)

    def intersection(self, other: BBox) -> float:
        ix = max(0.0, min(self.x + self.w, other.x + other.w) - max(self.x, other.x))
        iy = max(0.0, min(self.y + self.h, other.y + other.h) - max(self.y, other.y))
        return ix * iy

    def iou(self, other: BBox) -> float:
        inter = self.intersection(other)
        union = self.w * self.h + other.w * other.h - inter
        return inter / union if union > 0 else 0.0

    def cover(self, other: BBox) -> float:
        """How much of the smaller of the two boxes the other covers (0 to 1): a half
        box on an object covers itself wholly within the object's box."""
        smaller = min(self.w * self.h, other.w * other.h)
        return self.intersection(other) / smaller if smaller > 0 else 0.0

    def as_list(self) -> list[float]:
        return [round(self.x, 1), round(self.y, 1), round(self.w, 1), round(self.h, 1)]


@dataclass(frozen=True)
class Detection:
    box: BBox
    score: float  # objectness in [0, 1]
    truth_id: str | None = None  # set only by ground-truth detectors (the oracle)


@dataclass(frozen=True)
class Grounding:
    """Scores of one or more sentences: one per detection (same order) and one per box."""

    object_scores: tuple[float, ...]
    destination_scores: dict[str, float]


# --- robot and planning -------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    position: Vec3
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class BinGeometry:
    """One open box of the workspace, world frame."""

    code: str
    center: Vec3  # centre of the inside floor
    inner_size: tuple[float, float]  # inside x, y extent in metres
    wall_height: float
    wall_thickness: float


@dataclass(frozen=True)
class RobotModel:
    """What a planner needs to plan for a robot without touching the backend.

    `tool_link` is the suction cup's face; its +z axis points out of the cup, so a
    top-down pick has the tool z axis along world -z.
    """

    name: str
    urdf_path: str
    base_pose: Pose
    joint_names: tuple[str, ...]
    lower_limits: tuple[float, ...]
    upper_limits: tuple[float, ...]
    home: tuple[float, ...]
    tool_link: str
    max_joint_speed: float = 1.0  # rad/s (or m/s for prismatic joints)
    cup_radius: float = 0.015
    # How uneven (bellows stroke) and how steep a surface the cup still seals on.
    cup_compliance_m: float = 0.008
    cup_max_tilt_deg: float = 30.0


@dataclass(frozen=True)
class RobotDescription:
    robot: RobotModel
    bins: tuple[BinGeometry, ...]
    table_height: float = 0.0

    def bin(self, code: str) -> BinGeometry:
        for b in self.bins:
            if b.code == code:
                return b
        raise KeyError(code)


@dataclass(frozen=True)
class Trajectory:
    """A named joint-space path, waypoints in the order of RobotModel.joint_names."""

    name: str
    waypoints: np.ndarray  # (N, n_joints)
    linear: bool = False  # a straight tool-space segment (approach/retreat)

    def reversed(self) -> Trajectory:
        """The same path travelled backwards (for retracing a motion)."""
        return Trajectory(f"{self.name}_back", self.waypoints[::-1].copy(), self.linear)


@dataclass(frozen=True)
class PlanRequest:
    description: RobotDescription
    frame: CameraFrame
    target: Detection
    destination: str
    start: tuple[float, ...]  # current joint positions


@dataclass(frozen=True)
class PickPlacePlan:
    pick_pose: Pose
    place_pose: Pose
    pick: tuple[Trajectory, ...]  # start -> above target -> down to contact
    lift: tuple[Trajectory, ...]  # contact -> above target
    place: tuple[Trajectory, ...]  # above target -> above destination -> release height
    retreat: tuple[Trajectory, ...]  # release height -> home


@dataclass(frozen=True)
class PressureReading:
    kpa: float  # gauge pressure at the cup: 0 is atmosphere, negative is vacuum
    vacuum_on: bool
    note: str = ""  # what a simulator knows about the seal ("the lip spans several bodies")


@dataclass(frozen=True)
class ObjectState:
    id: str
    position: Vec3
    box: str | None  # the box it rests in, or None (outside every box, or still held)


class PlanningFailed(Exception):
    """Raised by a planner that cannot find a plan; the machine reports and listens again."""


class CancelToken:
    """Thread-safe abort flag handed to blocking plugin calls so they can stop early."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.reason = ""

    def cancel(self, reason: str = "abort requested") -> None:
        self.reason = reason
        self._event.set()

    def clear(self) -> None:
        self.reason = ""
        self._event.clear()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()


@dataclass
class CandidateView:
    """What a feedback plugin shows when the robot asks: the frame and the candidates."""

    frame: CameraFrame
    detections: list[Detection] = field(default_factory=list)
    highlighted: list[int] = field(default_factory=list)
    question: str = ""
