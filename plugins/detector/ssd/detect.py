"""Inference: image in, scored boxes out (pixel coordinates of the frame given)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from orchestrator.checkpoints import fold_batch_norms, read_checkpoint
from orchestrator.imaging import height_map
from plugins.detector.ssd import OPTION_DEFAULTS as DEFAULTS  # the plugin's, in one place
from plugins.detector.ssd.model import (
    PIXEL_MEAN,
    PIXEL_SPREAD,
    DetectorConfig,
    SSDObjectness,
    anchors,
    beneath_spare,
    cxcywh_to_xyxy,
    decode,
    demoting_nms,
    mirrored_anchors,
)

CHECKPOINT_FORMAT = 1
PRE_NMS_TOP_K = 400  # boxes kept per image before NMS: bounds its cost


def image_tensor(rgb: np.ndarray, size: int) -> torch.Tensor:
    """(H, W, 3) uint8 RGB -> (3, size, size) uint8 tensor, area-resampled."""
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, not shape {tuple(rgb.shape)}")
    if rgb.shape[0] != size or rgb.shape[1] != size:
        shrink = rgb.shape[0] > size and rgb.shape[1] > size
        rgb = cv2.resize(rgb, (size, size),
                         interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).contiguous()


def depth_tensor(depth: np.ndarray, size: int) -> torch.Tensor:
    """(H, W) depth in metres along the optical axis -> (1, size, size) float16 height map.

    The height map of orchestrator.imaging, resized to the network's input side."""
    height = height_map(depth)
    if height.shape[0] != size or height.shape[1] != size:
        shrink = height.shape[0] > size and height.shape[1] > size
        height = cv2.resize(height, (size, size),
                            interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
    return torch.from_numpy(np.ascontiguousarray(height)).to(torch.float16)[None]


def network_input(images: torch.Tensor, heights: torch.Tensor | None) -> torch.Tensor:
    """uint8 RGB (N, 3, S, S) and optional float16 heights (N, 1, S, S) -> float input."""
    rgb = images.float().div_(255.0)
    return rgb if heights is None else torch.cat([rgb, heights.float()], 1)


def standardized_input(images: torch.Tensor, heights: torch.Tensor | None) -> torch.Tensor:
    """network_input() already standardized for SSDObjectness.read_standardized, written
    in one pass into the channels-last layout the loaded network reads fastest."""
    n, _, side, _ = images.shape
    out = torch.empty((n, 3 if heights is None else 4, side, side),
                      memory_format=torch.channels_last)
    rgb = out[:, :3]
    torch.div(images, 255.0, out=rgb)
    rgb.sub_(PIXEL_MEAN).div_(PIXEL_SPREAD)  # the same operations as forward(), in order
    if heights is not None:
        out[:, 3:].copy_(heights)
    return out


Network = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]  # -> offsets, logits


def _raw(network: Network, anchor_boxes: torch.Tensor, images: torch.Tensor
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Per anchor, the decoded (cx, cy, w, h) box and the objectness: (N, A, 4), (N, A)."""
    offsets, logits = network(images)
    scores = torch.softmax(logits.float(), -1)[..., 1].cpu()
    return decode(offsets.float().cpu(), anchor_boxes), scores


@torch.no_grad()
def predict(
    network: Network,
    anchor_boxes: torch.Tensor,
    images: torch.Tensor,
    score_threshold: float,
    nms_iou: float,
    max_detections: int,
    mirror: torch.Tensor | None = None,
    drop_iou: float | None = None,
    keep_beneath: bool = False,
) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Network input (N, C, S, S) -> per image (xyxy normalised boxes, scores), best first,
    after thresholding, NMS and the cap. `network`: the model, given network_input(), or
    its read_standardized, given standardized_input().

    With `mirror` (mirrored_anchors of the model's config), each image is also read
    flipped left-right, and every anchor's box and objectness are the mean of its own and
    its mirror anchor's in the flipped reading: two looks at every object.

    With `keep_beneath`, a box over the drop that holds the kept box and is half as large
    again is the object beneath it, demoted instead (beneath_spare)."""
    if mirror is None:
        offsets, logits = network(images)
        scores = torch.softmax(logits.float(), -1)[..., 1].cpu()
        offsets = offsets.float().cpu()
        # only the anchors above the threshold are decoded: a few dozen of 32,256
        kept = [s >= score_threshold for s in scores]
        picked = [(cxcywh_to_xyxy(decode(o[k], anchor_boxes[k])).clamp(0.0, 1.0), s[k])
                  for o, s, k in zip(offsets, scores, kept, strict=True)]
    else:
        both, both_scores = _raw(network, anchor_boxes, torch.cat([images, images.flip(3)]))
        n = len(images)
        flipped = both[n:, mirror].clone()
        flipped[..., 0] = 1.0 - flipped[..., 0]
        centred = (both[:n] + flipped) / 2
        scores = (both_scores[:n] + both_scores[n:, mirror]) / 2
        boxes = cxcywh_to_xyxy(centred).clamp(0.0, 1.0)
        picked = [(b[s >= score_threshold], s[s >= score_threshold])
                  for b, s in zip(boxes, scores, strict=True)]
    out = []
    for b, s in picked:
        # a stable sort: a confident network ties many scores at 1.0, and ties must break
        # the same way (by anchor) whatever the threshold, so that a lower cut only adds
        # boxes below the higher one's (detector_rank against detector_detect)
        top = torch.argsort(s, descending=True, stable=True)[:PRE_NMS_TOP_K]
        b, s = b[top], s[top]
        # boxes clamped to nothing (off the image) are not objects
        real = ((b[:, 2] - b[:, 0]) > 1e-4) & ((b[:, 3] - b[:, 1]) > 1e-4)
        b, s = b[real], s[real]
        # overlaps between nms_iou and drop_iou demote rather than drop; None: plain NMS
        drop = nms_iou if drop_iou is None else max(drop_iou, nms_iou)
        spare = beneath_spare(b) if keep_beneath else None
        kept, kept_scores = demoting_nms(b, s, nms_iou, drop, score_threshold, spare)
        out.append((b[kept[:max_detections]], kept_scores[:max_detections]))
    return out


@dataclass
class LoadedDetector:
    """A trained network with its anchors, ready to detect."""

    model: SSDObjectness
    config: DetectorConfig
    anchor_boxes: torch.Tensor
    device: torch.device
    meta: dict

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu") -> LoadedDetector:
        data = read_checkpoint(path, "ssd-objectness", CHECKPOINT_FORMAT)
        config = DetectorConfig.from_dict(data["config"])
        model = SSDObjectness(config)
        model.load_state_dict(data["model"])
        # channels-last: on a CPU the network reads one frame about a quarter faster
        # (the same boxes and scores to 1e-5)
        model.eval().to(device, memory_format=torch.channels_last)
        fold_batch_norms(model)
        meta = {k: data.get(k) for k in ("epoch", "epochs", "history", "options")}
        return cls(model, config, anchors(config), torch.device(device), meta)

    @functools.cached_property
    def mirror(self) -> torch.Tensor:
        """Each anchor's left-right mirror anchor, for detect(flip=True)."""
        return mirrored_anchors(self.config)

    @property
    def uses_depth(self) -> bool:
        return self.config.in_channels == 4

    def detect(self, rgb: np.ndarray, score_threshold: float = DEFAULTS["score_threshold"],
               nms_iou: float = DEFAULTS["nms_iou"],
               max_detections: int = DEFAULTS["max_detections"],
               depth: np.ndarray | None = None,
               flip: bool = DEFAULTS["flip"],
               drop_iou: float | None = None,
               keep_beneath: bool = False) -> list[tuple[list[float], float]]:
        """Boxes [x, y, w, h] in the pixels of `rgb`, with their objectness, best first.
        `depth` ((H, W) metres) is required by an RGB-D checkpoint, ignored otherwise;
        `flip` also reads the mirror image and averages the two (see predict);
        `drop_iou` above `nms_iou`: overlaps between the two demote (demoting_nms);
        `keep_beneath`: the object beneath a kept box is demoted, not dropped (predict)."""
        height, width = rgb.shape[:2]
        side = self.config.image_size
        heights = None
        if self.uses_depth:
            if depth is None:
                raise ValueError("this ssd-objectness checkpoint was trained on RGB + depth "
                                 "(in_channels 4): detect() needs the frame's depth map")
            heights = depth_tensor(depth, side)[None]
        image = standardized_input(image_tensor(rgb, side)[None], heights)
        mirror = self.mirror if flip else None
        boxes, scores = predict(self.model.read_standardized, self.anchor_boxes,
                                image.to(self.device), score_threshold, nms_iou,
                                max_detections, mirror, drop_iou, keep_beneath)[0]
        scale = torch.tensor([width, height, width, height], dtype=torch.float32)
        pixels = (boxes * scale).tolist()
        return [([x0, y0, x1 - x0, y1 - y0], float(score))
                for (x0, y0, x1, y1), score in zip(pixels, scores.tolist(), strict=True)]
