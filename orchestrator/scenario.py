"""Loading and validating scenario files (format 1, see docs/scenarios.md).

Validation walks the YAML node tree rather than the parsed dicts so that every refusal
can name the line it is about.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from orchestrator.errors import ScenarioError
from orchestrator.types import BOX_CODES, InstructionSpec, ObjectSpec, Scenario

PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.10, 0.10),
    "orange": (1.00, 0.50, 0.00),
    "yellow": (0.95, 0.85, 0.10),
    "green": (0.10, 0.65, 0.20),
    "blue": (0.10, 0.30, 0.85),
    "purple": (0.50, 0.20, 0.70),
    "pink": (1.00, 0.55, 0.70),
    "brown": (0.45, 0.28, 0.12),
    "black": (0.08, 0.08, 0.08),
    "white": (0.95, 0.95, 0.95),
    "gray": (0.50, 0.50, 0.50),
}
MESHES = ("duck", "teddy", "mug", "lego", "jenga", "domino", "soccerball")
SIZE_LENGTH = {"box": 3, "cylinder": 2, "sphere": 1}

_TOP_KEYS = {"format", "name", "seed", "objects", "instructions"}
_OBJECT_KEYS = {"id", "shape", "size", "scale", "color", "box", "at", "yaw", "pose", "material"}
_INSTRUCTION_KEYS = {"text", "target", "destination", "answers"}
_NAME_RE = re.compile(r"^[a-z0-9-]+$")
_ID_RE = re.compile(r"^[a-z0-9_]+$")
_UNKNOWN_RE = re.compile(r"^unknown:(\d{3})$")  # random_urdfs/000 ... 999


class _Checker:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, node: yaml.Node | None, rule: str) -> ScenarioError:
        line = node.start_mark.line + 1 if node is not None else None
        return ScenarioError(self.source, rule, line)

    def mapping(self, node: yaml.Node, what: str, allowed: set[str]) -> dict[str, yaml.Node]:
        if not isinstance(node, yaml.MappingNode):
            raise self.fail(node, f"{what} must be a mapping")
        out: dict[str, yaml.Node] = {}
        for key_node, value_node in node.value:
            key = key_node.value
            if key not in allowed:
                raise self.fail(
                    key_node,
                    f"unknown key '{key}' in {what} (allowed: {', '.join(sorted(allowed))})",
                )
            if key in out:
                raise self.fail(key_node, f"key '{key}' appears twice in {what}")
            out[key] = value_node
        return out

    def value(self, node: yaml.Node) -> Any:
        return yaml.safe_load(yaml.serialize(node))

    def string(self, node: yaml.Node, what: str) -> str:
        value = self.value(node)
        if not isinstance(value, str) or not value.strip():
            raise self.fail(node, f"{what} must be a non-empty string")
        return value

    def number(self, node: yaml.Node, what: str) -> float:
        value = self.value(node)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(node, f"{what} must be a number, not {value!r}")
        return float(value)

    def numbers(self, node: yaml.Node, what: str, length: int) -> tuple[float, ...]:
        if not isinstance(node, yaml.SequenceNode) or len(node.value) != length:
            raise self.fail(node, f"{what} must be a list of {length} numbers")
        return tuple(self.number(n, what) for n in node.value)


def parse_scenario(text: str, source: str = "<memory>") -> Scenario:
    """Validate scenario YAML text; raise ScenarioError naming the file, line and rule."""
    check = _Checker(source)
    try:
        root = yaml.compose(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else None
        raise ScenarioError(
            source, f"not valid YAML ({getattr(exc, 'problem', exc)})", line
        ) from None
    if root is None:
        raise ScenarioError(source, "the file is empty")
    top = check.mapping(root, "the scenario", _TOP_KEYS)
    for key in ("format", "name", "objects", "instructions"):
        if key not in top:
            raise check.fail(root, f"missing required key '{key}'")
    if check.value(top["format"]) != 1:
        raise check.fail(top["format"], "format must be 1")
    name = check.string(top["name"], "name")
    if not _NAME_RE.match(name):
        raise check.fail(top["name"], f"name '{name}' must match [a-z0-9-]+")
    seed = 0
    if "seed" in top:
        seed_value = check.value(top["seed"])
        if isinstance(seed_value, bool) or not isinstance(seed_value, int):
            raise check.fail(top["seed"], "seed must be an integer")
        seed = seed_value

    objects_node = top["objects"]
    if not isinstance(objects_node, yaml.SequenceNode) or not objects_node.value:
        raise check.fail(objects_node, "objects must be a non-empty list")
    objects: list[ObjectSpec] = []
    for node in objects_node.value:
        obj = _parse_object(check, node)
        if any(o.id == obj.id for o in objects):
            raise check.fail(node, f"object id '{obj.id}' is used twice")
        objects.append(obj)
    ids = {o.id for o in objects}

    instructions_node = top["instructions"]
    if not isinstance(instructions_node, yaml.SequenceNode):
        raise check.fail(instructions_node, "instructions must be a list")
    instructions = [_parse_instruction(check, n, ids) for n in instructions_node.value]
    return Scenario(name, seed, tuple(objects), tuple(instructions), source)


def _parse_object(check: _Checker, node: yaml.Node) -> ObjectSpec:
    fields = check.mapping(node, "an object", _OBJECT_KEYS)
    for key in ("id", "shape", "box", "at"):
        if key not in fields:
            raise check.fail(node, f"object is missing required key '{key}'")
    oid = check.string(fields["id"], "id")
    if not _ID_RE.match(oid):
        raise check.fail(fields["id"], f"object id '{oid}' must match [a-z0-9_]+")
    shape = check.string(fields["shape"], f"shape of '{oid}'")
    size: tuple[float, ...] | None = None
    scale = 1.0
    if shape in SIZE_LENGTH:
        if "size" not in fields:
            raise check.fail(node, f"object '{oid}' of shape {shape} needs a size")
        if "scale" in fields:
            raise check.fail(
                fields["scale"], f"scale is only for mesh: and unknown: shapes ('{oid}')"
            )
        size = check.numbers(fields["size"], f"size of '{oid}'", SIZE_LENGTH[shape])
        if any(s <= 0 for s in size):
            raise check.fail(fields["size"], f"size of '{oid}' must be positive")
    elif shape.startswith("mesh:") or _UNKNOWN_RE.match(shape):
        if shape.startswith("mesh:") and shape[5:] not in MESHES:
            raise check.fail(
                fields["shape"], f"unknown mesh '{shape[5:]}' (known: {', '.join(MESHES)})"
            )
        if "size" in fields:
            raise check.fail(fields["size"], f"'{oid}' is a {shape}: use scale, not size")
        if "scale" in fields:
            scale = check.number(fields["scale"], f"scale of '{oid}'")
            if scale <= 0:
                raise check.fail(fields["scale"], f"scale of '{oid}' must be positive")
    else:
        raise check.fail(
            fields["shape"],
            f"unknown shape '{shape}' (box, cylinder, sphere, mesh:NAME or unknown:NNN, "
            "NNN three digits 000-999)",
        )

    color: tuple[str, ...] | None = None
    if "color" in fields:
        raw = check.value(fields["color"])
        names = [raw] if isinstance(raw, str) else raw
        if not isinstance(names, list) or not 1 <= len(names) <= 2:
            raise check.fail(
                fields["color"], f"color of '{oid}' must be a name or [primary, secondary]"
            )
        for c in names:
            if c not in PALETTE:
                raise check.fail(
                    fields["color"], f"unknown colour '{c}' (palette: {', '.join(PALETTE)})"
                )
        color = tuple(names)
    elif shape in SIZE_LENGTH:
        raise check.fail(node, f"object '{oid}' needs a color (only mesh:/unknown: may omit it)")

    box = check.string(fields["box"], f"box of '{oid}'")
    if box not in BOX_CODES:
        raise check.fail(fields["box"], f"box '{box}' must be one of {', '.join(BOX_CODES)}")
    at = check.numbers(fields["at"], f"at of '{oid}'", 2)
    if any(not -0.5 <= a <= 0.5 for a in at):
        raise check.fail(fields["at"], f"at of '{oid}' must have both values in [-0.5, 0.5]")
    yaw = check.number(fields["yaw"], f"yaw of '{oid}'") if "yaw" in fields else 0.0
    pose = check.string(fields["pose"], "pose") if "pose" in fields else "lying"
    if pose not in ("lying", "upright"):
        raise check.fail(fields["pose"], f"pose of '{oid}' must be lying or upright")
    if "pose" not in fields and shape == "cylinder":
        pose = "upright"
    material = check.string(fields["material"], "material") if "material" in fields else "rigid"
    if material not in ("rigid", "porous"):
        raise check.fail(fields["material"], f"material of '{oid}' must be rigid or porous")
    return ObjectSpec(oid, shape, size, scale, color, box, (at[0], at[1]), yaw, pose, material)  # type: ignore[arg-type]


def _parse_instruction(check: _Checker, node: yaml.Node, ids: set[str]) -> InstructionSpec:
    fields = check.mapping(node, "an instruction", _INSTRUCTION_KEYS)
    for key in ("text", "target", "destination"):
        if key not in fields:
            raise check.fail(node, f"instruction is missing required key '{key}'")
    text = check.string(fields["text"], "text")
    target = check.string(fields["target"], "target")
    if target not in ids:
        raise check.fail(fields["target"], f"target '{target}' names no object of this file")
    destination = check.string(fields["destination"], "destination")
    if destination not in BOX_CODES:
        raise check.fail(
            fields["destination"],
            f"destination '{destination}' must be one of {', '.join(BOX_CODES)}",
        )
    answers: tuple[str, ...] = ()
    if "answers" in fields:
        raw = check.value(fields["answers"])
        if not isinstance(raw, list) or not all(isinstance(a, str) and a.strip() for a in raw):
            raise check.fail(fields["answers"], "answers must be a list of non-empty strings")
        answers = tuple(raw)
    return InstructionSpec(text, target, destination, answers)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate one scenario file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(str(path), f"cannot read the file ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ScenarioError(str(path), "the file is not UTF-8 text") from None
    return parse_scenario(text, str(path))


def protocol_answer(scenario: Scenario, instruction: InstructionSpec) -> str | None:
    """The simulated operator's reply where a file gives no answers (the paper's protocol):
    another instruction for the same target, the one sharing the fewest words.

    The paper's instructions were all written to be unique, so its replies always singled
    the target out; here one written ambiguous (it has `answers`) is taken only when the
    target has no instruction written unique: as a reply it would point at the look-alikes
    just asked about."""
    words = set(_words(instruction.text))
    others = [
        i for i in scenario.instructions if i.target == instruction.target and i is not instruction
    ]
    if not others:
        return None
    others = [i for i in others if not i.answers] or others
    return min(others, key=lambda i: len(words & set(_words(i.text)))).text


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z0-9']+", text.lower())
