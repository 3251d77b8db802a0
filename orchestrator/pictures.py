"""Pictures of what perception got wrong, for `saypick eval --misses DIR`: one image an
instruction, the frame with the target's true box, the boxes the grounder weighed, and
the instruction with what became of it written underneath."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from orchestrator.errors import SaypickError

GREY, GREEN, RED, AMBER = (150, 150, 150), (60, 200, 60), (40, 40, 230), (0, 190, 255)  # BGR
LINE_PX = 18
FONT = cv2.FONT_HERSHEY_SIMPLEX


def is_miss(record: dict[str, Any]) -> bool:
    """Wrong at first try, after the answers, or about the destination box."""
    return (not record["correct"] or not record["correct_after_clarification"]
            or record["predicted_destination"] != record["destination"])


def miss_picture(rgb: np.ndarray, boxes: list[list[float]], record: dict[str, Any]
                 ) -> np.ndarray:
    """BGR image: every detection in grey, the candidates within the margin in amber
    (numbered, 1 the one chosen), the chosen box in red when it is not the target, the
    target's true box in green; below, the instruction and its outcome."""
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR).copy()

    def rect(box: list[float] | None, colour: tuple[int, int, int], width: int) -> None:
        if box is not None:
            x, y, w, h = (int(round(v)) for v in box)
            cv2.rectangle(image, (x, y), (x + w, y + h), colour, width)

    for box in boxes:
        rect(box, GREY, 1)
    for rank, box in enumerate(record["candidates"], start=1):
        rect(box, AMBER, 1)
        cv2.putText(image, str(rank), (int(box[0]) + 2, int(box[1]) + 13), FONT, 0.45,
                    AMBER, 1, cv2.LINE_AA)
    if not record["correct"]:
        rect(record["chosen_box"], RED, 2)
    rect(record["target_box"], GREEN, 2)

    width = image.shape[1]
    chars = max(20, width // 8)  # about 8 px a character at this font size
    lines = textwrap.wrap(f'"{record["text"]}"', chars) + textwrap.wrap(outcome(record), chars)
    caption = np.full((LINE_PX * len(lines) + 8, width, 3), 255, np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(caption, line, (4, LINE_PX * (i + 1)), FONT, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return np.vstack([image, caption])


def outcome(record: dict[str, Any]) -> str:
    target = ("target not visible (green: none)" if record["target_box"] is None
              else f"first choice {'right' if record['correct'] else 'wrong'} "
                   f"(IoU {record['iou']:.2f} with the green box)")
    if record["judged_ambiguous"]:
        asked = (f"asked about {len(record['candidates'])}: "
                 f"{'right' if record['correct_after_clarification'] else 'wrong'} after")
    else:
        asked = "not asked"
    box = f"box {record['predicted_destination']}"
    box += (", right" if record["predicted_destination"] == record["destination"]
            else f", meant {record['destination']}")
    return f"{target}; {asked}; {box}"


def picture_name(scenario: str, number: int) -> str:
    """'pub-02', 3 -> 'pub-02-003.png' (characters a file name may not hold become '_')."""
    return f"{re.sub(r'[^A-Za-z0-9_.-]', '_', scenario)}-{number:03d}.png"


def write_miss(folder: Path, scenario: str, number: int, rgb: np.ndarray,
               boxes: list[list[float]], record: dict[str, Any]) -> Path:
    """The picture of a scenario's instruction `number` (from 1), in an existing folder."""
    path = folder / picture_name(scenario, number)
    if not cv2.imwrite(str(path), miss_picture(rgb, boxes, record)):
        raise SaypickError(f"--misses: could not write {path}")
    return path
