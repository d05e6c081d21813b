"""Splitting feature maps into memory cubes and combining the cubes' scores into a frame's.

With cube size equal to the feature map (the paper's setting: one 512x10x10 cube per
320x320 frame) a frame is one key.  A smaller cube (e.g. 5x5 of a 10x10 map) tiles the map
into non-overlapping keys; a frame's score is then the maximum over its tiles by default
("some region is new" makes the frame interesting), or their mean.
"""

from __future__ import annotations

import torch

from .memory import MemoryError_


def split_cubes(features: torch.Tensor, cube: tuple[int, int] | None) -> torch.Tensor:
    """(c, H, W) -> (K, c, h, w) tiles, row-major; cube None keeps the whole map."""
    if features.dim() != 3:
        raise MemoryError_(f"features: expected (c, H, W), got shape {tuple(features.shape)}")
    c, H, W = features.shape
    if cube is None or tuple(cube) == (H, W):
        return features[None]
    h, w = cube
    if H % h or W % w:
        raise MemoryError_(f"cube size {h}x{w} does not tile the {H}x{W} feature map")
    t = features.reshape(c, H // h, h, W // w, w).permute(1, 3, 0, 2, 4)
    return t.reshape(-1, c, h, w)


def merge_cubes(tiles: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """Inverse of ``split_cubes`` for (K, ..., h, w) -> (..., H, W) with a (gy, gx) grid."""
    gy, gx = grid
    k, *mid, h, w = tiles.shape
    t = tiles.reshape(gy, gx, *mid, h, w)
    nd = len(mid)
    perm = [2 + i for i in range(nd)] + [0, nd + 2, 1, nd + 3]
    return t.permute(*perm).reshape(*mid, gy * h, gx * w)


def combine_scores(scores: torch.Tensor, how: str = "max") -> float:
    """A frame's score from its cubes' scores."""
    if how == "max":
        return float(scores.max())
    if how == "mean":
        return float(scores.mean())
    raise MemoryError_(f"cube_reduce: expected 'max' or 'mean', got {how!r}")
