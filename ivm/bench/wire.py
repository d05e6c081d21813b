"""A benchmark, run as ``ivm bench wire``: the bytes a camera board sends per frame, and what a float16 wire does
to the scores.

Two parts:

* **On the link** (root only: ``ivm/boards.py``).  A main board (router, memory) and one camera
  board as network namespaces, configured from deploy/robot/; the camera board's encoder streams
  ``frames`` frames of the bundled clip, read frame by frame, for each preset and wire dtype.  The
  camera board's interface counters give the bytes sent and received per frame (everything:
  Ethernet, IP, TCP, Zenoh framing, status messages, acknowledgements), beside the payload of one
  features message (``shared/wire.py``).  Byte counts do not depend on the machine's load.
* **Scores** (no network).  The clip's 250 frames are encoded once per preset, and scored online
  by two memories: one fed the float32 features, one fed them rounded to float16 (what a memory
  behind a ``wire_dtype: float16`` encoder computes on).  Reported: the largest difference of raw
  and smoothed scores, the frames each flags, and the top frames.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from tempfile import mkdtemp

import numpy as np

from ..data import bundled_video

CASES = [("local", "float32"), ("local", "float16"), ("paper", "float32"), ("paper", "float16")]
CLIP_FPS = 25.0
LINK_MBIT = 10.0  # the Wi-Fi link the figures are given for


def payload_bytes(preset: str, wire_dtype: str) -> int:
    """Bytes of one features message (header and tensor) of a preset at the default input size."""
    from shared.config import IvmConfig
    from shared.features import published_shape
    from shared.wire import Features, encode
    cfg = IvmConfig(preset=preset)
    shape = published_shape(cfg)
    t = 1_765_000_000.123456  # a unix time of these years, to the microsecond
    msg = Features(camera="front", seq=12345, capture_time=t, backbone=cfg.backbone, encoder="0" * 16, sent_time=t)
    return len(encode(msg, np.zeros(shape, np.float16 if wire_dtype == "float16" else np.float32)))


def measure_link(frames: int = 60, log=print) -> list[dict]:
    """Bytes on the camera board's link per frame, for each (preset, wire dtype) of ``CASES``."""
    from ..boards import Boards, board_configs, unavailable
    why = unavailable()
    if why:
        raise RuntimeError(f"bench wire: the link part needs network namespaces ({why}); --no-link skips it")
    out = Path(mkdtemp(prefix="ivm-bench-wire-"))
    rows = []
    with Boards(1) as boards:
        router = None
        for preset, dtype in CASES:
            run = out / f"{preset}-{dtype}"
            cams = {1: [{"name": "front", "source": str(bundled_video()), "limit": frames}]}
            main, [cam] = board_configs(boards, run, cams, settings={"preset": preset, "wire_dtype": dtype})
            if router is None:
                router = boards.ivm(boards.main, ["router", "-c", str(main)], out / "router.log")
                time.sleep(2.0)
            memory = boards.ivm(boards.main, ["memory", "-c", str(main)], run / "memory.log")
            tx0, rx0 = boards.counters(1)
            enc = boards.ivm(boards.cams[0], ["encoder", "-c", str(cam)], run / "encoder.log")
            end = time.monotonic() + 600
            while "every camera finished" not in (run / "encoder.log").read_text(errors="replace"):
                if enc.poll() is not None or memory.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"bench wire: {preset}/{dtype} did not stream (see {run})")
                time.sleep(0.5)
            time.sleep(1.5)  # the last frames leave the socket
            tx1, rx1 = boards.counters(1)
            time.sleep(3.0)
            tx2, rx2 = boards.counters(1)
            for p in (enc, memory):
                p.terminate()
                p.wait(60)
            idle = (tx2 - tx1) / 3.0
            row = {"preset": preset, "wire_dtype": dtype, "frames": frames,
                   "payload_bytes": payload_bytes(preset, dtype),
                   "tx_bytes_per_frame": round((tx1 - tx0) / frames), "rx_bytes_per_frame": round((rx1 - rx0) / frames),
                   "idle_tx_bytes_per_s": round(idle)}
            row["overhead_pct"] = round(100 * (row["tx_bytes_per_frame"] / row["payload_bytes"] - 1), 1)
            row["mbit_per_camera_at_25fps"] = round(row["tx_bytes_per_frame"] * 8 * CLIP_FPS / 1e6, 2)
            row["fps_on_10mbit"] = round(LINK_MBIT * 1e6 / 8 / row["tx_bytes_per_frame"], 1)
            rows.append(row)
            log(f"  {preset}/{dtype}: {row['tx_bytes_per_frame']} B/frame sent on the link")
    return rows


def score_effect(log=print) -> list[dict]:
    """float16 against float32 features through the online memory, per preset, on the bundled clip."""
    import torch

    from services.encoder import FrameSource
    from services.encoder.extract import build_extractor
    from services.scorer.ranking import StreamRanker
    from shared.config import IvmConfig

    from ..pipeline import OnlineScorer, encode_source, memory_for
    out = []
    for preset in ("local", "paper"):
        cfg = IvmConfig(preset=preset)
        ex = build_extractor(cfg)
        feats = [x for _, _, x in encode_source(ex, FrameSource(bundled_video(), cfg.input_size), cfg.batch_size,
                                                what=f"{preset} features")]
        runs = {}
        for dtype in ("float32", "float16"):
            scorer = OnlineScorer(memory_for(cfg, ex), cfg, "bikes")
            raw, score, flagged = [], [], []
            for i, x in enumerate(feats):
                x = x.to(torch.float16).to(torch.float32) if dtype == "float16" else x
                r, _, ranked = scorer.step(x)
                raw.append(r)
                score.append(ranked.score)
                if ranked.interesting:
                    flagged.append(i)
            ranker: StreamRanker = scorer.ranker
            runs[dtype] = {"raw": np.array(raw), "score": np.array(score), "flagged": flagged,
                           "top": [f for f, _ in ranker.top()[:8]]}
        a, b = runs["float32"], runs["float16"]
        out.append({"preset": preset, "frames": len(feats),
                    "max_raw_diff": float(np.abs(a["raw"] - b["raw"]).max()),
                    "max_score_diff": float(np.abs(a["score"] - b["score"]).max()),
                    "score_range": float(a["score"].max() - a["score"].min()),
                    "top_float32": a["top"], "top_float16": b["top"],
                    "flagged_float32": a["flagged"], "flagged_float16": b["flagged"]})
        log(f"  {preset}: scores compared")
    return out


def main(frames: int = 60, link: bool = True, scores: bool = True, as_json: bool = False) -> None:
    if frames < 5:
        raise ValueError(f"bench wire: --frames must be at least 5, got {frames}")
    res: dict = {}

    def note(m: str) -> None:
        print(m, file=sys.stderr, flush=True)
    if link:
        note("bench wire: bytes on a camera board's link (network namespaces)")
        res["link"] = measure_link(frames, note)
    if scores:
        note("bench wire: float16 against float32 features on bikes.mp4")
        res["scores"] = score_effect(note)
    if as_json:
        print(json.dumps(res))
        return
    for r in res.get("link", []):
        print(f"{r['preset']:5s} {r['wire_dtype']}: payload {r['payload_bytes']} B/frame, on the link "
              f"{r['tx_bytes_per_frame']} B/frame sent (+{r['overhead_pct']}%), {r['rx_bytes_per_frame']} B received; "
              f"one camera at 25 fps {r['mbit_per_camera_at_25fps']} Mbit/s; a 10 Mbit/s link carries "
              f"{r['fps_on_10mbit']} frames/s; idle {r['idle_tx_bytes_per_s']} B/s")
    for r in res.get("scores", []):
        same = "same" if r["top_float32"] == r["top_float16"] else "differ"
        print(f"{r['preset']:5s} float16 vs float32 over {r['frames']} frames: max |raw diff| {r['max_raw_diff']:.2e}, "
              f"max |score diff| {r['max_score_diff']:.2e} (scores span {r['score_range']:.3f}); top frames {same}: "
              f"{r['top_float32']} / {r['top_float16']}; flagged {r['flagged_float32']} / {r['flagged_float16']}")

