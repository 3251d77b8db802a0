"""`robot: pybullet` — the simulated cell: a six-axis arm with a suction cup, four boxes and
a top-down camera, headless (DIRECT + TinyRenderer) by default.

`workcell` (table, boxes, camera, scenario objects) and `suction` (cup, valve, pressure
sensor) are written for reuse by other simulated backends.
"""

from __future__ import annotations

from orchestrator.hookspecs import hookimpl
from plugins.robot.pybullet.backend import PyBulletRobot

__all__ = ["PyBulletRobot"]


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(PyBulletRobot)
