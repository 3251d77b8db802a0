"""The machine's structure is data: the paths the brief names exist, and `graph` shows them."""

from __future__ import annotations

import json
from pathlib import Path

from orchestrator.cli import main
from orchestrator.machine import MODULES, WORKING, structure, transitions_table


def edges() -> set[tuple[str, str, str]]:
    return {(r["source"], r["trigger"], r["dest"]) for r in transitions_table()}


def test_the_main_path_and_its_detours() -> None:
    e = edges()
    for step in [
        ("listen", "heard", "ground"),
        ("ground", "ambiguous", "clarify"),
        ("clarify", "answered", "ground"),
        ("ground", "grounded", "plan"),
        ("ground", "gave_up", "listen"),
        ("plan", "planned", "pick"),
        ("plan", "plan_failed", "listen"),
        ("pick", "picked", "verify_pressure"),
        ("verify_pressure", "sealed", "place"),
        ("verify_pressure", "retry", "pick"),
        ("verify_pressure", "grasp_failed", "listen"),
        ("place", "placed", "listen"),
        ("listen", "finish", "done"),
    ]:
        assert step in e


def test_abort_and_fail_leave_every_working_state() -> None:
    e = edges()
    assert set(WORKING) == {
        "listen",
        "ground",
        "clarify",
        "plan",
        "pick",
        "verify_pressure",
        "place",
    }
    for name in WORKING:
        assert (name, "abort", "aborted") in e
        assert (name, "fail", "fault") in e


def test_every_state_has_its_own_module_with_entry_logic() -> None:
    for name, module in MODULES.items():
        assert module.__name__ == f"states.{name}"
        assert callable(module.run)
        for dest in module.OUTCOMES.values():
            assert dest in MODULES


def test_checksum_is_stable_and_the_one_the_bus_serves() -> None:
    from orchestrator.messages import machine_reply

    a = structure()
    assert a["checksum"] == structure()["checksum"]
    assert machine_reply("sim-1", a)["checksum"] == a["checksum"]


def test_graph_prints_mermaid_and_json(capsys) -> None:
    assert main(["graph"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("stateDiagram-v2")
    assert "ground --> clarify: ambiguous [can_clarify]" in text
    assert main(["graph", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["checksum"] == structure()["checksum"]


def test_graph_draws_an_image_with_graphviz(tmp_path: Path) -> None:
    # graphviz comes with `make setup`
    out = tmp_path / "machine.png"
    assert main(["graph", "--output", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_robot_asks_about_look_alikes_not_about_boxes_its_detector_doubts() -> None:
    from orchestrator.types import BBox, Detection
    from states.ground import asked_about

    def boxes(*scores: float) -> list[Detection]:
        return [Detection(BBox(10.0 * i, 0.0, 8.0, 8.0), s) for i, s in enumerate(scores)]

    # a sure look-alike within the margin is asked about; a demoted second box is not
    assert asked_about([0, 1, 2], boxes(0.99, 0.97, 0.3), 0.8) == [0, 1]
    assert asked_about([0, 2], boxes(0.99, 0.97, 0.3), 0.8) == [0]
    # a weak best candidate still competes with the boxes scored at least as well as it
    assert asked_about([2, 0], boxes(0.99, 0.97, 0.3), 0.8) == [2, 0]
    assert asked_about([2, 3], boxes(0.99, 0.97, 0.3, 0.25), 0.8) == [2]
    # a detector whose scores never reach the floor (another plugin's scale) still asks
    assert asked_about([0, 1], boxes(0.5, 0.5), 0.8) == [0, 1]
    assert asked_about([0, 1], boxes(0.99, 0.3), 0.0) == [0, 1]  # 0: every candidate


def test_a_sure_box_goes_first_over_a_half_box_the_grounder_scores_a_hair_above_it() -> None:
    from orchestrator.types import BBox, Detection
    from states.ground import firm_first

    half = Detection(BBox(0.0, 0.0, 20.0, 40.0), 0.3)  # the top half of the object below
    whole = Detection(BBox(0.0, 0.0, 20.0, 80.0), 0.95)
    elsewhere = Detection(BBox(100.0, 0.0, 20.0, 80.0), 0.95)
    detections = [half, whole, elsewhere]
    # the half box leads by less than the margin: the whole box is chosen instead
    assert firm_first([0, 1, 2], [0.40, 0.37, 0.36], detections, 0.05, 0.5) == [1, 0, 2]
    # a lead beyond the margin is the grounder's to keep
    assert firm_first([0, 1, 2], [0.40, 0.30, 0.20], detections, 0.05, 0.5) == [0, 1, 2]
    # a sure box on another spot is a look-alike to ask about, not the same object
    assert firm_first([0, 2, 1], [0.40, 0.30, 0.37], detections, 0.05, 0.5) == [0, 2, 1]
    # a sure best box stays first; 0 turns the rule off
    assert firm_first([1, 0], [0.40, 0.39, 0.1], detections, 0.05, 0.5) == [1, 0]
    assert firm_first([0, 1], [0.40, 0.37, 0.1], detections, 0.05, 0.0) == [0, 1]
