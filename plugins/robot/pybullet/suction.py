"""A suction cup with a vacuum valve and a pressure sensor, for any simulated robot.

The cup is a link of the robot whose origin is the cup face and whose +z axis points out
of the cup. Each physics step (`update`) it

1. checks the seal: rays from the centre and from points on the rim, cast along the cup
   axis, must all hit the same body within the bellows' compliance gap, on a surface
   facing the cup; a cup over an edge, a gap or a steep flank does not seal;
2. moves the gauge pressure (kPa, 0 = atmosphere, negative = vacuum) one step along a
   first-order response toward the level the valve and the seal allow: the supply vacuum
   when sealed on a rigid body, a slight leak-limited drop on a porous one, about zero
   when open to the air or when the valve is closed;
3. holds the sealed body (a fixed constraint at its current pose relative to the cup)
   while the vacuum is at least `hold_kpa`, with the suction force |p| x cup area as the
   constraint's strength, and lets it fall as soon as the seal or the vacuum is lost.

Rays only see bodies in `SCENE_GROUP` (see workcell.py), so the robot never seals on itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet as p

from plugins.robot.pybullet.workcell import GRAVITY, SCENE_GROUP


@dataclass(frozen=True)
class SuctionSpec:
    cup_radius: float = 0.015  # metres, radius of the sealing lip
    supply_kpa: float = -80.0  # what the ejector reaches against a perfect seal
    evacuate_tau_s: float = 0.15  # time constant while the vacuum builds
    vent_tau_s: float = 0.10  # time constant while it decays (valve closed or leak)
    open_kpa: float = -0.5  # valve open, cup in the air: the flow barely lowers the gauge
    porous_kpa: float = -3.0  # valve open against a porous surface: most air leaks through
    hold_kpa: float = -20.0  # vacuum needed before (and while) the cup holds a body
    # A 1.5-fold bellows cup: its lip stretches about 8 mm to meet a surface and follows
    # curvature up to ~30 degrees, which is what lets vacuum grippers take balls and cans.
    seal_gap_m: float = 0.008  # how far the bellows reach out to meet a surface
    max_tilt_deg: float = 30.0  # surface normal to cup axis, beyond which the lip leaks
    rim_points: int = 8
    ray_back_m: float = 0.01  # rays start this far inside the cup, to see surfaces it squeezes

    def __post_init__(self) -> None:
        if self.cup_radius <= 0 or self.seal_gap_m <= 0 or self.rim_points < 3:
            raise ValueError("suction: cup_radius and seal_gap_m must be > 0, rim_points >= 3")
        if not self.supply_kpa < self.hold_kpa < self.porous_kpa <= 0:
            raise ValueError("suction: need supply_kpa < hold_kpa < porous_kpa <= 0")
        if self.evacuate_tau_s <= 0 or self.vent_tau_s <= 0:
            raise ValueError("suction: time constants must be > 0")

    @property
    def area_m2(self) -> float:
        return math.pi * self.cup_radius**2


@dataclass(frozen=True)
class SealCheck:
    body: int | None  # the body the cup seals on, None when it does not seal
    reason: str  # why not (or "sealed")


class SuctionCup:
    """Valve, seal, pressure and grip of one cup link of a robot body."""

    def __init__(
        self,
        client: int,
        robot: int,
        cup_link: int,
        spec: SuctionSpec | None = None,
        is_porous: Callable[[int], bool] = lambda body: False,
    ) -> None:
        self.client = client
        self.robot = robot
        self.cup_link = cup_link
        self.spec = spec or SuctionSpec()
        self.is_porous = is_porous
        self.valve_open = False
        self.pressure_kpa = 0.0
        self.held_body: int | None = None
        self.last_seal = SealCheck(None, "not checked yet")
        self._constraint: int | None = None
        angles = np.linspace(0.0, 2.0 * math.pi, self.spec.rim_points, endpoint=False)
        rim = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        self._ray_offsets = np.vstack([np.zeros((1, 3)), rim * self.spec.cup_radius])

    def set_valve(self, on: bool) -> None:
        self.valve_open = bool(on)

    def reset(self) -> None:
        """Valve closed, atmosphere, nothing held (after the world was rebuilt)."""
        self.valve_open = False
        self.pressure_kpa = 0.0
        self.held_body = None
        self._constraint = None

    def cup_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World position of the cup face and the rotation matrix of the cup frame."""
        state = p.getLinkState(self.robot, self.cup_link, computeForwardKinematics=True,
                               physicsClientId=self.client)
        pos = np.asarray(state[4], dtype=float)
        rot = np.asarray(p.getMatrixFromQuaternion(state[5]), dtype=float).reshape(3, 3)
        return pos, rot

    def check_seal(self) -> SealCheck:
        spec = self.spec
        face, rot = self.cup_pose()
        axis = rot[:, 2]
        starts = face + self._ray_offsets @ rot.T - axis * spec.ray_back_m
        ends = face + self._ray_offsets @ rot.T + axis * spec.seal_gap_m
        hits = p.rayTestBatch(starts.tolist(), ends.tolist(), collisionFilterMask=SCENE_GROUP,
                              physicsClientId=self.client)
        bodies = {h[0] for h in hits}
        if -1 in bodies:
            missing = sum(1 for h in hits if h[0] == -1)
            return SealCheck(None, f"no surface under {missing} of {len(hits)} points of the lip")
        if len(bodies) > 1:
            return SealCheck(None, "the lip spans several bodies")
        span = spec.ray_back_m + spec.seal_gap_m
        gaps = np.array([h[2] * span - spec.ray_back_m for h in hits])
        if gaps.max() - gaps.min() > spec.seal_gap_m:
            uneven = 1000.0 * float(np.ptp(gaps))
            return SealCheck(None, f"surface too uneven under the lip ({uneven:.1f} mm)")
        cos_limit = math.cos(math.radians(spec.max_tilt_deg))
        for h in hits:
            if -float(np.dot(h[4], axis)) < cos_limit:
                return SealCheck(None, "surface too steep for the lip")
        return SealCheck(hits[0][0], "sealed")

    def touching(self, max_distance: float = 0.0005) -> bool:
        """Whether the cup link is in contact with anything after the last step."""
        contacts = p.getContactPoints(bodyA=self.robot, linkIndexA=self.cup_link,
                                      physicsClientId=self.client)
        return any(c[8] <= max_distance for c in contacts if c[2] != self.robot)

    def update(self, dt: float) -> None:
        """Advance valve, seal, pressure and grip by one physics step of `dt` seconds."""
        spec = self.spec
        seal = self.check_seal()
        self.last_seal = seal
        porous = seal.body is not None and self.is_porous(seal.body)
        if not self.valve_open:
            target = 0.0
        elif seal.body is None:
            target = spec.open_kpa
        elif porous:
            target = spec.porous_kpa
        else:
            target = spec.supply_kpa
        tau = spec.evacuate_tau_s if target < self.pressure_kpa else spec.vent_tau_s
        self.pressure_kpa += (target - self.pressure_kpa) * (1.0 - math.exp(-dt / tau))

        holding = (
            seal.body is not None and not porous and self.valve_open
            and self.pressure_kpa <= spec.hold_kpa
        )
        if self.held_body is not None and (not holding or seal.body != self.held_body):
            self.release()
        if holding and self.held_body is None and seal.body is not None:
            self._grip(seal.body)
        if self._constraint is not None:
            p.changeConstraint(self._constraint, maxForce=self.suction_force(),
                               physicsClientId=self.client)

    def suction_force(self) -> float:
        """Newtons the cup pulls with at the current vacuum."""
        return max(0.0, -self.pressure_kpa) * 1000.0 * self.spec.area_m2

    def release(self) -> None:
        if self._constraint is not None:
            p.removeConstraint(self._constraint, physicsClientId=self.client)
        self._constraint = None
        self.held_body = None

    def _grip(self, body: int) -> None:
        mass = p.getDynamicsInfo(body, -1, physicsClientId=self.client)[0]
        if mass <= 0.0:
            return  # sealed on something fixed (a box floor): vacuum, but nothing to lift
        if self.suction_force() < mass * GRAVITY:
            return  # too heavy for this vacuum: the seal holds, the object stays
        # the constraint frames are relative to the centres of mass of cup link and body
        link = p.getLinkState(self.robot, self.cup_link, computeForwardKinematics=True,
                              physicsClientId=self.client)
        link_pos, link_orn = link[0], link[1]
        body_pos, body_orn = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        inv_pos, inv_orn = p.invertTransform(link_pos, link_orn)
        rel_pos, rel_orn = p.multiplyTransforms(inv_pos, inv_orn, body_pos, body_orn)
        self._constraint = p.createConstraint(
            self.robot, self.cup_link, body, -1, p.JOINT_FIXED, (0.0, 0.0, 0.0),
            parentFramePosition=rel_pos, childFramePosition=(0.0, 0.0, 0.0),
            parentFrameOrientation=rel_orn, childFrameOrientation=(0.0, 0.0, 0.0, 1.0),
            physicsClientId=self.client,
        )
        p.changeConstraint(self._constraint, maxForce=self.suction_force(),
                           physicsClientId=self.client)
        self.held_body = body
