"""The JSON payloads carried on the bus (schema 1): builders, validators, decoding.

Every payload is a JSON object with `"schema": 1`, sent as UTF-8 with the zenoh encoding
`application/json`. Nothing is ever pickled. A validator returns None for a valid message,
or one sentence naming the field and the rule it breaks; inbound messages that fail are
logged and dropped by the bus, never fatal. docs/bus.md describes each payload.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from orchestrator.errors import SaypickError
from orchestrator.types import BOX_CODES

SCHEMA_VERSION = 1
ROBOT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
ROBOT_ID_RULE = "1-64 characters: letters, digits, '-' or '_', starting with a letter or digit"
JSON_ENCODINGS = ("application/json", "text/json", "text/plain", "zenoh/string", "zenoh/bytes")
MAX_TEXT = 10000
MAX_DETECTIONS = 1000

ROLE_KINDS = {"operator": ("heard",), "robot": ("said", "asked")}


class MessageError(SaypickError, ValueError):
    """A payload breaks a rule of its schema; the message names the field and the rule."""


# --- encoding -------------------------------------------------------------------------


def encode(message: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON on one line, so observers can print one payload per line."""
    return json.dumps(message, ensure_ascii=False, separators=(",", ":"), allow_nan=False).encode(
        "utf-8"
    )


def canonical_json(value: Any) -> str:
    """Key order and spacing fixed, so equal structures hash equal."""
    return json.dumps(
        value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    )


def machine_checksum(structure: Mapping[str, Any]) -> str:
    """sha256 (hex) of the structure's canonical JSON, leaving out a checksum it carries,
    so that `saypick graph --json` and the bus's `machine` reply show the same one."""
    body = {k: v for k, v in structure.items() if k != "checksum"}
    return hashlib.sha256(canonical_json(body).encode("utf-8")).hexdigest()


def decode_text(payload: bytes, encoding: str | None = None) -> str:
    """The payload as text; raises MessageError for a non-JSON encoding or invalid UTF-8."""
    if encoding:
        base = encoding.split(";", 1)[0].strip().lower()
        if base and base not in JSON_ENCODINGS:
            raise MessageError(f"encoding {encoding!r} is not JSON (send application/json)")
    try:
        return payload.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MessageError(
            f"payload is not UTF-8 text (byte 0x{payload[exc.start]:02x} at offset {exc.start})"
        ) from None


def decode(payload: bytes, encoding: str | None = None) -> dict[str, Any]:
    """Parse a payload into a JSON object; raises MessageError saying what is wrong."""
    return load_object(decode_text(payload, encoding))


def load_object(text: str) -> dict[str, Any]:
    """Parse JSON text that must hold one object (NaN and Infinity are not JSON)."""
    try:
        value = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise MessageError(f"payload is not JSON: {exc.msg} at offset {exc.pos}") from None
    except ValueError as exc:
        raise MessageError(f"payload is not JSON: {exc}") from None
    if not isinstance(value, dict):
        raise MessageError(f"payload must be a JSON object, got {_json_type(value)}")
    return value


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


# --- field rules ----------------------------------------------------------------------


def _json_type(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, int | float):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list | tuple):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _schema(msg: Mapping[str, Any]) -> str | None:
    if "schema" not in msg:
        return "field 'schema' is missing (must be 1)"
    if not _is_int(msg["schema"]) or msg["schema"] != SCHEMA_VERSION:
        return f"field 'schema' must be {SCHEMA_VERSION}, got {msg['schema']!r}"
    return None


def _fields(msg: Mapping[str, Any], required: set[str], optional: set[str]) -> str | None:
    if not isinstance(msg, Mapping):
        return f"message must be a JSON object, got {_json_type(msg)}"
    problem = _schema(msg)
    if problem:
        return problem
    missing = sorted(required - msg.keys())
    if missing:
        return f"field '{missing[0]}' is missing"
    unknown = sorted(set(msg) - required - optional - {"schema"})
    if unknown:
        allowed = ", ".join(sorted(required | optional | {"schema"}))
        return f"field '{unknown[0]}' is not part of schema 1 (fields: {allowed})"
    return None


def _robot(msg: Mapping[str, Any]) -> str | None:
    robot = msg["robot"]
    if not isinstance(robot, str) or not ROBOT_ID.match(robot):
        return f"field 'robot' must be a robot id ({ROBOT_ID_RULE}), got {robot!r}"
    return None


def _count(msg: Mapping[str, Any], name: str) -> str | None:
    value = msg[name]
    if not _is_int(value) or value < 0:
        return f"field '{name}' must be an integer >= 0, got {value!r}"
    return None


def _time(msg: Mapping[str, Any]) -> str | None:
    t = msg["t"]
    if not _is_number(t) or t <= 0:
        return f"field 't' must be a positive number (unix time in seconds), got {t!r}"
    return None


def _name(msg: Mapping[str, Any], name: str) -> str | None:
    value = msg[name]
    if not isinstance(value, str) or not value:
        return f"field '{name}' must be a non-empty string, got {value!r}"
    return None


def _text(value: Any, name: str) -> str | None:
    if not isinstance(value, str):
        return f"field '{name}' must be a string, got {_json_type(value)}"
    if len(value) > MAX_TEXT:
        return f"field '{name}' must be at most {MAX_TEXT} characters, got {len(value)}"
    return None


def _first(*checks: Callable[[], str | None]) -> str | None:
    for check in checks:
        problem = check()
        if problem:
            return problem
    return None


# --- state: saypick/<robot>/state ----------------------------------------------------

STATE_FIELDS = {"robot", "seq", "episode", "from", "to", "trigger", "t", "reason"}


def state_message(
    robot: str,
    seq: int,
    episode: int,
    from_state: str,
    to_state: str,
    trigger: str,
    t: float,
    reason: str | None = None,
) -> dict[str, Any]:
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "seq": seq,
        "episode": episode,
        "from": from_state,
        "to": to_state,
        "trigger": trigger,
        "t": t,
        "reason": reason,
    }
    _raise_if(check_state(msg))
    return msg


def check_state(msg: Mapping[str, Any]) -> str | None:
    """One transition of a robot's machine; `seq` grows by one per transition of a process."""
    return _first(
        lambda: _fields(msg, STATE_FIELDS, set()),
        lambda: _robot(msg),
        lambda: _count(msg, "seq"),
        lambda: _count(msg, "episode"),
        lambda: _name(msg, "from"),
        lambda: _name(msg, "to"),
        lambda: _name(msg, "trigger"),
        lambda: _time(msg),
        lambda: None if msg["reason"] is None else _text(msg["reason"], "reason"),
    )


# --- dialogue: saypick/<robot>/dialogue ----------------------------------------------

DIALOGUE_FIELDS = {"robot", "episode", "role", "kind", "text", "t"}


def dialogue_message(
    robot: str, episode: int, role: str, kind: str, text: str, t: float
) -> dict[str, Any]:
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "episode": episode,
        "role": role,
        "kind": kind,
        "text": text,
        "t": t,
    }
    _raise_if(check_dialogue(msg))
    return msg


def check_dialogue(msg: Mapping[str, Any]) -> str | None:
    """What the operator was heard saying, or what the robot said or asked."""

    def role_kind() -> str | None:
        role, kind = msg["role"], msg["kind"]
        if role not in ROLE_KINDS:
            return f"field 'role' must be one of {', '.join(ROLE_KINDS)}, got {role!r}"
        if kind not in ROLE_KINDS[role]:
            kinds = " or ".join(ROLE_KINDS[role])
            return f"field 'kind' must be {kinds} when role is {role}, got {kind!r}"
        return None

    return _first(
        lambda: _fields(msg, DIALOGUE_FIELDS, set()),
        lambda: _robot(msg),
        lambda: _count(msg, "episode"),
        role_kind,
        lambda: _text(msg["text"], "text"),
        lambda: _time(msg),
    )


# --- perception: saypick/<robot>/perception ------------------------------------------

PERCEPTION_FIELDS = {
    "robot",
    "episode",
    "sentences",
    "detections",
    "destination_scores",
    "target_candidates",
    "box_candidates",
    "t",
}


def perception_message(
    robot: str,
    episode: int,
    sentences: list[str],
    detections: list[dict[str, Any]],
    destination_scores: Mapping[str, float],
    target_candidates: list[int],
    box_candidates: list[str],
    t: float,
) -> dict[str, Any]:
    """One grounding: each detection's box [x, y, w, h] (pixels), objectness and score."""
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "episode": episode,
        "sentences": list(sentences),
        "detections": [dict(d) for d in detections],
        "destination_scores": dict(destination_scores),
        "target_candidates": list(target_candidates),
        "box_candidates": list(box_candidates),
        "t": t,
    }
    _raise_if(check_perception(msg))
    return msg


def check_perception(msg: Mapping[str, Any]) -> str | None:
    def sentences() -> str | None:
        value = msg["sentences"]
        if not isinstance(value, list) or not value:
            return "field 'sentences' must be a non-empty array of strings"
        for i, s in enumerate(value):
            problem = _text(s, f"sentences[{i}]")
            if problem:
                return problem
        return None

    def detections() -> str | None:
        value = msg["detections"]
        if not isinstance(value, list) or len(value) > MAX_DETECTIONS:
            return f"field 'detections' must be an array of at most {MAX_DETECTIONS} objects"
        for i, d in enumerate(value):
            where = f"detections[{i}]"
            if not isinstance(d, dict) or set(d) != {"box", "objectness", "score"}:
                return f"field '{where}' must be an object with exactly box, objectness, score"
            box = d["box"]
            if (
                not isinstance(box, list)
                or len(box) != 4
                or not all(_is_number(v) for v in box)
                or box[2] < 0
                or box[3] < 0
            ):
                return f"field '{where}.box' must be [x, y, w, h]: 4 numbers, w and h >= 0"
            if not _is_number(d["objectness"]) or not 0.0 <= d["objectness"] <= 1.0:
                return f"field '{where}.objectness' must be a number in [0, 1]"
            if not _is_number(d["score"]):
                return f"field '{where}.score' must be a finite number"
        return None

    def destination_scores() -> str | None:
        value = msg["destination_scores"]
        if not isinstance(value, dict):
            return "field 'destination_scores' must be an object of box code -> number"
        for code, score in value.items():
            if code not in BOX_CODES:
                return f"field 'destination_scores' key {code!r} must be one of {BOX_CODES}"
            if not _is_number(score):
                return f"field 'destination_scores.{code}' must be a finite number"
        return None

    def candidates() -> str | None:
        n = len(msg["detections"])
        targets = msg["target_candidates"]
        if not isinstance(targets, list) or not all(_is_int(i) and 0 <= i < n for i in targets):
            return f"field 'target_candidates' must be an array of indices into detections (< {n})"
        boxes = msg["box_candidates"]
        if not isinstance(boxes, list) or not all(b in BOX_CODES for b in boxes):
            return f"field 'box_candidates' must be an array of box codes {BOX_CODES}"
        return None

    return _first(
        lambda: _fields(msg, PERCEPTION_FIELDS, set()),
        lambda: _robot(msg),
        lambda: _count(msg, "episode"),
        sentences,
        detections,
        destination_scores,
        candidates,
        lambda: _time(msg),
    )


# --- instruction: saypick/<robot>/instruction (inbound) ------------------------------


@dataclass(frozen=True)
class InstructionMessage:
    """A validated inbound message: an instruction (or an answer) to act on, or an abort."""

    text: str | None = None
    abort: bool = False


def instruction_message(text: str | None = None, abort: bool = False) -> dict[str, Any]:
    """`{"schema": 1, "text": "..."}` or `{"schema": 1, "abort": true}`."""
    msg: dict[str, Any] = {"schema": SCHEMA_VERSION}
    if text is not None:
        msg["text"] = text
    if abort:
        msg["abort"] = True
    _raise_if(check_instruction(msg))
    return msg


def check_instruction(msg: Mapping[str, Any]) -> str | None:
    def text_or_abort() -> str | None:
        has_text, has_abort = "text" in msg, "abort" in msg
        if has_text and has_abort:
            return "fields 'text' and 'abort' exclude each other: send one message for each"
        if not has_text and not has_abort:
            return "field 'text' is missing (or send 'abort': true)"
        if has_abort:
            if msg["abort"] is not True:
                return f"field 'abort' must be true when present, got {msg['abort']!r}"
            return None
        problem = _text(msg["text"], "text")
        if problem:
            return problem
        if not msg["text"].strip():
            return "field 'text' must not be blank"
        return None

    return _first(lambda: _fields(msg, set(), {"text", "abort"}), text_or_abort)


def parse_instruction(payload: bytes, encoding: str | None = None) -> InstructionMessage:
    """Decode and validate an inbound instruction; raises MessageError naming the problem."""
    msg = decode(payload, encoding)
    _raise_if(check_instruction(msg))
    if msg.get("abort"):
        return InstructionMessage(abort=True)
    return InstructionMessage(text=msg["text"].strip())


# --- machine: the queryable saypick/<robot>/machine ----------------------------------

MACHINE_FIELDS = {"robot", "checksum", "structure"}


def machine_reply(robot: str, structure: Mapping[str, Any]) -> dict[str, Any]:
    msg = {
        "schema": SCHEMA_VERSION,
        "robot": robot,
        "checksum": machine_checksum(structure),
        "structure": dict(structure),
    }
    _raise_if(check_machine_reply(msg))
    return msg


def check_machine_reply(msg: Mapping[str, Any]) -> str | None:
    def structure_and_checksum() -> str | None:
        if not isinstance(msg["structure"], dict):
            return "field 'structure' must be an object"
        checksum = msg["checksum"]
        if not isinstance(checksum, str) or not re.fullmatch(r"[0-9a-f]{64}", checksum):
            return "field 'checksum' must be 64 lowercase hex digits (sha256)"
        if checksum != machine_checksum(msg["structure"]):
            return "field 'checksum' does not match the sha256 of the structure's canonical JSON"
        return None

    return _first(
        lambda: _fields(msg, MACHINE_FIELDS, set()), lambda: _robot(msg), structure_and_checksum
    )


# --- delivery acknowledgement: the queryable saypick/@observers/<id> -----------------

ACK_FIELDS = {"source", "seq"}


def ack_reply(source: str, seq: int) -> dict[str, Any]:
    """How far an observer got in one publishing session: every transition up to `seq`."""
    return {"schema": SCHEMA_VERSION, "source": source, "seq": seq}


def check_ack(msg: Mapping[str, Any]) -> str | None:
    return _first(
        lambda: _fields(msg, ACK_FIELDS, set()),
        lambda: _count(msg, "seq"),
        lambda: _name(msg, "source"),
    )


def _raise_if(problem: str | None) -> None:
    if problem:
        raise MessageError(problem)
