"""place: carry the object over the destination box, release it, and go home."""

from __future__ import annotations

from orchestrator.context import Outcome, TaskContext

NAME = "place"
OUTCOMES = {"placed": "listen"}


def run(ctx: TaskContext) -> Outcome:
    plan = ctx.plan
    assert plan is not None and ctx.destination is not None
    for trajectory in plan.place:
        if not ctx.execute(trajectory):
            return Outcome("abort", f"stopped during {trajectory.name}")
    ctx.set_vacuum(False)
    ctx.released_at_destination = True
    ctx.trail.clear()  # from here an abort only has the retreat left to do
    ctx.plugins.robot.robot_wait(seconds=ctx.config.task.release_wait_s)
    for trajectory in plan.retreat:
        if not ctx.execute(trajectory):
            return Outcome("abort", f"stopped during {trajectory.name}")
    ctx.trail.clear()  # home again: nothing to retrace
    ctx.released_at_destination = False
    ctx.finish("placed")
    return Outcome("placed", f"in {ctx.destination}")
