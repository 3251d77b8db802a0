"""`feedback: console` — the robot's words on the terminal, and pictures of what it asks about.

With the option `snapshot_dir`, every question also writes a PNG of the camera frame with
the candidates outlined and numbered, which is quicker to read than a list of boxes.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from orchestrator.hookspecs import hookimpl
from orchestrator.options import reject_unknown
from orchestrator.types import CandidateView

OPTIONS = {"snapshot_dir", "prefix", "stream"}


class ConsoleFeedback:
    name = "console"
    kind = "feedback"

    def __init__(self, options: dict[str, Any]) -> None:
        reject_unknown("feedback 'console'", options, OPTIONS)
        self.snapshot_dir = Path(options["snapshot_dir"]) if options.get("snapshot_dir") else None
        self.prefix = str(options.get("prefix", "robot> "))
        stream = options.get("stream", "stdout")
        if stream not in ("stdout", "stderr", "none"):
            raise ValueError(f"stream must be stdout, stderr or none, not {stream!r}")
        self.stream: TextIO = {"stdout": sys.stdout, "stderr": sys.stderr}.get(
            stream, open(os.devnull, "w")  # noqa: SIM115 - lives as long as the plugin
        )
        self._count = 0

    @hookimpl
    def feedback_say(self, text: str) -> None:
        print(f"{self.prefix}{text}", file=self.stream, flush=True)

    @hookimpl
    def feedback_show(self, view: CandidateView) -> None:
        for rank, index in enumerate(view.highlighted, start=1):
            box = view.detections[index].box
            print(
                f"{self.prefix}  candidate {rank}: pixels x={box.x:.0f} y={box.y:.0f} "
                f"w={box.w:.0f} h={box.h:.0f}",
                file=self.stream,
                flush=True,
            )
        if self.snapshot_dir is None:
            return
        self.snapshot_dir.mkdir(parents=True, exist_ok=True)
        self._count += 1
        path = self.snapshot_dir / f"question-{self._count:03d}.png"
        cv2.imwrite(str(path), draw_candidates(view))
        print(f"{self.prefix}  (picture: {path})", file=self.stream, flush=True)


def draw_candidates(view: CandidateView) -> np.ndarray:
    """BGR image with every detection in grey and the candidates numbered in colour."""
    image = cv2.cvtColor(view.frame.rgb, cv2.COLOR_RGB2BGR).copy()
    for det in view.detections:
        b = det.box
        cv2.rectangle(
            image, (int(b.x), int(b.y)), (int(b.x + b.w), int(b.y + b.h)), (160, 160, 160), 1
        )
    for rank, index in enumerate(view.highlighted, start=1):
        b = view.detections[index].box
        p1, p2 = (int(b.x), int(b.y)), (int(b.x + b.w), int(b.y + b.h))
        cv2.rectangle(image, p1, p2, (0, 200, 255), 2)
        cv2.putText(
            image,
            str(rank),
            (p1[0], max(12, p1[1] - 4)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.5,
            (0, 200, 255),
            2,
        )
    return image


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(ConsoleFeedback)
