"""How long a state transition takes from `EventBus.publish_state` to an observer.

Two processes on loopback: this one publishes N transition-sized events at a steady rate
as a robot would (`EventBus`), a child process receives them as `saypick observe` does
(`BusClient.subscribe_states`, ordering layer included) and echoes each seq back.

Two figures, both taken where the observer's callback runs:
  one-way     receiver's time.time() minus the `t` the sender put in the event. Both
              processes read the same system clock, so this is valid on one machine only.
  rtt/2       half the round trip publish -> observer -> echo -> sender, timed with the
              sender's monotonic clock alone (no clock comparison at all; the echo leg is
              a plain zenoh put, so this slightly understates the observer path).

    python bench/bus_latency.py            # 1000 events at 200/s
    python bench/bus_latency.py --count 5000 --rate 1000 --json
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from orchestrator.bus import BusClient, BusConfig, EventBus, ReceivedState, key  # noqa: E402

ROBOT = "bench-1"
ECHO = key(ROBOT, "bench-echo")
STATES = ["listen", "ground", "clarify", "plan", "pick", "verify_pressure", "place"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def percentile(values: list[float], p: float) -> float:
    """Nearest-rank percentile (values need not be sorted)."""
    ordered = sorted(values)
    rank = max(1, min(len(ordered), round(p / 100.0 * len(ordered) + 0.5)))
    return ordered[rank - 1]


def stats_ms(values_s: list[float]) -> dict[str, float]:
    if not values_s:
        return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "p50": round(percentile(values_s, 50) * 1e3, 3),
        "p99": round(percentile(values_s, 99) * 1e3, 3),
        "max": round(max(values_s) * 1e3, 3),
    }


def receive(port: int, count: int, timeout_s: float) -> None:
    """The observer process: take transitions, echo each seq, report one-way delays."""
    config = BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{port}"]})
    one_way: list[float] = []
    seqs: list[int] = []
    done = threading.Event()
    with BusClient(config) as client:
        echo = client.session.declare_publisher(ECHO)

        def take(state: ReceivedState) -> None:  # runs on the client's dispatcher thread
            one_way.append(time.time() - state.message["t"])
            seqs.append(state.message["seq"])
            echo.put(str(state.message["seq"]))
            if len(seqs) >= count:
                done.set()

        client.subscribe_states(take, ROBOT)
        print("ready", flush=True)
        done.wait(timeout_s)
    report = {"received": len(seqs), "in_order": seqs == list(range(1, len(seqs) + 1))}
    print(json.dumps({**report, "one_way_s": one_way}), flush=True)


def run(count: int, rate: float, port: int) -> dict[str, Any]:
    timeout_s = count / rate + 20.0
    receiver = subprocess.Popen(
        [sys.executable, __file__, "--role", "receiver", "--port", str(port)]
        + ["--count", str(count), "--timeout", str(timeout_s)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    try:
        assert receiver.stdout is not None
        if receiver.stdout.readline().strip() != "ready":
            raise SystemExit("the receiver process did not start")
        sent_at: dict[int, float] = {}
        echoes: queue.SimpleQueue[tuple[int, float]] = queue.SimpleQueue()
        config = BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{port}"]})
        with EventBus(config, ROBOT) as bus:
            bus.session.declare_subscriber(
                ECHO,
                lambda s: echoes.put((int(s.payload.to_string()), time.monotonic())),
            )
            # Start timing once the observer is connected, so no event waits on a connect.
            deadline = time.monotonic() + 10
            while not bus.session.info.peers_zid() and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.3)
            start = time.monotonic()
            for seq in range(1, count + 1):
                pause = start + (seq - 1) / rate - time.monotonic()
                if pause > 0:
                    time.sleep(pause)
                sent_at[seq] = time.monotonic()
                bus.publish_state(
                    {
                        "seq": seq,
                        "episode": seq // 7,
                        "from": STATES[seq % 7],
                        "to": STATES[(seq + 1) % 7],
                        "trigger": "next",
                        "t": time.time(),
                        "reason": "target #3, destination tr (2 candidates within 0.1)",
                    }
                )
            wait_until = time.monotonic() + 5
            round_trips: list[float] = []
            while len(round_trips) < count and time.monotonic() < wait_until:
                try:
                    seq, back = echoes.get(timeout=0.1)
                except queue.Empty:
                    continue
                round_trips.append(back - sent_at[seq])
        out, _ = receiver.communicate(timeout=timeout_s)
    finally:
        if receiver.poll() is None:
            receiver.kill()
    report = json.loads(out.strip().splitlines()[-1])
    return {
        "count": count,
        "rate_hz": rate,
        "received": report["received"],
        "in_order": report["in_order"],
        "echoes": len(round_trips),
        "one_way_ms": stats_ms(report["one_way_s"]),
        "rtt_half_ms": stats_ms([r / 2 for r in round_trips]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description="Delivery latency of state transitions between two processes on loopback."
    )
    parser.add_argument("--count", type=int, default=1000, help="transitions to send (1000)")
    parser.add_argument("--rate", type=float, default=200.0, help="transitions per second (200)")
    parser.add_argument("--port", type=int, help="loopback TCP port (default: a free one)")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")
    parser.add_argument(
        "--role", choices=["sender", "receiver"], default="sender", help=argparse.SUPPRESS
    )
    parser.add_argument("--timeout", type=float, default=60.0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.count < 1 or args.rate <= 0:
        parser.error("--count must be >= 1 and --rate > 0")
    if args.role == "receiver":
        receive(args.port, args.count, args.timeout)
        return 0
    result = run(args.count, args.rate, args.port or free_port())
    if args.json:
        print(json.dumps(result))
    else:
        ow, rt = result["one_way_ms"], result["rtt_half_ms"]
        print(f"{result['count']} transitions at {result['rate_hz']:g}/s over loopback TCP")
        print(
            f"  received {result['received']}/{result['count']}"
            f" ({'in order, none missing' if result['in_order'] else 'OUT OF ORDER or missing'}),"
            f" echoes {result['echoes']}/{result['count']}"
        )
        print(
            f"  one-way (time.time, same machine): p50 {ow['p50']:.3f} ms  p99 {ow['p99']:.3f} ms"
            f"  max {ow['max']:.3f} ms"
        )
        print(
            f"  round trip / 2 (monotonic):        p50 {rt['p50']:.3f} ms  p99 {rt['p99']:.3f} ms"
            f"  max {rt['max']:.3f} ms"
        )
    ok = result["received"] == result["count"] and result["in_order"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
