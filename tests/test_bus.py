"""The zenoh event bus, on real zenoh sessions over loopback TCP, across real processes."""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import zenoh
import zenoh.ext as zext

from orchestrator import messages
from orchestrator.bus import BusClient, BusConfig, BusError, EventBus, observe
from orchestrator.messages import InstructionMessage, MessageError

ROOT = Path(__file__).resolve().parents[1]
ROBOT = "sim-1"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot_config(port: int, **extra: object) -> BusConfig:
    return BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{port}"], **extra})


def python(code: str, *args: str, **popen: object) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        env=env,
        text=True,
        **popen,  # type: ignore[arg-type]
    )


def wait_for(predicate: Callable[[], bool], timeout_s: float = 10.0, what: str = "it") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def transition(seq: int, reason: str | None = None) -> dict:
    return {
        "seq": seq,
        "episode": 1,
        "from": "listen",
        "to": "ground",
        "trigger": "heard",
        "t": time.time(),
        "reason": reason,
    }


OBSERVER = """
    import logging, sys
    from orchestrator.bus import BusConfig, observe
    logging.basicConfig(level=logging.INFO, stream=sys.stderr)
    config = BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{sys.argv[1]}"]}).as_client()
    sys.exit(observe(config, robot="sim-1", as_json=True, max_events=int(sys.argv[2]),
                     timeout_s=30))
"""

# A run that publishes right after its session opens and exits right after the last one.
PUBLISHER = """
    import sys, time
    from orchestrator import messages
    from orchestrator.bus import BusConfig, EventBus
    config = BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{sys.argv[1]}"]})
    names = ["listen", "ground", "clarify", "plan", "pick", "verify_pressure", "place"]
    with EventBus(config, "sim-1") as bus:
        for seq in range(1, int(sys.argv[2]) + 1):
            sent = bus.publish_state({
                "seq": seq, "episode": seq // 7, "from": names[seq % 7],
                "to": names[(seq + 1) % 7], "trigger": "next", "t": time.time(),
                "reason": f"step {seq}" if seq % 3 else None,
            })
            print(messages.encode(sent).decode(), flush=True)
"""


def test_observer_started_first_sees_every_transition_of_each_run(tmp_path: Path) -> None:
    port, per_run = free_port(), 40
    errors = tmp_path / "observer.err"
    with errors.open("w") as err:
        observer = python(OBSERVER, str(port), str(2 * per_run), stdout=subprocess.PIPE, stderr=err)
    try:
        wait_for(lambda: "observing saypick/sim-1/state" in errors.read_text(), what="observer")
        sent: list[str] = []
        for _ in range(2):  # two runs one after the other, the observer up throughout
            run = subprocess.run(
                [sys.executable, "-c", textwrap.dedent(PUBLISHER), str(port), str(per_run)],
                env={**os.environ, "PYTHONPATH": str(ROOT)},
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert run.returncode == 0, run.stderr
            sent += run.stdout.splitlines()
        out, _ = observer.communicate(timeout=30)
    finally:
        observer.kill()
    assert observer.returncode == 0, errors.read_text()
    received = out.splitlines()
    assert received == sent  # every payload, in order, exactly as sent
    seqs = [json.loads(line)["seq"] for line in received]
    assert seqs == list(range(1, per_run + 1)) * 2
    assert "missing" not in errors.read_text()


def test_late_observer_gets_the_run_from_its_first_transition_and_gaps_are_reported(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.WARNING, logger="saypick.bus")
    port = free_port()
    got: list[int] = []
    with EventBus(robot_config(port, linger_s=0), ROBOT) as bus:
        for seq in (1, 2, 3):
            bus.publish_state(transition(seq))
        with BusClient(robot_config(port)) as client:
            # Joins after three transitions and while the robot is idle: the robot's token
            # tells it to fetch them.
            client.subscribe_states(lambda state: got.append(state.message["seq"]), ROBOT)
            wait_for(lambda: got == [1, 2, 3], what="the first three transitions")
            bus.publish_state(transition(4))
            bus.publish_state(transition(6))  # 5 never existed: reported, then skipped
            bus.publish_state(transition(7))
            wait_for(lambda: got[-1:] == [7], what="the later transitions")
    assert got == [1, 2, 3, 4, 6, 7]
    assert any("[sim-1] transitions #5-#5 are missing" in r.getMessage() for r in caplog.records)


SENDER = """
    import sys, time, zenoh
    from orchestrator.bus import BusConfig, send_instruction
    config = BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{sys.argv[1]}"]}).as_client()
    bad = [
        (b"pick the red cup", None),
        (b'{"text": "pick the red cup"}', None),
        (b'{"schema": 2, "text": "pick the red cup"}', None),
        (b'{"schema": 1, "text": 5}', None),
        (b'{"schema": 1, "text": "pick it", "priority": 1}', None),
        (b'\\xff\\xfe{"schema": 1}', None),
        (b'{"schema": 1, "text": "pick it"}', "image/png"),
        (b"[1, 2]", None),
        (b'{"schema": 1, "abort": false}', None),
        (b'{"schema": 1}', None),
    ]
    with zenoh.open(config.zenoh_config()) as session:
        publisher = session.declare_publisher("saypick/sim-1/instruction")
        deadline = time.monotonic() + 10
        while not publisher.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for payload, encoding in bad:
            publisher.put(payload, encoding=encoding)
    send_instruction(config, "sim-1", text="  pick the red cup ")
    send_instruction(config, "sim-1", abort=True)
"""


def test_malformed_instructions_are_logged_and_ignored(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, logger="saypick.bus")
    port = free_port()
    received: list[InstructionMessage] = []
    aborted = threading.Event()

    def broken(message: InstructionMessage) -> None:
        raise RuntimeError("a failing callback")

    def take(message: InstructionMessage) -> None:
        received.append(message)
        if message.abort:
            aborted.set()

    with EventBus(robot_config(port), ROBOT) as bus:
        bus.on_instruction(broken)
        bus.on_instruction(take)
        sender = python(SENDER, str(port), stderr=subprocess.PIPE)
        _, err = sender.communicate(timeout=30)
        assert sender.returncode == 0, err
        assert aborted.wait(10)
    assert received == [InstructionMessage(text="pick the red cup"), InstructionMessage(abort=True)]
    warnings = [
        r.getMessage() for r in caplog.records if r.name == "saypick.bus" and "malformed" in r.msg
    ]
    expected = [
        "payload is not JSON",
        "field 'schema' is missing",
        "field 'schema' must be 1, got 2",
        "field 'text' must be a string, got a number",
        "field 'priority' is not part of schema 1",
        "payload is not UTF-8 text",
        "encoding 'image/png' is not JSON",
        "payload must be a JSON object, got an array",
        "field 'abort' must be true when present",
        "field 'text' is missing",
    ]
    assert len(warnings) == len(expected)
    for line, reason in zip(warnings, expected, strict=True):
        assert "saypick/sim-1/instruction" in line and reason in line, line


def test_machine_queryable_returns_structure_and_checksum() -> None:
    port = free_port()
    structure = {
        "initial": "listen",
        "states": ["listen", "ground", "plan"],
        "transitions": [{"trigger": "heard", "source": "listen", "dest": "ground"}],
    }
    canonical = json.dumps(structure, sort_keys=True, separators=(",", ":"))
    with EventBus(robot_config(port), ROBOT) as bus, BusClient(robot_config(port)) as client:
        checksum = bus.serve_machine(structure)
        assert checksum == hashlib.sha256(canonical.encode()).hexdigest()
        reply = client.query_machine(ROBOT, timeout_s=10)
        assert reply == {
            "schema": 1,
            "robot": ROBOT,
            "checksum": checksum,
            "structure": structure,
        }
        # Same structure, other key order: same checksum.
        assert messages.machine_checksum(dict(reversed(structure.items()))) == checksum
        changed = {**structure, "states": ["listen", "ground", "plan", "pick"]}
        new_checksum = bus.serve_machine(changed)
        assert new_checksum != checksum
        assert client.query_machine(ROBOT, timeout_s=10)["checksum"] == new_checksum
        with pytest.raises(BusError, match="no robot 'other' answered on saypick/other/machine"):
            client.query_machine("other", timeout_s=0.3)
        with pytest.raises(BusError, match="no robot 'other' takes instructions"):
            client.send_instruction("other", text="pick the cup", timeout_s=0.3)


def test_liveliness_and_readable_observe_output() -> None:
    port = free_port()
    out, stop = io.StringIO(), threading.Event()
    codes: list[int] = []
    watcher = threading.Thread(
        target=lambda: codes.append(
            observe(robot_config(port), ROBOT, as_json=False, out=out, stop=stop, timeout_s=30)
        )
    )
    watcher.start()
    try:
        time.sleep(0.2)  # the observer is up first and keeps retrying the connection
        with EventBus(robot_config(port), ROBOT) as bus:
            wait_for(lambda: f"[{ROBOT}] appeared" in out.getvalue(), what="liveliness token")
            bus.publish_state(transition(1, reason="pick the red cup"))
            bus.publish_state({**transition(2), "from": "ground", "to": "plan", "trigger": "go"})
        wait_for(lambda: f"[{ROBOT}] gone" in out.getvalue(), what="token to disappear")
    finally:
        stop.set()
        watcher.join(10)
    assert codes == [0]
    assert out.getvalue().splitlines() == [
        "[sim-1] appeared",
        "[sim-1] #1 ep1 listen -> ground (heard): pick the red cup",
        "[sim-1] #2 ep1 ground -> plan (go)",
        "[sim-1] gone",
    ]


ROBOT_PROCESS = """
    import sys, time
    from orchestrator.bus import BusConfig, EventBus
    bus = EventBus(BusConfig.from_dict({"listen": [f"tcp/127.0.0.1:{sys.argv[1]}"]}), "sim-1")
    print("up", flush=True)
    time.sleep(60)
"""


def test_liveliness_token_vanishes_when_the_robot_process_is_killed() -> None:
    port = free_port()
    seen: list[tuple[str, bool]] = []
    with BusClient(robot_config(port)) as client:
        client.subscribe_alive(lambda robot, alive: seen.append((robot, alive)))
        robot = python(ROBOT_PROCESS, str(port), stdout=subprocess.PIPE)
        try:
            assert robot.stdout is not None and robot.stdout.readline().strip() == "up"
            wait_for(lambda: seen == [(ROBOT, True)], what="the robot to appear")
            robot.kill()  # no close(): the token must go with the process
            robot.wait(10)
            wait_for(lambda: seen == [(ROBOT, True), (ROBOT, False)], what="the robot to go")
        finally:
            robot.kill()
            robot.wait(10)


def test_dialogue_and_perception_reach_a_subscriber_and_bad_events_are_refused() -> None:
    port = free_port()
    with EventBus(robot_config(port, linger_s=0), ROBOT) as bus:
        got: list[dict] = []
        with zenoh.open(robot_config(port).as_client().zenoh_config()) as session:
            # History fetches what was published before this subscriber connected.
            subscriber = zext.declare_advanced_subscriber(
                session,
                f"saypick/{ROBOT}/*",
                lambda s: got.append(json.loads(s.payload.to_bytes())),
                history=zext.HistoryConfig(detect_late_publishers=True),
            )
            bus.publish_dialogue(
                {
                    "role": "operator",
                    "kind": "heard",
                    "text": "pick the cup",
                    "episode": 1,
                    "t": time.time(),
                }
            )
            bus.publish_perception(
                {
                    "episode": 1,
                    "sentences": ["pick the cup"],
                    "detections": [
                        {"box": [10.0, 20.0, 30.0, 40.0], "objectness": 0.9, "score": 0.7},
                        {"box": [50.0, 20.0, 30.0, 40.0], "objectness": 0.8, "score": 0.65},
                    ],
                    "destination_scores": {"tl": 0.1, "tr": 0.9, "bl": 0.0, "br": 0.2},
                    "target_candidates": [0, 1],
                    "box_candidates": ["tr"],
                    "t": time.time(),
                }
            )
            wait_for(lambda: len(got) == 2, what="dialogue and perception")
            subscriber.undeclare()
        assert {m["schema"] for m in got} == {1} and {m["robot"] for m in got} == {ROBOT}
        dialogue = next(m for m in got if "role" in m)
        perception = next(m for m in got if "detections" in m)
        assert dialogue["text"] == "pick the cup" and perception["target_candidates"] == [0, 1]

        with pytest.raises(MessageError, match="field 'kind' must be said or asked"):
            bus.publish_dialogue(
                {"role": "robot", "kind": "heard", "text": "hi", "episode": 1, "t": time.time()}
            )
        with pytest.raises(MessageError, match="field 'seq' is missing"):
            bus.publish_state({k: v for k, v in transition(1).items() if k != "seq"})
        bus.publish_state(transition(1))
        with pytest.raises(MessageError, match="field 'seq' must be above 1"):
            bus.publish_state(transition(1))
        with pytest.raises(MessageError, match="field 'robot' is 'other'"):
            bus.publish_state({**transition(6), "robot": "other"})


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        ({"listn": []}, "bus.listn: unknown key"),
        ({"enabled": "yes"}, "bus.enabled: must be true or false, got 'yes'"),
        ({"mode": "router"}, "bus.mode: must be peer or client, got 'router'"),
        ({"listen": "tcp/127.0.0.1:7557"}, "bus.listen: must be a list of endpoints"),
        ({"listen": ["127.0.0.1:7557"]}, "bus.listen[0]: '127.0.0.1:7557' is not an endpoint"),
        ({"listen": ["tcp/127.0.0.1:99999"]}, "bus.listen[0]: 'tcp/127.0.0.1:99999': port must"),
        ({"listen": ["tcp/localhost"]}, "bus.listen[0]: 'tcp/localhost': address must be host:"),
        ({"connect": [7557]}, "bus.connect[0]: must be an endpoint string"),
        ({"connect": ["http/127.0.0.1:80"]}, "protocol 'http' is not one of"),
        ({"multicast_scouting": 1}, "bus.multicast_scouting: must be true or false, got 1"),
        ({"mode": "client"}, "bus.connect: must list at least one router endpoint"),
        ({"linger_s": -1}, "bus.linger_s: must be a number of seconds in [0, 60]"),
        ({"history": 0}, "bus.history: must be an integer in [1, 1000000]"),
    ],
)
def test_bad_bus_config_names_the_key_and_the_rule(bad: dict, message: str) -> None:
    with pytest.raises(ValueError) as caught:
        BusConfig.from_dict(bad)
    assert message in str(caught.value)
    with pytest.raises(ValueError, match=r"^robot\.yaml: bus\."):
        BusConfig.from_dict(bad, where="robot.yaml: bus")


def test_config_defaults_and_the_client_side() -> None:
    config = BusConfig.from_dict({})
    assert (config.enabled, config.mode, config.multicast_scouting) == (True, "peer", False)
    assert config.listen == ("tcp/127.0.0.1:7557",) and config.connect == ()
    client = BusConfig.from_dict(
        {"listen": ["tcp/0.0.0.0:7500"], "connect": ["tcp/10.0.0.2:7557"]}
    ).as_client()
    assert client.listen == ()
    assert client.connect == ("tcp/10.0.0.2:7557", "tcp/127.0.0.1:7500")
    assert client.as_client() == client
    with pytest.raises(BusError, match="bus.enabled is false"):
        EventBus(BusConfig.from_dict({"enabled": False}), ROBOT)


def test_port_in_use_names_the_endpoint_and_the_key() -> None:
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(BusError) as caught:
            EventBus(robot_config(port), ROBOT)
    text = str(caught.value)
    assert f"bus.listen: cannot listen on tcp/127.0.0.1:{port}" in text
    assert "already in use" in text
