"""A benchmark, run as ``ivm bench ucsd ROOT``: frame-level ROC AUC on a UCSD-layout anomaly dataset (e.g. UCSD
Ped2).

Layout: ``ROOT/training/NN/*.jpg`` (normal clips), ``ROOT/testing/NN/*.jpg`` and frame labels
``ROOT/frame_labels_*.npy`` (shape (1, total test frames), 1 = anomalous, clips concatenated
in sorted order).  Short-term learning runs on the training clips; then each test clip is
scored online (read, score, write) starting from the short-term memory (default) or
continuing the memory of the previous clip; the scores of all clips are pooled, raw (no
per-clip normalisation, which would look at the whole clip).  With a feature cache (``--feature-cache``) each
clip's features are encoded once and read back by later runs: a run then costs the memory's steps alone.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np

from services.encoder import FrameSource
from services.encoder.extract import build_extractor
from services.scorer import roc_auc
from shared.config import IvmConfig

from ..featcache import FeatureCache, cached_encode
from ..pipeline import OnlineScorer, encode_ahead, learn_short, memory_for


def bench_ucsd(root: Path, cfg: IvmConfig, train_stride: int = 1, continue_memory: bool = False,
               epochs: int = 1, cache: FeatureCache | None = None) -> dict:
    train = sorted(p for p in (root / "training").iterdir() if p.is_dir()) if (root / "training").is_dir() else []
    test = sorted(p for p in (root / "testing").iterdir() if p.is_dir()) if (root / "testing").is_dir() else []
    labels_files = sorted(root.glob("frame_labels_*.npy"))
    if not train or not test or not labels_files:
        raise ValueError(f"ucsd: {root} needs training/NN/, testing/NN/ folders and a frame_labels_*.npy file")
    labels = np.load(labels_files[0], allow_pickle=False).reshape(-1).astype(int)
    encoder = build_extractor(cfg)
    memory = memory_for(cfg, encoder)
    encode = encode_ahead if cache is None else cached_encode(cache, encode_ahead)
    learn_short([FrameSource(p, cfg.input_size, stride=train_stride) for p in train], cfg, encoder, memory,
                epochs=epochs, patience=1, log=lambda m: print(m, file=sys.stderr), encode=encode)
    short_term = copy.deepcopy(memory)
    scores, clips = [], {}
    offset = 0
    for clip in test:
        mem = memory if continue_memory else copy.deepcopy(short_term)
        scorer = OnlineScorer(mem, cfg, str(clip))
        s = [scorer.step(x)[0] for _, _, x in encode(encoder, FrameSource(clip, cfg.input_size), cfg.batch_size,
                                                     what=f"clip {clip.name}")]
        memory = mem
        y = labels[offset:offset + len(s)]
        offset += len(s)
        clips[clip.name] = roc_auc(np.array(s), y) if 0 < y.sum() < len(y) else None
        scores += s
    if offset != len(labels):
        raise ValueError(f"ucsd: {offset} test frames but {len(labels)} labels")
    return {"auc": roc_auc(np.array(scores), labels), "clips": clips, "frames": offset,
            "clip_start": "continues the memory of the previous clip" if continue_memory
            else "starts from the short-term memory", "memory_size": cfg.memory_size, "backbone": cfg.backbone}
