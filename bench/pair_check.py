"""A learned pair check for the detector's NMS, trained and measured (not in the plugin).

Above `nms_drop_iou` the demoting NMS drops the weaker of two boxes as a second box on
one object; in a pile that loses objects (`bench/nms_sweep.py`'s "perfect pair check"
column: 0.7-1.5 points of AP50). This trains a small CNN to judge such pairs from what
a detector can see, and measures what it earns (docs/detector.md, "Objects lost to the
drop"). Every time NMS would drop a box for a kept one in a training scene, the pair is
a question: is the weaker box on another object (IoU >= 0.5 with an object other than
the one the kept box overlaps most)? The CNN reads the pair's union (RGB and height as
the detector reads them, 32 x 32, and a mask of each box) with the two boxes' geometry
and scores. A box it judges another object's is demoted as a pile's neighbour (times
1 - `nms_drop_iou`) instead of dropped.

    python bench/pair_check.py --data DATA SCENARIO... [--epochs 12] [--seed 0]

Trains on `DATA/train/` (every "two objects" pair and `--negatives` "one object" pairs
per such pair, drawn at random), holds out its last tenth, prints the held-out pairs'
precision and recall per epoch and AP50 without and with the check at each threshold
on the held-out scenes and on the scenario files given. "Without" drops every box over
the drop, as the plugin did before `nms_keep_beneath`; the check replaces that rule.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import torch
from torch import nn
from torch.nn import functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# the sweep's frames, AP50 and perfect judge (this script runs from bench/, beside it)
from nms_sweep import Frame, truth_spare  # noqa: E402
from nms_sweep import ap50 as sweep_ap50  # noqa: E402

from orchestrator.app import build_plugins  # noqa: E402
from orchestrator.errors import SaypickError  # noqa: E402
from orchestrator.evaluation import (  # noqa: E402
    capture,
    detection_truth,
    eval_config,
    frame_truth,
    load_scenarios,
)
from orchestrator.progress import ProgressBar  # noqa: E402
from plugins.detector.ssd import OPTION_DEFAULTS, RANK_FLOOR  # noqa: E402
from plugins.detector.ssd.detect import (  # noqa: E402
    LoadedDetector,
    depth_tensor,
    image_tensor,
    predict,
    standardized_input,
)
from plugins.detector.ssd.model import (  # noqa: E402
    Spare,
    aligned_intersection,
    aligned_iou,
    demoting_nms,
)
from training.generate import read_depth, scene_records  # noqa: E402
from training.instructions import MIN_VISIBLE_PX_512  # noqa: E402

CROP, MARGIN, WIDTH, GEOMETRY = 32, 0.1, 16, 8
THRESHOLDS = (0.5, 0.7, 0.8, 0.9)


@dataclass
class Scene:
    image: torch.Tensor  # the detector's standardized input (1, C, S, S)
    # nms_sweep's frame in normalised units: the boxes before NMS (xyxy, best first),
    # their scores, the objects AP50 counts and the slivers it ignores ([x, y, w, h])
    frame: Frame

    @property
    def boxes(self) -> torch.Tensor:
        return self.frame[0]


def read(detector: LoadedDetector, rgb, depth, objects: list, slivers: list,  # type: ignore[no-untyped-def]
         ) -> Scene:
    """A frame's boxes before NMS and its truth (pixel [x, y, w, h] lists)."""
    height, width = rgb.shape[:2]
    side = detector.config.image_size
    image = standardized_input(image_tensor(rgb, side)[None],
                               depth_tensor(depth, side)[None] if detector.uses_depth else None)
    boxes, scores = predict(detector.model.read_standardized, detector.anchor_boxes, image,
                            RANK_FLOOR, 1.0, 10**6, drop_iou=1.0)[0]

    def normalised(rows: list) -> list[list[float]]:
        return [[x / width, y / height, w / width, h / height] for x, y, w, h in rows]
    return Scene(image, (boxes, scores, normalised(objects), normalised(slivers)))


def generated_scenes(detector: LoadedDetector, folder: Path) -> list[Scene]:
    records = scene_records(folder)
    bar = ProgressBar(len(records), "reading training scenes", unit="scene")
    scenes = []
    for done, path in enumerate(records, start=1):
        record = json.loads(path.read_text(encoding="utf-8"))
        bgr = cv2.imread(str(folder / record["image"]), cv2.IMREAD_COLOR)
        depth = read_depth(folder / record["depth"], path.name)
        least = MIN_VISIBLE_PX_512 * bgr.shape[0] * bgr.shape[1] / (512 * 512)
        seen = [o for o in record["objects"] if o.get("bbox") is not None]
        scenes.append(read(detector, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth,
                           [o["bbox"] for o in seen if o.get("visible_px", 0) >= least],
                           [o["bbox"] for o in seen if o.get("visible_px", 0) < least]))
        bar.update(done)
    bar.finish()
    return scenes


def scenario_scenes(detector: LoadedDetector, files: list[str]) -> dict[str, list[Scene]]:
    """Scenario files built in the simulator and rendered, as `saypick eval` does, by
    folder: each folder's files are one set."""
    scenarios = load_scenarios(files)
    plugins = build_plugins(eval_config(None), None, kinds=("robot",))
    bar = ProgressBar(len(scenarios), "reading scenarios", unit="scene")
    sets: dict[str, list[Scene]] = {}
    try:
        for done, scenario in enumerate(scenarios, start=1):
            frame = capture(plugins, scenario)
            truth, slivers = detection_truth(frame, frame_truth(frame))
            folder = str(Path(scenario.source).parent) if scenario.source else "scenarios"
            sets.setdefault(folder, []).append(read(detector, frame.rgb, frame.depth, truth,
                                                    slivers))
            bar.update(done)
    finally:
        plugins.close()
        bar.finish()
    return sets


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PairNet(nn.Module):
    def __init__(self, in_channels: int) -> None:
        super().__init__()
        w = WIDTH
        self.features = nn.Sequential(
            _conv(in_channels + 2, w), _conv(w, w), _conv(w, 2 * w, 2), _conv(2 * w, 2 * w),
            _conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w, 2), nn.AdaptiveAvgPool2d(1),
            nn.Flatten())
        self.head = nn.Sequential(nn.Linear(4 * w + GEOMETRY, 64), nn.ReLU(inplace=True),
                                  nn.Linear(64, 1))

    def forward(self, crops: torch.Tensor, geometry: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.features(crops), geometry], 1)).squeeze(1)


def pair_inputs(scene: Scene, kept: torch.Tensor, weaker: torch.Tensor,
                kept_scores: torch.Tensor, weaker_scores: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per pair: the union's crop with a mask of each box, and the scalar features (IoU,
    the overlap's share of each box, log area ratio, log aspects, both scores)."""
    a, b = scene.boxes[kept], scene.boxes[weaker]
    low = torch.minimum(a[:, :2], b[:, :2])
    high = torch.maximum(a[:, 2:], b[:, 2:])
    centre, half = (low + high) / 2, (high - low) * (0.5 + MARGIN)
    theta = torch.zeros(len(a), 2, 3)
    theta[:, 0, 0], theta[:, 1, 1] = 2 * half[:, 0], 2 * half[:, 1]  # [-1, 1] units
    theta[:, :, 2] = 2 * centre - 1
    grid = F.affine_grid(theta, [len(a), 1, CROP, CROP], align_corners=False)
    pixels = F.grid_sample(scene.image.expand(len(a), -1, -1, -1).float(), grid,
                           align_corners=False)
    where = (grid + 1) / 2

    def mask(box: torch.Tensor) -> torch.Tensor:
        inside = ((where >= box[:, None, None, :2]) & (where <= box[:, None, None, 2:])).all(-1)
        return inside.float()[:, None]

    sides_a = (a[:, 2:] - a[:, :2]).clamp_min(1e-4)
    sides_b = (b[:, 2:] - b[:, :2]).clamp_min(1e-4)
    inter = aligned_intersection(a, b)
    area_a, area_b = sides_a.prod(1), sides_b.prod(1)
    geometry = torch.stack([aligned_iou(a, b), inter / area_a, inter / area_b,
                            torch.log(area_b / area_a),
                            torch.log(sides_a[:, 0] / sides_a[:, 1]),
                            torch.log(sides_b[:, 0] / sides_b[:, 1]),
                            kept_scores, weaker_scores], 1)
    return torch.cat([pixels, mask(a), mask(b)], 1), geometry


def questions(scene: Scene, negatives: int, drop: float, generator: torch.Generator
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The pairs NMS asks about in a scene (sparing what the truth says to), answered:
    every "two objects" pair and `negatives` "one object" pairs per such pair."""
    boxes, scores, truth, _ = scene.frame
    perfect = truth_spare(boxes, truth)
    asked: list[tuple[int, int, float, float, bool]] = []

    def truth_says(kept: int, weaker: torch.Tensor, kept_score: float,
                   weaker_scores: torch.Tensor) -> torch.Tensor:
        other = perfect(kept, weaker, kept_score, weaker_scores)
        asked.extend((kept, j, kept_score, s, o) for j, s, o in
                     zip(weaker.tolist(), weaker_scores.tolist(), other.tolist(), strict=True))
        return other

    demoting_nms(boxes, scores, OPTION_DEFAULTS["nms_iou"], drop, RANK_FLOOR, truth_says)
    yes = [q for q in asked if q[4]]
    no = [q for q in asked if not q[4]]
    if not yes and not no:
        return (torch.zeros(0, scene.image.shape[1] + 2, CROP, CROP, dtype=torch.float16),
                torch.zeros(0, GEOMETRY), torch.zeros(0))
    picked = torch.randperm(len(no), generator=generator)[:max(negatives,
                                                               negatives * len(yes))]
    chosen = yes + [no[i] for i in picked.tolist()]
    columns = list(zip(*chosen, strict=True))
    crops, geometry = pair_inputs(scene, torch.tensor(columns[0], dtype=torch.long),
                                  torch.tensor(columns[1], dtype=torch.long),
                                  torch.tensor(columns[2]), torch.tensor(columns[3]))
    return crops.half(), geometry, torch.tensor(columns[4], dtype=torch.float32)


def ap50(scenes: list[Scene], drop: float, model: PairNet | None = None,
         threshold: float = 0.5) -> float:
    """AP50 over the scenes (nms_sweep's), the check (model, threshold) judging the
    pairs NMS meets."""
    def judge(k: int) -> Spare:
        scene = scenes[k]

        @torch.no_grad()
        def judged(kept: int, weaker: torch.Tensor, kept_score: float,
                   weaker_scores: torch.Tensor) -> torch.Tensor:
            crops, geometry = pair_inputs(scene, torch.full_like(weaker, kept), weaker,
                                          torch.full((len(weaker),), kept_score),
                                          weaker_scores)
            return torch.sigmoid(model(crops, geometry)) > threshold
        return judged

    return sweep_ap50([scene.frame for scene in scenes], OPTION_DEFAULTS["nms_iou"], drop,
                      None if model is None else judge)[0]


def train(pairs: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
          held: tuple[torch.Tensor, torch.Tensor, torch.Tensor], in_channels: int,
          epochs: int, generator: torch.Generator) -> PairNet:
    crops, geometry, labels = pairs
    model = PairNet(in_channels)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-4)
    batch = 256
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, 1e-3, total_steps=epochs * max(1, -(-len(labels) // batch)))
    positive = float(labels.sum())
    weight = torch.tensor(((len(labels) - positive) / max(positive, 1.0)) ** 0.5)
    for epoch in range(1, epochs + 1):
        started, total, steps = time.monotonic(), 0.0, 0
        model.train()
        order = torch.randperm(len(labels), generator=generator)
        for first in range(0, len(order), batch):
            index = order[first:first + batch]
            x = crops[index].float()
            for dim in (2, 3):  # a mirror image asks the same question
                flip = torch.rand(len(index), generator=generator) < 0.5
                x[flip] = x[flip].flip(dim)
            loss = F.binary_cross_entropy_with_logits(model(x, geometry[index]),
                                                      labels[index], pos_weight=weight)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            total, steps = total + float(loss.detach()), steps + 1
        model.eval()
        with torch.no_grad():
            said = model(held[0].float(), held[1]) > 0
        truth = held[2] > 0.5
        hits = float((said & truth).sum())
        print(f"epoch {epoch}: loss {total / max(steps, 1):.4f}; held-out pairs: precision "
              f"{hits / max(float(said.sum()), 1.0):.3f}, recall "
              f"{hits / max(float(truth.sum()), 1.0):.3f} ({time.monotonic() - started:.0f} s)",
              flush=True)
    return model


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenarios", nargs="*", help="scenario files or folders to measure on")
    parser.add_argument("--data", required=True, help="generated data: DATA/train/")
    parser.add_argument("--checkpoint", default=OPTION_DEFAULTS["checkpoint"],
                        help="detector weights (default: %(default)s)")
    parser.add_argument("--epochs", type=int, default=12)
    parser.add_argument("--negatives", type=int, default=8,
                        help="'one object' pairs kept per 'two objects' pair (default 8)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    drop = OPTION_DEFAULTS["nms_drop_iou"]
    try:
        detector = LoadedDetector.from_checkpoint(args.checkpoint)
        scenes = generated_scenes(detector, Path(args.data) / "train")
        measured = scenario_scenes(detector, args.scenarios) if args.scenarios else {}
    except (OSError, ValueError, SaypickError) as exc:
        print(f"pair_check: {exc}", file=sys.stderr)
        return 2
    held_count = max(1, len(scenes) // 10)
    asked = [questions(scene, args.negatives, drop, generator) for scene in scenes]

    def joined(part: list) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return tuple(torch.cat([p[k] for p in part]) for k in range(3))  # type: ignore[return-value]

    learn, held = joined(asked[:-held_count]), joined(asked[-held_count:])
    print(f"{len(learn[2])} pairs to learn from ({int(learn[2].sum())} on two objects), "
          f"{len(held[2])} held out ({int(held[2].sum())}) in {held_count} scenes")
    model = train(learn, held, detector.config.in_channels, args.epochs, generator)
    for name, group in [("held-out training scenes", scenes[-held_count:]),
                        *measured.items()]:
        if group:
            row = ", ".join(f"at {t:g} {100 * ap50(group, drop, model, t):.2f}%"
                            for t in THRESHOLDS)
            print(f"AP50, {name} ({len(group)}): without the check "
                  f"{100 * ap50(group, drop):.2f}%, {row}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
