"""A benchmark, run as ``ivm bench stages``: where a frame's time goes, stage by stage, in one process.

Each stage of a frame of the bundled clip, timed alone on real frames (median ms over the timed
frames, after a warm-up), with the alternatives beside it so that each figure has its baseline
from the same run: the encoder in torch and in OpenVINO, the motion cue (DIS flow and the
camera fit), and the memory's online step on a memory filled with the clip's frames, with the
patch memories' two-pass top-k and with one ``topk`` over every cube.  The stages run in turn,
round after round (``rounds``), so that a shared host's drift falls on all of them alike.

Example::

    >>> res = bench_stages(frames=4, rounds=1, fill=4, threads=(1,), input_size=64)  # doctest: +SKIP
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch


def _median_ms(fn: Callable[[int], object], n: int) -> float:
    fn(0)  # warm: a first call converts, allocates or fills caches
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def bench_stages(frames: int = 40, rounds: int = 3, fill: int = 200, threads: tuple[int, ...] = (1, 2),
                 input_size: int = 320, log=print) -> dict:
    """Per-stage ms per frame (median over ``frames`` frames, then over ``rounds``) for each torch thread count."""
    import copy

    from services.encoder import FrameSource
    from services.encoder.extract import build_extractor
    from services.encoder.runtime import OpenVinoForward
    from services.memory import patches
    from services.memory.build import new_memory
    from shared.config import IvmConfig

    from ..data import bundled_video

    cfg = IvmConfig(input_size=input_size)
    src = [f for _, f in FrameSource(bundled_video(), input_size, limit=fill + frames + 1)]
    ov, pt = build_extractor(cfg), build_extractor(cfg.model_copy(update={"encoder_runtime": "torch"}))
    # the fill: the clip's first frames as they are, flipped, and turned (distinct content, so that the memory holds
    # what a longer mission would: its cost grows with the cubes in use)
    views = [lambda f: f, lambda f: f[:, ::-1], lambda f: f[::-1], lambda f: f.transpose(1, 0, 2)]
    feats = []
    for v, view in enumerate(views):
        log(f"  encoding view {v + 1}/{len(views)} of {fill} frames for the memory's fill")
        feats.append(torch.cat([ov([np.ascontiguousarray(view(f))], [f"fill{v}"]) for f in src[:fill]]))
    timed = torch.cat([ov([f], ["timed"]) for f in src[fill:]])
    filled = new_memory(cfg, tuple(timed.shape[1:]), cfg.backbone)
    for v, part in enumerate(feats):
        for x in part:
            filled.step(x, f"fill{v}")
    in_use = filled.mems["appearance"].used
    log(f"  memory filled: {in_use} appearance cubes in use")
    one_pass = lambda s, k: s.topk(k, dim=1)  # noqa: E731 - the baseline of top_rows
    two_pass = patches.top_rows
    results: dict[int, dict[str, list[float]]] = {}
    for th in threads:
        torch.set_num_threads(th)
        if ov.runtime == "openvino":
            ov.forward = OpenVinoForward(ov.encoder, th)
        row = results.setdefault(th, {})
        for r in range(rounds):
            stages = {
                "encoder torch": lambda i: pt.forward(_rgb(src[i % len(src)])),
                "encoder openvino": lambda i: ov.forward(_rgb(src[i % len(src)])),
                "motion (DIS medium + camera fit)": lambda i, cue=ov.cue(f"bench{th}.{r}"): cue(src[i % len(src)]),
            }
            for name, top in (("memory step, two-pass top-k", two_pass), ("memory step, one topk", one_pass)):
                mem = copy.deepcopy(filled)
                stages[name] = lambda i, mem=mem, top=top: _step(mem, timed[i % len(timed)], top)
            for name, fn in stages.items():
                row.setdefault(name, []).append(_median_ms(fn, frames))
            log(f"  threads {th}, round {r + 1}/{rounds}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in row.items()))
    patches.top_rows = two_pass
    return {"machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or 'cpu'}",
            "input_size": input_size, "frames": frames, "rounds": rounds, "fill": fill,
            "patch_memory_size": cfg.patch_memory_size, "cubes_in_use": in_use,
            "ms": {th: {k: round(statistics.median(v), 1) for k, v in row.items()} for th, row in results.items()},
            "rounds_ms": {th: {k: [round(x, 1) for x in v] for k, v in row.items()} for th, row in results.items()}}


def _rgb(frame) -> torch.Tensor:
    from services.encoder.model import frames_to_tensor
    return frames_to_tensor([frame])


def _step(mem, x: torch.Tensor, top) -> None:
    from services.memory import patches
    patches.top_rows = top
    mem.step(x, "bench")


def print_stages(res: dict) -> None:
    print(f"stages bench: bikes.mp4 at {res['input_size']} px, {res['machine']}; median ms per frame over "
          f"{res['frames']} frames, median of {res['rounds']} rounds; memory filled with 4 views of "
          f"{res['fill']} frames "
          f"({res['cubes_in_use']} of {res['patch_memory_size']} appearance cubes in use)")
    names = list(next(iter(res["ms"].values())))
    print(f"  {'stage':<34}" + "".join(f"{str(th) + ' thread' + ('s' if th > 1 else ''):>12}" for th in res["ms"]))
    for name in names:
        print(f"  {name:<34}" + "".join(f"{res['ms'][th][name]:>12.1f}" for th in res["ms"]))
