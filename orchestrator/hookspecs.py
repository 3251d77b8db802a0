"""The hook specifications: one class per plugin kind, plus the registration hook.

A plugin is a class with a `name`, a `kind` (a key of KINDS) and hook implementations
marked with `@hookimpl`. A package makes its plugins known by exposing, through the
entry-point group `saypick.plugins`, a module or object that implements
`saypick_add_plugins(register)` and calls `register.add(SomePluginClass)` for each.
Every hook is called with keyword arguments and answered by the one selected plugin
(`firstresult=True`).
"""

from __future__ import annotations

import pluggy

from orchestrator.types import (
    CameraFrame,
    CancelToken,
    CandidateView,
    Detection,
    Grounding,
    ObjectState,
    PickPlacePlan,
    PlanRequest,
    PressureReading,
    RobotDescription,
    Scenario,
    Trajectory,
    Transcript,
    Utterance,
)

PROJECT = "saypick"
ENTRY_POINT_GROUP = "saypick.plugins"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


class RegistrationSpec:
    @hookspec
    def saypick_add_plugins(self, register) -> None:  # type: ignore[no-untyped-def]
        """Call `register.add(cls)` for every plugin class this package provides."""


class AsrSpec:
    @hookspec(firstresult=True)
    def asr_transcribe(self, utterance: Utterance) -> Transcript:
        """Turn what was said (text or audio) into text."""


class DetectorSpec:
    @hookspec(firstresult=True)
    def detector_detect(self, frame: CameraFrame) -> list[Detection]:
        """Find candidate objects in an RGB(-D) frame, each with an objectness score."""

    @hookspec(firstresult=True)
    def detector_rank(self, frame: CameraFrame) -> list[Detection]:
        """Optional: every box the detector scores, best first, without the operating
        score cut of detector_detect (down to a floor near zero). Average precision
        integrates over all thresholds, so `saypick eval` measures AP50 on this ranking
        where a detector gives one, and on detector_detect's boxes where it does not."""


class GrounderSpec:
    @hookspec(firstresult=True)
    def grounder_ground(
        self, sentences: list[str], frame: CameraFrame, detections: list[Detection]
    ) -> Grounding:
        """Score every detection as the target and every box as the destination.

        Several sentences describe the same target (the instruction and its
        clarifications); their evidence adds up.
        """


class PlannerSpec:
    @hookspec(firstresult=True)
    def planner_plan(self, request: PlanRequest) -> PickPlacePlan:
        """Pick and place poses plus collision-free joint trajectories.

        Raises orchestrator.types.PlanningFailed when no plan exists.
        """


class RobotSpec:
    @hookspec(firstresult=True)
    def robot_load_scenario(self, scenario: Scenario) -> None:
        """Build the scene a scenario file describes (simulators) or check it (real cells)."""

    @hookspec(firstresult=True)
    def robot_describe(self) -> RobotDescription:
        """Kinematics and workspace geometry, for planners."""

    @hookspec(firstresult=True)
    def robot_capture(self) -> CameraFrame:
        """One top-down RGB + depth frame, in arrays of its own that nothing changes
        afterwards (a grounder may keep what it read of a frame, by identity, for the
        next sentence about the same frame): a camera that reuses its buffer copies it."""

    @hookspec(firstresult=True)
    def robot_joint_positions(self) -> tuple[float, ...]:
        """Current joint positions, in RobotModel.joint_names order."""

    @hookspec(firstresult=True)
    def robot_execute(self, trajectory: Trajectory, cancel: CancelToken) -> bool:
        """Follow a trajectory; stop early and return False when `cancel` is set."""

    @hookspec(firstresult=True)
    def robot_set_vacuum(self, on: bool) -> None:
        """Open (True) or close (False) the vacuum valve."""

    @hookspec(firstresult=True)
    def robot_wait(self, seconds: float) -> None:
        """Let time pass (the simulator steps; a real cell sleeps)."""

    @hookspec(firstresult=True)
    def robot_pressure(self) -> PressureReading:
        """Gauge pressure at the suction cup."""

    @hookspec(firstresult=True)
    def robot_objects(self) -> list[ObjectState]:
        """Where every known object is now (simulator ground truth; [] on a real cell)."""

    @hookspec(firstresult=True)
    def robot_close(self) -> None:
        """Release everything the backend holds (simulator, connections)."""


class FeedbackSpec:
    @hookspec(firstresult=True)
    def feedback_say(self, text: str) -> None:
        """Tell the operator something (a report, a question)."""

    @hookspec(firstresult=True)
    def feedback_show(self, view: CandidateView) -> None:
        """Show the candidates the robot is asking about."""


KINDS: dict[str, type] = {
    "asr": AsrSpec,
    "detector": DetectorSpec,
    "grounder": GrounderSpec,
    "planner": PlannerSpec,
    "robot": RobotSpec,
    "feedback": FeedbackSpec,
}

# Hooks a plugin of each kind must implement; the rest of its spec is optional.
REQUIRED_HOOKS: dict[str, tuple[str, ...]] = {
    "asr": ("asr_transcribe",),
    "detector": ("detector_detect",),
    "grounder": ("grounder_ground",),
    "planner": ("planner_plan",),
    "robot": (
        "robot_load_scenario",
        "robot_describe",
        "robot_capture",
        "robot_joint_positions",
        "robot_execute",
        "robot_set_vacuum",
        "robot_wait",
        "robot_pressure",
    ),
    "feedback": ("feedback_say",),
}
