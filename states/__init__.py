"""One module per state of the task machine.

Each module declares `NAME`, `OUTCOMES` (trigger -> next state) and `run(ctx)`, the
state's entry logic, which returns the `Outcome` to fire (or None to rest there).
Abort (to `aborted`) and plugin failure (to `fault`) are added to every working state
by the machine itself.
"""

from states import (
    aborted,
    clarify,
    done,
    fault,
    ground,
    listen,
    pick,
    place,
    plan,
    verify_pressure,
)

STATE_MODULES = (listen, ground, clarify, plan, pick, verify_pressure, place, aborted, fault, done)

__all__ = ["STATE_MODULES"]
