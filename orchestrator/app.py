"""Putting it together: plugins from the config, a scenario, the machine, the bus."""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from orchestrator.config import Config
from orchestrator.context import Events, Inbox, Instruction, Result, TaskContext
from orchestrator.errors import SaypickError
from orchestrator.hookspecs import KINDS
from orchestrator.machine import TaskMachine, structure
from orchestrator.registry import PluginRegistry, Plugins
from orchestrator.scenario import protocol_answer
from orchestrator.types import ObjectState, Scenario, Utterance

log = logging.getLogger("saypick")


def build_plugins(
    config: Config, registry: PluginRegistry | None = None, kinds: Iterable[str] = KINDS
) -> Plugins:
    """Instantiate the plugin the config names for every kind (or only `kinds`, for tools
    that need a few); errors name the YAML key."""
    registry = registry or PluginRegistry.discover()
    plugins = Plugins()
    try:
        for kind in kinds:
            choice = config.plugins[kind]
            info = registry.get(kind, choice.name, f"{config.source}: plugins.{kind}")
            plugins.install(info, choice.options, f"{config.source}: plugins.{kind}")
    except Exception:
        plugins.close()
        raise
    return plugins


def scenario_instructions(scenario: Scenario) -> list[Instruction]:
    """The file's instructions, each with the simulated operator's replies."""
    items = []
    for spec in scenario.instructions:
        replies = list(spec.answers)
        if not replies:
            fallback = protocol_answer(scenario, spec)
            replies = [fallback] if fallback else []
        items.append(Instruction(Utterance(spec.text), [Utterance(r) for r in replies], spec))
    return items


def build_scene(plugins: Plugins, scenario: Scenario) -> None:
    """Have the robot build (or check) a scenario's scene; its failure names the file."""
    try:
        plugins.robot.robot_load_scenario(scenario=scenario)
    except SaypickError:
        raise
    except Exception as exc:  # the file was valid, but this robot cannot build it
        raise SaypickError(
            f"{scenario.source}: the robot could not build the scene: {exc}"
        ) from exc


@dataclass
class MovedObject:
    instruction: int
    object_id: str | None
    box: str | None
    sent_to: str | None

    @property
    def ok(self) -> bool:
        return self.object_id is not None and self.box is not None and self.box == self.sent_to


@dataclass
class GroundTruthTracker:
    """Which object each instruction moved and where it came to rest (simulator truth)."""

    read: Callable[[], list[ObjectState] | None]
    moved: list[MovedObject] = field(default_factory=list)
    _before: dict[str, np.ndarray] = field(default_factory=dict)

    def snapshot(self) -> None:
        self._before = {o.id: np.asarray(o.position) for o in self.read() or []}

    def settle(self, index: int, sent_to: str | None) -> MovedObject:
        after = self.read() or []
        best, shift = None, 0.05  # moved at least 5 cm
        for obj in after:
            if obj.id in self._before:
                d = float(np.linalg.norm(np.asarray(obj.position) - self._before[obj.id]))
                if d > shift:
                    best, shift = obj, d
        record = MovedObject(index, best.id if best else None, best.box if best else None, sent_to)
        self.moved.append(record)
        return record


class Runner:
    """One process's robot: plugins, context, machine, and (optionally) the bus."""

    def __init__(
        self,
        config: Config,
        inbox: Inbox,
        registry: PluginRegistry | None = None,
        use_bus: bool | None = None,
    ) -> None:
        self.config = config
        self.plugins = build_plugins(config, registry)
        self.events = Events()
        self.ctx = TaskContext(config=config, plugins=self.plugins, inbox=inbox, events=self.events)
        self.machine = TaskMachine(self.ctx, config.robot_id)
        self.tracker = GroundTruthTracker(self.plugins.robot.robot_objects)
        self.bus: Any = None
        enabled = config.bus.get("enabled", True) if use_bus is None else use_bus
        if enabled:
            self._open_bus()

    def _open_bus(self) -> None:
        from orchestrator.bus import BusConfig, EventBus

        bus_config = BusConfig.from_dict(self.config.bus, where=f"{self.config.source}: bus")
        self.bus = EventBus(bus_config, self.config.robot_id)
        self.bus.serve_machine(structure())
        channels = {
            "state": self.bus.publish_state,
            "dialogue": self.bus.publish_dialogue,
            "perception": self.bus.publish_perception,
        }
        self.events.listeners.append(lambda channel, payload: channels[channel](payload))
        self.bus.on_instruction(self._on_bus_instruction)

    def _on_bus_instruction(self, message: Any) -> None:
        if message.abort or (message.text or "").strip().lower().strip(" .!") in {"stop", "abort"}:
            self.machine.request_abort("abort requested over the bus")
        elif self.machine.state == "clarify" and self.ctx.answers_from_bus is not None:
            self.ctx.answers_from_bus.put(Utterance(message.text))
        else:
            self.ctx.inbox.put(Instruction(Utterance(message.text)))

    def load_scenario(self, scenario: Scenario) -> None:
        build_scene(self.plugins, scenario)

    def serve_answers(self) -> None:
        self.ctx.answers_from_bus = queue.Queue()

    def run(self) -> str:
        self.events.listeners.append(self._track)
        return self.machine.run()

    def _track(self, channel: str, payload: dict[str, Any]) -> None:
        if channel != "state":
            return
        if payload["trigger"] == "heard":
            self.tracker.snapshot()
        elif (
            payload["to"] in ("listen", "done", "fault", "aborted") and payload["from"] != "listen"
        ):
            result = self.ctx.results[-1] if self.ctx.results else None
            if result is not None and len(self.tracker.moved) < len(self.ctx.results):
                self.tracker.settle(len(self.ctx.results) - 1, result.destination)

    def report(self) -> dict[str, Any]:
        objects = self.plugins.robot.robot_objects() or []
        while (left := self.ctx.inbox.get(self.ctx.cancel)) is not None:
            text = left.utterance.text or "(audio)"
            truth = left.truth
            self.ctx.results.append(Result(
                text, "not_run", "the run ended before this instruction",
                expected_target=truth.target if truth else None,
                expected_destination=truth.destination if truth else None,
            ))
        instructions = []
        for i, result in enumerate(self.ctx.results):
            entry = result.as_dict()
            moved = next((m for m in self.tracker.moved if m.instruction == i), None)
            entry["moved_object"] = moved.object_id if moved else None
            entry["moved_object_box"] = moved.box if moved else None
            instructions.append(entry)
        return {
            "schema": 1,
            "robot": self.config.robot_id,
            "final_state": self.machine.state,
            "instructions": instructions,
            "objects": [
                {"id": o.id, "position": [round(float(c), 4) for c in o.position], "box": o.box}
                for o in objects
            ],
        }

    def close(self) -> None:
        try:
            self.plugins.close()
        finally:
            if self.bus is not None:
                self.bus.close()


def print_transition(out: TextIO = sys.stdout) -> Callable[[str, dict[str, Any]], None]:
    lock = threading.Lock()

    def show(channel: str, payload: dict[str, Any]) -> None:
        if channel != "state":
            return
        reason = f"  {payload['reason']}" if payload.get("reason") else ""
        with lock:
            print(
                f"  #{payload['seq']:<3} ep{payload['episode']} {payload['from']:>15} -> "
                f"{payload['to']:<15} ({payload['trigger']}){reason}",
                file=out,
                flush=True,
            )

    return show


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
