"""A benchmark harness, run from Python (``merge_figures``; tests/test_fleet.py and deploy/README.md use it):
what a peer's memory is worth, robot B driving the route robot A drove, alone and with A's memory merged.

``merge_figures(SOURCE)`` encodes the clip once, then scores it online three times with the local
preset: robot A (a fresh memory), robot B alone (a fresh memory: the same drive again, as B
would see it), and robot B after merging A's memory (``LocalNovelty.merge``, the path of
``ivm memory merge``).  It counts the frames flagged interesting in each and the bytes of A's
snapshot (what the merge moves over the network).

Example (2 cores, ~20 s)::

    >>> from ivm.data import bundled_video                             # doctest: +SKIP
    >>> merge_figures(bundled_video("bikes.mp4"), input_size=160)     # doctest: +SKIP
"""

from __future__ import annotations

from pathlib import Path

import torch

from services.encoder import FrameSource
from services.encoder.extract import build_extractor
from services.memory.local import LocalNovelty
from shared.config import IvmConfig
from shared.wire import Snapshot, encode

from ..pipeline import OnlineScorer, encode_source, memory_for


def drive(memory, cfg: IvmConfig, feats: list[torch.Tensor], stream: str) -> tuple[list[int], list[float], list]:
    """Score the drive online with ``memory``: (frames flagged interesting, raw scores, each frame's
    (score, rank, interesting, novelty map))."""
    scorer = OnlineScorer(memory, cfg, stream)
    flags, raws, out = [], [], []
    for i, x in enumerate(feats):
        raw, nmap, ranked = scorer.step(x)
        raws.append(raw)
        out.append((ranked.score, ranked.rank, ranked.interesting, nmap))
        if ranked.interesting:
            flags.append(i)
    return flags, raws, out


def merge_figures(source: str | Path, input_size: int = 160, limit: int | None = None, **settings) -> dict:
    """Flags and mean raw novelty of A, of B alone, of B with A's memory merged; the merge's bytes;
    ``above_a_bar``: frames of B at least as novel (raw) as the least novel frame A flagged.

    Also ``drive_a``: A's per-frame (score, rank, interesting, map) and ``memory_a`` (its snapshot's
    memory bytes), for whoever replays A's drive."""
    cfg = IvmConfig(input_size=input_size, **settings)
    if cfg.mode != "local":
        raise ValueError("merge figures: the local preset (patch memories) only")
    ex = build_extractor(cfg)
    feats = [x for _, _, x in encode_source(ex, FrameSource(source, input_size, limit=limit), cfg.batch_size)]
    a = memory_for(cfg, ex)
    flags_a, raw_a, drive_a = drive(a, cfg, feats, "A")
    flags_alone, raw_alone, _ = drive(memory_for(cfg, ex), cfg, feats, "B")
    memory_a = a.to_bytes()
    snapshot = encode(Snapshot(memory="main", writes=a.writes), memory_a)
    b = memory_for(cfg, ex)
    cubes = b.merge(LocalNovelty.from_bytes(memory_a))
    flags_merged, raw_merged, _ = drive(b, cfg, feats, "B")
    mean = lambda v: round(float(sum(v) / len(v)), 4)  # noqa: E731
    # an absolute reading of the same runs: frames at least as novel as the least novel frame A flagged
    bar = min((raw_a[i] for i in flags_a), default=float("inf"))
    above = {"b_alone": sum(r >= bar for r in raw_alone), "b_merged": sum(r >= bar for r in raw_merged)}
    return {"above_a_bar": above, "frames": len(feats), "input_size": input_size, "flags_a": flags_a,
            "flags_b_alone": flags_alone,
            "flags_b_merged": flags_merged, "raw_mean_a": mean(raw_a), "raw_mean_b_alone": mean(raw_alone),
            "raw_mean_b_merged": mean(raw_merged), "merge_bytes": len(snapshot), "cubes_merged": cubes,
            "drive_a": drive_a, "raw_a": raw_a, "memory_a": memory_a, "encoder": a.encoder}
