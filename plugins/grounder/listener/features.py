"""What the listener sees of each candidate box: a crop, its geometry and its relations.

All of it is computed from what a real camera gives (the colour image and the depth
map) and the candidate boxes, so training on ground-truth boxes and running on the
detector's boxes go through the same code. Positions are fractions of the image; the
four boxes of the work cell are the four quadrants of the top-down picture.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from orchestrator.scenario import PALETTE

CROP = 32  # crop side in pixels fed to the CNN
CONTEXT = 0.15  # each side of a crop grows by this share of the box: edges and a little ground
APPEARANCE_DIM = 11 + 5  # palette colour votes, then shape of the raised part
GEOMETRY_DIM = 14 + APPEARANCE_DIM
PAIR_DIM = 8  # continuous pair features, fed to the relation MLP
INDICATOR_DIM = 8  # 0/1 pair facts counted over the objects a sentence is about
POOLED_DIM = 25  # the paper's relational features: pooled differences to all others


def crops(rgb: np.ndarray, heights: np.ndarray, boxes: np.ndarray) -> torch.Tensor:
    """(N, 4, CROP, CROP) float: RGB in [0, 1] and height, around each [x, y, w, h] box."""
    height, width = rgb.shape[:2]
    out = np.zeros((len(boxes), 4, CROP, CROP), np.float32)
    for i, (x, y, w, h) in enumerate(boxes):
        pad_x, pad_y = CONTEXT * w + 1, CONTEXT * h + 1
        x0, y0 = max(0, int(x - pad_x)), max(0, int(y - pad_y))
        x1 = min(width, int(np.ceil(x + w + pad_x)))
        y1 = min(height, int(np.ceil(y + h + pad_y)))
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        patch = rgb[y0:y1, x0:x1]
        mode = cv2.INTER_AREA if min(patch.shape[:2]) > CROP else cv2.INTER_LINEAR
        out[i, :3] = cv2.resize(patch, (CROP, CROP), interpolation=mode).transpose(2, 0, 1) / 255.0
        out[i, 3] = cv2.resize(heights[y0:y1, x0:x1], (CROP, CROP), interpolation=mode)
    return torch.from_numpy(out)


@dataclass
class SceneFeatures:
    """Per-candidate features of one picture (N candidates)."""

    crops: torch.Tensor  # (N, 4, CROP, CROP)
    geometry: torch.Tensor  # (N, GEOMETRY_DIM)
    pooled: torch.Tensor  # (N, POOLED_DIM)
    pairs: torch.Tensor  # (N, N, PAIR_DIM): about object j as seen from object i
    indicators: torch.Tensor  # (N, N, INDICATOR_DIM)
    quadrant: torch.Tensor  # (N,) long: 0 tl, 1 tr, 2 bl, 3 br (BOX_CODES order)


_PALETTE = np.array(list(PALETTE.values()), np.float32)  # (11, 3) in [0, 1]
_PALETTE_T = np.ascontiguousarray(_PALETTE.T)
_PALETTE_NORM = (_PALETTE ** 2).sum(1)


def _appearance(rgb: np.ndarray, heights: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Per box, from the pixels standing above the floor (the object, not the box bottom
    around it): the share voting for each palette colour under any shading, the raised
    share of the box, how elongated the raised part is, and how flat its top is.

    The CNN could learn all of this, but colour and shape words are most of what people
    say, and these make them learnable in far fewer steps than raw pixels."""
    out = np.zeros((len(boxes), APPEARANCE_DIM), np.float32)
    rng = np.random.default_rng(0)  # a fixed pixel sample: the same box reads the same
    for i, (x, y, w, h) in enumerate(boxes):
        x0, y0 = max(0, int(x + 0.1 * w)), max(0, int(y + 0.1 * h))
        x1, y1 = max(x0 + 1, int(x + 0.9 * w)), max(y0 + 1, int(y + 0.9 * h))
        patch = heights[y0:y1, x0:x1]
        if not patch.size:
            continue
        raised = patch > 0.03  # 4.5 mm above the floor
        ys, xs = np.nonzero(raised)
        if len(ys) < 4:
            ys, xs = np.nonzero(np.ones_like(raised))
        if len(ys) > 200:
            pick = rng.choice(len(ys), 200, replace=False)
            ys, xs = ys[pick], xs[pick]
        pixels = rgb[y0 + ys, x0 + xs].astype(np.float32) / 255.0
        # each pixel's best shading of each palette colour, then the closest colour
        shade = np.clip(pixels @ _PALETTE_T / _PALETTE_NORM, 0.3, 1.3)
        residual = ((pixels[:, None, :] - shade[..., None] * _PALETTE[None]) ** 2).sum(-1)
        out[i, :11] = np.bincount(residual.argmin(1), minlength=11) / len(pixels)
        out[i, 11] = raised.mean()
        # elongation: minor over major axis of the raised pixels (closed-form 2x2 moments)
        dx, dy = xs - xs.mean(), ys - ys.mean()
        a, b, c = (dx * dx).mean(), (dx * dy).mean(), (dy * dy).mean()
        root = np.sqrt(((a - c) / 2) ** 2 + b * b)
        major, minor = (a + c) / 2 + root, max((a + c) / 2 - root, 0.0)
        out[i, 12] = np.sqrt(minor / major) if major > 1e-6 else 1.0
        tops = np.sort(patch[ys, xs])
        top = max(float(tops[int(0.9 * (len(tops) - 1))]), 1e-3)
        out[i, 13] = float(tops.std()) / top
        out[i, 14] = float(tops.mean()) / top
        out[i, 15] = float(tops[int(0.1 * (len(tops) - 1))]) / top
    return out


def _box_heights(heights: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Per box: the top (90th percentile) and mean height inside its central part."""
    out = np.zeros((len(boxes), 2), np.float32)
    for i, (x, y, w, h) in enumerate(boxes):
        x0, y0 = int(x + 0.2 * w), int(y + 0.2 * h)
        x1, y1 = max(x0 + 1, int(x + 0.8 * w)), max(y0 + 1, int(y + 0.8 * h))
        part = heights[y0:y1, x0:x1]
        if part.size:
            out[i] = (np.percentile(part, 90), part.mean())
    return out


def scene_features(rgb: np.ndarray, heights: np.ndarray, boxes: np.ndarray) -> SceneFeatures:
    """Everything the listener reads about candidate `boxes` ([x, y, w, h] px, (N, 4))."""
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    height, width = rgb.shape[:2]
    n = len(boxes)
    x, y = boxes[:, 0] / width, boxes[:, 1] / height
    w = np.maximum(boxes[:, 2], 1.0) / width
    h = np.maximum(boxes[:, 3], 1.0) / height
    cx, cy = x + w / 2, y + h / 2
    size = np.sqrt(w * h)
    tops = _box_heights(heights, boxes)
    right, low = (cx >= 0.5).astype(np.int64), (cy >= 0.5).astype(np.int64)
    quadrant = 2 * low + right
    onehot = np.eye(4, dtype=np.float32)[quadrant]
    # where inside its box: 0 at the box's left/top edge, 1 at its right/bottom edge
    u, v = (cx - 0.5 * right) * 2, (cy - 0.5 * low) * 2
    geometry = np.column_stack([cx, cy, w, h, np.log(w / h), size, tops[:, 0], tops[:, 1],
                                u, v, onehot, _appearance(rgb, heights, boxes)]
                               ).astype(np.float32)

    # pair (i, j): object j relative to object i
    dx = (cx[None, :] - cx[:, None]) / 0.25
    dy = (cy[None, :] - cy[:, None]) / 0.25
    dsize = np.log(size[None, :] / size[:, None])
    dtop = tops[None, :, 0] - tops[:, None, 0]
    dist = np.sqrt(dx ** 2 + dy ** 2)
    x0, y0, x1, y1 = x, y, x + w, y + h
    def span(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        return np.clip(np.minimum(hi[:, None], hi[None, :]) - np.maximum(lo[:, None], lo[None, :]),
                       0, None)

    inter = span(x0, x1) * span(y0, y1)
    overlap = inter / np.minimum((w * h)[:, None], (w * h)[None, :])  # share of the smaller
    same = (quadrant[:, None] == quadrant[None, :]).astype(np.float32)
    pairs = np.stack([dx, dy, dsize, dtop, dist, np.exp(-dist * 2), overlap, same], -1)

    left, above = (dx < 0), (dy < 0)  # j is left of / behind i
    smaller, lower = (dsize < 0), (dtop < 0)
    indicators = np.stack([left, above, smaller, lower, left * same, above * same,
                           smaller * same, same], -1).astype(np.float32)
    others = ~np.eye(n, dtype=bool)
    indicators *= others[..., None]

    diffs = np.stack([dx, dy, dsize, dtop], -1)  # (N, N, 4)
    pooled = np.zeros((n, POOLED_DIM), np.float32)
    for i in range(n):
        for k, mask in enumerate((others[i], others[i] & (same[i] > 0))):
            if mask.any():
                d = diffs[i, mask]
                pooled[i, 12 * k:12 * k + 12] = np.concatenate([d.mean(0), d.max(0), d.min(0)])
        pooled[i, 24] = (others[i] & (same[i] > 0)).sum() / 10.0
    return SceneFeatures(
        crops=crops(rgb, heights, boxes),
        geometry=torch.from_numpy(geometry),
        pooled=torch.from_numpy(pooled),
        pairs=torch.from_numpy(pairs.astype(np.float32)),
        indicators=torch.from_numpy(indicators),
        quadrant=torch.from_numpy(quadrant),
    )
