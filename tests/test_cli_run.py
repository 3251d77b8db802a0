"""`saypick run` as a user calls it: exit status, the JSON report, the event log."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAYPICK = [sys.executable, "-m", "orchestrator.cli"]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*SAYPICK, "run", "--no-bus", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


def test_report_and_log_of_a_typed_instruction(tmp_path: Path) -> None:
    report, log = tmp_path / "r.json", tmp_path / "events.jsonl"
    out = run("--scenario", "examples/scenarios/demo.yaml",
              "--say", "put the blue book in the top right box",
              "--report", str(report), "--log", str(log))
    assert out.returncode == 0, out.stderr
    data = json.loads(report.read_text())
    assert [(i["text"], i["outcome"]) for i in data["instructions"]] == [
        ("put the blue book in the top right box", "placed")
    ]
    objects = {o["id"]: o for o in data["objects"]}
    assert set(objects) == {"red_can", "blue_book", "yellow_ball", "green_box_a",
                            "green_box_b", "white_carton"}
    assert objects["blue_book"]["box"] == "tr"
    assert len(objects["blue_book"]["position"]) == 3
    assert "placed blue_book -> rests in tr (sent to tr): OK" in out.stdout
    events = [json.loads(line) for line in log.read_text().splitlines()]
    seqs = [e["seq"] for e in events if e["channel"] == "state"]
    assert seqs == list(range(1, len(seqs) + 1))
    assert any(e["channel"] == "perception" for e in events)


def test_exit_status_tells_when_an_instruction_was_not_carried_out(tmp_path: Path) -> None:
    out = run("--scenario", "examples/scenarios/porous.yaml", "--quiet")
    assert out.returncode == 1  # the sponge cannot be held
    out = run("--say", "put the red can into the bottom right box")  # an empty cell
    assert out.returncode == 1
    assert "no_target (the detector found no object)" in out.stdout


def test_nothing_to_do_is_a_clear_error() -> None:
    out = run()
    assert out.returncode == 2
    assert "nothing to do: give --say TEXT, or --scenario FILE" in out.stderr


def test_stop_ends_the_run_and_the_rest_is_reported_not_run(tmp_path: Path) -> None:
    report = tmp_path / "r.json"
    out = run("--scenario", "examples/scenarios/demo.yaml", "--quiet", "--report", str(report),
              "--say", "stop", "--say", "put the blue book in the top right box")
    assert out.returncode == 3
    data = json.loads(report.read_text())
    assert [(i["text"], i["outcome"]) for i in data["instructions"]] == [
        ("stop", "aborted"), ("put the blue book in the top right box", "not_run")
    ]
    assert data["final_state"] == "aborted"
