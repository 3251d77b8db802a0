"""Scenario files: the shipped examples load, and every broken rule is refused clearly."""

from __future__ import annotations

from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.errors import ScenarioError
from orchestrator.scenario import load_scenario, parse_scenario, protocol_answer

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "scenarios"

GOOD = """\
format: 1
name: two-things
seed: 3
objects:
  - id: can_a
    shape: cylinder
    size: [0.03, 0.1]
    color: red
    box: tl
    at: [0.1, -0.2]
  - id: duck
    shape: mesh:duck
    box: br
    at: [0, 0]
instructions:
  - text: "move the red can to the top right box"
    target: can_a
    destination: tr
  - text: "the can on the upper left goes to the box on the upper right"
    target: can_a
    destination: tr
"""


def test_a_valid_file_loads_with_its_defaults() -> None:
    scenario = parse_scenario(GOOD, "good.yaml")
    can = scenario.object("can_a")
    assert can.pose == "upright"  # cylinders stand by default
    assert can.material == "rigid"
    assert scenario.object("duck").color is None  # meshes keep their own look
    assert [i.destination for i in scenario.instructions] == ["tr", "tr"]


def test_the_protocol_answer_shares_fewest_words() -> None:
    scenario = parse_scenario(GOOD, "good.yaml")
    first = scenario.instructions[0]
    assert protocol_answer(scenario, first) == scenario.instructions[1].text


def test_shipped_examples_are_valid() -> None:
    files = sorted(EXAMPLES.glob("*.yaml"))
    assert files, "examples/scenarios holds example scenarios"
    for path in files:
        assert load_scenario(path).objects


@pytest.mark.parametrize(
    ("old", "new", "rule", "line"),
    [
        ("    box: tl\n", "    box: tl\n    colour: red\n", "unknown key 'colour'", 10),
        ("  - id: duck\n", "  - id: can_a\n", "object id 'can_a' is used twice", 11),
        (
            "    target: can_a\n    destination: tr\n  - text",
            "    target: nobody\n    destination: tr\n  - text",
            "target 'nobody' names no object",
            17,
        ),
        (
            "at: [0.1, -0.2]",
            "at: [0.7, -0.2]",
            "at of 'can_a' must have both values in [-0.5, 0.5]",
            10,
        ),
        ("color: red", "color: mauve", "unknown colour 'mauve'", 8),
        ("shape: mesh:duck", "shape: mesh:dragon", "unknown mesh 'dragon'", 12),
        ("shape: cylinder", "shape: pyramid", "unknown shape 'pyramid'", 6),
        ("shape: mesh:duck", "shape: unknown:1234", "unknown shape 'unknown:1234'", 12),
        ("format: 1", "format: 2", "format must be 1", 1),
    ],
)
def test_broken_rules_name_file_line_and_rule(old: str, new: str, rule: str, line: int) -> None:
    text = GOOD.replace(old, new, 1)
    assert text != GOOD
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, "scene.yaml")
    message = str(info.value)
    assert message.startswith(f"scene.yaml:{line}: ")
    assert rule in message


def test_validate_command_reports_without_traceback(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(GOOD.replace("color: red", "color: mauve"))
    good = tmp_path / "good.yaml"
    good.write_text(GOOD)
    assert main(["validate", str(good), str(bad)]) == 2
    captured = capsys.readouterr()
    assert "good.yaml: ok (2 objects, 2 instructions)" in captured.out
    assert f"{bad}:8: unknown colour 'mauve'" in captured.err
    assert "Traceback" not in captured.err


def test_missing_and_non_utf8_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read the file"):
        load_scenario(tmp_path / "nope.yaml")
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(binary)
