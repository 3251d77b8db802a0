"""The whole loop in the pybullet simulation, with the shipped plugins: listen to place,
clarification, the failed-pressure path, giving up, planning failures, faults and abort.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from orchestrator.app import Runner, scenario_instructions
from orchestrator.config import PluginChoice, load_config
from orchestrator.context import Inbox, Instruction
from orchestrator.hookspecs import hookimpl
from orchestrator.machine import WORKING
from orchestrator.registry import PluginRegistry
from orchestrator.scenario import load_scenario
from orchestrator.types import Utterance

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "scenarios"
# The robot, planner and state machine are under test here, not perception: the baseline
# configuration's ground-truth boxes and word matching make every dialogue predictable.
BASELINE = Path(__file__).resolve().parents[1] / "config" / "baseline.yaml"


def config(**changes: Any):  # type: ignore[no-untyped-def]
    base = load_config(BASELINE)
    return dataclasses.replace(base, **changes)


class Recorder:
    def __init__(self) -> None:
        self.transitions: list[tuple[str, str, str]] = []
        self.reasons: list[str] = []
        self.said: list[str] = []

    def __call__(self, channel: str, payload: dict[str, Any]) -> None:
        if channel == "state":
            self.transitions.append((payload["from"], payload["trigger"], payload["to"]))
            self.reasons.append(payload["reason"] or "")
        elif channel == "dialogue" and payload["role"] == "robot":
            self.said.append(payload["text"])


def run_scenario(
    name: str,
    cfg: Any = None,
    items: list[Instruction] | None = None,
    registry: PluginRegistry | None = None,
    on_event: Any = None,
) -> tuple[Runner, Recorder, dict]:
    scenario = load_scenario(EXAMPLES / name)
    runner = Runner(
        cfg or config(),
        Inbox(items or scenario_instructions(scenario)),
        registry=registry,
        use_bus=False,
    )
    recorder = Recorder()
    runner.events.listeners.append(recorder)
    if on_event is not None:
        runner.events.listeners.append(lambda c, p: on_event(runner, c, p))
    try:
        runner.load_scenario(scenario)
        runner.run()
        report = runner.report()
    finally:
        runner.close()
    return runner, recorder, report


def boxes(report: dict) -> dict[str, str | None]:
    return {o["id"]: o["box"] for o in report["objects"]}


def test_demo_carries_instructions_from_listen_to_place() -> None:
    _, rec, report = run_scenario("demo.yaml")
    outcomes = [i["outcome"] for i in report["instructions"]]
    assert outcomes == ["placed", "placed", "placed"]
    final = boxes(report)
    assert final["red_can"] == "br"
    assert final["green_box_a"] == "tr"  # after asking which green box
    assert final["blue_book"] == "bl"
    assert ("ground", "ambiguous", "clarify") in rec.transitions
    assert rec.transitions[-1] == ("listen", "finish", "done")
    for entry in report["instructions"]:
        assert entry["moved_object"] == entry["expected_target"]
        assert entry["moved_object_box"] == entry["expected_destination"]


def test_a_porous_target_fails_the_pressure_check_and_is_never_placed() -> None:
    _, rec, report = run_scenario("porous.yaml")
    first = report["instructions"][0]
    assert first["outcome"] == "grasp_failed"
    episode = rec.transitions[
        : rec.transitions.index(("verify_pressure", "grasp_failed", "listen")) + 1
    ]
    assert ("verify_pressure", "retry", "pick") in episode  # one retry, as configured
    assert sum(1 for t in episode if t[0] == "pick") == 2
    assert not any(t[2] == "place" for t in episode)
    final = boxes(report)
    assert final["sponge"] == "tl"  # released, still in its box
    assert report["instructions"][1]["outcome"] == "placed"  # a rigid one is placed
    assert final["carton"] == "br"


def test_retries_are_configurable() -> None:
    cfg = config(task=dataclasses.replace(load_config(BASELINE).task, pick_retries=0))
    scenario = load_scenario(EXAMPLES / "porous.yaml")
    _, rec, report = run_scenario("porous.yaml", cfg, scenario_instructions(scenario)[:1])
    assert report["instructions"][0]["outcome"] == "grasp_failed"
    assert ("verify_pressure", "retry", "pick") not in rec.transitions


def test_still_ambiguous_after_the_last_clarification_gives_up_and_says_so() -> None:
    cfg = config(dialogue=dataclasses.replace(load_config(BASELINE).dialogue, max_clarifications=1))
    vague = Instruction(
        Utterance("move the green box to the top right bin"),
        [Utterance("the green one"), Utterance("green")],
    )
    _, rec, report = run_scenario("demo.yaml", cfg, [vague])
    assert report["instructions"][0]["outcome"] == "gave_up"
    assert [t for t in rec.transitions if t[1] == "ambiguous"] == [
        ("ground", "ambiguous", "clarify")
    ]
    assert ("ground", "gave_up", "listen") in rec.transitions
    assert any("not sure" in s for s in rec.said)
    final = boxes(report)
    assert final["green_box_a"] == "bl" and final["green_box_b"] == "br"  # nothing moved


def test_a_failed_plan_reports_and_listens_again() -> None:
    base = load_config(BASELINE)
    plugins = dict(base.plugins)
    # a clearance no motion can keep: the real planner has to refuse
    plugins["planner"] = PluginChoice("ompl", {"collision_margin_m": 0.6})
    cfg = config(plugins=plugins)
    item = Instruction(Utterance("put the red can into the bottom right box"))
    _, rec, report = run_scenario("demo.yaml", cfg, [item])
    assert report["instructions"][0]["outcome"] == "plan_failed"
    assert ("plan", "plan_failed", "listen") in rec.transitions
    assert rec.transitions[-1] == ("listen", "finish", "done")


class BrokenGrounder:
    name = "broken"
    kind = "grounder"

    def __init__(self, options: dict) -> None:
        pass

    @hookimpl
    def grounder_ground(self, sentences, frame, detections):  # type: ignore[no-untyped-def]
        raise RuntimeError("weights file is corrupt")


class BrokenProvider:
    @hookimpl
    def saypick_add_plugins(self, register) -> None:  # type: ignore[no-untyped-def]
        register.add(BrokenGrounder)


def test_a_plugin_exception_goes_to_fault_with_the_reason() -> None:
    registry = PluginRegistry.discover()
    registry.add_provider(BrokenProvider(), origin="tests")
    plugins = dict(load_config(BASELINE).plugins)
    plugins["grounder"] = PluginChoice("broken")
    _, rec, report = run_scenario("demo.yaml", config(plugins=plugins), registry=registry)
    assert rec.transitions[-1] == ("ground", "fail", "fault")
    assert "RuntimeError: weights file is corrupt" in rec.reasons[-1]
    assert report["final_state"] == "fault"
    assert report["instructions"][0]["outcome"] == "fault"


@pytest.mark.parametrize("state", WORKING)
def test_abort_from_every_state_leaves_nothing_hanging(state: str) -> None:
    """An abort as soon as `state` is entered: the machine goes to `aborted`, and every
    object rests inside a box — the one being moved back where it was, or where it was sent."""
    entered: list[str] = []

    def abort_on_entry(runner: Runner, channel: str, payload: dict) -> None:
        if channel == "state" and payload["to"] == state and not entered:
            entered.append(state)
            runner.machine.request_abort(f"test abort in {state}")

    scenario = load_scenario(EXAMPLES / "demo.yaml")
    items = scenario_instructions(scenario)
    if state == "listen":
        items = items[:1]
        # the first transition into listen happens after one instruction is done
    else:
        items = [items[1]]  # the ambiguous green box: passes through clarify as well
    _, rec, report = run_scenario("demo.yaml", items=items, on_event=abort_on_entry)
    assert entered == [state]
    assert (state, "abort", "aborted") in rec.transitions
    assert report["final_state"] == "aborted"
    final = boxes(report)
    assert all(box is not None for box in final.values()), final
    if state == "listen":
        assert final["red_can"] == "br"
    else:
        assert final["green_box_a"] == "bl"  # never carried off: put back where it was


def abort_during_motion(state: str, after_steps: int, again_after: int | None = None):  # type: ignore[no-untyped-def]
    """An abort `after_steps` physics steps into `state` (from the simulator's own step
    callback, so it lands mid-trajectory), and optionally a second one during the safe stop."""
    counts = {"in_state": 0, "aborted": 0}

    def on_event(runner: Runner, channel: str, payload: dict) -> None:
        if channel != "state" or payload["to"] != state or counts.get("armed"):
            return
        counts["armed"] = 1
        robot = runner.plugins.instances["robot"]

        def tick(dt: float) -> None:
            # count only while the object is in the cup: the abort finds it held
            if runner.machine.state == state and robot.suction.held_body is not None:
                counts["in_state"] += 1
                if counts["in_state"] == after_steps:
                    runner.machine.request_abort("operator: stop")
            elif runner.machine.state == "aborted" and again_after is not None:
                counts["aborted"] += 1
                if counts["aborted"] == again_after:
                    runner.machine.request_abort("operator: stop! stop!")

        robot.workcell.step_listeners.append(tick)

    return on_event


@pytest.mark.parametrize(
    ("state", "steps", "again"),
    [("place", 150, None), ("pick", 30, None), ("place", 150, 40)],
    ids=["carrying", "lifting", "stop-said-twice"],
)
def test_abort_mid_motion_puts_the_object_back_where_it_was(
    state: str, steps: int, again: int | None
) -> None:
    """Abort while the arm moves with the object in the cup — even twice: it is put down
    where it was picked, never dropped over another box."""
    scenario = load_scenario(EXAMPLES / "demo.yaml")
    _, rec, report = run_scenario(
        "demo.yaml", items=scenario_instructions(scenario)[:1],
        on_event=abort_during_motion(state, steps, again),
    )
    assert (state, "abort", "aborted") in rec.transitions
    assert report["final_state"] == "aborted"
    assert report["instructions"][0]["outcome"] == "aborted"
    final = boxes(report)
    assert final["red_can"] == "tl"
    assert all(box is not None for box in final.values()), final
