"""Across processes, as users run it: `saypick observe` watching `saypick run`, and
`saypick serve` taking instructions (and garbage) from the bus."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import yaml
import zenoh

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "examples" / "scenarios" / "demo.yaml"
SAYPICK = [sys.executable, "-m", "orchestrator.cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_config(tmp_path: Path, robot_id: str) -> tuple[Path, int]:
    # the baseline perception (ground truth + word matching): dialogue is predictable
    raw = yaml.safe_load((ROOT / "config" / "baseline.yaml").read_text())
    port = free_port()
    raw["robot_id"] = robot_id
    raw["bus"]["listen"] = [f"tcp/127.0.0.1:{port}"]
    path = tmp_path / f"{robot_id}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path, port


def start(args: list[str], tmp_path: Path, name: str) -> tuple[subprocess.Popen, Path, Path]:
    out, err = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
    proc = subprocess.Popen(
        [*SAYPICK, *args],
        stdout=out.open("w"),
        stderr=err.open("w"),
        cwd=ROOT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        # a test run started in the background (`cmd &` in a script) hands its children
        # SIGINT ignored; these tests stop the processes with Ctrl-C, so restore it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    return proc, out, err


def wait_for(predicate, timeout_s: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def test_observe_started_first_receives_every_transition_of_a_run(tmp_path: Path) -> None:
    config, _ = write_config(tmp_path, "e2e-observe")
    observer, obs_out, obs_err = start(
        [
            "observe",
            "--config",
            str(config),
            "--robot",
            "e2e-observe",
            "--json",
            "--timeout",
            "120",
        ],
        tmp_path,
        "observe",
    )
    try:
        wait_for(lambda: "observing" in obs_err.read_text(), 20, "the observer to subscribe")
        run = subprocess.run(
            [*SAYPICK, "run", "--config", str(config), "--scenario", str(DEMO)],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=180,
        )
        assert run.returncode == 0, run.stderr
        printed = [int(n) for n in re.findall(r"^\s+#(\d+)\s", run.stdout, re.M)]
        assert printed == list(range(1, len(printed) + 1)) and len(printed) > 10

        def all_arrived() -> bool:
            return len(obs_out.read_text().splitlines()) >= len(printed)

        wait_for(all_arrived, 10, "every transition at the observer")
    finally:
        observer.send_signal(signal.SIGINT)
        observer.wait(timeout=10)
    lines = obs_out.read_text().splitlines()
    payloads = [json.loads(line) for line in lines]
    assert [p["seq"] for p in payloads] == printed  # in order, none missing, none extra
    for p in payloads:
        assert {"schema", "seq", "episode", "from", "to", "trigger", "t", "reason"} <= set(p)
    assert payloads[0]["from"] == "listen" and payloads[-1]["to"] == "done"
    assert observer.returncode == 0


def test_serve_takes_instructions_from_the_bus_and_survives_garbage(tmp_path: Path) -> None:
    config, port = write_config(tmp_path, "e2e-serve")
    server, _, serve_err = start(
        ["serve", "--config", str(config), "--scenario", str(DEMO), "--quiet"], tmp_path, "serve"
    )
    observer, obs_out, obs_err = start(
        ["observe", "--config", str(config), "--robot", "e2e-serve", "--json", "--timeout", "120"],
        tmp_path,
        "observe",
    )
    try:
        wait_for(lambda: "serving robot" in serve_err.read_text(), 30, "the server to start")
        wait_for(lambda: "observing" in obs_err.read_text(), 20, "the observer to subscribe")
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        conf.insert_json5("listen/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as session:
            time.sleep(0.5)
            key = "saypick/e2e-serve/instruction"
            for garbage in [b"\xff\xfe not json", b'{"schema": 9, "text": "x"}', b'{"text": 3}']:
                session.put(key, garbage)
        said = subprocess.run(
            [*SAYPICK, "say", "--config", str(config), "put the red can into the bottom right box"],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=60,
        )
        assert said.returncode == 0, said.stderr

        def placed() -> bool:
            return any(
                json.loads(line)["trigger"] == "placed" for line in obs_out.read_text().splitlines()
            )

        wait_for(placed, 90, "the instruction to be carried out")
        assert server.poll() is None, "the server survived the malformed messages"
        assert "malformed" in serve_err.read_text()
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=30)
        observer.send_signal(signal.SIGINT)
        observer.wait(timeout=10)
    assert server.returncode == 0, serve_err.read_text()
    triggers = [json.loads(line)["trigger"] for line in obs_out.read_text().splitlines()]
    assert triggers[:6] == ["heard", "grounded", "planned", "picked", "sealed", "placed"]
