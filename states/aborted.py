"""aborted: stop safely. An object in the cup goes back where it was picked, never
dropped over a box it was not meant for; then the arm retraces its path home.
"""

from __future__ import annotations

from orchestrator.context import Outcome, TaskContext
from orchestrator.types import CancelToken

NAME = "aborted"
OUTCOMES = {"resume": "listen"}


def run(ctx: TaskContext) -> Outcome | None:
    reason = ctx.cancel.reason or "abort requested"
    ctx.cancel.clear()  # the safe-stop motions below must run to the end
    retrace_home(ctx)
    if ctx.instruction is not None:
        if ctx.released_at_destination:
            ctx.finish("placed", f"released in the destination box before: {reason}")
        else:
            ctx.finish("aborted", reason)
    ctx.say("Stopped.")
    if ctx.inbox.keep_open:
        return Outcome("resume", "ready for the next instruction")
    return None


def retrace_home(ctx: TaskContext) -> None:
    """Follow the motions since home backwards and end at home with the valve closed.

    Retracing passes through the pick contact pose (where the approach ended), so an
    object still in the cup is put down exactly where it was taken from. After a release
    in the destination box only the retreat is left to finish.
    """
    # The safe stop has a token of its own: a second "stop" must not cut it short and
    # leave the object to be dropped wherever the arm happens to be.
    safe = CancelToken()
    approach = ctx.plan.pick[-1].name if ctx.plan is not None else None
    holding = ctx.vacuum_on and not ctx.released_at_destination
    for trajectory in reversed(ctx.trail):
        if holding and trajectory.name == approach:
            _release(ctx)
            holding = False
        if not ctx.plugins.robot.robot_execute(trajectory=trajectory.reversed(), cancel=safe):
            raise RuntimeError(f"safe stop: the robot did not finish retracing {trajectory.name}")
    if ctx.released_at_destination and ctx.plan is not None:
        for trajectory in ctx.plan.retreat:
            ctx.plugins.robot.robot_execute(trajectory=trajectory, cancel=safe)
    if ctx.vacuum_on and not holding:
        _release(ctx)
    ctx.trail.clear()


def _release(ctx: TaskContext) -> None:
    ctx.set_vacuum(False)
    ctx.plugins.robot.robot_wait(seconds=ctx.config.task.release_wait_s)
