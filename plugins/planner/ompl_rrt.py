"""The `ompl` planner: pick and place poses from depth, OMPL RRTConnect for transit motions.

How a plan is made (docs/planner.md has the long version):

1. Perception. The depth frame is deprojected into world points. In the target's image box
   the target is the surface (split from others at depth steps) that lies inside the box
   and fills it best; on it the planner predicts where the cup would seal (the lip's reach
   below the first contact, the surface tilt under the lip) and takes the best place by
   seal margin, room from the edges and nearness to the middle, the least bad one when
   none is predicted to seal. The object's height is its top minus the lowest surface around.
2. Collision world, in the planner's own pybullet DIRECT client: the table, the boxes' walls
   and floors from the robot description, and the clutter seen in depth as boxes standing on
   a coarse height map. The target's cells are cleared from the map once it is picked.
3. Poses. The cup points straight down. IK (damped least squares on pybullet's Jacobian,
   yaw left free) is tried from several seeds; the yaw that is reachable, collision-free and
   closest to the start wins. The release spot is the lowest place of the destination box
   far enough from its walls; the cup stops `release_height_m` above the pile plus the
   object's height, so the object drops a few centimetres.
4. Motions. Straight tool-space lines (1 cm IK steps seeded with the previous solution) go
   down to the pick pose plus an overtravel, up again, and down/up at the release spot.
   RRTConnect in joint space, simplified by OMPL, joins them: start -> pre-grasp, lifted
   -> pre-place while carrying the object (a box under the cup), and back home.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from orchestrator.hookspecs import hookimpl
from orchestrator.options import reject_unknown
from orchestrator.types import (
    BinGeometry,
    CameraFrame,
    PickPlacePlan,
    PlanningFailed,
    PlanRequest,
    Pose,
    RobotDescription,
    RobotModel,
    Trajectory,
)

DEFAULT_OPTIONS: dict[str, float | int] = {
    "planning_time_s": 1.0,  # time limit of each RRTConnect query
    "seed": 0,  # seeds OMPL's sampler and the IK restarts: same seed, same plan
    "approach_height_m": 0.10,  # pre-grasp / pre-place height above the pick / release pose
    "overtravel_m": 0.015,  # the approach ends this far below the seen surface
    "collision_margin_m": 0.01,  # clearance kept by transit motions
    "release_height_m": 0.03,  # drop height of the object above the pile at the release spot
    "max_joint_step": 0.05,  # rad (m for prismatic joints) between consecutive waypoints
    "linear_step_m": 0.01,  # tool-space step of the straight segments
    # height spread allowed under the cup; by default the robot's cup compliance
    "flat_tolerance_m": 0.008,
    "edge_margin_m": 0.003,  # flat ring kept around the cup, away from edges
    # steepest surface under the cup's lip that still seals; by default the robot's
    "max_tilt_deg": 30.0,
    # the cup may lean toward a tilted surface's normal by up to this much (0: always down)
    "max_cup_tilt_deg": 35.0,
    "wall_clearance_m": 0.02,  # gap kept between the released object and the box walls
    "heightmap_cell_m": 0.01,  # cell size of the clutter height map
}
_NON_NEGATIVE = {"seed", "overtravel_m", "edge_margin_m", "wall_clearance_m", "max_cup_tilt_deg"}

_IK_POSITION_TOL = 1e-3  # m
_IK_ANGLE_TOL = 0.01  # rad
_IK_SEEDS = 8  # start, home, then random configurations
_GOOD_ENOUGH = 3  # valid lines found before the search for a better yaw stops
_MAX_IK_JUMP = 0.35  # rad (m) a joint may move between two 1 cm steps of a straight line
_CLUTTER_MIN_HEIGHT = 0.008  # m above the known world that counts as clutter
_HEIGHT_QUANTUM = 0.005  # clutter heights are rounded up to this
_DEPTH_STEP_M = 0.012  # a height step this large between neighbouring pixels parts objects
_SHAPES_PER_BODY = 16  # pybullet's limit on the children of one compound shape
_TILE_M = 0.1  # obstacle boxes are grouped into bodies by tiles of this size
_RRT_ATTEMPTS = 3


def _check_options(options: dict) -> dict[str, float | int]:
    merged = dict(DEFAULT_OPTIONS)
    reject_unknown("planner 'ompl'", options, DEFAULT_OPTIONS)
    for key, value in (options or {}).items():
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"planner 'ompl': option '{key}' must be a number, got {value!r}")
        if key == "seed" and (not float(value).is_integer() or value < 0):
            raise ValueError(f"planner 'ompl': option 'seed' must be an integer >= 0, got {value}")
        if key in _NON_NEGATIVE and value < 0 or key not in _NON_NEGATIVE and value <= 0:
            rule = ">= 0" if key in _NON_NEGATIVE else "> 0"
            raise ValueError(f"planner 'ompl': option '{key}' must be {rule}, got {value}")
        merged[key] = int(value) if key == "seed" else float(value)
    return merged


# --- small geometry helpers ----------------------------------------------------------


def _quat_matrix(quat: Sequence[float]) -> np.ndarray:
    return np.asarray(pb.getMatrixFromQuaternion(quat), dtype=float).reshape(3, 3)


def _matrix_quat(rot: np.ndarray) -> tuple[float, float, float, float]:
    """xyzw quaternion of a rotation matrix (Shepperd's method, numerically safe branch)."""
    m = rot
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (
            (m[2, 1] - m[1, 2]) / s,
            (m[0, 2] - m[2, 0]) / s,
            (m[1, 0] - m[0, 1]) / s,
            0.25 * s,
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s)
    norm = math.sqrt(sum(c * c for c in q))
    return tuple(float(c / norm) for c in q)  # type: ignore[return-value]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross without its per-call overhead (the IK loop calls it thousands of times)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _tool_rotation(z_axis: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """A tool rotation with z along `z_axis` and x as close as possible to `x_hint`."""
    z = np.asarray(z_axis, dtype=float) / np.linalg.norm(z_axis)
    x = np.asarray(x_hint, dtype=float) - z * float(np.dot(x_hint, z))
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0]) - z * z[0]
        if np.linalg.norm(x) < 1e-6:
            x = np.array([0.0, 1.0, 0.0]) - z * z[1]
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _densify(waypoints: np.ndarray, max_step: float) -> np.ndarray:
    """Insert joint-space points so no joint moves more than `max_step` between two waypoints."""
    out = [waypoints[0]]
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        count = max(1, math.ceil(float(np.max(np.abs(b - a))) / max_step - 1e-9))
        for k in range(1, count + 1):
            out.append(a + (b - a) * (k / count))
    return np.asarray(out, dtype=float)


# --- perception ----------------------------------------------------------------------


def _deproject(frame: CameraFrame) -> tuple[np.ndarray, np.ndarray]:
    """World points (H, W, 3) of every pixel and the mask of pixels with usable depth.

    Same pinhole model as CameraModel.pixel_to_world, vectorised.
    """
    cam = frame.camera
    depth = np.asarray(frame.depth, dtype=float)
    if depth.shape != (cam.height, cam.width):
        raise PlanningFailed(
            f"depth image is {depth.shape[1]}x{depth.shape[0]} but the camera model says "
            f"{cam.width}x{cam.height}"
        )
    proj = np.asarray(cam.projection_matrix, dtype=float).reshape(4, 4, order="F")
    inv_view = np.linalg.inv(np.asarray(cam.view_matrix, dtype=float).reshape(4, 4, order="F"))
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > cam.near * 1.001) & (depth < cam.far * 0.999)
    d = np.where(valid, depth, 0.0)
    x_ndc = 2.0 * (np.arange(cam.width) + 0.5) / cam.width - 1.0
    y_ndc = 1.0 - 2.0 * (np.arange(cam.height) + 0.5) / cam.height
    x_cam = x_ndc[None, :] * d / proj[0, 0]
    y_cam = y_ndc[:, None] * d / proj[1, 1]
    points = (
        x_cam[..., None] * inv_view[:3, 0]
        + y_cam[..., None] * inv_view[:3, 1]
        - d[..., None] * inv_view[:3, 2]
        + inv_view[:3, 3]
    )
    return points, valid


def _static_top(desc: RobotDescription, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height of the known world (table, box floors and walls) at world points x, y."""
    top = np.full(np.shape(x), desc.table_height, dtype=float)
    for b in desc.bins:
        cx, cy, floor = b.center
        hx, hy = b.inner_size[0] / 2.0, b.inner_size[1] / 2.0
        t = b.wall_thickness
        inner = (np.abs(x - cx) <= hx) & (np.abs(y - cy) <= hy)
        outer = (np.abs(x - cx) <= hx + t) & (np.abs(y - cy) <= hy + t)
        top = np.where(outer & ~inner, np.maximum(top, floor + b.wall_height), top)
        top = np.where(inner, np.maximum(top, floor), top)
    return top


@dataclass
class _HeightMap:
    """Max seen height per grid cell over the workspace, plus the known world's height."""

    x0: float
    y0: float
    cell: float
    seen: np.ndarray  # (ny, nx) highest world z seen in the cell
    static: np.ndarray  # (ny, nx) height of the table / box floors / walls there

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ix = np.floor((np.asarray(x) - self.x0) / self.cell).astype(int)
        iy = np.floor((np.asarray(y) - self.y0) / self.cell).astype(int)
        return np.clip(iy, 0, self.seen.shape[0] - 1), np.clip(ix, 0, self.seen.shape[1] - 1)

    def centers(self) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.seen.shape
        xs = self.x0 + (np.arange(nx) + 0.5) * self.cell
        ys = self.y0 + (np.arange(ny) + 0.5) * self.cell
        return np.meshgrid(xs, ys)


def _height_map(
    desc: RobotDescription, points: np.ndarray, valid: np.ndarray, cell: float
) -> _HeightMap:
    xyz = points[valid]
    if len(xyz) == 0:
        raise PlanningFailed("the depth image has no valid pixel")
    lo = np.maximum(xyz[:, :2].min(axis=0), -3.0)
    hi = np.minimum(xyz[:, :2].max(axis=0), 3.0)
    nx = max(1, int(math.ceil((hi[0] - lo[0]) / cell)) + 1)
    ny = max(1, int(math.ceil((hi[1] - lo[1]) / cell)) + 1)
    grid = _HeightMap(float(lo[0]), float(lo[1]), cell, np.empty(0), np.empty(0))
    grid.seen = np.full((ny, nx), -np.inf)
    iy, ix = grid.cell_of(xyz[:, 0], xyz[:, 1])
    np.maximum.at(grid.seen, (iy, ix), xyz[:, 2])
    # Cells hidden behind tall things get the height of their neighbours (the safe guess).
    for _ in range(3):
        empty = ~np.isfinite(grid.seen)
        if not empty.any():
            break
        grown = cv2.dilate(np.where(empty, -1e3, grid.seen).astype(np.float32), np.ones((3, 3)))
        grid.seen = np.where(empty & (grown > -1e2), grown.astype(float), grid.seen)
    xs, ys = grid.centers()
    # A cell touching a wall counts as wall, so wall pixels never turn into clutter.
    half = cell / 2.0
    grid.static = np.max(
        [_static_top(desc, xs + dx, ys + dy) for dx in (-half, 0, half) for dy in (-half, 0, half)],
        axis=0,
    )
    grid.seen = np.where(np.isfinite(grid.seen), grid.seen, grid.static)
    return grid


def _clutter_boxes(grid: _HeightMap, heights: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes (centre, half extents) standing on the known world up to the seen height.

    A cell is clutter when anything in it rises above the known world, and its box fills the
    whole cell, so the boxes cover every seen object. Runs of cells with the same rounded
    height merge along rows, and equal runs of consecutive rows merge into rectangles.
    """
    occupied = heights - grid.static > _CLUTTER_MIN_HEIGHT
    top = np.ceil(heights / _HEIGHT_QUANTUM) * _HEIGHT_QUANTUM
    rects: list[tuple[int, int, int, int, float, float]] = []  # ix0, ix1, iy0, iy1, z0, z1
    open_runs: dict[tuple[int, int, float, float], int] = {}
    ny, nx = heights.shape
    for iy in range(ny + 1):
        runs = set()
        if iy < ny:
            row_occ, row_top, row_bot = occupied[iy], top[iy], grid.static[iy]
            ix = 0
            while ix < nx:
                if not row_occ[ix]:
                    ix += 1
                    continue
                end = ix + 1
                while (
                    end < nx
                    and row_occ[end]
                    and row_top[end] == row_top[ix]
                    and row_bot[end] == row_bot[ix]
                ):
                    end += 1
                runs.add((ix, end, float(row_bot[ix]), float(row_top[ix])))
                ix = end
        for key in [k for k in open_runs if k not in runs]:
            rects.append((key[0], key[1], open_runs.pop(key), iy, key[2], key[3]))
        for key in runs:
            open_runs.setdefault(key, iy)
    boxes = []
    c = grid.cell
    for ix0, ix1, iy0, iy1, z0, z1 in sorted(rects):
        lo = np.array([grid.x0 + ix0 * c, grid.y0 + iy0 * c, z0])
        hi = np.array([grid.x0 + ix1 * c, grid.y0 + iy1 * c, z1])
        boxes.append(((lo + hi) / 2.0, (hi - lo) / 2.0))
    return boxes


@dataclass
class _Target:
    pick_point: np.ndarray  # cup face on the top surface
    axis: np.ndarray  # unit vector out of the surface: the cup points along minus it
    height: float  # estimated object height
    footprint_lo: np.ndarray  # world xy of the seen top part of the object
    footprint_hi: np.ndarray
    cells: tuple[np.ndarray, np.ndarray]  # height map cells the object occupies
    base_z: float  # surface the object rests on


def _support_floor(desc: RobotDescription, xy: np.ndarray) -> float:
    for b in desc.bins:
        if abs(xy[0] - b.center[0]) <= b.inner_size[0] / 2 and (
            abs(xy[1] - b.center[1]) <= b.inner_size[1] / 2
        ):
            return float(b.center[2])
    return float(desc.table_height)


def _target_pixels(
    desc: RobotDescription, points: np.ndarray, valid: np.ndarray, in_box: np.ndarray
) -> tuple[np.ndarray, tuple[float, float]]:
    """Which pixels of a crop around the detection box are the target, and their centroid.

    Without a mask the box also shows the floor, neighbours poking in at its corners and
    objects lying on the target. Pixels above the known world split into surfaces at depth
    steps; the target is the surface that lies inside the box and fills it best (objects
    reaching in from outside do not lie inside it).
    """
    z = points[..., 2]
    raised = valid & (z - _static_top(desc, points[..., 0], points[..., 1]) > _CLUTTER_MIN_HEIGHT)
    z32 = np.where(valid, z, 0.0).astype(np.float32)
    ring = np.ones((3, 3), np.uint8)
    step = cv2.dilate(z32, ring) - cv2.erode(z32, ring)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(
        (raised & (step < _DEPTH_STEP_M)).astype(np.uint8), connectivity=4
    )
    rows, cols = np.nonzero(in_box)
    bx0, by0, bx1, by1 = cols.min(), rows.min(), cols.max() + 1, rows.max() + 1
    best, best_score = 0, 0.0
    for i in range(1, count):
        left, top, width, height, area = stats[i]
        if area < 10:
            continue
        inter_w = max(0, min(left + width, bx1) - max(left, bx0))
        inter_h = max(0, min(top + height, by1) - max(top, by0))
        inter = inter_w * inter_h
        iou = inter / (width * height + (bx1 - bx0) * (by1 - by0) - inter)
        inside_share = float(np.count_nonzero(in_box[labels == i])) / area
        if iou * inside_share > best_score:
            best, best_score = i, iou * inside_share
    if best == 0:  # nothing stands out above the known world: a flat sheet, say
        return valid & in_box, ((bx0 + bx1 - 1) / 2.0, (by0 + by1 - 1) / 2.0)
    return (labels == best) & in_box, (float(centroids[best][0]), float(centroids[best][1]))


_RIM_SAMPLES = 16  # points on the cup's lip where the seal is predicted (yaw is free)
_SMOOTH_M = 0.003  # depth is smoothed over this scale before the surface normal is taken


@dataclass
class _Patch:
    row: int
    col: int
    contact: float  # how far along `axis` above the seen surface the cup meets it first
    seal: float  # predicted seal badness: <= 1 seals (worst of gap / compliance, tilt / limit)
    reason: str  # what limits the seal there
    axis: np.ndarray  # approach axis, out of the surface (world +z for a cup pointing down)


_CUP_TILT_STEP_DEG = 5.0  # cup directions are quantised to this many degrees
_LEAN_GAIN = 0.1  # seal badness a leaning cup must gain over a vertical one to be chosen


def _cup_directions(
    normals: np.ndarray, mask: np.ndarray, max_cup_tilt_deg: float
) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Per pixel, the id of the cup axis nearest its surface normal clamped to
    `max_cup_tilt_deg` from vertical (0: vertical), and each id's unit axis.

    Axes lie on rings `_CUP_TILT_STEP_DEG` apart in tilt, with about as many degrees between
    neighbours on a ring, so nearby pixels share an axis and each is evaluated once.
    """
    tilt = np.degrees(np.arccos(np.clip(normals[..., 2], -1.0, 1.0)))
    tilt = np.minimum(tilt, max_cup_tilt_deg)
    ring = np.rint(tilt / _CUP_TILT_STEP_DEG).astype(int)
    ring = np.minimum(ring, int(max_cup_tilt_deg // _CUP_TILT_STEP_DEG))
    per_ring = np.maximum(1, np.rint(2.0 * math.pi * ring).astype(int))
    azimuth = np.arctan2(normals[..., 1], normals[..., 0]) % (2.0 * math.pi)
    slot = np.rint(azimuth / (2.0 * math.pi) * per_ring).astype(int) % per_ring
    ids = np.where(mask & (ring > 0), ring * 1000 + slot, 0)
    axes: dict[int, np.ndarray] = {}
    for key in np.unique(ids):
        k, j = divmod(int(key), 1000)
        t = math.radians(k * _CUP_TILT_STEP_DEG)
        a = 2.0 * math.pi * j / max(1, round(2.0 * math.pi * k))
        axes[int(key)] = np.array(
            [math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)]
        )
    return ids, axes


def _seal_along(
    axis: np.ndarray,
    raw_z: np.ndarray,
    raw_valid: np.ndarray,
    smooth: np.ndarray,
    normals: np.ndarray,
    mask: np.ndarray,
    metres_per_px: float,
    cup_radius: float,
    body_radius: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The seal predicted at every pixel for a cup approaching along -`axis`.

    Heights are measured along `axis` and the cup's body and lip are circles in the plane
    across it, seen from above as ellipses. Returns whether the whole lip is on the target,
    the worst lip gap below the first contact (m), the steepest surface under the lip
    relative to the axis (degrees), the first contact's height along the axis and the
    seen surface's.
    """
    h, w = raw_z.shape
    rows_i, cols_i = np.indices((h, w))
    # World x is image right, world y image up.
    across = axis[0] * cols_i * metres_per_px - axis[1] * rows_i * metres_per_px
    raw_s = across + axis[2] * raw_z
    smooth_s = across + axis[2] * smooth
    vertical = axis[2] > 1.0 - 1e-9
    body_px = max(1, int(math.ceil(body_radius / metres_per_px)))
    if vertical:
        body = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * body_px + 1, 2 * body_px + 1))
    else:
        dr, dc = np.mgrid[-body_px : body_px + 1, -body_px : body_px + 1]
        dx, dy = dc * metres_per_px, -dr * metres_per_px
        dz = -(axis[0] * dx + axis[1] * dy) / axis[2]  # the offset lies across the axis
        body = (dx * dx + dy * dy + dz * dz <= (body_radius + 0.5 * metres_per_px) ** 2)
        body = body.astype(np.uint8)
    first_contact = cv2.dilate(np.where(raw_valid, raw_s, -1e3).astype(np.float32), body)
    facing = np.degrees(np.arccos(np.clip(normals @ axis, -1.0, 1.0)))
    rot = _tool_rotation(axis, np.array([1.0, 0.0, 0.0]))
    lip_px = cup_radius / metres_per_px
    pad = int(math.ceil(lip_px)) + 1
    mask_p = np.pad(mask, pad, constant_values=False)
    smooth_p = np.pad(smooth_s, pad, constant_values=-1e3)
    facing_p = np.pad(facing, pad, constant_values=90.0)
    on_target = mask.copy()
    worst_gap = first_contact - smooth_s
    worst_tilt = facing.copy()
    for angle in np.linspace(0.0, 2.0 * math.pi, _RIM_SAMPLES, endpoint=False):
        if vertical:
            dr = int(round(lip_px * math.sin(angle)))
            dc = int(round(lip_px * math.cos(angle)))
        else:
            offset = cup_radius * (math.cos(angle) * rot[:, 0] + math.sin(angle) * rot[:, 1])
            dr = int(round(-offset[1] / metres_per_px))
            dc = int(round(offset[0] / metres_per_px))
        rows = slice(pad + dr, pad + dr + h)
        cols = slice(pad + dc, pad + dc + w)
        on_target &= mask_p[rows, cols]
        worst_gap = np.maximum(worst_gap, first_contact - smooth_p[rows, cols])
        worst_tilt = np.maximum(worst_tilt, facing_p[rows, cols])
    return on_target, worst_gap, worst_tilt, first_contact, raw_s


def _choose_patch(
    crop_z: np.ndarray,
    crop_valid: np.ndarray,
    target: np.ndarray,
    centre: tuple[float, float],
    metres_per_px: float,
    cup_radius: float,
    body_radius: float,
    compliance: float,
    max_tilt_deg: float,
    max_cup_tilt_deg: float = 0.0,
) -> _Patch | None:
    """The best place and direction for the cup on the target's seen surface, or None when
    no place has the whole lip on the target.

    The seal is predicted as the cup will meet the surface: the guarded approach stops where
    the cup's face first touches anything under its body (`body_radius`), neighbours
    included; from there the lip must reach every point of its circle within the bellows'
    `compliance`, on a surface no steeper than `max_tilt_deg` relative to the cup, all on
    the target. The cup points straight down, or along minus the smoothed surface normal
    (at most `max_cup_tilt_deg` from vertical) where that predicts a better seal. Among the
    places predicted to seal, the best keeps the largest seal margin, stays away from the
    target's edges and near its middle; when none is predicted to seal, the least bad one
    is returned and the pressure check decides.
    """
    h, w = crop_z.shape
    mask = target & crop_valid
    if not mask.any():
        return None
    # Heights smoothed over the target alone (normalised convolution): neither the depth
    # steps at its rim nor the neighbours bend the normals, and pixel noise averages out.
    sigma = max(0.8, _SMOOTH_M / metres_per_px)
    weight = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)
    summed = cv2.GaussianBlur(np.where(mask, crop_z, 0.0).astype(np.float32), (0, 0), sigma)
    smooth = (summed / np.maximum(weight, 1e-6)).astype(float)
    grad_y, grad_x = np.gradient(smooth, metres_per_px)
    # Rows run down the image, world y up it.
    normals = np.stack([-grad_x, grad_y, np.ones_like(smooth)], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)

    def evaluate(axis: np.ndarray) -> tuple[np.ndarray, ...]:
        on, gap, tilt, first, seen = _seal_along(
            axis, crop_z, crop_valid, smooth, normals, mask, metres_per_px, cup_radius,
            body_radius,
        )
        return on, gap / compliance, tilt / max_tilt_deg, first - seen

    up = np.array([0.0, 0.0, 1.0])
    on_target, gap_share, tilt_share, contact = evaluate(up)
    seal = np.maximum(gap_share, tilt_share)
    axis_id = np.zeros((h, w), dtype=int)
    axes = {0: up}
    if max_cup_tilt_deg > 0.0:
        ids, axes = _cup_directions(normals, mask, max_cup_tilt_deg)
        axes[0] = up
        for key, axis in axes.items():
            if key == 0:
                continue
            on, gap_t, tilt_t, contact_t = evaluate(axis)
            seal_t = np.maximum(gap_t, tilt_t)
            # Leaning costs reach and clearance: only where it seals clearly better.
            better = (ids == key) & on & (
                ~on_target | (seal_t + _LEAN_GAIN < seal)
            )
            on_target = np.where(better, True, on_target)
            seal = np.where(better, seal_t, seal)
            gap_share = np.where(better, gap_t, gap_share)
            tilt_share = np.where(better, tilt_t, tilt_share)
            contact = np.where(better, contact_t, contact)
            axis_id = np.where(better, key, axis_id)
    if not on_target.any():
        return None
    # Room between the lip and the target's edge, and distance from its middle, in metres.
    inside = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    edge_room = inside * metres_per_px - cup_radius
    rows_i, cols_i = np.indices((h, w))
    off_centre = np.hypot(cols_i - centre[0], rows_i - centre[1]) * metres_per_px
    cost = (
        seal
        + 0.5 * np.clip(1.0 - edge_room / 0.01, 0.0, 1.0)  # within 1 cm of an edge
        + 0.5 * np.clip(off_centre / 0.05, 0.0, 2.0)  # per 5 cm from the middle
    )
    sealing = on_target & (seal <= 1.0)
    if sealing.any():
        cost = np.where(sealing, cost, np.inf)
    else:
        cost = np.where(on_target, seal + 0.1 * np.clip(off_centre / 0.05, 0.0, 2.0), np.inf)
    r, c = np.unravel_index(int(np.argmin(cost)), cost.shape)
    reason = "lip gap" if gap_share[r, c] >= tilt_share[r, c] else "surface tilt"
    return _Patch(
        int(r), int(c), float(contact[r, c]), float(seal[r, c]), reason,
        axes[int(axis_id[r, c])].copy(),
    )


def _find_target(
    request: PlanRequest,
    points: np.ndarray,
    valid: np.ndarray,
    grid: _HeightMap,
    options: dict[str, float | int],
) -> _Target:
    cam = request.frame.camera
    box = request.target.box
    x0, y0 = max(0, int(math.floor(box.x))), max(0, int(math.floor(box.y)))
    x1 = min(cam.width, int(math.ceil(box.x + box.w)))
    y1 = min(cam.height, int(math.ceil(box.y + box.h)))
    where = f"target box {box.as_list()}"
    if x1 <= x0 or y1 <= y0:
        raise PlanningFailed(f"{where} lies outside the {cam.width}x{cam.height} image")
    box_valid = valid[y0:y1, x0:x1]
    if box_valid.sum() < max(4, 0.05 * box_valid.size):
        raise PlanningFailed(
            f"{where} has no valid depth ({int(box_valid.sum())} of {box_valid.size} pixels)"
        )
    z = points[..., 2]
    box_z = z[y0:y1, x0:x1][box_valid]
    depth = np.asarray(request.frame.depth, dtype=float)
    proj = np.asarray(cam.projection_matrix, dtype=float).reshape(4, 4, order="F")
    typical_depth = float(np.median(depth[y0:y1, x0:x1][box_valid]))
    metres_per_px = typical_depth * 2.0 / min(cam.width * proj[0, 0], cam.height * proj[1, 1])
    cup_radius = request.description.robot.cup_radius
    radius_px = max(1, int(math.ceil((cup_radius + options["edge_margin_m"]) / metres_per_px)))

    # Where the cup can go: the target's surface around the box, with room for the cup.
    body_radius = cup_radius + float(options["edge_margin_m"])
    pad = radius_px + 2
    cx0, cy0 = max(0, x0 - pad), max(0, y0 - pad)
    cx1, cy1 = min(cam.width, x1 + pad), min(cam.height, y1 + pad)
    crop_z, crop_valid = z[cy0:cy1, cx0:cx1], valid[cy0:cy1, cx0:cx1]
    crop_pts = points[cy0:cy1, cx0:cx1]
    in_box = np.zeros(crop_z.shape, dtype=bool)
    in_box[y0 - cy0 : y1 - cy0, x0 - cx0 : x1 - cx0] = True
    target_px, centre = _target_pixels(request.description, crop_pts, crop_valid, in_box)
    patch = _choose_patch(
        crop_z,
        crop_valid,
        target_px,
        centre,
        metres_per_px,
        cup_radius,
        body_radius,
        float(options["flat_tolerance_m"]),
        float(options["max_tilt_deg"]),
        float(options["max_cup_tilt_deg"]),
    )
    if patch is None:
        raise PlanningFailed(
            f"{where}: no flat patch on top of the target fits the cup: no place has the "
            f"whole lip (radius {cup_radius * 1000:.0f} mm) on the target's seen surface"
        )
    r, c = patch.row, patch.col
    # The cup face's centre at the first contact, on the approach axis through the patch.
    pick = points[cy0 + r, cx0 + c] + patch.contact * patch.axis
    surface_z = float(pick[2])

    # What the object stands on: the lowest surfaces just around and inside its box.
    ring = np.zeros(valid.shape, dtype=bool)
    ring[cy0:cy1, cx0:cx1] = True
    ring[y0:y1, x0:x1] = False
    ring &= valid
    lows = [float(np.percentile(box_z, 5))]
    if ring.any():
        lows.append(float(np.percentile(z[ring], 10)))
    base_z = max(min(lows), _support_floor(request.description, pick[:2]))
    height = max(surface_z - base_z, 0.01)
    xy = crop_pts[target_px][:, :2]
    # Depth steps at the object's rim are not part of its surface: grow it by two pixels.
    footprint_lo = xy.min(axis=0) - 2 * metres_per_px
    footprint_hi = xy.max(axis=0) + 2 * metres_per_px
    # The object's cells, rim included, are cleared from the map once it is lifted.
    # (Not what stands higher next to it, or leans over it.)
    rim = cv2.dilate(target_px.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    # A leaning cup's face is lower than the high side of the surface it sits on.
    lean_rise = cup_radius * math.sqrt(max(0.0, 1.0 - float(patch.axis[2]) ** 2))
    rim &= in_box & crop_valid & (
        crop_z <= surface_z + lean_rise + options["flat_tolerance_m"]
    )
    rim_xy = crop_pts[rim][:, :2]
    mask = np.zeros(grid.seen.shape, dtype=bool)
    mask[grid.cell_of(rim_xy[:, 0], rim_xy[:, 1])] = True
    return _Target(pick, patch.axis, height, footprint_lo, footprint_hi, np.nonzero(mask), base_z)


def _place_spot(
    grid: _HeightMap, heights: np.ndarray, dest: BinGeometry, reach: float, clearance: float
) -> tuple[np.ndarray, float]:
    """Where to release: the lowest spot of `dest` whose disc of radius `reach` (the carried
    object around the cup) keeps `clearance` from the walls; returns the cup xy and the
    highest thing under that disc."""
    cx, cy, floor = dest.center
    hx, hy = dest.inner_size[0] / 2.0, dest.inner_size[1] / 2.0
    xs, ys = grid.centers()
    x_max, y_max = xs[0, -1] + grid.cell / 2, ys[-1, 0] + grid.cell / 2
    if not (grid.x0 <= cx - hx and cx + hx <= x_max and grid.y0 <= cy - hy and cy + hy <= y_max):
        raise PlanningFailed(f"destination box '{dest.code}' is not fully in the camera's view")
    cells = max(0, int(math.ceil(reach / grid.cell)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * cells + 1, 2 * cells + 1))
    pile = cv2.dilate(heights.astype(np.float32), disc).astype(float)
    room_x = max(0.0, hx - reach - clearance)
    room_y = max(0.0, hy - reach - clearance)
    inside = (np.abs(xs - cx) <= room_x + 1e-9) & (np.abs(ys - cy) <= room_y + 1e-9)
    distance = np.hypot(xs - cx, ys - cy)
    if not inside.any():  # too big to keep the clearance: drop it in the middle
        inside = distance <= distance.min() + 1e-9
    # Lowest pile first; among equals, nearer the middle of the box.
    score = np.where(inside, pile + 0.05 * distance, np.inf)
    iy, ix = np.unravel_index(int(np.argmin(score)), score.shape)
    return np.array([xs[iy, ix], ys[iy, ix]]), max(float(pile[iy, ix]), float(floor))


# --- the planner's own pybullet world ------------------------------------------------


class _World:
    """A pybullet DIRECT client with the robot and the obstacles of one request."""

    def __init__(self) -> None:
        self.client = pb.connect(pb.DIRECT)
        self.model: RobotModel | None = None

    def close(self) -> None:
        if self.client >= 0:
            try:
                pb.disconnect(physicsClientId=self.client)
            except pb.error:
                pass
            self.client = -1

    # robot ---------------------------------------------------------------------------

    def load(self, model: RobotModel) -> None:
        """Start a fresh simulation with the robot: every request sees the same body ids."""
        c = self.client
        pb.resetSimulation(physicsClientId=c)
        try:
            self.robot = pb.loadURDF(
                model.urdf_path,
                model.base_pose.position,
                model.base_pose.orientation,
                useFixedBase=True,
                flags=pb.URDF_USE_SELF_COLLISION,
                physicsClientId=c,
            )
        except pb.error as exc:
            raise PlanningFailed(f"cannot load robot URDF {model.urdf_path}: {exc}") from None
        self.model = model
        n = len(model.joint_names)
        sizes = {"lower_limits": model.lower_limits, "upper_limits": model.upper_limits}
        for name, seq in (*sizes.items(), ("home", model.home)):
            if len(seq) != n:
                raise PlanningFailed(
                    f"robot '{model.name}': {name} has {len(seq)} values for {n} joints"
                )
        self.lower = np.asarray(model.lower_limits, dtype=float)
        self.upper = np.asarray(model.upper_limits, dtype=float)
        joints = [
            pb.getJointInfo(self.robot, j, physicsClientId=c)
            for j in range(pb.getNumJoints(self.robot, physicsClientId=c))
        ]
        by_name = {info[1].decode(): info[0] for info in joints}
        link_by_name = {info[12].decode(): info[0] for info in joints}
        missing = [name for name in model.joint_names if name not in by_name]
        if missing:
            raise PlanningFailed(
                f"robot '{model.name}': joints {missing} are not in {model.urdf_path}"
            )
        if model.tool_link not in link_by_name:
            raise PlanningFailed(
                f"robot '{model.name}': tool link '{model.tool_link}' is not a link of "
                f"{model.urdf_path}"
            )
        self.joint_ids = [by_name[name] for name in model.joint_names]
        for jid in self.joint_ids:
            if joints[jid][2] not in (pb.JOINT_REVOLUTE, pb.JOINT_PRISMATIC):
                raise PlanningFailed(
                    f"robot '{model.name}': joint '{joints[jid][1].decode()}' is neither "
                    "revolute nor prismatic"
                )
        self.tool = link_by_name[model.tool_link]
        self.link_names = {info[0]: info[12].decode() for info in joints}
        self.link_names[-1] = "base"
        # The Jacobian wants every non-fixed joint, in index order.
        self.dofs = [info[0] for info in joints if info[2] != pb.JOINT_FIXED]
        self.dof_of = [self.dofs.index(jid) for jid in self.joint_ids]
        self.all_q = [0.0] * len(self.dofs)
        state = pb.getLinkState(self.robot, self.tool, physicsClientId=c)
        inertial_rot = _quat_matrix(state[3])
        # Jacobian points are given in the link's inertial frame; we want the link origin.
        self.tool_point = list(-inertial_rot.T @ np.asarray(state[2]))

        # Links move when a planned joint lies between them and the base; rigid groups are
        # the links welded together by fixed (or unplanned) joints.
        parent = {info[0]: info[16] for info in joints}
        planned = set(self.joint_ids)

        def group(link: int) -> int:
            while link != -1 and link not in planned:
                link = parent[link]
            return link

        self.group = {link: group(link) for link in [-1, *parent]}
        self.moving = {link for link in parent if self.group[link] != -1}
        shaped = {
            link
            for link in [-1, *parent]
            if pb.getCollisionShapeData(self.robot, link, physicsClientId=c)
        }
        self.moving &= shaped

        def adjacent(a: int, b: int) -> bool:
            ga, gb = self.group[a], self.group[b]
            if ga == gb:
                return True
            return (ga != -1 and self.group[parent[ga]] == gb) or (
                gb != -1 and self.group[parent[gb]] == ga
            )

        self.set_q(np.asarray(model.home, dtype=float))
        pairs = set()
        for a in sorted(shaped):
            for b in sorted(shaped):
                if a >= b:
                    continue
                if (
                    adjacent(a, b)
                    or (a not in self.moving and b not in self.moving)
                    # Links that touch at home are designed to (covers, cable ducts).
                    or pb.getClosestPoints(self.robot, self.robot, 0.0, a, b, physicsClientId=c)
                ):
                    pb.setCollisionFilterPair(self.robot, self.robot, a, b, 0, physicsClientId=c)
                else:
                    pairs.add((a, b))
        self.self_pairs = pairs
        # Bullet's broadphase then finds self-collisions alone: obstacles are queried
        # explicitly (with a margin) and take no part in it.
        for link in shaped:
            pb.setCollisionFilterGroupMask(self.robot, link, 1, 1, physicsClientId=c)
        # The links a held object may touch: the tool's rigid group and the one above it.
        tool_group = self.group[self.tool]
        near = {tool_group, self.group[parent[tool_group]] if tool_group != -1 else -1}
        self.held_touch_ok = {link for link in [-1, *parent] if self.group[link] in near}
        self.obstacles: dict[str, tuple[list[int], list, list]] = {}
        self._groups: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray, list, list]] = {}
        self.moving_list = sorted(self.moving)
        self.held: int | None = None
        self.held_offset = (np.zeros(3), np.eye(3))

    def set_q(self, q: np.ndarray) -> None:
        pb.resetJointStatesMultiDof(
            self.robot, self.joint_ids, [[float(v)] for v in q], physicsClientId=self.client
        )

    def tool_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.set_q(q)
        state = pb.getLinkState(
            self.robot, self.tool, computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.asarray(state[4], dtype=float), _quat_matrix(state[5])

    def jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        for i, v in zip(self.dof_of, q, strict=True):
            self.all_q[i] = float(v)
        zeros = [0.0] * len(self.dofs)
        lin, ang = pb.calculateJacobian(
            self.robot,
            self.tool,
            self.tool_point,
            self.all_q,
            zeros,
            zeros,
            physicsClientId=self.client,
        )
        return np.asarray(lin)[:, self.dof_of], np.asarray(ang)[:, self.dof_of]

    def ik(
        self,
        position: np.ndarray,
        rotation: np.ndarray,
        free_yaw: bool,
        seed: np.ndarray,
        iterations: int = 200,
    ) -> tuple[np.ndarray, float, float]:
        """Damped least squares toward the tool pose; with `free_yaw` only the tool z axis
        is constrained. Returns joints, position error (m) and angle error (rad)."""
        q = np.clip(np.asarray(seed, dtype=float), self.lower, self.upper)
        best = (math.inf, q, math.inf, math.inf)
        weight, damping = 0.3, 0.05
        for _ in range(iterations):
            pos, rot = self.tool_pose(q)
            e_pos = position - pos
            if free_yaw:
                e_rot = _cross(rot[:, 2], rotation[:, 2])
                cos = float(rot[:, 2] @ rotation[:, 2])
            else:
                e_rot = 0.5 * (
                    _cross(rot[:, 0], rotation[:, 0])
                    + _cross(rot[:, 1], rotation[:, 1])
                    + _cross(rot[:, 2], rotation[:, 2])
                )
                cos = (float(np.sum(rot * rotation)) - 1.0) / 2.0
            angle = math.acos(min(1.0, max(-1.0, cos)))
            err = float(np.linalg.norm(e_pos))
            score = err + weight * angle
            if score < best[0]:
                best = (score, q.copy(), err, angle)
            if err < _IK_POSITION_TOL and angle < _IK_ANGLE_TOL:
                break
            j_lin, j_ang = self.jacobian(q)
            if free_yaw:
                z = rot[:, 2]
                j_ang = j_ang - np.outer(z, z @ j_ang)
            if err > 0.05:
                e_pos = e_pos * (0.05 / err)
            rot_norm = float(np.linalg.norm(e_rot))
            if rot_norm > 0.3:
                e_rot = e_rot * (0.3 / rot_norm)
            jac = np.vstack([j_lin, weight * j_ang])
            error = np.concatenate([e_pos, weight * e_rot])
            dq = jac.T @ np.linalg.solve(jac @ jac.T + damping**2 * np.eye(6), error)
            q = np.clip(q + dq, self.lower, self.upper)
        return best[1], best[2], best[3]

    # obstacles -----------------------------------------------------------------------

    def add_boxes(self, label: str, boxes: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Static boxes as compound bodies of neighbouring boxes, each with its bounds kept
        so a query only asks pybullet about bodies near a link."""
        c = self.client
        tiles: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
        for centre, half in boxes:
            key = (int(math.floor(centre[0] / _TILE_M)), int(math.floor(centre[1] / _TILE_M)))
            tiles.setdefault(key, []).append((centre, half))
        bodies, lows, highs = self.obstacles.get(label, ([], [], []))
        for key in sorted(tiles):
            tile = tiles[key]
            for i in range(0, len(tile), _SHAPES_PER_BODY):
                chunk = tile[i : i + _SHAPES_PER_BODY]
                shape = pb.createCollisionShapeArray(
                    [pb.GEOM_BOX] * len(chunk),
                    halfExtents=[list(map(float, half)) for _, half in chunk],
                    collisionFramePositions=[list(map(float, centre)) for centre, _ in chunk],
                    physicsClientId=c,
                )
                body = pb.createMultiBody(0, shape, physicsClientId=c)
                pb.setCollisionFilterGroupMask(body, -1, 2, 0, physicsClientId=c)
                bodies.append(body)
                lows.append(np.min([centre - half for centre, half in chunk], axis=0))
                highs.append(np.max([centre + half for centre, half in chunk], axis=0))
        self.obstacles[label] = (bodies, lows, highs)
        self._groups.clear()

    def _group(self, against: Sequence[str]) -> tuple[np.ndarray, np.ndarray, list, list]:
        """Bounds, bodies and labels of a set of obstacle labels, stacked once per set."""
        key = tuple(against)
        if key not in self._groups:
            lows, highs, bodies, labels = [], [], [], []
            for label in key:
                if label in self.obstacles:
                    b, lo, hi = self.obstacles[label]
                    bodies += b
                    lows += lo
                    highs += hi
                    labels += [label] * len(b)
            self._groups[key] = (
                np.array(lows).reshape(-1, 3),
                np.array(highs).reshape(-1, 3),
                bodies,
                labels,
            )
        return self._groups[key]

    def add_static(self, desc: RobotDescription) -> None:
        table = (np.array([0.0, 0.0, desc.table_height - 0.05]), np.array([3.0, 3.0, 0.05]))
        self.add_boxes("table", [table])
        self.add_boxes(
            "box walls", [box for b in desc.bins for box in _bin_boxes(b, desc.table_height)]
        )

    def set_held(self, half_extents: np.ndarray) -> None:
        c = self.client
        shape = pb.createCollisionShape(
            pb.GEOM_BOX, halfExtents=list(map(float, half_extents)), physicsClientId=c
        )
        self.held = pb.createMultiBody(0, shape, basePosition=[0, 0, -10], physicsClientId=c)
        pb.setCollisionFilterGroupMask(self.held, -1, 2, 0, physicsClientId=c)

    def grip(self, q: np.ndarray, centre: np.ndarray) -> None:
        """Hold the object (axis-aligned, centred at `centre`) as the cup at q grips it."""
        pos, rot = self.tool_pose(q)
        self.held_offset = (rot.T @ (centre - pos), rot.T)

    def held_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos, rot = self.tool_pose(q)
        off_pos, off_rot = self.held_offset
        return pos + rot @ off_pos, rot @ off_rot

    # queries -------------------------------------------------------------------------

    def collision(
        self, q: np.ndarray, against: Sequence[str], margin: float, carrying: bool = False
    ) -> str | None:
        """What q hits (closer than `margin`), or None when it is free."""
        c, robot = self.client, self.robot
        self.set_q(q)
        links = self.moving_list
        lo, hi, bodies, labels = self._group(against)
        if bodies:
            bounds = np.array([pb.getAABB(robot, link, physicsClientId=c) for link in links])
            # Only links and bodies whose bounding boxes come closer than the margin go to
            # pybullet's exact (and much slower) query.
            gap = np.minimum(hi[None] - bounds[:, None, 0, :], bounds[:, None, 1, :] - lo[None])
            for i, j in zip(*np.nonzero(gap.min(axis=2) >= -margin), strict=True):
                for pt in pb.getClosestPoints(
                    robot, bodies[j], margin, linkIndexA=links[i], physicsClientId=c
                ):
                    if pt[8] < margin:
                        return f"link '{self.link_names[links[i]]}' hits the {labels[j]}"
        pb.performCollisionDetection(physicsClientId=c)
        for pt in pb.getContactPoints(robot, robot, physicsClientId=c):
            a, b = min(pt[3], pt[4]), max(pt[3], pt[4])
            if pt[8] < 0.0 and (a, b) in self.self_pairs:
                return (
                    f"link '{self.link_names[a]}' hits link '{self.link_names[b]}' (self-collision)"
                )
        if carrying and self.held is not None:
            pos, rot = self.held_pose(q)
            pb.resetBasePositionAndOrientation(
                self.held, pos.tolist(), _matrix_quat(rot), physicsClientId=c
            )
            if bodies:
                held = np.array(pb.getAABB(self.held, physicsClientId=c))
                gap = np.minimum(hi - held[0], held[1] - lo).min(axis=1)
                for j in np.nonzero(gap >= -margin)[0]:
                    if pb.getClosestPoints(self.held, bodies[j], margin, physicsClientId=c):
                        return f"the held object hits the {labels[j]}"
            for pt in pb.getClosestPoints(self.held, robot, 0.0, physicsClientId=c):
                if pt[4] not in self.held_touch_ok:
                    return f"the held object hits link '{self.link_names[pt[4]]}'"
        return None


def _bin_boxes(b: BinGeometry, table_height: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Floor slab and four walls of an open box; wall_height counts from the inside floor."""
    cx, cy, floor = b.center
    hx, hy, t = b.inner_size[0] / 2.0, b.inner_size[1] / 2.0, b.wall_thickness
    bottom = min(table_height, floor)
    top = floor + b.wall_height
    zc, zh = (bottom + top) / 2.0, (top - bottom) / 2.0
    boxes = [
        (np.array([cx - hx - t / 2, cy, zc]), np.array([t / 2, hy + t, zh])),
        (np.array([cx + hx + t / 2, cy, zc]), np.array([t / 2, hy + t, zh])),
        (np.array([cx, cy - hy - t / 2, zc]), np.array([hx, t / 2, zh])),
        (np.array([cx, cy + hy + t / 2, zc]), np.array([hx, t / 2, zh])),
    ]
    if floor - table_height > 1e-4:
        boxes.append(
            (
                np.array([cx, cy, (table_height + floor) / 2.0]),
                np.array([hx, hy, (floor - table_height) / 2.0]),
            )
        )
    return boxes


# --- OMPL ----------------------------------------------------------------------------


def _rrt_connect(
    start: np.ndarray,
    goal: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    is_valid: Callable[[np.ndarray], bool],
    time_s: float,
    resolution: float,
    seed: int,
) -> np.ndarray | None:
    """One RRTConnect query plus OMPL's path simplification; None when it found no path.

    Every OMPL object lives only inside this call, so none is left for nanobind to report as
    leaked when the interpreter exits.
    """
    n = len(start)
    # Reseeding after the first query is what makes plans repeatable (OMPL would log an
    # error about it, but its log is off).
    ou.RNG.setSeed(seed)
    space = ob.RealVectorStateSpace(n)
    bounds = ob.RealVectorBounds(n)
    for i in range(n):
        bounds.setLow(i, float(lower[i]))
        bounds.setHigh(i, float(upper[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    setup.setStateValidityChecker(lambda s: is_valid(np.array([s[i] for i in range(n)])))
    a, b = space.allocState(), space.allocState()
    for i in range(n):
        a[i], b[i] = float(start[i]), float(goal[i])
    setup.setStartAndGoalStates(a, b)
    info = setup.getSpaceInformation()
    info.setStateValidityCheckingResolution(min(0.5, resolution / space.getMaximumExtent()))
    setup.setPlanner(og.RRTConnect(info))
    status = setup.solve(time_s)
    if status.getStatus() != ob.PlannerStatus.EXACT_SOLUTION:
        return None
    setup.simplifySolution(0.0)
    path = setup.getSolutionPath()
    states = np.array(
        [[path.getState(k)[i] for i in range(n)] for k in range(path.getStateCount())]
    )
    states[0], states[-1] = start, goal
    return states


# --- the plugin ----------------------------------------------------------------------


@dataclass
class _Column:
    """IK solutions along a vertical tool line, bottom to top, with their heights."""

    z: np.ndarray
    q: np.ndarray

    def between(self, z_from: float, z_to: float) -> np.ndarray:
        i = int(np.argmin(np.abs(self.z - z_from)))
        j = int(np.argmin(np.abs(self.z - z_to)))
        return self.q[i : j + 1] if i <= j else self.q[j : i + 1][::-1]


class OmplPlanner:
    """Plans pick-and-place motions with OMPL and its own pybullet collision world."""

    name = "ompl"
    kind = "planner"

    def __init__(self, options: dict | None = None) -> None:
        self.options = _check_options(options or {})
        self._given = set(options or {})
        self._leaned = False  # the last plan's cup leant toward the surface normal
        self._world: _World | None = None
        # OMPL logs every query by default; PlanningFailed says what matters.
        ou.setLogLevel(ou.LOG_NONE)

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: pybullet may already be gone
            pass

    @hookimpl
    def planner_plan(self, request: PlanRequest) -> PickPlacePlan:
        desc = request.description
        model = desc.robot
        opt = dict(self.options)
        # What seals is the robot's cup's business: follow it unless told otherwise.
        for key, value in (("flat_tolerance_m", model.cup_compliance_m),
                           ("max_tilt_deg", model.cup_max_tilt_deg)):
            if key not in self._given:
                opt[key] = value
        try:
            return self._plan(request, opt)
        except PlanningFailed:
            if not self._leaned:
                raise
        # A leaning cup could not get there: the cup pointing down may.
        return self._plan(request, {**opt, "max_cup_tilt_deg": 0.0})

    def _plan(self, request: PlanRequest, opt: dict[str, float | int]) -> PickPlacePlan:
        desc = request.description
        model = desc.robot
        self._leaned = False
        try:
            dest = desc.bin(request.destination)
        except KeyError:
            codes = ", ".join(b.code for b in desc.bins)
            raise PlanningFailed(
                f"destination box '{request.destination}' is not one of the robot's boxes ({codes})"
            ) from None
        if self._world is None:
            self._world = _World()
        world = self._world
        world.load(model)
        n = len(model.joint_names)
        start = np.asarray(request.start, dtype=float)
        home = np.asarray(model.home, dtype=float)
        if start.shape != (n,):
            raise PlanningFailed(f"start has {start.size} joint values, the robot has {n} joints")
        for name, q in (("start", start), ("home", home)):
            outside = (q < world.lower - 1e-6) | (q > world.upper + 1e-6)
            if outside.any():
                j = int(np.argmax(outside))
                raise PlanningFailed(
                    f"{name} joint '{model.joint_names[j]}' = {q[j]:.3f} is outside its limits "
                    f"[{world.lower[j]:.3f}, {world.upper[j]:.3f}]"
                )
        start = np.clip(start, world.lower, world.upper)
        home = np.clip(home, world.lower, world.upper)
        rng = np.random.default_rng(int(opt["seed"]))

        points, valid = _deproject(request.frame)
        grid = _height_map(desc, points, valid, float(opt["heightmap_cell_m"]))
        target = _find_target(request, points, valid, grid, opt)
        axis = target.axis
        self._leaned = bool(axis[2] < 1.0 - 1e-9)
        # Heights along a leaning axis rise by only this share of their length.
        rise = float(axis[2])
        cleared = grid.seen.copy()
        cleared[target.cells] = np.maximum(grid.static[target.cells], target.base_z)

        world.add_static(desc)
        world.add_boxes("clutter", _clutter_boxes(grid, grid.seen))
        world.add_boxes("clutter left after the pick", _clutter_boxes(grid, cleared))
        before = ("table", "box walls", "clutter")
        after = ("table", "box walls", "clutter left after the pick")
        margin = float(opt["collision_margin_m"])

        for name, q in (("start", start), ("home", home)):
            hit = world.collision(q, before if name == "start" else after, margin)
            if hit is not None:
                raise PlanningFailed(f"the {name} configuration is in collision: {hit}")

        # The carried object: a box with the seen footprint, hanging under the cup.
        pick = target.pick_point
        h = target.height
        half = np.array(
            [
                max(0.005, (target.footprint_hi[0] - target.footprint_lo[0]) / 2.0),
                max(0.005, (target.footprint_hi[1] - target.footprint_lo[1]) / 2.0),
                h / 2.0,
            ]
        )
        centre = np.array(
            [
                (target.footprint_lo[0] + target.footprint_hi[0]) / 2.0,
                (target.footprint_lo[1] + target.footprint_hi[1]) / 2.0,
                pick[2] - h / 2.0,
            ]
        )
        world.set_held(half)

        # Pick: cup along the patch's axis (straight down on a flat top), yaw free. The
        # pre-grasp rises above anything tall right beside the cup's way down; the lift
        # raises the object's bottom the approach height above its old top, and clear of
        # what stands around it (heights above are vertical, the lines follow the axis).
        cup_reach = model.cup_radius + margin + grid.cell
        xs, ys = grid.centers()
        beside = np.hypot(xs - target.pick_point[0], ys - target.pick_point[1]) <= cup_reach
        approach = float(opt["approach_height_m"])
        pre_grasp = max(
            approach,
            (float(grid.seen[beside].max(initial=-np.inf)) + margin + 0.01 - target.pick_point[2])
            / rise,
        )
        # The approach may sink into the object, never into what it rests on.
        over = min(float(opt["overtravel_m"]), max(0.0, pick[2] - target.base_z - 0.003))
        step = float(opt["linear_step_m"])
        reach_out = margin + grid.cell
        lo_iy, lo_ix = grid.cell_of(*(target.footprint_lo - reach_out))
        hi_iy, hi_ix = grid.cell_of(*(target.footprint_hi + reach_out))
        around = float(cleared[lo_iy : hi_iy + 1, lo_ix : hi_ix + 1].max())
        lift = (max(approach, around + margin + 0.02 - pick[2]) + h) / rise
        pick_col, pick_rot = self._best_column(
            "pick",
            pick,
            axis=axis,
            bottom=-over,
            top=max(lift, pre_grasp),
            checks=[
                (pre_grasp, before, margin, False),  # pre-grasp: RRT goal
                (lift, after, margin, True),  # lifted: carrying RRT start
            ],
            line_check=lambda q: world.collision(q, after, 0.0),
            seeds=[start, home],
            rng=rng,
            step=step,
            grip=lambda q: world.grip(q, centre),
        )
        pick_q = pick_col.between(0.0, 0.0)[0]
        q_pre = pick_col.between(pre_grasp, pre_grasp)[0]
        q_lifted = pick_col.between(lift, lift)[0]
        world.grip(pick_q, centre)

        # Place: lowest spot of the destination far enough from its walls.
        reach = float(
            np.max(
                np.hypot(
                    np.array([target.footprint_lo[0], target.footprint_hi[0]]) - pick[0],
                    np.array([target.footprint_lo[1], target.footprint_hi[1]])[:, None] - pick[1],
                )
            )
        )
        spot, pile_top = _place_spot(grid, cleared, dest, reach, float(opt["wall_clearance_m"]))
        # An object picked with a leaning cup hangs tilted under the upright one: its low
        # side reaches further down.
        hang = reach * math.sqrt(max(0.0, 1.0 - rise * rise))
        release = np.array(
            [spot[0], spot[1], pile_top + h + hang + float(opt["release_height_m"])]
        )
        world.add_boxes(
            "placed object",
            [
                (
                    np.array([spot[0], spot[1], pile_top + h / 2.0]),
                    np.array([reach, reach, h / 2.0]),
                )
            ],
        )
        placed = (*after, "placed object")
        place_col, place_rot = self._best_column(
            "release",
            release,
            bottom=0.0,
            top=approach,
            checks=[
                (approach, after, margin, True),  # pre-place: carrying RRT goal
                (approach, placed, margin, False),  # empty-handed RRT start for home
            ],
            line_check=lambda q: world.collision(q, after, 0.0, carrying=True),
            seeds=[q_lifted, home],
            rng=rng,
            step=step,
        )
        q_preplace = place_col.between(approach, approach)[0]
        for q in place_col.q:
            hit = world.collision(q, placed, 0.0)
            if hit is not None:
                raise PlanningFailed(f"raising the empty cup from the release pose: {hit}")

        seed_base = int(opt["seed"]) * 1000
        to_pregrasp = self._transit("to_pregrasp", start, q_pre, before, False, seed_base + 1)
        to_preplace = self._transit("to_preplace", q_lifted, q_preplace, after, True, seed_base + 2)
        go_home = self._transit("home", q_preplace, home, placed, False, seed_base + 3)

        max_step = float(opt["max_joint_step"])

        def line(name: str, qs: np.ndarray) -> Trajectory:
            return Trajectory(name, _densify(np.asarray(qs), max_step), linear=True)

        lowering = place_col.between(approach, 0.0)
        return PickPlacePlan(
            pick_pose=Pose(tuple(map(float, pick)), _matrix_quat(pick_rot)),  # type: ignore[arg-type]
            place_pose=Pose(tuple(map(float, release)), _matrix_quat(place_rot)),  # type: ignore[arg-type]
            pick=(
                Trajectory("to_pregrasp", to_pregrasp),
                line("approach", pick_col.between(pre_grasp, -over)),
            ),
            lift=(line("lift", pick_col.between(-over, lift)),),
            place=(Trajectory("to_preplace", to_preplace), line("lower", lowering)),
            retreat=(line("raise", lowering[::-1]), Trajectory("home", go_home)),
        )

    # ---------------------------------------------------------------------------------

    def _best_column(
        self,
        what: str,
        point: np.ndarray,
        bottom: float,
        top: float,
        checks: list[tuple[float, tuple[str, ...], float, bool]],
        line_check: Callable[[np.ndarray], str | None],
        seeds: list[np.ndarray],
        rng: np.random.Generator,
        step: float,
        grip: Callable[[np.ndarray], None] | None = None,
        axis: np.ndarray | None = None,
    ) -> tuple[_Column, np.ndarray]:
        """The best reachable straight line through `point` along `axis` (world +z unless
        given), the tool pointing along minus it, over several yaws.

        `checks` are (height above point, obstacles, margin, carrying) for the configurations
        the RRT queries start or end at; the line itself is checked with `line_check`.
        """
        world = self._world
        assert world is not None
        seeds = list(seeds) + [
            rng.uniform(world.lower, world.upper) for _ in range(_IK_SEEDS - len(seeds))
        ]
        axis = np.array([0.0, 0.0, 1.0]) if axis is None else np.asarray(axis, dtype=float)
        down = _tool_rotation(-axis, np.array([1.0, 0.0, 0.0]))
        heights = np.unique(
            np.concatenate(
                [np.arange(bottom, top, step), [bottom, 0.0, top], [c[0] for c in checks]]
            )
        )
        base_index = int(np.argmin(np.abs(heights)))
        best: tuple[float, _Column, np.ndarray] | None = None
        best_residual = (math.inf, math.inf)
        reasons: list[str] = []
        found = 0
        for seed in seeds:
            q0, err, angle = world.ik(point, down, True, seed)
            if err > 2 * _IK_POSITION_TOL or angle > 2 * _IK_ANGLE_TOL:
                if err + 0.3 * angle < best_residual[0] + 0.3 * best_residual[1]:
                    best_residual = (err, angle)
                continue
            _, rot = world.tool_pose(q0)
            rot = _tool_rotation(-axis, rot[:, 0])
            qs: dict[int, np.ndarray] = {base_index: q0}
            failed = None
            for direction in (1, -1):
                prev = q0
                k = base_index + direction
                while 0 <= k < len(heights) and failed is None:
                    goal = point + axis * heights[k]
                    q, err, angle = world.ik(goal, rot, False, prev, iterations=60)
                    if err > 2 * _IK_POSITION_TOL or angle > 2 * _IK_ANGLE_TOL:
                        failed = f"the line leaves the reach {heights[k] * 100:+.0f} cm from it"
                    elif float(np.max(np.abs(q - prev))) > _MAX_IK_JUMP:
                        failed = f"IK jumps {float(np.max(np.abs(q - prev))):.2f} rad on the line"
                    qs[k] = prev = q
                    k += direction
            if failed is None:
                for k in sorted(qs):
                    hit = line_check(qs[k])
                    if hit is not None:
                        failed = f"{hit} with the cup {heights[k] * 100:+.0f} cm from it"
                        break
            if failed is None:
                if grip is not None:
                    grip(q0)
                for offset, against, margin, carrying in checks:
                    k = int(np.argmin(np.abs(heights - offset)))
                    hit = world.collision(qs[k], against, margin, carrying)
                    if hit is not None:
                        failed = f"{hit} with the cup {offset * 100:+.0f} cm from it"
                        break
            if failed is not None:
                reasons.append(failed)
                continue
            column = _Column(heights, np.array([qs[k] for k in range(len(heights))]))
            q_top = column.q[-1]
            limit_room = np.minimum(q_top - world.lower, world.upper - q_top)
            score = float(np.linalg.norm(q_top - seeds[0])) + 2.0 * float(
                np.sum(np.maximum(0.0, 0.2 - limit_room))
            )
            if best is None or score < best[0]:
                best = (score, column, rot)
            found += 1
            if found == _GOOD_ENOUGH:
                break
        where = "({:.3f}, {:.3f}, {:.3f})".format(*point)
        if best is None:
            if not reasons:
                raise PlanningFailed(
                    f"the {what} pose {where} is unreachable with the cup pointing "
                    f"{'down' if axis[2] > 1.0 - 1e-9 else 'along the surface normal'}: "
                    f"best IK residual {best_residual[0]:.3f} m, {best_residual[1]:.2f} rad"
                )
            common = max(set(reasons), key=reasons.count)
            raise PlanningFailed(
                f"no collision-free straight approach to the {what} pose {where}: {common}"
            )
        return best[1], best[2]

    def _transit(
        self,
        name: str,
        start: np.ndarray,
        goal: np.ndarray,
        against: tuple[str, ...],
        carrying: bool,
        seed: int,
    ) -> np.ndarray:
        world = self._world
        assert world is not None
        opt = self.options
        margin = float(opt["collision_margin_m"])
        max_step = float(opt["max_joint_step"])

        def is_valid(q: np.ndarray) -> bool:
            return world.collision(q, against, margin, carrying) is None

        for attempt in range(_RRT_ATTEMPTS):
            path = _rrt_connect(
                start,
                goal,
                world.lower,
                world.upper,
                is_valid,
                float(opt["planning_time_s"]),
                max_step,
                (seed * _RRT_ATTEMPTS + attempt) % (2**31 - 2) + 1,
            )
            if path is None:
                break
            dense = _densify(path, max_step)
            if all(is_valid(q) for q in dense[1:-1]):
                return dense
        raise PlanningFailed(
            f"no collision-free path for '{name}' within {opt['planning_time_s']:g} s"
        )


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(OmplPlanner)
