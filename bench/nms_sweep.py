"""The detector's AP50 under other NMS settings, from one reading of each scene.

`saypick eval` measures AP50 at the configured NMS only, and a sweep by it costs a full
evaluation per setting. This builds each scenario's scene once, reads the network once,
keeps every box the plugin's ranking could hold before NMS (objectness at least its
floor, the network's best 400), and then ranks them by the plugin's own demoting NMS
(`demoting_nms`) at every pair of settings, scoring each ranking as `saypick eval` does:
the same ground-truth boxes, the same slivers ignored, the same 300 boxes at most.

    python bench/nms_sweep.py SCENARIO... [--demote 0.45 0.5 0.55] [--drop 0.6 0.65 0.7]

Prints AP50 and boxes per scene for every `nms_iou` (demote) / `nms_drop_iou` (drop)
pair, the configured pair marked (docs/detector.md, "Demoted, not dropped"), with the
plugin's `nms_keep_beneath` (the object beneath a kept box demoted, not dropped:
`beneath_spare`), then the AP50 without it (every box over the drop dropped) and the
AP50 a perfect pair check would reach: every box NMS drops for a kept box although it
lies on another object (IoU >= 0.5 with an object other than the one the kept box
overlaps most) demoted instead, as a pile's neighbour is. No detector can know the
truth; the last column says how much AP50 the dropping costs (docs/detector.md,
"Objects lost to the drop").
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from orchestrator.app import build_plugins  # noqa: E402
from orchestrator.errors import SaypickError  # noqa: E402
from orchestrator.evaluation import (  # noqa: E402
    IOU_RIGHT,
    capture,
    detection_truth,
    eval_config,
    frame_truth,
    load_scenarios,
)
from orchestrator.progress import ProgressBar  # noqa: E402
from plugins.detector.ssd import OPTION_DEFAULTS, RANK_FLOOR, RANK_LIMIT  # noqa: E402
from plugins.detector.ssd.detect import LoadedDetector  # noqa: E402
from plugins.detector.ssd.metrics import average_precision  # noqa: E402
from plugins.detector.ssd.model import Spare, beneath_spare, box_iou, demoting_nms  # noqa: E402

Frame = tuple[torch.Tensor, torch.Tensor, list, list]  # xyxy boxes, scores, truth, slivers


def read_scenes(files: list[str], config_path: str | None, checkpoint: str) -> list[Frame]:
    """Every scene's boxes before NMS, with the truth `saypick eval` scores AP50 by. Only
    the robot is built (to make the scenes): the network is read here, once per scene."""
    scenarios = load_scenarios(files)
    config = eval_config(config_path)
    detector = LoadedDetector.from_checkpoint(checkpoint)
    plugins = build_plugins(config, None, kinds=("robot",))
    bar = ProgressBar(len(scenarios), "reading", unit="scene")
    frames: list[Frame] = []
    try:
        for done, scenario in enumerate(scenarios, start=1):
            frame = capture(plugins, scenario)
            truth, slivers = detection_truth(frame, frame_truth(frame))
            # overlaps never above 1: nothing demoted or dropped, the network's ranking
            found = detector.detect(frame.rgb, RANK_FLOOR, 1.0, 10**6, depth=frame.depth,
                                    drop_iou=1.0)
            boxes = torch.tensor([[x, y, x + w, y + h] for (x, y, w, h), _ in found],
                                 dtype=torch.float32).reshape(-1, 4)
            scores = torch.tensor([score for _, score in found], dtype=torch.float32)
            frames.append((boxes, scores, truth, slivers))
            bar.update(done)
    finally:
        plugins.close()
        bar.finish()
    return frames


def truth_spare(boxes: torch.Tensor, truth: list) -> Spare:
    """demoting_nms's `spare` answered by the truth: a box is another object's when it
    overlaps an object at IoU >= 0.5 other than the one the kept box overlaps most."""
    objects = [-1] * len(boxes)
    if truth and len(boxes):
        truth_xyxy = torch.tensor([[x, y, x + w, y + h] for x, y, w, h in truth],
                                  dtype=torch.float32)
        overlap, which = box_iou(boxes, truth_xyxy).max(1)
        objects = torch.where(overlap >= IOU_RIGHT, which, -1).tolist()

    def spare(kept: int, weaker: torch.Tensor, kept_score: float,
              weaker_scores: torch.Tensor) -> torch.Tensor:
        return torch.tensor([objects[j] >= 0 and objects[j] != objects[kept]
                             for j in weaker.tolist()], dtype=torch.bool)
    return spare


def ap50(frames: list[Frame], demote: float, drop: float,
         judge: Callable[[int], Spare] | None = None,
         keep_beneath: bool = False) -> tuple[float, float]:
    """AP50 and boxes per scene with the demoting NMS at (demote, drop); with `judge`,
    frame k's dropped pairs are judged by judge(k) (truth_spare: a perfect judge),
    otherwise with `keep_beneath` by their shapes, as the plugin's `nms_keep_beneath`."""
    ranked, truths, ignored = [], [], []
    for k, (boxes, scores, truth, slivers) in enumerate(frames):
        xywh = [[x0, y0, x1 - x0, y1 - y0] for x0, y0, x1, y1 in boxes.tolist()]
        spare = (judge(k) if judge is not None
                 else beneath_spare(boxes) if keep_beneath else None)
        kept, kept_scores = demoting_nms(boxes, scores, demote, drop, RANK_FLOOR, spare)
        kept, kept_scores = kept[:RANK_LIMIT], kept_scores[:RANK_LIMIT]
        ranked.append([(xywh[i], score) for i, score in zip(kept.tolist(),
                                                            kept_scores.tolist(),
                                                            strict=True)])
        truths.append(truth)
        ignored.append(slivers)
    per_scene = sum(len(r) for r in ranked) / max(len(ranked), 1)
    return average_precision(ranked, truths, IOU_RIGHT, ignored=ignored), per_scene


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="+", help="scenario files or folders")
    parser.add_argument("--config", help="configuration file (default: the shipped one); "
                                         "its robot builds the scenes")
    parser.add_argument("--checkpoint", default=OPTION_DEFAULTS["checkpoint"],
                        help="detector weights (default: %(default)s)")
    parser.add_argument("--demote", type=float, nargs="+", default=[0.45, 0.5, 0.55],
                        help="nms_iou values (default: %(default)s)")
    parser.add_argument("--drop", type=float, nargs="+",
                        default=[0.55, 0.6, 0.65, 0.7, 0.75],
                        help="nms_drop_iou values (default: %(default)s)")
    args = parser.parse_args()
    for name in ("demote", "drop"):
        bad = [v for v in getattr(args, name) if not 0.0 <= v <= 1.0]
        if bad:
            print(f"nms_sweep: --{name} {bad[0]:g}: an overlap is between 0 and 1",
                  file=sys.stderr)
            return 2
    try:
        frames = read_scenes(args.scenarios, args.config, args.checkpoint)
    except (OSError, ValueError, SaypickError) as exc:
        print(f"nms_sweep: {exc}", file=sys.stderr)
        return 2
    objects = sum(len(truth) for _, _, truth, _ in frames)
    print(f"AP50 over {objects} objects in {len(frames)} scenes; {args.checkpoint}")
    beneath = OPTION_DEFAULTS["nms_keep_beneath"]
    print(f"{'nms_iou':>8} {'nms_drop_iou':>13} {'AP50':>7} {'boxes/scene':>12} "
          f"{'all dropped':>12} {'perfect pair check':>19}")
    shipped = (OPTION_DEFAULTS["nms_iou"], OPTION_DEFAULTS["nms_drop_iou"])
    for demote in args.demote:
        for drop in args.drop:
            if drop < demote:
                continue  # the plugin refuses it: a box is demoted before it is dropped
            ap, per_scene = ap50(frames, demote, drop, keep_beneath=beneath)
            dropped, _ = ap50(frames, demote, drop)
            perfect, _ = ap50(frames, demote, drop,
                              lambda k: truth_spare(frames[k][0], frames[k][2]))
            mark = "  (default)" if (demote, drop) == shipped else ""
            print(f"{demote:8.2f} {drop:13.2f} {100 * ap:6.2f}% {per_scene:12.1f} "
                  f"{100 * dropped:11.2f}% {100 * perfect:18.2f}%{mark}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
