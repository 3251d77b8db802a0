"""`saypick train detector`: train the objectness SSD on generated scenes (docs/detector.md).

Reads `DATA/train/*.png` with their `*.json` (per-object pixel boxes from the
segmentation, written by `saypick data generate`), with `depth` also their
`*.depth.npz`, and, when present, `DATA/val/` for the per-epoch AP50. Every object
showing at least `min_pixels` pixels (at 512 x 512, scaled with the image) is a box to
find.

Anchors are matched to boxes by IoU (>= 0.5 foreground, < 0.4 background, in between
ignored; every box also takes its best anchor); the loss is smooth-L1 on the
foreground anchors' offsets plus cross-entropy on foreground and the hardest background
anchors (3 per foreground one), both per foreground anchor; with `iou_targets` a
foreground anchor's objectness target is the IoU of its own predicted box with its
object instead of 1. Augmentation: flips and transposition with their boxes (the height
channel too), colour and lighting jitter and sensor noise (RGB only; the height channel
gets a little noise of its own). Everything random is seeded by (seed, epoch), so a
resumed run draws what an unbroken one would.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.nn import functional as F

from orchestrator.checkpoints import (
    load_resume_state,
    read_training_checkpoint,
    save_checkpoint,
    save_resume_state,
    training_device,
)
from orchestrator.errors import TrainingError
from orchestrator.progress import ProgressBar
from plugins.detector.ssd.detect import (
    CHECKPOINT_FORMAT,
    depth_tensor,
    image_tensor,
    network_input,
    predict,
)
from plugins.detector.ssd.metrics import average_precision
from plugins.detector.ssd.model import (
    DetectorConfig,
    SSDObjectness,
    aligned_iou,
    anchors,
    box_iou,
    cxcywh_to_xyxy,
    decode,
    encode,
    xyxy_to_cxcywh,
)
from training.generate import read_depth, scene_records

POS_IOU, NEG_IOU = 0.5, 0.4
NEG_PER_POS = 3
EVAL_SCORE_THRESHOLD = 0.05  # AP needs the low-scored tail of the ranking too
EVAL_NMS_IOU = 0.55  # with the low threshold: the network's ranking, not the plugin's cut
HEIGHT_NOISE = 0.01  # sd of the noise added to the height channel, in height units


@dataclass
class TrainOptions:
    data: str
    out: str = "models/detector.pt"
    epochs: int = 40
    batch_size: int = 16
    image_size: int = 384
    seed: int = 0
    resume: bool = False
    max_minutes: float | None = None
    lr: float = 2e-3
    weight_decay: float = 1e-4
    min_pixels: int = 30
    depth: bool = True  # RGB + height map (4 input channels) rather than RGB only
    progress: bool = True
    # start from this detector's weights: a new run (epochs, schedule and optimizer
    # afresh), at --image-size, which may differ (anchors are fractions of the side)
    init: str | None = None
    # objectness learns how well each foreground anchor's own box fits its object (the
    # IoU as a soft target), meant to rank the better-placed of two boxes on one object
    # first; --resume keeps the checkpoint's choice
    iou_targets: bool = False


# --- data ---------------------------------------------------------------------------


@dataclass
class SceneSet:
    """Images resized to the training side, uint8 (N, 3, S, S), and per image its boxes
    as normalised xyxy (k, 4), plus the original pixel size of each image. `heights`:
    float16 (N, 1, S, S) height maps (detect.depth_tensor), when loaded with depth."""

    images: torch.Tensor
    boxes: list[torch.Tensor]
    sizes: list[tuple[int, int]]  # (width, height)
    names: list[str]
    heights: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.names)

    def inputs(self, index: torch.Tensor | slice) -> torch.Tensor:
        """Float network input (B, C, S, S) of the scenes picked by `index`."""
        return network_input(self.images[index],
                             None if self.heights is None else self.heights[index])


def load_scenes(folder: str | Path, image_size: int, min_pixels: int = 30,
                depth: bool = False) -> SceneSet:
    """Every `NAME.json` + `NAME.png` pair of a generated split folder, with `depth` also
    its `NAME.depth.npz` as a height map."""
    folder = Path(folder)
    records = scene_records(folder)
    images, boxes, sizes, names, heights = [], [], [], [], []
    for path in records:
        record = json.loads(path.read_text(encoding="utf-8"))
        image_path = folder / record.get("image", f"{path.stem}.png")
        bgr = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise TrainingError(f"{image_path}: missing or unreadable image for {path.name}")
        height, width = bgr.shape[:2]
        least = min_pixels * width * height / (512 * 512)
        rows = []
        for obj in record["objects"]:
            if obj.get("bbox") is None or obj.get("visible_px", 0) < least:
                continue
            x, y, w, h = obj["bbox"]
            rows.append([x / width, y / height, (x + w) / width, (y + h) / height])
        images.append(image_tensor(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), image_size))
        if depth:
            depth_path = folder / record.get("depth", f"{path.stem}.depth.npz")
            heights.append(depth_tensor(read_depth(depth_path, path.name), image_size))
        boxes.append(torch.tensor(rows, dtype=torch.float32).reshape(-1, 4))
        sizes.append((width, height))
        names.append(path.stem)
    return SceneSet(torch.stack(images), boxes, sizes, names,
                    torch.stack(heights) if depth else None)


# --- augmentation -------------------------------------------------------------------


def augment(images: torch.Tensor, boxes: list[torch.Tensor],
            generator: torch.Generator) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Network input (B, C, S, S) and its xyxy boxes, jittered per image. Flips and the
    transposition move every channel; the colour, lighting and noise changes touch RGB
    (channels 0-2) only, and a height channel (3) gets HEIGHT_NOISE instead."""
    out_images, out_boxes = [], []
    batch = images.shape[0]
    draws = torch.rand(batch, 12, generator=generator)
    noise = torch.randn((batch, 3, *images.shape[2:]), generator=generator)
    height_noise = (torch.randn((batch, images.shape[1] - 3, *images.shape[2:]),
                                generator=generator) * HEIGHT_NOISE
                    if images.shape[1] > 3 else None)
    side = images.shape[-1]
    ramp = torch.linspace(-1.0, 1.0, side)
    for i in range(batch):
        image, box, r = images[i], boxes[i].clone(), draws[i]
        if r[0] < 0.5:  # left-right
            image = image.flip(-1)
            box = torch.stack([1 - box[:, 2], box[:, 1], 1 - box[:, 0], box[:, 3]], -1)
        if r[1] < 0.5:  # top-bottom
            image = image.flip(-2)
            box = torch.stack([box[:, 0], 1 - box[:, 3], box[:, 2], 1 - box[:, 1]], -1)
        if r[2] < 0.5:  # the camera looks straight down: a quarter turn is a scene too
            image = image.transpose(-1, -2)
            box = box[:, [1, 0, 3, 2]]
        image, extra = image[:3], image[3:]
        brightness = 0.7 + 0.6 * r[3]
        contrast = 0.7 + 0.6 * r[4]
        saturation = 0.6 + 0.8 * r[5]
        gains = 0.9 + 0.2 * torch.stack([r[6], r[7], r[8]])  # white balance
        grey = image.mean(0, keepdim=True)
        image = grey + (image - grey) * saturation
        image = (image - image.mean()) * contrast + image.mean()
        image = image * brightness * gains.view(3, 1, 1)
        # uneven lighting: a brightness ramp across the picture in a random direction
        angle = 2 * math.pi * r[9]
        slope = 0.25 * r[10]
        light = 1 + slope * (math.cos(angle) * ramp.view(1, -1)
                             + math.sin(angle) * ramp.view(-1, 1))
        image = image * light + noise[i] * (0.03 * r[11])
        image = image.clamp(0.0, 1.0)
        if height_noise is not None:
            image = torch.cat([image, extra + height_noise[i]], 0)
        out_images.append(image)
        out_boxes.append(box)
    return torch.stack(out_images), out_boxes


# --- targets and loss ---------------------------------------------------------------


def match_anchors(anchor_xyxy: torch.Tensor, anchor_cxcywh: torch.Tensor,
                  gt_xyxy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per anchor: label 1 foreground, 0 background, -1 ignored; regression target (A, 4)."""
    count = anchor_xyxy.shape[0]
    labels = torch.zeros(count, dtype=torch.long)
    targets = torch.zeros(count, 4)
    if gt_xyxy.numel() == 0:
        return labels, targets
    iou = box_iou(anchor_xyxy, gt_xyxy)  # (A, G)
    best_iou, best_gt = iou.max(1)
    # every box keeps its best anchor, even when that IoU is under the threshold
    forced = iou.argmax(0)
    best_gt[forced] = torch.arange(gt_xyxy.shape[0])
    best_iou[forced] = 1.0
    labels[best_iou >= POS_IOU] = 1
    labels[(best_iou >= NEG_IOU) & (best_iou < POS_IOU)] = -1
    positive = labels == 1
    targets[positive] = encode(xyxy_to_cxcywh(gt_xyxy[best_gt[positive]]),
                               anchor_cxcywh[positive])
    return labels, targets


def box_quality(offsets: torch.Tensor, targets: torch.Tensor,
                anchor_cxcywh: torch.Tensor) -> torch.Tensor:
    """Per anchor (B, A), the IoU of the box it predicts with the box it was matched to
    (meaningful on foreground anchors only), without gradient."""
    with torch.no_grad():
        predicted = cxcywh_to_xyxy(decode(offsets.detach().float(), anchor_cxcywh))
        return aligned_iou(predicted, cxcywh_to_xyxy(decode(targets, anchor_cxcywh)))


def detection_loss(offsets: torch.Tensor, logits: torch.Tensor, labels: torch.Tensor,
                   targets: torch.Tensor, quality: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, float, float]:
    """Smooth-L1 + hard-negative-mined cross-entropy, per foreground anchor of the batch.
    With `quality` (box_quality), a foreground anchor's objectness target is that IoU
    instead of 1."""
    positive = labels == 1
    n_pos = int(positive.sum())
    ce = F.cross_entropy(logits.reshape(-1, 2), labels.clamp(min=0).reshape(-1),
                         reduction="none").view(labels.shape)
    if quality is not None:
        log_p = F.log_softmax(logits.float(), -1)
        q = quality.to(log_p.dtype)
        soft = -(q * log_p[..., 1] + (1.0 - q) * log_p[..., 0])
        ce = torch.where(positive, soft, ce)
    with torch.no_grad():
        mining = ce.detach().clone()
        mining[labels != 0] = -1.0  # only background anchors compete to be hard negatives
        rank = mining.argsort(1, descending=True).argsort(1)
        quota = (positive.sum(1, keepdim=True) * NEG_PER_POS).clamp(min=8)
        hard = (rank < quota) & (labels == 0)
    denominator = max(1, n_pos)
    cls_loss = (ce[positive].sum() + ce[hard].sum()) / denominator
    if n_pos:
        box_loss = F.smooth_l1_loss(offsets[positive], targets[positive], reduction="sum",
                                    beta=1.0) / denominator
    else:
        box_loss = offsets.sum() * 0.0
    return cls_loss + box_loss, float(box_loss.detach()), float(cls_loss.detach())


def batch_targets(boxes: list[torch.Tensor], anchor_cxcywh: torch.Tensor,
                  anchor_xyxy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    pairs = [match_anchors(anchor_xyxy, anchor_cxcywh, b) for b in boxes]
    return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])


# --- evaluation ---------------------------------------------------------------------


def evaluate_ap50(model: SSDObjectness, scenes: SceneSet, device: torch.device,
                  batch_size: int = 16, max_detections: int = 100) -> float:
    """AP50 of the model on a scene set, in each image's original pixels."""
    anchor_boxes = anchors(model.config)
    if (model.config.in_channels == 4) != (scenes.heights is not None):
        loaded = "with" if scenes.heights is not None else "without"
        raise TrainingError(f"the network takes {model.config.in_channels} input channels "
                            f"but the scenes were loaded {loaded} depth")
    was_training = model.training
    model.eval()
    detections, truths = [], []
    for start in range(0, len(scenes), batch_size):
        chunk = scenes.inputs(slice(start, start + batch_size)).to(device)
        results = predict(model, anchor_boxes, chunk, EVAL_SCORE_THRESHOLD, EVAL_NMS_IOU,
                          max_detections)
        for offset, (boxes, scores) in enumerate(results):
            width, height = scenes.sizes[start + offset]
            scale = torch.tensor([width, height, width, height], dtype=torch.float32)
            px = (boxes * scale).tolist()
            detections.append([([a, b, c - a, d - b], s)
                               for (a, b, c, d), s in zip(px, scores.tolist(), strict=True)])
            gt = (scenes.boxes[start + offset] * scale).tolist()
            truths.append([[a, b, c - a, d - b] for a, b, c, d in gt])
    model.train(was_training)
    return average_precision(detections, truths, 0.5)


# --- the loop -----------------------------------------------------------------------


def _learning_rate(options: TrainOptions, step: int, total_steps: int) -> float:
    """Linear warm-up, then cosine decay to 2% of the peak at the last planned step."""
    warmup = min(300, max(1, total_steps // 20))
    if step < warmup:
        return options.lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, total_steps - warmup)
    return options.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def _validate(options: TrainOptions) -> None:
    if not 0.0 < options.lr <= 1.0:
        raise TrainingError(f"--lr must be in (0, 1], not {options.lr}")
    if options.epochs < 1 or options.batch_size < 1:
        raise TrainingError("--epochs and --batch-size must be at least 1")
    if not 64 <= options.image_size <= 1024 or options.image_size % 32:
        raise TrainingError(f"--image-size must be a multiple of 32 in [64, 1024], "
                            f"not {options.image_size}")
    if options.max_minutes is not None and options.max_minutes <= 0:
        raise TrainingError("--max-minutes must be positive")
    if options.init and options.resume:
        raise TrainingError("--init starts a new run and --resume continues one: give one")


def train(options: TrainOptions, log: Any = None) -> dict[str, Any]:
    """Train (or, with `resume`, continue training) and write the checkpoint after every
    epoch. Returns the checkpoint's summary: epochs done, history, seconds per epoch."""
    say = log or (lambda text: print(text, flush=True))
    _validate(options)
    started = time.perf_counter()
    data = Path(options.data)
    train_folder = data / "train" if (data / "train").is_dir() else None
    if train_folder is None:
        raise TrainingError(f"{data}: expected generated splits here ({data}/train/, and "
                            f"{data}/val/ for validation); make them with `saypick data "
                            f"generate --out {data} --split train`")
    out = Path(options.out)
    device = training_device()

    checkpoint: dict[str, Any] | None = None
    if options.resume:
        if not out.is_file():
            raise TrainingError(f"--resume: no checkpoint at {out} to continue from")
        checkpoint = read_training_checkpoint(out, "ssd-objectness", CHECKPOINT_FORMAT,
                                              "--resume")
        config = DetectorConfig.from_dict(checkpoint["config"])
        if config.image_size != options.image_size:
            say(f"resuming at the checkpoint's image size {config.image_size} "
                f"(not {options.image_size})")
        # the objectness target is part of the run: switching it halfway mixes two losses
        kept = bool((checkpoint.get("options") or {}).get("iou_targets", False))
        if kept != options.iou_targets:
            say(f"resuming with the checkpoint's objectness targets "
                f"({'IoU' if kept else 'hard'}, not {'IoU' if options.iou_targets else 'hard'})")
            options = replace(options, iou_targets=kept)
    elif options.init:
        start = read_training_checkpoint(options.init, "ssd-objectness", CHECKPOINT_FORMAT,
                                         "--init")
        config = replace(DetectorConfig.from_dict(start["config"]),
                         image_size=options.image_size)
    else:
        config = DetectorConfig(image_size=options.image_size,
                                in_channels=4 if options.depth else 3)
    with_depth = config.in_channels == 4
    if with_depth != options.depth:  # a resumed or --init checkpoint keeps its input
        say(f"{'resuming' if options.resume else 'starting from --init'} with the "
            f"checkpoint's input, {'RGB + depth' if with_depth else 'RGB only'}")

    torch.manual_seed(options.seed)
    model = SSDObjectness(config).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=options.lr,
                                  weight_decay=options.weight_decay)
    history: list[dict[str, Any]] = []
    first_epoch = 0
    init_history: list[dict[str, Any]] = []  # the runs the weights started from
    if checkpoint is not None:
        model.load_state_dict(checkpoint["model"])
        init_history = list(checkpoint.get("init_history", []))
        saved = checkpoint.get("optimizer") or load_resume_state(out, int(checkpoint["epoch"]))
        if saved is not None:
            optimizer.load_state_dict(saved)
        else:
            say("no optimizer state kept with the checkpoint (a finished run): the optimizer "
                "starts afresh")
        history = list(checkpoint.get("history", []))
        first_epoch = int(checkpoint["epoch"])
        if first_epoch >= options.epochs:
            say(f"{out}: already trained for {first_epoch} epochs; give a larger --epochs "
                f"to continue")
            return {"epoch": first_epoch, "history": history, "seconds_per_epoch": None}
    elif options.init:
        model.load_state_dict(start["model"])
        init_history = [*start.get("init_history", []),
                        {"checkpoint": options.init, "epochs": int(start["epoch"]),
                         "image_size": int(start["config"]["image_size"]),
                         "history": list(start.get("history", []))}]

    train_set = load_scenes(train_folder, config.image_size, options.min_pixels, with_depth)
    val_folder = data / "val"
    val_set = load_scenes(val_folder, config.image_size, options.min_pixels, with_depth) \
        if val_folder.is_dir() and any(val_folder.glob("*.json")) else None
    anchor_cxcywh = anchors(config)
    anchor_xyxy = cxcywh_to_xyxy(anchor_cxcywh)
    device_anchors = anchor_cxcywh.to(device)  # box_quality decodes beside the network
    steps_per_epoch = math.ceil(len(train_set) / options.batch_size)
    total_steps = steps_per_epoch * options.epochs
    parameters = sum(p.numel() for p in model.parameters())
    say(f"training ssd-objectness: {len(train_set)} train scenes, "
        f"{len(val_set) if val_set else 0} val scenes, {config.image_size} px, "
        f"{'RGB + depth' if with_depth else 'RGB'}, {len(anchor_cxcywh)} anchors, "
        f"{parameters / 1e6:.2f} M parameters, on {device}"
        + (f", from epoch {first_epoch + 1}" if first_epoch else ""))

    epoch_seconds: list[float] = []
    for epoch in range(first_epoch, options.epochs):
        if options.max_minutes is not None and epoch_seconds:
            expected = time.perf_counter() - started + np.mean(epoch_seconds)
            if expected > options.max_minutes * 60:
                say(f"stopping before epoch {epoch + 1}: it would end past --max-minutes "
                    f"{options.max_minutes:g}; continue with --resume")
                break
        epoch_start = time.perf_counter()
        generator = torch.Generator().manual_seed(options.seed * 100_003 + epoch)
        order = torch.randperm(len(train_set), generator=generator)
        model.train()
        bar = ProgressBar(steps_per_epoch, f"epoch {epoch + 1}/{options.epochs}",
                          enabled=options.progress)
        totals = np.zeros(3)
        for step in range(steps_per_epoch):
            index = order[step * options.batch_size:(step + 1) * options.batch_size]
            images = train_set.inputs(index)
            images, boxes = augment(images, [train_set.boxes[i] for i in index], generator)
            labels, targets = batch_targets(boxes, anchor_cxcywh, anchor_xyxy)
            for group in optimizer.param_groups:
                group["lr"] = _learning_rate(options, epoch * steps_per_epoch + step,
                                             total_steps)
            offsets, logits = model(images.to(device))
            targets = targets.to(device)
            quality = (box_quality(offsets, targets, device_anchors)
                       if options.iou_targets else None)
            loss, box_loss, cls_loss = detection_loss(offsets, logits, labels.to(device),
                                                      targets, quality)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            optimizer.step()
            totals += (float(loss.detach()), box_loss, cls_loss)
            bar.update(step + 1, loss=totals[0] / (step + 1))
        bar.finish()
        mean = totals / steps_per_epoch
        ap50 = evaluate_ap50(model, val_set, device) if val_set is not None else None
        seconds = time.perf_counter() - epoch_start
        epoch_seconds.append(seconds)
        entry = {"epoch": epoch + 1, "loss": round(float(mean[0]), 4),
                 "box_loss": round(float(mean[1]), 4), "cls_loss": round(float(mean[2]), 4),
                 "val_ap50": None if ap50 is None else round(ap50, 4),
                 "seconds": round(seconds, 1)}
        history.append(entry)
        say(f"epoch {epoch + 1}/{options.epochs}: loss {mean[0]:.4f} (box {mean[1]:.4f}, "
            f"objectness {mean[2]:.4f}), val AP50 "
            f"{'-' if ap50 is None else f'{ap50:.4f}'}, {seconds:.0f} s")
        save_checkpoint(out, {
            "format": CHECKPOINT_FORMAT, "kind": "ssd-objectness",
            "config": config.to_dict(), "model": model.state_dict(),
            "optimizer": None,  # beside the file: it would triple the shipped checkpoint
            "epoch": epoch + 1,
            "epochs": options.epochs, "history": history,
            "init_history": init_history,  # the runs the weights started from, oldest first
            "options": {k: v for k, v in asdict(options).items() if k != "progress"},
        })
        save_resume_state(out, epoch + 1,
                          optimizer.state_dict() if epoch + 1 < options.epochs else None)
    done = history[-1]["epoch"] if history else first_epoch
    return {"epoch": done, "history": history,
            "seconds_per_epoch": float(np.mean(epoch_seconds)) if epoch_seconds else None}
