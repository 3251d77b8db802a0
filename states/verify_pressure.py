"""verify_pressure: after the lift, the vacuum must hold; if not, release and try again."""

from __future__ import annotations

from orchestrator.context import Outcome, TaskContext

NAME = "verify_pressure"
OUTCOMES = {"sealed": "place", "retry": "pick", "grasp_failed": "listen"}


def run(ctx: TaskContext) -> Outcome:
    task = ctx.config.task
    reading = ctx.plugins.robot.robot_pressure()
    if reading.kpa <= task.pressure_threshold_kpa:
        return Outcome("sealed", f"{reading.kpa:.1f} kPa")
    ctx.set_vacuum(False)
    ctx.plugins.robot.robot_wait(seconds=task.release_wait_s)
    why = f"{reading.kpa:.1f} kPa, above the {task.pressure_threshold_kpa:.1f} kPa threshold"
    seal = ctx.seal_reading  # what the cup met on the object, before the lift
    if seal is not None and seal.note:
        why += f"; on the object: {seal.kpa:.1f} kPa, {seal.note}"
    if ctx.attempts <= task.pick_retries:
        return Outcome("retry", f"no seal ({why}); attempt {ctx.attempts + 1}")
    assert ctx.plan is not None
    # Back home the way we came (the approach is already undone by the lift).
    for trajectory in reversed(ctx.plan.pick[:-1]):
        ctx.execute(trajectory.reversed())
    ctx.say(f"I couldn't hold the object after {ctx.attempts} attempts ({why}).")
    ctx.finish("grasp_failed", why)
    return Outcome("grasp_failed", why)
