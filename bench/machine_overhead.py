"""Orchestrator overhead per transition, against a bare `transitions` machine.

Both machines make the same transitions (a pick-and-place episode with one clarification
and one pressure retry, repeated). The bare machine only fires triggers; saypick's also
runs its step loop, abort checks, the `fail`/`abort` guards, builds each transition's
event payload and hands it to the event listeners (one listener here, as the bus would
be). Printed: microseconds per transition for each, and the ratio, from the same run.

    python bench/machine_overhead.py [--episodes 2000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from transitions import Machine  # noqa: E402

from orchestrator.config import DialogueConfig, TaskConfig  # noqa: E402
from orchestrator.context import Events, Outcome  # noqa: E402
from orchestrator.machine import INITIAL, MODULES, TaskMachine, transitions_table  # noqa: E402
from orchestrator.types import CancelToken  # noqa: E402

EPISODE = [
    ("listen", "heard"),
    ("ground", "ambiguous"),
    ("clarify", "answered"),
    ("ground", "grounded"),
    ("plan", "planned"),
    ("pick", "picked"),
    ("verify_pressure", "retry"),
    ("pick", "picked"),
    ("verify_pressure", "sealed"),
    ("place", "placed"),
]


class Replay:
    """Stands in for a state's entry logic: returns the recorded outcome, does no work."""

    def __init__(self, name: str, script: list[str]) -> None:
        self.NAME = name
        self.script = script

    def run(self, ctx: SimpleNamespace) -> Outcome | None:
        if not self.script:
            return None
        return Outcome(self.script.pop(0), "")


def replay_modules(episodes: int) -> dict[str, Replay]:
    scripts: dict[str, list[str]] = {name: [] for name in MODULES}
    for _ in range(episodes):
        for state, trigger in EPISODE:
            scripts[state].append(trigger)
    scripts["listen"].append("finish")
    return {name: Replay(name, script) for name, script in scripts.items()}


def run_saypick(episodes: int, bus: object | None = None) -> tuple[float, int]:
    ctx = SimpleNamespace(
        cancel=CancelToken(),
        events=Events(),
        episode=0,
        clarifications=0,
        config=SimpleNamespace(dialogue=DialogueConfig(), task=TaskConfig()),
        fault_reason="",
    )
    received = []
    ctx.events.listeners.append(lambda channel, payload: received.append(payload["seq"]))
    if bus is not None:  # the real zenoh publication of every transition, as `run` does
        ctx.events.listeners.append(lambda channel, payload: bus.publish_state(payload))
    machine = TaskMachine(ctx, "bench", modules=replay_modules(episodes))  # type: ignore[arg-type]
    start = time.perf_counter()
    machine.run()
    elapsed = time.perf_counter() - start
    return elapsed, len(received)


def run_bare(episodes: int) -> tuple[float, int]:
    model = SimpleNamespace(can_clarify=lambda *a, **k: True)
    Machine(model=model, states=list(MODULES), transitions=transitions_table(),
            initial=INITIAL, auto_transitions=False)
    triggers = [t for _ in range(episodes) for _, t in EPISODE] + ["finish"]
    start = time.perf_counter()
    for trigger in triggers:
        model.trigger(trigger)
    return time.perf_counter() - start, len(triggers)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--bus", action="store_true",
                        help="also publish every transition on a real zenoh session")
    args = parser.parse_args()
    bus = None
    if args.bus:
        import socket

        from orchestrator.bus import BusConfig, EventBus

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        bus = EventBus(BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{port}"]}), "bench")
    ours, bare = [], []
    for _ in range(args.repeats):  # interleaved so both see the same machine state
        t, n = run_saypick(args.episodes, bus)
        ours.append(t / n * 1e6)
        t, n = run_bare(args.episodes)
        bare.append(t / n * 1e6)
    o, b = statistics.median(ours), statistics.median(bare)
    print(f"transitions per run:          {n}")
    print(f"bare transitions machine:     {b:8.2f} us/transition (median of {args.repeats})")
    print(f"saypick TaskMachine{' + zenoh' if bus else '        '}:  {o:8.2f} us/transition")
    label = "saypick TaskMachine + zenoh" if bus is not None else "saypick TaskMachine"
    print(f"overhead ratio ({label} / bare): {o / b:.2f}x  (+{o - b:.2f} us per transition)")
    if bus is not None:
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
