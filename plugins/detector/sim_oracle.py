"""`detector: sim-oracle` — perfect detections from the simulator's ground-truth labels.

One box per object that the camera sees: the bounding box of its visible pixels, score
1.0, `truth_id` set. Objects showing fewer than `min_pixels` pixels (slivers peeking out
under a pile) are left out, as a person marking the image would leave them out.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from orchestrator.hookspecs import hookimpl
from orchestrator.options import reject_unknown
from orchestrator.types import BBox, CameraFrame, Detection

OPTION_DEFAULTS: dict[str, Any] = {"min_pixels": 30}


class SimOracleDetector:
    name = "sim-oracle"
    kind = "detector"

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        options = dict(options or {})
        reject_unknown("sim-oracle detector", options, OPTION_DEFAULTS)
        self.min_pixels = options.get("min_pixels", OPTION_DEFAULTS["min_pixels"])
        if isinstance(self.min_pixels, bool) or not isinstance(self.min_pixels, int) \
                or self.min_pixels < 1:
            raise ValueError(f"sim-oracle detector: 'min_pixels' must be an integer >= 1, "
                             f"not {self.min_pixels!r}")

    @hookimpl
    def detector_detect(self, frame: CameraFrame) -> list[Detection]:
        truth = frame.truth
        if truth is None:
            raise ValueError(
                "sim-oracle detector: this frame has no ground truth; the oracle needs a "
                "frame from a simulator (robot: pybullet) — choose another detector for a "
                "real camera"
            )
        labels = np.asarray(truth.labels)
        if labels.shape != frame.rgb.shape[:2]:
            raise ValueError(f"sim-oracle detector: truth labels {labels.shape} do not match "
                             f"the image {frame.rgb.shape[:2]}")
        ys, xs = np.nonzero(labels >= 0)
        found = labels[ys, xs]
        detections = []
        for index in np.unique(found):
            if not 0 <= index < len(truth.object_ids):
                raise ValueError(f"sim-oracle detector: label {index} names no object "
                                 f"({len(truth.object_ids)} known)")
            mine = found == index
            if int(mine.sum()) < self.min_pixels:
                continue
            x0, x1 = int(xs[mine].min()), int(xs[mine].max())
            y0, y1 = int(ys[mine].min()), int(ys[mine].max())
            box = BBox(float(x0), float(y0), float(x1 - x0 + 1), float(y1 - y0 + 1))
            detections.append(Detection(box=box, score=1.0, truth_id=truth.object_ids[index]))
        return detections


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(SimOracleDetector)
