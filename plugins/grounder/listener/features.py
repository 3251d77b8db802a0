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

CROP = 32  # crop side in pixels fed to the CNN, unless the listener's config says otherwise
CONTEXT = 0.15  # each side of a crop grows by this share of the box: edges and a little ground
APPEARANCE_DIM = 11 + 5  # palette colour votes, then shape of the raised part
GEOMETRY_DIM = 14 + APPEARANCE_DIM
PAIR_DIM = 8  # continuous pair features, fed to the relation MLP
INDICATOR_DIM = 8  # 0/1 pair facts counted over the objects a sentence is about
POOLED_DIM = 25  # the paper's relational features: pooled differences to all others


def crops(rgb: np.ndarray, heights: np.ndarray, boxes: np.ndarray,
          side: int = CROP) -> torch.Tensor:
    """(N, 4, side, side) float: RGB in [0, 1] and height, around each [x, y, w, h] box."""
    height, width = rgb.shape[:2]
    out = np.zeros((len(boxes), 4, side, side), np.float32)
    for i, (x, y, w, h) in enumerate(boxes):
        pad_x, pad_y = CONTEXT * w + 1, CONTEXT * h + 1
        x0, y0 = max(0, int(x - pad_x)), max(0, int(y - pad_y))
        x1 = min(width, int(np.ceil(x + w + pad_x)))
        y1 = min(height, int(np.ceil(y + h + pad_y)))
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        patch = rgb[y0:y1, x0:x1]
        mode = cv2.INTER_AREA if min(patch.shape[:2]) > side else cv2.INTER_LINEAR
        out[i, :3] = cv2.resize(patch, (side, side), interpolation=mode).transpose(2, 0, 1) / 255.0
        out[i, 3] = cv2.resize(heights[y0:y1, x0:x1], (side, side), interpolation=mode)
    return torch.from_numpy(out)


@dataclass
class SceneFeatures:
    """Per-candidate features of one picture (N candidates)."""

    crops: torch.Tensor  # (N, 4, side, side)
    geometry: torch.Tensor  # (N, GEOMETRY_DIM)
    pooled: torch.Tensor  # (N, POOLED_DIM)
    pairs: torch.Tensor  # (N, N, PAIR_DIM): about object j as seen from object i
    indicators: torch.Tensor  # (N, N, INDICATOR_DIM)
    quadrant: torch.Tensor  # (N,) long: 0 tl, 1 tr, 2 bl, 3 br (BOX_CODES order)


_PALETTE = np.array(list(PALETTE.values()), np.float32)  # (11, 3) in [0, 1]
_PALETTE_T = np.ascontiguousarray(_PALETTE.T)
_PALETTE_NORM = (_PALETTE ** 2).sum(1)


SHADING_PENALTY = 0.02  # small beside real colour differences; it breaks white/grey ties
SAMPLE_GRID = 16  # per box, a 16 x 16 grid of pixels is read: every box costs the same


def _grid(boxes: np.ndarray, lo: float, hi: float, width: int, height: int
          ) -> tuple[np.ndarray, np.ndarray]:
    """(N, G*G) pixel columns and rows of an even grid over the [lo, hi] share of each box."""
    steps = (np.arange(SAMPLE_GRID, dtype=np.float32) + 0.5) / SAMPLE_GRID
    x, y, w, h = (boxes[:, k:k + 1] for k in range(4))
    cols = x + (lo + (hi - lo) * steps[None]) * w  # (N, G)
    rows = y + (lo + (hi - lo) * steps[None]) * h
    cols = np.clip(cols, 0, width - 1).astype(np.int64)
    rows = np.clip(rows, 0, height - 1).astype(np.int64)
    n = len(boxes)
    return (np.broadcast_to(cols[:, None, :], (n, SAMPLE_GRID, SAMPLE_GRID)).reshape(n, -1),
            np.broadcast_to(rows[:, :, None], (n, SAMPLE_GRID, SAMPLE_GRID)).reshape(n, -1))


def _masked_quantile(values: np.ndarray, mask: np.ndarray, q: float) -> np.ndarray:
    """Per row, the q-quantile (nearest lower rank) of the values where mask holds."""
    ordered = np.sort(np.where(mask, values, np.inf), axis=1)
    count = np.maximum(mask.sum(1), 1)
    rank = (q * (count - 1)).astype(np.int64)
    return ordered[np.arange(len(values)), rank]


def _appearance(rgb: np.ndarray, heights: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Per box, from the pixels standing above the floor (the object, not the box bottom
    around it): the share voting for each palette colour under any shading, the raised
    share of the box, how elongated the raised part is, and how flat its top is.

    The CNN could learn all of this, but colour and shape words are most of what people
    say, and these make them learnable in far fewer steps than raw pixels. All boxes at
    once, on a fixed grid of samples: per-box numpy calls cost more than the arithmetic."""
    out = np.zeros((len(boxes), APPEARANCE_DIM), np.float32)
    if not len(boxes):
        return out
    cols, rows = _grid(boxes, 0.1, 0.9, rgb.shape[1], rgb.shape[0])
    tops = heights[rows, cols].astype(np.float32)  # (N, P)
    raised = tops > 0.03  # 4.5 mm above the floor
    use = np.where((raised.sum(1) >= 4)[:, None], raised, True)  # nothing raised: all
    weight = use / use.sum(1, keepdims=True)
    pixels = rgb[rows, cols].astype(np.float32) / 255.0  # (N, P, 3)
    # each pixel's best shading of each palette colour, then the closest colour
    # (|p - s c|^2 expanded, so no (N, P, 11, 3) array is made)
    dot = pixels @ _PALETTE_T  # (N, P, 11)
    shade = np.clip(dot / _PALETTE_NORM, 0.3, 1.3)
    residual = shade * (shade * _PALETTE_NORM - 2.0 * dot)  # |p|^2 is the same for all
    # grey is white in shadow: of colours that fit, the one needing the least shading
    residual += SHADING_PENALTY * (shade - 1.0) ** 2
    colours = len(_PALETTE)
    closest = residual.argmin(-1) + colours * np.arange(len(boxes))[:, None]
    out[:, :11] = np.bincount(closest.ravel(), weights=weight.ravel(),
                              minlength=colours * len(boxes)).reshape(-1, colours)
    out[:, 11] = raised.mean(1)
    # elongation: minor over major axis of the raised pixels (closed-form 2x2 moments)
    dx = cols - (cols * weight).sum(1, keepdims=True)
    dy = rows - (rows * weight).sum(1, keepdims=True)
    a, b, c = ((dx * dx * weight).sum(1), (dx * dy * weight).sum(1),
               (dy * dy * weight).sum(1))
    root = np.sqrt(((a - c) / 2) ** 2 + b * b)
    major, minor = (a + c) / 2 + root, np.maximum((a + c) / 2 - root, 0.0)
    out[:, 12] = np.where(major > 1e-6, np.sqrt(minor / np.maximum(major, 1e-6)), 1.0)
    top = np.maximum(_masked_quantile(tops, use, 0.9), 1e-3)
    mean = (tops * weight).sum(1)
    spread = np.sqrt(np.maximum(((tops - mean[:, None]) ** 2 * weight).sum(1), 0.0))
    out[:, 13] = spread / top
    out[:, 14] = mean / top
    out[:, 15] = _masked_quantile(tops, use, 0.1) / top
    return out


def _box_heights(heights: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Per box: the top (90th percentile) and mean height inside its central part."""
    out = np.zeros((len(boxes), 2), np.float32)
    for i, (x, y, w, h) in enumerate(boxes):
        x0, y0 = int(x + 0.2 * w), int(y + 0.2 * h)
        x1, y1 = max(x0 + 1, int(x + 0.8 * w)), max(y0 + 1, int(y + 0.8 * h))
        part = heights[y0:y1, x0:x1].ravel()
        if part.size:
            k = int(0.9 * (part.size - 1))  # the 90th percentile, without a full sort
            out[i] = (np.partition(part, k)[k], part.mean())
    return out


def scene_features(rgb: np.ndarray, heights: np.ndarray, boxes: np.ndarray,
                   crop: int = CROP) -> SceneFeatures:
    """Everything the listener reads about candidate `boxes` ([x, y, w, h] px, (N, 4)),
    with crops of `crop` x `crop` pixels."""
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
        crops=crops(rgb, heights, boxes, crop),
        geometry=torch.from_numpy(geometry),
        pooled=torch.from_numpy(pooled),
        pairs=torch.from_numpy(pairs.astype(np.float32)),
        indicators=torch.from_numpy(indicators),
        quadrant=torch.from_numpy(quadrant),
    )
