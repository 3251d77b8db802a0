"""Image helpers every perception plugin reads the camera frame with."""

from __future__ import annotations

import numpy as np

HEIGHT_UNIT_M = 0.15  # one unit of a height map: about the tallest object's height
HEIGHT_RANGE = (-1.0, 2.0)  # height-map values are clipped to this


def height_map(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth in metres along the optical axis -> (H, W) float32 height above the floor.

    The floor is the picture's median depth (box bottoms and table fill most of a top-down
    view), so the map does not change with the camera's distance; heights are in units of
    HEIGHT_UNIT_M, clipped to HEIGHT_RANGE. Pixels without a finite depth read 0.
    """
    depth = np.asarray(depth, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"expected an (H, W) depth map, not shape {tuple(depth.shape)}")
    finite = np.isfinite(depth)
    reference = float(np.median(depth[finite])) if finite.any() else 0.0
    heights = np.where(finite, (reference - depth) / HEIGHT_UNIT_M, 0.0).astype(np.float32)
    return np.clip(heights, *HEIGHT_RANGE)
