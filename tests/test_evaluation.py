"""`saypick eval`: the paper's figures on scenario files, each recomputable from the
per-instruction records; bad input is a clear error; the simulated operator's reply
follows the paper's protocol; AP50 leaves slivers out."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from orchestrator import cli
from orchestrator.evaluation import clarification_replies
from orchestrator.scenario import load_scenario, parse_scenario
from plugins.detector.ssd.metrics import average_precision

ROOT = Path(__file__).resolve().parents[1]
SAYPICK = ROOT / ".venv" / "bin" / "saypick"
DEMO = ROOT / "examples" / "scenarios" / "demo.yaml"
ORACLE_LEXICAL = "detector=sim-oracle,grounder=lexical-baseline"

SUMMARY_KEYS = {
    "n_instructions", "detection_ap50", "destination_top1", "target_top1", "target_top2",
    "target_top1_unique", "target_top2_unique", "judged_ambiguous_rate",
    "target_top1_unambiguous", "target_top1_ambiguous", "target_top1_with_clarification",
    "decision_latency_ms_p50", "decision_latency_ms_p95",
}
RECORD_KEYS = {
    "scenario", "text", "target", "destination", "predicted_destination", "chosen_box",
    "target_box", "iou", "correct", "top2_hit", "judged_ambiguous", "candidates",
    "correct_after_clarification",
}

TWO_THINGS = """\
format: 1
name: two-things
seed: 5
objects:
  - id: red_can
    shape: cylinder
    size: [0.033, 0.12]
    color: red
    box: tl
    at: [0, 0]
  - id: blue_book
    shape: box
    size: [0.15, 0.21, 0.03]
    color: blue
    box: br
    at: [0, 0]
instructions:
  - text: "put the red can into the top right box"
    target: red_can
    destination: tr
    answers: ["the one in the top left box", "the red one"]
"""


def eval_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(SAYPICK), "eval", "--quiet", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=120)


def share(flags: list[bool]) -> float | None:
    return sum(flags) / len(flags) if flags else None


def test_eval_figures_are_the_records_summed_up(tmp_path: Path) -> None:
    out_json = tmp_path / "eval.json"
    out = eval_cli(str(DEMO), "--plugins", ORACLE_LEXICAL, "--json", str(out_json))
    assert out.returncode == 0, out.stderr
    assert "Table I" in out.stdout and "Table II" in out.stdout
    assert "decision latency" in out.stdout
    # the oracle gives no ranking of its own: AP50 is measured on its boxes, which find all
    assert "AP50 over the detector's 6.0 boxes per scene (it gives no ranking" in out.stdout
    assert "box 6 of the 6 objects (100.0%" in out.stdout
    data = json.loads(out_json.read_text())
    assert set(data) == SUMMARY_KEYS | {"records"}
    records = data["records"]
    scenario = load_scenario(DEMO)
    assert data["n_instructions"] == len(records) == len(scenario.instructions) == 3
    assert all(set(r) == RECORD_KEYS for r in records)
    assert [(r["scenario"], r["text"]) for r in records] == [
        ("demo", i.text) for i in scenario.instructions]
    assert data["detection_ap50"] == pytest.approx(1.0)  # the oracle finds everything

    for r in records:
        assert r["correct"] == (r["iou"] >= 0.5)
        assert r["chosen_box"] == r["candidates"][0]
        assert r["judged_ambiguous"] == (len(r["candidates"]) > 1)
        if not r["judged_ambiguous"]:
            assert r["correct_after_clarification"] == r["correct"]
    # the two green boxes are one description: the robot has to ask
    assert [r["judged_ambiguous"] for r in records] == [False, True, False]

    unique = [r for r, i in zip(records, scenario.instructions, strict=True) if not i.answers]
    clear = [r for r in records if not r["judged_ambiguous"]]
    ambiguous = [r for r in records if r["judged_ambiguous"]]
    recomputed = {
        "destination_top1": share([r["predicted_destination"] == r["destination"]
                                   for r in records]),
        "target_top1": share([r["correct"] for r in records]),
        "target_top2": share([r["top2_hit"] for r in records]),
        "target_top1_unique": share([r["correct"] for r in unique]),
        "target_top2_unique": share([r["top2_hit"] for r in unique]),
        "judged_ambiguous_rate": share([r["judged_ambiguous"] for r in records]),
        "target_top1_unambiguous": share([r["correct"] for r in clear]),
        "target_top1_ambiguous": share([r["correct"] for r in ambiguous]),
        "target_top1_with_clarification": share([r["correct_after_clarification"]
                                                 for r in records]),
    }
    assert {k: data[k] for k in recomputed} == pytest.approx(recomputed)
    p50, p95 = data["decision_latency_ms_p50"], data["decision_latency_ms_p95"]
    assert 0 < p50 <= p95


def test_every_miss_gets_a_picture_and_nothing_else_does(tmp_path: Path) -> None:
    import cv2

    scenario = tmp_path / "misses.yaml"
    scenario.write_text(TWO_THINGS.replace("name: two-things", "name: misses").replace(
        "instructions:\n", "instructions:\n"
        "  - text: \"put the blue book into the top right box\"\n"
        "    target: red_can\n"
        "    destination: tr\n"))  # describes the book: the red can is missed by design
    folder = tmp_path / "misses"
    out = eval_cli(str(scenario), "--plugins", ORACLE_LEXICAL, "--misses", str(folder))
    assert out.returncode == 0, out.stderr
    assert "1 picture of misses in" in out.stdout
    assert sorted(p.name for p in folder.iterdir()) == ["misses-001.png"]
    picture = cv2.imread(str(folder / "misses-001.png"))
    assert picture is not None and picture.shape[0] > picture.shape[1]  # frame + caption
    taken = tmp_path / "a-file"
    taken.write_text("")
    out = eval_cli(str(scenario), "--plugins", ORACLE_LEXICAL, "--misses", str(taken))
    assert out.returncode == 2 and "--misses" in out.stderr and "a-file" in out.stderr


def test_rates_over_nothing_are_null_and_margins_come_from_the_command_line(
        tmp_path: Path) -> None:
    folder = tmp_path / "scenes"
    folder.mkdir()
    (folder / "two.yaml").write_text(TWO_THINGS)
    out_json = tmp_path / "eval.json"
    # a folder stands for its *.yaml files; with margin 0 two different things never tie
    out = eval_cli(str(folder), "--plugins", ORACLE_LEXICAL, "--object-margin", "0",
                   "--json", str(out_json))
    assert out.returncode == 0, out.stderr
    data = json.loads(out_json.read_text())
    assert data["n_instructions"] == 1
    assert data["target_top1_unique"] is None  # the one instruction has answers
    assert data["target_top1_ambiguous"] is None  # and it was not judged ambiguous
    assert "n/a" in out.stdout
    assert data["records"][0]["target_box"] is not None

    out = eval_cli(str(folder), "--plugins", ORACLE_LEXICAL, "--object-margin", "5",
                   "--json", str(out_json))
    assert out.returncode == 0, out.stderr
    data = json.loads(out_json.read_text())
    record = data["records"][0]
    assert record["judged_ambiguous"] and len(record["candidates"]) == 2
    assert data["judged_ambiguous_rate"] == 1.0
    assert "margins object 5" in out.stdout


def test_bad_input_is_exit_2_with_the_file_named(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(TWO_THINGS.replace("    box: br\n", "    box: br\n    colour: red\n"))
    out = eval_cli(str(DEMO), str(bad))
    assert out.returncode == 2
    assert f"{bad}:" in out.stderr and "unknown key 'colour'" in out.stderr
    assert "Traceback" not in out.stderr

    assert cli.main(["eval", str(DEMO), "--plugins", "detector=nope"]) == 2
    assert "--plugins detector: unknown detector plugin 'nope'" in capsys.readouterr().err
    assert cli.main(["eval", str(DEMO), "--plugins", "planner=ompl"]) == 2
    assert "cannot be chosen here" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["eval", str(tmp_path / "empty")]) == 2
    assert "holds no *.yaml scenario file" in capsys.readouterr().err
    assert cli.main(["eval", str(DEMO), "--object-margin", "-1"]) == 2
    assert "--object-margin must be a number >= 0" in capsys.readouterr().err
    assert cli.main(["eval", str(DEMO), "--ask-objectness", "1.5"]) == 2
    assert "--ask-objectness is an objectness, from 0 to 1" in capsys.readouterr().err


PROTOCOL = """\
format: 1
name: protocol
objects:
  - {id: can, shape: cylinder, size: [0.03, 0.1], color: red, box: tl, at: [0, 0]}
  - {id: duck, shape: "mesh:duck", box: br, at: [0, 0]}
  - {id: ball, shape: sphere, size: [0.03], color: blue, box: tr, at: [0, 0]}
instructions:
  - {text: "put the red can in the top left box", target: can, destination: bl}
  - {text: "Take the red can to the top left box", target: can, destination: bl}
  - {text: "grab that cylinder near the duck", target: can, destination: bl}
  - {text: "pick up that shiny cylinder", target: can, destination: bl}
  - {text: "yellow bird please", target: duck, destination: tl,
     answers: ["the duck in the bottom right", "the yellow one"]}
  - {text: "shiny nothing here", target: ball, destination: tl}
  - {text: "move the ball", target: ball, destination: tl, answers: ["the shiny one"]}
  - {text: "the white ball in the corner", target: ball, destination: tl}
"""


def test_the_reply_is_the_same_targets_sentence_sharing_fewest_words() -> None:
    scenario = parse_scenario(PROTOCOL, "protocol.yaml")
    first, second, third, fourth, duck, *_ = scenario.instructions
    # it shares no word; "shiny nothing here" shares none either but is about another target
    assert clarification_replies(scenario, first, 2) == [fourth.text]
    # the first two share no word with it, the third two: the first in the file wins
    assert clarification_replies(scenario, fourth, 2) == [first.text]
    # one word ("the") with each of the first two, two with the fourth: a tie, the first
    assert clarification_replies(scenario, third, 1) == [first.text]
    assert clarification_replies(scenario, duck, 2) == list(duck.answers)  # the file's own
    assert clarification_replies(scenario, duck, 1) == [duck.answers[0]]  # one per round
    assert clarification_replies(scenario, second, 0) == []


def test_the_reply_is_an_instruction_written_unique_when_the_target_has_one() -> None:
    scenario = parse_scenario(PROTOCOL, "protocol.yaml")
    ball, vague_ball, plain_ball = scenario.instructions[-3:]
    # "move the ball" shares no word with "shiny nothing here", but it was written
    # ambiguous: as a reply it would point at the look-alikes again
    assert clarification_replies(scenario, ball, 2) == [plain_ball.text]
    lone = parse_scenario(PROTOCOL.replace(
        '  - {text: "the white ball in the corner", target: ball, destination: tl}\n', ""),
        "lone.yaml")
    # with no other instruction for the target, the ambiguous one is all there is
    assert clarification_replies(lone, lone.instructions[5], 1) == [vague_ball.text]
    alone = parse_scenario(PROTOCOL.split(
        '  - {text: "move the ball"')[0], "alone.yaml")
    assert clarification_replies(alone, alone.instructions[5], 2) == []  # nothing to say


TWINS = """\
format: 1
name: twins
objects:
  - {id: cube_a, shape: box, size: [0.05, 0.05, 0.05], color: green, box: tl, at: [0, 0]}
  - {id: cube_b, shape: box, size: [0.05, 0.05, 0.05], color: green, box: br, at: [0, 0]}
instructions:
  - {text: "put the green cube in the top right box", target: cube_a, destination: tr}
  - {text: "move the green cube to the bottom left box", target: cube_b, destination: bl,
     answers: ["the one in the bottom right box"]}
"""


def test_a_question_nobody_can_answer_fails_the_instruction(tmp_path: Path) -> None:
    """Two look-alikes: the robot must ask about either. cube_a has no answers and no
    other instruction, so the simulated operator cannot reply and the instruction fails
    whatever the first choice was (SCENARIO_FORMAT.md); cube_b's answer settles it."""
    path = tmp_path / "twins.yaml"
    path.write_text(TWINS)
    out_json = tmp_path / "eval.json"
    done = eval_cli(str(path), "--plugins", ORACLE_LEXICAL, "--json", str(out_json))
    assert done.returncode == 0, done.stderr
    lone, answered = json.loads(out_json.read_text())["records"]
    assert lone["judged_ambiguous"] and answered["judged_ambiguous"]
    assert lone["correct_after_clarification"] is False
    assert answered["correct_after_clarification"] is True


def test_ap50_ignores_slivers_as_voc_ignores_difficult_objects() -> None:
    whole, sliver, elsewhere = [0, 0, 40, 40], [100, 100, 6, 30], [300, 300, 20, 20]
    ranked_sliver_first = [[(sliver, 0.95), (whole, 0.9)]]
    # counted as a miss it halves the precision; ignored it is neither hit nor false positive
    assert average_precision(ranked_sliver_first, [[whole]]) == pytest.approx(0.5)
    assert average_precision(ranked_sliver_first, [[whole]], ignored=[[sliver]]) == 1.0
    # a sliver nobody found costs no recall
    assert average_precision([[(whole, 0.9)]], [[whole, sliver]]) == pytest.approx(0.5)
    assert average_precision([[(whole, 0.9)]], [[whole]], ignored=[[sliver]]) == 1.0
    # a false positive stays one when it matches neither
    assert average_precision([[(elsewhere, 0.95), (whole, 0.9)]], [[whole]],
                             ignored=[[sliver]]) == pytest.approx(0.5)
    # a frame with only slivers, found: nothing invented
    assert average_precision([[(sliver, 0.9)]], [[]], ignored=[[sliver]]) == 1.0
    assert average_precision([[(sliver, 0.9)]], [[]]) == 0.0
    with pytest.raises(ValueError, match="1 frames of ignored boxes but 2 of ground truth"):
        average_precision([[], []], [[], []], ignored=[[]])
