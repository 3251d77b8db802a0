"""pick: move down onto the target, open the vacuum, wait for the seal, lift."""

from __future__ import annotations

import numpy as np

from orchestrator.context import Outcome, TaskContext

NAME = "pick"
OUTCOMES = {"picked": "verify_pressure"}
SEAL_POLL_S = 0.05


def run(ctx: TaskContext) -> Outcome:
    plan = ctx.plan
    assert plan is not None
    approach = plan.pick[-1]
    # A retry starts above the target, where the last lift ended: only the approach is left.
    at_pregrasp = np.allclose(ctx.joints(), approach.waypoints[0], atol=1e-2)
    for trajectory in plan.pick[-1:] if at_pregrasp else plan.pick:
        if not ctx.execute(trajectory):
            return Outcome("abort", f"stopped during {trajectory.name}")
    ctx.attempts += 1
    ctx.set_vacuum(True)
    threshold = ctx.config.task.pressure_threshold_kpa
    waited = 0.0
    while waited < ctx.config.task.seal_timeout_s and not ctx.cancel.cancelled:
        ctx.seal_reading = ctx.plugins.robot.robot_pressure()
        if ctx.seal_reading.kpa <= threshold:
            break
        ctx.plugins.robot.robot_wait(seconds=SEAL_POLL_S)
        waited += SEAL_POLL_S
    for trajectory in plan.lift:
        if not ctx.execute_from_here(trajectory):
            return Outcome("abort", f"stopped during {trajectory.name}")
    return Outcome("picked", f"attempt {ctx.attempts}")
