"""plan: ask the planner for pick and place poses and collision-free trajectories."""

from __future__ import annotations

from orchestrator.context import Outcome, TaskContext
from orchestrator.types import BOX_NAMES, PlanningFailed, PlanRequest

NAME = "plan"
OUTCOMES = {"planned": "pick", "plan_failed": "listen"}


def run(ctx: TaskContext) -> Outcome:
    assert ctx.frame is not None and ctx.target_index is not None and ctx.destination
    request = PlanRequest(
        description=ctx.description,
        frame=ctx.frame,
        target=ctx.detections[ctx.target_index],
        destination=ctx.destination,
        start=tuple(float(q) for q in ctx.joints()),
    )
    try:
        ctx.plan = ctx.plugins.planner.planner_plan(request=request)
    except PlanningFailed as exc:
        ctx.say(f"I can't plan that move: {exc}")
        ctx.finish("plan_failed", str(exc))
        return Outcome("plan_failed", str(exc))
    ctx.say(f"Moving it to the {BOX_NAMES[ctx.destination]} box.")
    return Outcome("planned", f"to {ctx.destination}")
