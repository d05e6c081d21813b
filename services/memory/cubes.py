"""Splitting feature maps into memory cubes and combining the cubes' scores into a frame's.

With cube size equal to the feature map (the paper's setting: one 512x10x10 cube per
320x320 frame) a frame is one key.  A smaller cube (e.g. 5x5 of a 10x10 map) tiles the map
into non-overlapping keys; a frame's score is then the maximum over its tiles by default
("some region is new" makes the frame interesting), or their mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .errors import MemoryInputError
from .local import LocalNovelty
from .memory import VisualMemory, interest_score, novelty_map


def split_cubes(features: torch.Tensor, cube: tuple[int, int] | None) -> torch.Tensor:
    """(c, H, W) -> (K, c, h, w) tiles, row-major; cube None keeps the whole map."""
    if features.dim() != 3:
        raise MemoryInputError(f"features: expected (c, H, W), got shape {tuple(features.shape)}")
    c, H, W = features.shape
    if cube is None or tuple(cube) == (H, W):
        return features[None]
    h, w = cube
    if H % h or W % w:
        raise MemoryInputError(f"cube size {h}x{w} does not tile the {H}x{W} feature map")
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
    raise MemoryInputError(f"cube_reduce: expected 'max' or 'mean', got {how!r}")


@dataclass
class FrameSteps:
    """What a memory operation gave for a batch of B frames of G cubes each."""

    scores: list[float]  # (B,) frame scores, combined from the cubes
    cubes: torch.Tensor  # (B, G) score of each cube
    reading: torch.Tensor | None  # (B, c, H, W) the memory's reading, merged back
    novelty: torch.Tensor | None  # (B, H, W) per-position 1 - cosine of frame and reading


def step_local(memory: LocalNovelty, frames: torch.Tensor, op: str, streams: list[str] | None) -> FrameSteps:
    """A memory operation on frames (B, C, gh, gw) of a local-novelty memory, frame by frame in order."""
    streams = streams or [""] * len(frames)
    if op == "write":
        for x, s in zip(frames, streams, strict=True):
            memory.learn(x, s)
        return FrameSteps([], torch.empty(len(frames), 0), None, None)
    fn = {"step": memory.step, "learn": memory.learn, "read": memory.read}.get(op)
    if fn is None:
        raise MemoryInputError(f"operation {op!r}: one of step, learn, read, write")
    res = [fn(x, s) for x, s in zip(frames, streams, strict=True)]
    scores = [r.score for r in res]
    return FrameSteps(scores, torch.tensor(scores)[:, None], None, torch.stack([r.map for r in res]).float())


def step_frames(memory: VisualMemory | LocalNovelty, frames: torch.Tensor, op: str = "step", reduce: str = "max",
                streams: list[str] | None = None) -> FrameSteps:
    """Apply a memory operation to whole frames (B, c, H, W), split into the memory's cubes.

    op: "step" (online: read, score, then write), "learn" (write, then read), "read", "write".
    The B*G cubes go through the memory as one batch (see ``online_step_batch`` for what a
    batch sees of its own writes).  A local-novelty memory takes the frames one by one, each
    of its stream (``streams``: a camera name per frame).
    """
    if frames.dim() == 3:
        frames = frames[None]
    if frames.dim() != 4:
        raise MemoryInputError(f"frames: expected (c, H, W) or (B, c, H, W), got shape {tuple(frames.shape)}")
    if isinstance(memory, LocalNovelty):
        return step_local(memory, frames, op, streams)
    B, c, H, W = frames.shape
    if c != memory.c or H % memory.h or W % memory.w:
        raise MemoryInputError(f"frames of shape {(c, H, W)} do not fit the memory's cubes "
                           f"{(memory.c, memory.h, memory.w)}")
    tiles = torch.cat([split_cubes(f, (memory.h, memory.w)) for f in frames])  # (B*G, c, h, w)
    G = tiles.shape[0] // B
    if op == "write":
        memory.write(tiles)
        return FrameSteps([], torch.empty(B, 0), None, None)
    if op == "step":
        res = memory.online_step_batch(tiles)
        scores, reading = res.scores, res.reading.features
    elif op == "learn":
        res = memory.learn_step_batch(tiles)
        scores, reading = res.scores, res.reading.features
    elif op == "read":
        reading = memory.read(tiles).features
        scores = interest_score(tiles.to(reading.dtype), reading)
    else:
        raise MemoryInputError(f"operation {op!r}: one of step, learn, read, write")
    grid = (H // memory.h, W // memory.w)
    cubes = scores.reshape(B, G).float().cpu()
    nov = novelty_map(tiles.to(reading.dtype), reading).reshape(B, G, memory.h, memory.w)
    merged = torch.stack([merge_cubes(reading[b * G:(b + 1) * G], grid) for b in range(B)])
    return FrameSteps([combine_scores(cubes[b], reduce) for b in range(B)], cubes, merged.float().cpu(),
                      torch.stack([merge_cubes(nov[b], grid) for b in range(B)]).float().cpu())
