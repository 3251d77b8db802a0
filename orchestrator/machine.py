"""The task machine: the states of `states/`, wired with `transitions`, run one at a time.

The structure is data (`structure()`), built from each state module's OUTCOMES plus an
`abort` and a `fail` transition from every working state. `TaskMachine.run()` enters a
state, runs its entry logic, and fires the trigger it returns; every transition is
emitted as an event (the bus publishes them) with a sequence number.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from transitions import Machine

from orchestrator.context import Outcome, TaskContext
from orchestrator.messages import machine_checksum
from states import STATE_MODULES

log = logging.getLogger("saypick")

SCHEMA = 1
INITIAL = "listen"
TERMINAL = ("done", "fault")
RESTING = ("aborted",)  # where `run` stops after an abort; `serve` resumes from it
MODULES = {module.NAME: module for module in STATE_MODULES}
WORKING = tuple(n for n in MODULES if n not in ("done", "fault", "aborted"))


def transitions_table() -> list[dict[str, Any]]:
    table: list[dict[str, Any]] = []
    for module in STATE_MODULES:
        conditions = getattr(module, "CONDITIONS", {})
        for trigger, dest in module.OUTCOMES.items():
            row = {"trigger": trigger, "source": module.NAME, "dest": dest}
            if trigger in conditions:
                row["conditions"] = conditions[trigger]
            table.append(row)
    for name in WORKING:
        table.append({"trigger": "abort", "source": name, "dest": "aborted"})
        table.append({"trigger": "fail", "source": name, "dest": "fault"})
    table.append({"trigger": "fail", "source": "aborted", "dest": "fault"})
    return table


def structure() -> dict[str, Any]:
    """States, transitions and a checksum: what `saypick graph` draws and the bus serves."""
    body = {
        "schema": SCHEMA,
        "initial": INITIAL,
        "states": list(MODULES),
        "terminal": list(TERMINAL),
        "resting": list(RESTING),
        "transitions": transitions_table(),
    }
    return {**body, "checksum": machine_checksum(body)}


def mermaid() -> str:
    lines = ["stateDiagram-v2", f"    [*] --> {INITIAL}"]
    for row in transitions_table():
        label = row["trigger"] + (f" [{row['conditions']}]" if "conditions" in row else "")
        lines.append(f"    {row['source']} --> {row['dest']}: {label}")
    for name in TERMINAL:
        lines.append(f"    {name} --> [*]")
    for name in RESTING:
        lines.append(f"    {name} --> [*]: run ends here")
    return "\n".join(lines) + "\n"


class TaskMachine:
    """Runs a TaskContext through the states until a terminal state (or a rest)."""

    def __init__(
        self, ctx: TaskContext, robot_id: str, modules: dict[str, Any] | None = None
    ) -> None:
        self.ctx = ctx
        self.modules = modules or MODULES  # another table runs the same machine (benchmarks)
        self.robot_id = robot_id
        self.seq = 0
        self._lock = threading.Lock()
        self._pending_reason = ""
        self.machine = Machine(
            model=self,
            states=list(MODULES),
            transitions=transitions_table(),
            initial=INITIAL,
            auto_transitions=False,
            send_event=True,
            after_state_change="_emit_transition",
        )

    # the `transitions` model interface ------------------------------------------------
    state: str

    def can_clarify(self, event: Any = None) -> bool:
        return self.ctx.clarifications < self.ctx.config.dialogue.max_clarifications

    def _emit_transition(self, event: Any) -> None:
        with self._lock:
            self.seq += 1
            payload = {
                "schema": SCHEMA,
                "robot": self.robot_id,
                "seq": self.seq,
                "episode": self.ctx.episode,
                "from": event.transition.source,
                "to": event.transition.dest,
                "trigger": event.event.name,
                "t": time.time(),
                "reason": event.kwargs.get("reason") or None,
            }
        self.ctx.events.emit("state", payload)

    # running ------------------------------------------------------------------------
    def step(self) -> bool:
        """Run the current state's entry logic and fire its outcome; False when resting."""
        name = self.state
        ctx = self.ctx
        outcome: Outcome | None
        if ctx.cancel.cancelled and name in WORKING:
            outcome = Outcome("abort", ctx.cancel.reason or "abort requested")
        else:
            try:
                outcome = self.modules[name].run(ctx)
            except Exception as exc:  # any plugin or backend failure ends in `fault`
                reason = f"{name}: {type(exc).__name__}: {exc}"
                log.debug("fault in %s", name, exc_info=True)
                ctx.fault_reason = reason
                outcome = Outcome("fail", reason)
            if outcome is not None and ctx.cancel.cancelled and name in WORKING:
                if outcome.trigger not in ("abort", "fail"):
                    outcome = Outcome("abort", ctx.cancel.reason or "abort requested")
        if outcome is None:
            return False
        if outcome.trigger == "abort" and not ctx.cancel.cancelled:
            ctx.cancel.cancel(outcome.reason)
        fired = self.trigger(outcome.trigger, reason=outcome.reason)
        if not fired:
            raise RuntimeError(f"{name}: outcome '{outcome.trigger}' was refused by its guard")
        return True

    def reset(self) -> None:
        """Back to `listen` without a transition (a new trial on a freshly built scene)."""
        self.ctx.cancel.clear()
        self.machine.set_state(INITIAL)

    def run(self) -> str:
        while self.step():
            pass
        return self.state

    def request_abort(self, reason: str = "abort requested") -> None:
        """Ask the machine to stop (thread-safe); the current state's motion stops early."""
        self.ctx.cancel.cancel(reason)
