"""A benchmark, run as ``ivm bench paste BASE``: a localisation case built from real video, a real object pasted
into a real clip, with its box.

The object is a crop of one frame of another clip (another shot of another video); it enters
at ``start``, moves across the frame for ``moving`` frames, then stays still for ``still``
frames, and leaves.  Its box in every frame is the ground truth.  The online pipeline scores
every frame (no later frame used); we report AUC-OP over the pasted frames and the share of
pasted frames whose novelty-map peak lies on the object.

Example (see ``ivm bench paste --help``)::

    case = pasted_case(base_frames, crop, start=40, moving=30, still=30)
    report = evaluate_case(case, cfg)

or ``ivm bench paste BASE --learn OTHER_CLIP_OF_THE_SITE``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from services.encoder.extract import build_extractor
from services.memory.build import new_memory
from services.memory.cubes import step_frames
from services.scorer import StreamRanker
from services.scorer.aucop import auc_op
from shared.config import IvmConfig


@dataclass
class PastedCase:
    frames: list[np.ndarray]  # RGB uint8, all of one size
    boxes: dict[int, tuple[int, int, int, int]]  # frame -> (x0, y0, x1, y1) of the pasted object
    still_from: int  # first frame where the object stops moving


def pasted_case(base: list[np.ndarray], crop: np.ndarray, start: int, moving: int, still: int,
                y: float = 0.55) -> PastedCase:
    """Paste ``crop`` into ``base`` frames [start, start + moving + still): left to right, then still."""
    frames = [f.copy() for f in base]
    H, W = frames[0].shape[:2]
    ch, cw = crop.shape[:2]
    y0 = int(y * (H - ch))
    x_first, x_last = int(0.05 * W), int(0.6 * (W - cw))
    boxes = {}
    for k in range(moving + still):
        t = start + k
        if t >= len(frames):
            break
        x0 = int(round(x_first + (x_last - x_first) * min(k, moving - 1) / max(moving - 1, 1)))
        frames[t][y0:y0 + ch, x0:x0 + cw] = crop
        boxes[t] = (x0, y0, x0 + cw, y0 + ch)
    return PastedCase(frames, boxes, start + moving)


def peak_on_object(nov: np.ndarray, box: tuple[int, int, int, int], size: tuple[int, int]) -> bool:
    """Whether the map's highest cell overlaps the box (map cells cover the whole frame)."""
    gh, gw = nov.shape
    H, W = size
    gy, gx = np.unravel_index(int(np.argmax(nov)), nov.shape)
    cx0, cx1 = gx * W / gw, (gx + 1) * W / gw
    cy0, cy1 = gy * H / gh, (gy + 1) * H / gh
    x0, y0, x1, y1 = box
    return cx0 < x1 and cx1 > x0 and cy0 < y1 and cy1 > y0


@torch.no_grad()
def evaluate_case(case: PastedCase, cfg: IvmConfig, batch: int = 8, learn: list[np.ndarray] | None = None) -> dict:
    """Score the case online with the settings; AUC-OP of the pasted frames and where the map peaks.

    ``learn``: frames of the same site written first (short-term learning), as before a mission."""
    ex = build_extractor(cfg)
    mem = new_memory(cfg, ex.shape, ex.name)
    if learn:
        cues = []
        for b in range(0, len(learn), batch):
            for x in ex(learn[b:b + batch], ["learn"] * len(learn[b:b + batch])):
                cues.append(mem.learn(x, "learn").cue_scores)
        mem.forget_stream("learn")
        mem.calibrate(cues[len(cues) // 2:])
    ranker = StreamRanker.from_config(cfg)
    scores, maps, flags = [], [], []
    for b in range(0, len(case.frames), batch):
        feats = ex(case.frames[b:b + batch], ["case"] * len(case.frames[b:b + batch]))
        for x in feats:
            res = step_frames(mem, x, "step", cfg.cube_reduce, ["case"])
            scores.append(res.scores[0])
            maps.append(res.novelty[0].numpy())
            flags.append(ranker.push(res.scores[0]).interesting)
    size = case.frames[0].shape[:2]
    on = {t: peak_on_object(maps[t], box, size) for t, box in case.boxes.items()}
    gt = np.array(sorted(case.boxes))
    moving = [t for t in gt if t < case.still_from]
    still = [t for t in gt if t >= case.still_from]
    first = int(gt[0])
    flagged = [i for i, f in enumerate(flags) if f]
    return {"frames": len(scores), "pasted": len(gt), "auc_op": [round(v, 4) for v in auc_op(np.array(scores), gt)],
            "peak_on_object": round(float(np.mean(list(on.values()))), 3),
            "peak_on_object_moving": round(float(np.mean([on[t] for t in moving])), 3) if moving else None,
            "peak_on_object_still": round(float(np.mean([on[t] for t in still])), 3) if still else None,
            "entry_flagged_within_3": any(first <= i <= first + 3 for i in flagged),
            "flagged": flagged, "scores": [round(float(s), 5) for s in scores]}


def bench_paste(base: str, cfg: IvmConfig, crop_from: str | None = None, crop_frame: int = 215,
                crop_box: tuple[int, int, int, int] = (140, 130, 200, 190), learn: str | None = None,
                start: int = 40, moving: int = 30, still: int = 30, limit: int = 130) -> dict:
    """``ivm bench paste``: build the case from files and evaluate it."""
    from services.encoder import FrameSource

    from ..data import bundled_video
    frames = [f for _, f in FrameSource(base, cfg.input_size, limit=limit)]
    if len(frames) < start + 2:
        raise ValueError(f"bench paste: {base} has {len(frames)} frames, fewer than the start {start} + 2")
    src = FrameSource(crop_from or bundled_video(), cfg.input_size)
    pick = next((f for i, f in src if i == crop_frame), None)
    if pick is None:
        raise ValueError(f"bench paste: {src.spec} has no frame {crop_frame}")
    x0, y0, x1, y1 = crop_box
    crop = pick[y0:y1, x0:x1]
    if crop.size == 0 or crop.shape[0] >= frames[0].shape[0] or crop.shape[1] >= frames[0].shape[1]:
        raise ValueError(f"bench paste: crop box {crop_box} is empty or larger than the frame")
    learned = [f for _, f in FrameSource(learn, cfg.input_size)] if learn else None
    case = pasted_case(frames, crop, start, moving, still)
    res = evaluate_case(case, cfg, learn=learned)
    gt = sorted(case.boxes)
    return {**res, "first": gt[0], "last": gt[-1], "base": str(base), "learn": learn,
            "crop": {"from": str(src.spec), "frame": crop_frame, "box": list(crop_box)}}
