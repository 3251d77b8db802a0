"""What the states share while the machine runs: plugins, settings, the current instruction.

States read and write a `TaskContext`; they never talk to each other directly.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from orchestrator.config import Config
from orchestrator.registry import Plugins
from orchestrator.types import (
    CameraFrame,
    CancelToken,
    Detection,
    Grounding,
    InstructionSpec,
    PickPlacePlan,
    PressureReading,
    RobotDescription,
    Trajectory,
    Utterance,
)

log = logging.getLogger("saypick")

STOP_WORDS = {"stop", "abort", "halt", "cancel", "freeze"}


@dataclass(frozen=True)
class Outcome:
    """What a state's entry logic decided: the trigger to fire and why."""

    trigger: str
    reason: str = ""


@dataclass
class Instruction:
    """One instruction to carry out, with the operator's replies if the robot asks."""

    utterance: Utterance
    answers: list[Utterance] = field(default_factory=list)
    truth: InstructionSpec | None = None  # scenario ground truth, for reports only


@dataclass
class Result:
    text: str
    # placed | gave_up | no_answer | no_target | plan_failed | grasp_failed | aborted | fault
    outcome: str
    reason: str = ""
    destination: str | None = None
    target: str | None = None
    expected_target: str | None = None
    expected_destination: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return {
            "text": self.text,
            "outcome": self.outcome,
            "reason": self.reason,
            "destination": self.destination,
            "picked": self.target,
            "expected_target": self.expected_target,
            "expected_destination": self.expected_destination,
        }


class Inbox:
    """Instructions waiting to be carried out (from the command line or the bus)."""

    def __init__(self, items: list[Instruction] | None = None, keep_open: bool = False) -> None:
        self._queue: queue.Queue[Instruction] = queue.Queue()
        for item in items or []:
            self._queue.put(item)
        self.keep_open = keep_open  # serve: wait for more instead of finishing

    def put(self, item: Instruction) -> None:
        self._queue.put(item)

    def get(self, cancel: CancelToken, poll_s: float = 0.1) -> Instruction | None:
        while True:
            try:
                return self._queue.get(timeout=poll_s if self.keep_open else 0.0)
            except queue.Empty:
                if not self.keep_open or cancel.cancelled:
                    return None


class Events:
    """Where states report what happened; the bus and the console subscribe to it."""

    def __init__(self) -> None:
        self.listeners: list[Callable[[str, dict[str, Any]], None]] = []

    def emit(self, channel: str, payload: dict[str, Any]) -> None:
        for listener in list(self.listeners):
            try:
                listener(channel, payload)
            except Exception:  # an observer must never stop the robot
                log.exception("event listener failed on %s", channel)


@dataclass
class TaskContext:
    config: Config
    plugins: Plugins
    inbox: Inbox
    cancel: CancelToken = field(default_factory=CancelToken)
    events: Events = field(default_factory=Events)
    answers_from_bus: queue.Queue[Utterance] | None = None  # serve: replies arrive here
    results: list[Result] = field(default_factory=list)
    episode: int = 0

    # the current instruction
    instruction: Instruction | None = None
    sentences: list[str] = field(default_factory=list)
    clarifications: int = 0
    frame: CameraFrame | None = None
    detections: list[Detection] = field(default_factory=list)
    grounding: Grounding | None = None
    target_index: int | None = None
    candidates: list[int] = field(default_factory=list)
    pending_question: str = ""
    destination: str | None = None
    plan: PickPlacePlan | None = None
    attempts: int = 0
    trail: list[Trajectory] = field(default_factory=list)  # motions since leaving home
    vacuum_on: bool = False
    seal_reading: PressureReading | None = None  # the last reading while the cup met the target
    released_at_destination: bool = False
    fault_reason: str = ""
    _description: RobotDescription | None = None

    def begin(self, instruction: Instruction, text: str) -> None:
        self.episode += 1
        self.instruction = instruction
        self.sentences = [text]
        self.clarifications = 0
        self.frame = None
        self.detections = []
        self.grounding = None
        self.target_index = None
        self.candidates = []
        self.pending_question = ""
        self.destination = None
        self.plan = None
        self.attempts = 0
        self.trail = []
        self.released_at_destination = False

    @property
    def description(self) -> RobotDescription:
        if self._description is None:
            self._description = self.plugins.robot.robot_describe()
        return self._description

    def finish(self, outcome: str, reason: str = "") -> None:
        """Record how the current instruction ended and tell the operator."""
        if self.instruction is None:
            return
        truth = self.instruction.truth
        target = None
        if self.target_index is not None and self.target_index < len(self.detections):
            target = self.detections[self.target_index].truth_id
        self.results.append(
            Result(
                text=self.sentences[0] if self.sentences else "",
                outcome=outcome,
                reason=reason,
                destination=self.destination,
                target=target,
                expected_target=truth.target if truth else None,
                expected_destination=truth.destination if truth else None,
            )
        )
        self.instruction = None

    def say(self, text: str, kind: str = "said") -> None:
        self.plugins.feedback.feedback_say(text=text)
        self.events.emit(
            "dialogue",
            {
                "role": "robot",
                "kind": kind,
                "text": text,
                "episode": self.episode,
                "t": time.time(),
            },
        )

    def heard(self, text: str) -> None:
        self.events.emit(
            "dialogue",
            {
                "role": "operator",
                "kind": "heard",
                "text": text,
                "episode": self.episode,
                "t": time.time(),
            },
        )

    def execute(self, trajectory: Trajectory) -> bool:
        """Run one trajectory on the robot, remembering it so an abort can retrace it."""
        ok = bool(self.plugins.robot.robot_execute(trajectory=trajectory, cancel=self.cancel))
        if ok:
            self.trail.append(trajectory)
        else:
            self.trail.append(_executed_part(trajectory, self.joints()))
        return ok

    def execute_from_here(self, trajectory: Trajectory) -> bool:
        """Run a trajectory from the robot's current joints, skipping the waypoints it is
        already past (a guarded approach stops early; the lift must not push down first)."""
        here = self.joints()
        rest = trajectory.waypoints[_nearest_waypoint(trajectory, here) + 1 :]
        waypoints = np.vstack([here[None, :], rest])
        return self.execute(Trajectory(trajectory.name, waypoints, trajectory.linear))

    def joints(self) -> np.ndarray:
        return np.asarray(self.plugins.robot.robot_joint_positions(), dtype=float)

    def set_vacuum(self, on: bool) -> None:
        self.plugins.robot.robot_set_vacuum(on=on)
        self.vacuum_on = on


def _executed_part(trajectory: Trajectory, joints: np.ndarray) -> Trajectory:
    """The stretch of a trajectory up to where the robot stopped (its nearest waypoint)."""
    stop = _nearest_waypoint(trajectory, joints)
    waypoints = np.vstack([trajectory.waypoints[: stop + 1], joints[None, :]])
    return Trajectory(trajectory.name, waypoints, trajectory.linear)


def _nearest_waypoint(trajectory: Trajectory, joints: np.ndarray) -> int:
    """Index of the waypoint closest to `joints`: where the robot is along the path."""
    return int(np.argmin(np.linalg.norm(trajectory.waypoints - joints[None, :], axis=1)))
