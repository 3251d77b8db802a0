"""`detector: ssd-objectness` — a trained single-shot detector of "an object is here".

It scores every anchor box as foreground or background only (the paper's section III-A),
so objects of kinds it never saw are boxed too. A checkpoint trained with depth (the
default) also reads the frame's depth map, as a height above the scene's floor. Options:

* `checkpoint` — the trained weights (default `models/detector.pt`); a relative path is
  looked up from the working directory, then from the project root;
* `score_threshold` — least objectness kept (default 0.15);
* `nms_iou` — overlap above which the weaker of two boxes is demoted, its objectness
  multiplied by (1 - IoU) (default 0.5);
* `nms_drop_iou` — overlap above which it is dropped instead (default 0.6; equal to
  `nms_iou`, plain NMS): objects in a pile overlap by 0.5-0.6, second boxes on one
  object by more (docs/detector.md);
* `nms_keep_beneath` — a box over the drop that holds the kept box and is half as large
  again is the object it lies on, demoted rather than dropped (default true;
  docs/detector.md, "The object beneath");
* `max_detections` — at most this many boxes, best first (default 100);
* `flip` — also read the mirror image and average every anchor's two boxes and scores
  (default false; true doubles the detector's time).

Train the weights with `saypick train detector` (docs/detector.md). torch is imported
only when the plugin is constructed, so listing plugins stays fast.
"""

from __future__ import annotations

from typing import Any

from orchestrator.hookspecs import hookimpl
from orchestrator.options import file_option, flag_option, number_option, reject_unknown
from orchestrator.types import BBox, CameraFrame, Detection

DEFAULT_CHECKPOINT = "models/detector.pt"
# detector_rank goes down to this objectness: lower adds boxes but no AP50 (0.001 and
# 0.01 measure the same on the public files)
RANK_FLOOR = 0.01
RANK_LIMIT = 300
TRAIN_HINT = ("saypick train detector --data data --out models/detector.pt "
              "(after `saypick data generate --split train` and `--split val`)")
OPTION_DEFAULTS: dict[str, Any] = {
    "checkpoint": DEFAULT_CHECKPOINT,
    # Chosen by what the grounder makes of the boxes (docs/detector.md): a lower cut and
    # looser NMS find more half-hidden objects, and a listener trained on this detector's
    # boxes is hardly misled by the weak ones they add; at 0.05 it is.
    "score_threshold": 0.15,
    "nms_iou": 0.5,
    # Between the two overlaps a box is demoted, not dropped: a pile's objects keep their
    # boxes, lower in the ranking (public AP50 98.5% against 98.1%; docs/detector.md).
    "nms_drop_iou": 0.6,
    # An object under another of about its size shows around it: its box frames the top
    # one's, overlapping it by 0.6-0.67. Kept, the public AP50 reaches 98.6% and the
    # generated splits stay level (docs/detector.md).
    "nms_keep_beneath": True,
    "max_detections": 100,
    # Also read the mirror image and average every anchor's two readings: better-placed
    # boxes (AP50 +0.5 on val) for twice the detector's time, and on the generated splits
    # the grounder makes no more of them (docs/detector.md), so off by default.
    "flip": False,
}


class SSDObjectnessDetector:
    name = "ssd-objectness"
    kind = "detector"

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        options = dict(options or {})
        reject_unknown("ssd-objectness detector", options, OPTION_DEFAULTS)
        owner = "ssd-objectness detector"
        self.score_threshold = number_option(owner, options, OPTION_DEFAULTS,
                                             "score_threshold", 0.0, 1.0)
        self.nms_iou = number_option(owner, options, OPTION_DEFAULTS, "nms_iou", 0.0, 1.0)
        self.nms_drop_iou = number_option(owner, options, OPTION_DEFAULTS, "nms_drop_iou",
                                          0.0, 1.0)
        if self.nms_drop_iou < self.nms_iou:
            raise ValueError(f"ssd-objectness detector: 'nms_drop_iou' ({self.nms_drop_iou:g})"
                             f" must be at least 'nms_iou' ({self.nms_iou:g}): boxes "
                             f"overlapping by more than 'nms_iou' are demoted, by more than "
                             f"'nms_drop_iou' dropped")
        limit = options.get("max_detections", OPTION_DEFAULTS["max_detections"])
        if isinstance(limit, bool) or not isinstance(limit, int) or limit < 1:
            raise ValueError(f"ssd-objectness detector: 'max_detections' must be an integer "
                             f">= 1, not {limit!r}")
        self.max_detections = limit
        self.flip = flag_option(owner, options, OPTION_DEFAULTS, "flip")
        self.keep_beneath = flag_option(owner, options, OPTION_DEFAULTS, "nms_keep_beneath")
        self.checkpoint = file_option(owner, options, OPTION_DEFAULTS, "checkpoint")
        if not self.checkpoint.is_file():
            raise ValueError(f"ssd-objectness detector: no checkpoint at {self.checkpoint}; "
                             f"train one with `{TRAIN_HINT}`, or set the 'checkpoint' option")
        from plugins.detector.ssd.detect import LoadedDetector

        try:
            self.detector = LoadedDetector.from_checkpoint(self.checkpoint)
        except (OSError, RuntimeError, KeyError) as exc:
            raise ValueError(f"ssd-objectness detector: cannot load {self.checkpoint}: "
                             f"{exc}") from exc

    @hookimpl
    def detector_detect(self, frame: CameraFrame) -> list[Detection]:
        return self._boxes(frame, self.score_threshold, self.max_detections)

    @hookimpl
    def detector_rank(self, frame: CameraFrame) -> list[Detection]:
        # the same boxes and scores as detector_detect above its cut: NMS only ever drops
        # or demotes a box for a better-scored one
        return self._boxes(frame, RANK_FLOOR, RANK_LIMIT)

    def _boxes(self, frame: CameraFrame, threshold: float, limit: int) -> list[Detection]:
        found = self.detector.detect(frame.rgb, threshold, self.nms_iou, limit,
                                     depth=frame.depth, flip=self.flip,
                                     drop_iou=self.nms_drop_iou,
                                     keep_beneath=self.keep_beneath)
        return [Detection(box=BBox(*box), score=score) for box, score in found]


@hookimpl
def saypick_add_plugins(register) -> None:  # type: ignore[no-untyped-def]
    register.add(SSDObjectnessDetector)
