"""A small single-shot multibox detector that scores boxes as object or background.

The paper (section III-A) trains its SSD with two classes only, foreground and
background, so that objects it never saw are still boxed. This is that detector, small
enough to train from scratch on two CPU cores: a plain conv-BN-ReLU backbone with three
output strides (8, 16, 32), a light top-down pathway so the fine map also sees context,
and one shared head predicting, per anchor, 4 box offsets and 2 class logits.

Boxes are normalised to the input side ([0, 1]) everywhere inside this package; pixel
coordinates appear only at the plugin boundary.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch.nn import functional as F

# Offsets are divided by these before regression (the SSD convention): centre offsets are
# small fractions of an anchor, log-size ratios larger, and both then have similar spread.
CENTER_VARIANCE = 0.1
SIZE_VARIANCE = 0.2
PIXEL_MEAN, PIXEL_SPREAD = 0.45, 0.25  # RGB in [0, 1] -> roughly zero-mean, unit spread


@dataclass(frozen=True)
class DetectorConfig:
    """Everything needed to rebuild the network and its anchors; stored in checkpoints."""

    image_size: int = 384
    # 3: RGB only; 4: RGB plus the height map of detect.depth_tensor. Checkpoints from
    # before the field existed are RGB-only, hence the default.
    in_channels: int = 3
    widths: tuple[int, ...] = (16, 32, 64, 128, 160)  # stride 2, 4 (stem), 8, 16, 32
    depths: tuple[int, ...] = (3, 3, 2)  # 3x3 convs at strides 8, 16, 32
    neck_channels: int = 80
    # Anchor sides as fractions of the image, per level (strides 8, 16, 32). The
    # generated scenes hold objects of about 10 to 150 px at 512 px, i.e. 0.02 to 0.3.
    anchor_scales: tuple[tuple[float, ...], ...] = ((0.028, 0.05), (0.08, 0.125), (0.19, 0.29))
    aspect_ratios: tuple[float, ...] = (1.0, 2.0, 0.5)
    strides: tuple[int, ...] = field(default=(8, 16, 32))

    def __post_init__(self) -> None:
        if self.in_channels not in (3, 4):
            raise ValueError(f"in_channels must be 3 (RGB) or 4 (RGB + height), "
                             f"not {self.in_channels!r}")

    @property
    def anchors_per_cell(self) -> int:
        return len(self.anchor_scales[0]) * len(self.aspect_ratios)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> DetectorConfig:
        known = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        if "anchor_scales" in known:
            known["anchor_scales"] = tuple(tuple(s) for s in known["anchor_scales"])
        for key in ("widths", "depths", "aspect_ratios", "strides"):
            if key in known:
                known[key] = tuple(known[key])
        return cls(**known)


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


def _stage(cin: int, cout: int, depth: int) -> nn.Sequential:
    """Halve the resolution, then `depth - 1` more convs at that resolution."""
    return nn.Sequential(_conv(cin, cout, 2), *[_conv(cout, cout) for _ in range(depth - 1)])


class SSDObjectness(nn.Module):
    """Input (N, C, S, S) -> box offsets (N, A, 4) and class logits (N, A, 2). Channels 0-2
    are RGB in [0, 1]; with `in_channels` 4, channel 3 is the height map (about -1..2)."""

    def __init__(self, config: DetectorConfig) -> None:
        super().__init__()
        self.config = config
        w = config.widths
        self.stem = nn.Sequential(_conv(config.in_channels, w[0], 2), _conv(w[0], w[1], 2),
                                  _conv(w[1], w[1]))
        d = config.depths
        self.stage8 = _stage(w[1], w[2], d[0])
        self.stage16 = _stage(w[2], w[3], d[1])
        self.stage32 = _stage(w[3], w[4], d[2])
        c = config.neck_channels
        self.lateral = nn.ModuleList([nn.Conv2d(ch, c, 1) for ch in (w[2], w[3], w[4])])
        self.smooth = nn.ModuleList([_conv(c, c) for _ in range(3)])
        a = config.anchors_per_cell
        self.box_head = nn.Conv2d(c, a * 4, 3, padding=1)
        self.cls_head = nn.Conv2d(c, a * 2, 3, padding=1)
        self._init_heads()

    def _init_heads(self) -> None:
        # Start with a low foreground probability (about 1%): almost every anchor is
        # background, and a uniform start makes the first steps' loss huge.
        nn.init.normal_(self.cls_head.weight, std=0.01)
        bias = self.cls_head.bias.detach().view(-1, 2)
        bias[:, 0] = 0.0
        bias[:, 1] = -math.log(99.0)
        nn.init.normal_(self.box_head.weight, std=0.01)
        nn.init.zeros_(self.box_head.bias)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Input (N, C, S, S): RGB in [0, 1], then the height map where C is 4."""
        if images.ndim != 4 or images.shape[1] != self.config.in_channels:
            raise ValueError(f"the network takes (N, {self.config.in_channels}, S, S) input, "
                             f"not shape {tuple(images.shape)}")
        x = (images[:, :3] - PIXEL_MEAN) / PIXEL_SPREAD
        if images.shape[1] > 3:  # the height map already has about unit spread
            x = torch.cat([x, images[:, 3:]], 1)
        return self.read_standardized(x)

    def read_standardized(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """forward() on input whose RGB is already standardized (inference builds it so,
        in one pass, in the channels-last layout: detect.standardized_input)."""
        x = self.stem(x)
        c8 = self.stage8(x)
        c16 = self.stage16(c8)
        c32 = self.stage32(c16)
        p32 = self.lateral[2](c32)
        p16 = self.lateral[1](c16) + F.interpolate(p32, size=c16.shape[-2:], mode="nearest")
        p8 = self.lateral[0](c8) + F.interpolate(p16, size=c8.shape[-2:], mode="nearest")
        boxes, logits = [], []
        for feature, smooth in zip((p8, p16, p32), self.smooth, strict=True):
            f = smooth(feature)
            n = f.shape[0]
            # (N, A*k, H, W) -> (N, H, W, A*k) -> (N, H*W*A, k): the order anchors() uses
            boxes.append(self.box_head(f).permute(0, 2, 3, 1).reshape(n, -1, 4))
            logits.append(self.cls_head(f).permute(0, 2, 3, 1).reshape(n, -1, 2))
        return torch.cat(boxes, 1), torch.cat(logits, 1)


def anchors(config: DetectorConfig) -> torch.Tensor:
    """(A, 4) anchors as normalised (cx, cy, w, h), in the order the head emits them:
    level by level, row-major over cells, then scale by aspect ratio within a cell."""
    out = []
    for stride, scales in zip(config.strides, config.anchor_scales, strict=True):
        cells = math.ceil(config.image_size / stride)
        centers = (torch.arange(cells, dtype=torch.float32) + 0.5) / cells
        cy, cx = torch.meshgrid(centers, centers, indexing="ij")
        shapes = []
        for scale in scales:
            for ratio in config.aspect_ratios:
                shapes.append((scale * math.sqrt(ratio), scale / math.sqrt(ratio)))
        wh = torch.tensor(shapes, dtype=torch.float32)  # (k, 2)
        k = wh.shape[0]
        grid = torch.stack([cx, cy], -1).reshape(-1, 1, 2).expand(-1, k, 2)
        sizes = wh.reshape(1, k, 2).expand(grid.shape[0], k, 2)
        out.append(torch.cat([grid, sizes], -1).reshape(-1, 4))
    return torch.cat(out, 0)


def mirrored_anchors(config: DetectorConfig) -> torch.Tensor:
    """(A,) long: for each anchor, the index of its left-right mirror image (the same
    row, size and aspect ratio, the column counted from the other side). Cell centres
    are symmetric about the image's middle, so every anchor has one."""
    out, start = [], 0
    for stride in config.strides:
        cells = math.ceil(config.image_size / stride)
        per_cell = config.anchors_per_cell
        index = torch.arange(cells * cells * per_cell).reshape(cells, cells, per_cell)
        out.append(index.flip(1).reshape(-1) + start)
        start += cells * cells * per_cell
    return torch.cat(out)


# --- box utilities (no torchvision) -------------------------------------------------


def cxcywh_to_xyxy(boxes: torch.Tensor) -> torch.Tensor:
    half = boxes[..., 2:] / 2
    return torch.cat([boxes[..., :2] - half, boxes[..., :2] + half], -1)


def xyxy_to_cxcywh(boxes: torch.Tensor) -> torch.Tensor:
    return torch.cat([(boxes[..., :2] + boxes[..., 2:]) / 2, boxes[..., 2:] - boxes[..., :2]], -1)


def box_area(boxes: torch.Tensor) -> torch.Tensor:
    """Area of xyxy boxes (..., 4) -> (...); an inverted box has none."""
    return (boxes[..., 2:] - boxes[..., :2]).clamp(min=0).prod(-1)


def aligned_intersection(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Area shared by xyxy boxes taken in pairs along broadcastable (..., 4) shapes."""
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    return (rb - lt).clamp(min=0).prod(-1)


def aligned_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of xyxy boxes taken in pairs along broadcastable (..., 4) shapes -> (...)."""
    area_a, area_b = box_area(a), box_area(b)
    inter = aligned_intersection(a, b)
    union = area_a + area_b - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(inter))


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise IoU of (N, 4) and (M, 4) xyxy boxes -> (N, M)."""
    return aligned_iou(a[:, None], b[None, :])


def encode(gt_cxcywh: torch.Tensor, anchor_cxcywh: torch.Tensor) -> torch.Tensor:
    """Regression targets of matched ground-truth boxes relative to their anchors."""
    centre = (gt_cxcywh[..., :2] - anchor_cxcywh[..., :2]) / (anchor_cxcywh[..., 2:]
                                                              * CENTER_VARIANCE)
    size = torch.log(gt_cxcywh[..., 2:].clamp(min=1e-6) / anchor_cxcywh[..., 2:]) / SIZE_VARIANCE
    return torch.cat([centre, size], -1)


def decode(offsets: torch.Tensor, anchor_cxcywh: torch.Tensor) -> torch.Tensor:
    """Predicted offsets -> normalised (cx, cy, w, h) boxes."""
    centre = anchor_cxcywh[..., :2] + offsets[..., :2] * CENTER_VARIANCE * anchor_cxcywh[..., 2:]
    # clamp the exponent: an untrained head must not overflow to inf
    size = anchor_cxcywh[..., 2:] * torch.exp((offsets[..., 2:] * SIZE_VARIANCE).clamp(max=4.0))
    return torch.cat([centre, size], -1)


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy non-maximum suppression of (N, 4) xyxy boxes: indices kept, best first."""
    return demoting_nms(boxes, scores, iou_threshold, iou_threshold, -math.inf)[0]


Spare = Callable[[int, torch.Tensor, float, torch.Tensor], torch.Tensor]


def demoting_nms(boxes: torch.Tensor, scores: torch.Tensor, demote_iou: float,
                 drop_iou: float, floor: float, spare: Spare | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """NMS that demotes before it drops (linear soft-NMS, Bodla et al. 2017, with a hard
    limit): taking the boxes best first, each one kept multiplies the score of every box
    overlapping it by more than `demote_iou` by (1 - IoU), and drops those overlapping it
    by more than `drop_iou`. Two objects in a pile overlap by 0.5-0.6 often enough that
    dropping the weaker loses an object; a box on the same object again overlaps by
    more. Boxes whose score falls under `floor` are not kept. Returns the indices kept
    and their scores, best first; with drop_iou == demote_iou it is plain greedy NMS.

    Only boxes kept earlier, hence scored higher than any box they demote, change a
    score, so boxes under a cut never change the ones above it: a lower `floor` only
    adds boxes below the higher one's.

    `spare(kept, weaker, kept_score, weaker_scores)`, given the index of the box just
    kept and those (of `boxes`) it would drop that still score at least `floor`, says
    which of them are other objects: those are demoted at `drop_iou` instead of dropped
    (a judge of pairs: beneath_spare answers it from the boxes' shapes, the plugin's
    `nms_keep_beneath`; bench/nms_sweep.py from the truth, to measure what the drop
    costs). A judge that reads each pair alone keeps the property above."""
    if boxes.numel() == 0:
        return torch.zeros(0, dtype=torch.long), torch.zeros(0)
    order = torch.argsort(scores, descending=True, stable=True)  # ties keep their order
    current = scores[order].clone()
    overlaps = box_iou(boxes[order], boxes[order])
    open_ = torch.ones(len(order), dtype=torch.bool)
    keep: list[int] = []
    kept_scores: list[float] = []
    while True:
        waiting = current.masked_fill(~open_, -1.0)
        i = int(waiting.argmax())  # the first of equal scores: ties break by order
        if not open_[i] or float(waiting[i]) < floor:
            break
        keep.append(i)
        kept_scores.append(float(current[i]))
        open_[i] = False
        overlap = overlaps[i]
        if spare is not None:
            asked = torch.nonzero(open_ & (overlap > drop_iou) & (current >= floor)).flatten()
            if len(asked):
                other = spare(int(order[i]), order[asked], float(current[i]), current[asked])
                overlap = overlap.clone()
                overlap[asked[other]] = drop_iou  # a pile's neighbour: demoted, kept
        open_ &= overlap <= drop_iou
        current = torch.where(overlap > demote_iou, current * (1.0 - overlap), current)
    return order[torch.tensor(keep, dtype=torch.long)], torch.tensor(kept_scores)


# An object lying on another of about its size hides the middle of the one beneath,
# whose visible pixels frame the top one: its box holds the top one's and is larger by
# half or more, so the two overlap by 0.6-0.67, just over the drop. A second box on the
# top object that large would be placed badly, and the objectness, trained on IoU
# targets, scores such boxes low. Measured in docs/detector.md ("The object beneath").
BENEATH_COVER = 0.9   # least share of the kept box's area inside the weaker box
BENEATH_LARGER = 1.5  # least area of the weaker box, in kept boxes


def beneath_spare(boxes: torch.Tensor, cover: float = BENEATH_COVER,
                  larger: float = BENEATH_LARGER) -> Spare:
    """demoting_nms's `spare` from the boxes' shapes alone (xyxy `boxes`, those given to
    demoting_nms): a weaker box that holds at least `cover` of the kept box's area and
    is at least `larger` times as large is the object beneath it, demoted, not dropped."""
    area = box_area(boxes)

    def spare(kept: int, weaker: torch.Tensor, kept_score: float,
              weaker_scores: torch.Tensor) -> torch.Tensor:
        inside = aligned_intersection(boxes[weaker], boxes[kept])
        return (area[weaker] >= larger * area[kept]) & (inside >= cover * area[kept])
    return spare
