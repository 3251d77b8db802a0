"""done: every instruction has been handled."""

from __future__ import annotations

from orchestrator.context import TaskContext

NAME = "done"
OUTCOMES: dict[str, str] = {}


def run(ctx: TaskContext) -> None:
    placed = sum(1 for r in ctx.results if r.outcome == "placed")
    ctx.say(f"Done: {placed} of {len(ctx.results)} instructions carried out.")
    return None
