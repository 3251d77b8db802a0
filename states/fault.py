"""fault: a plugin or the robot failed. Report why and make the cell safe if possible."""

from __future__ import annotations

import logging

from orchestrator.context import TaskContext
from states.aborted import retrace_home

NAME = "fault"
OUTCOMES: dict[str, str] = {}
log = logging.getLogger("saypick")


def run(ctx: TaskContext) -> None:
    reason = ctx.fault_reason or "unknown failure"
    try:
        ctx.cancel.clear()
        retrace_home(ctx)
    except Exception as exc:  # the backend may be the thing that broke
        log.error("could not make the cell safe after the fault: %s", exc)
    if ctx.instruction is not None:
        ctx.finish("fault", reason)
    try:
        ctx.say(f"I had to stop: {reason}")
    except Exception:
        log.error("fault: %s", reason)
    return None
