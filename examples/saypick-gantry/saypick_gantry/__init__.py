"""`robot: gantry` — a Cartesian gantry with a suction cup over saypick's simulated cell.

An example of a robot backend shipped as its own package: it registers through the
`saypick.plugins` entry point exactly as the built-in plugins do.
"""

from __future__ import annotations

from orchestrator.hookspecs import hookimpl
from saypick_gantry.backend import GantryRobot

__all__ = ["GantryRobot"]
__version__ = "0.1.0"


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(GantryRobot)
