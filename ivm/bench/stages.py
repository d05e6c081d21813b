"""A benchmark, run as ``ivm bench stages``: where a frame's time goes, stage by stage, in one process.

Each stage of a frame of the bundled clip, timed alone on real frames (median ms over the timed
frames, after a warm-up), with the alternatives beside it so that each figure has its baseline
from the same run: the encoder in torch and in OpenVINO, the motion cue (DIS flow and the camera
fit), and the memory's online step on full memories of each size in ``cubes``, with the default
search (``memory_search``) and with the exact one, on the same memory and the same frames.  A
memory is filled until full and some frames past it (consolidation merges then, as on a long
mission) with the bundled clips in their 8 flips and turns (distinct content: a longer mission's).
The stages run in turn, round after round (``rounds``), so that a shared host's drift falls on all
of them alike.

Example::

    >>> res = bench_stages(frames=4, rounds=1, cubes=(4096,), threads=(1,), input_size=64)  # doctest: +SKIP
"""

from __future__ import annotations

import copy
import os
import platform
import statistics
import time
from collections.abc import Callable, Iterator

import numpy as np
import torch

from . import STAGE_FRAMES

CLIPS = ("bikes.mp4", "bigbuckbunny.mp4", "carphone_pristine.mp4")
VIEWS: tuple[Callable[[np.ndarray], np.ndarray], ...] = (  # the 8 flips and turns of a frame
    lambda f: f, lambda f: f[:, ::-1], lambda f: f[::-1], lambda f: f[::-1, ::-1],
    lambda f: f.transpose(1, 0, 2), lambda f: f.transpose(1, 0, 2)[::-1],
    lambda f: f.transpose(1, 0, 2)[:, ::-1], lambda f: f.transpose(1, 0, 2)[::-1, ::-1])
PAST_FULL = 60  # frames written after the memory is full: its merges run while timed


def _median_ms(fn: Callable[[int], object], n: int) -> float:
    fn(0)  # warm: a first call converts, allocates or fills caches
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _fill_features(ex, clips: dict[str, list[np.ndarray]], cache: list[tuple[str, torch.Tensor]],
                   log) -> Iterator[tuple[str, torch.Tensor]]:
    """(stream, features of one frame) of every clip in every view, encoded once into ``cache``."""
    yield from ((s, x) for s, part in cache for x in part)
    for v, view in enumerate(VIEWS):
        for name, frames in clips.items():
            stream = f"fill{v}.{name}"
            if any(s == stream for s, _ in cache):
                continue
            log(f"  encoding {name} in view {v + 1}/{len(VIEWS)} for the memories' fill")
            part = torch.cat([ex([np.ascontiguousarray(view(f))], [stream]) for f in frames])
            cache.append((stream, part))
            yield from ((stream, x) for x in part)


def filled_memory(cfg, shape: tuple[int, int, int], ex, clips: dict[str, list[np.ndarray]],
                  cache: list[tuple[str, torch.Tensor]], log=print):
    """A local memory of ``cfg.patch_memory_size`` appearance cubes, written until full and ``PAST_FULL``
    frames past it (fewer where the clips run out)."""
    from services.memory.build import new_memory
    mem = new_memory(cfg, shape, cfg.backbone)
    app, past, t0 = mem.mems["appearance"], None, time.perf_counter()
    for k, (stream, x) in enumerate(_fill_features(ex, clips, cache, log)):
        mem.step(x, stream)
        past = past if past is None and app.used < app.n else (past or 0) + 1
        if k % 250 == 0:
            log(f"  filling {app.n} cubes: {k} frames, {app.used} in use ({time.perf_counter() - t0:.0f} s)")
        if past is not None and past >= PAST_FULL:
            break
    return mem


def bench_stages(frames: int = STAGE_FRAMES, rounds: int = 1, cubes: tuple[int, ...] = (16384,),
                 threads: tuple[int, ...] = (1, 2), input_size: int = 320, log=print) -> dict:
    """Per-stage ms per frame (median over ``frames`` frames, then over ``rounds``) for each torch thread count;
    ``step_ms_by_cubes``: the memory step at one thread (the first of ``threads``) by memory size."""
    from services.encoder import FrameSource
    from services.encoder.extract import build_extractor
    from services.encoder.runtime import OpenVinoForward
    from services.memory.build import memory_from_bytes
    from shared.config import IvmConfig

    from ..data import bundled_video

    cfg = IvmConfig(input_size=input_size)
    clips = {n: [f for _, f in FrameSource(bundled_video(n), input_size)] for n in CLIPS}
    src = clips["bikes.mp4"][:frames + 1]
    ov, pt = build_extractor(cfg), build_extractor(cfg.model_copy(update={"encoder_runtime": "torch"}))
    timed = torch.cat([ov([f], ["timed"]) for f in src])
    memories, cache = {}, []
    for n in cubes:
        c = cfg.model_copy(update={"patch_memory_size": n})
        data = filled_memory(c, tuple(timed.shape[1:]), ov, clips, cache, log).to_bytes()
        memories[n] = {s: memory_from_bytes(data, c, "bench", search=s) for s in (cfg.memory_search, "exact")}
        log(f"  {n} cubes: {memories[n]['exact'].cubes_in_use()} in use, {len(data) / 1e6:.0f} MB saved")
    results: dict[int, dict[str, list[float]]] = {}
    last: dict[int, object] = {}  # each size's last timed memory searched by default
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
            for n, pair in memories.items():
                for label, mem in (("default", pair[cfg.memory_search]), ("exact", pair["exact"])):
                    m = copy.deepcopy(mem)
                    stages[_step_name(label, n, cubes)] = lambda i, m=m: m.step(timed[i % len(timed)], "bench")
                    last[n] = m if label == "default" else last[n]
            for name, fn in stages.items():
                row.setdefault(name, []).append(_median_ms(fn, frames))
            log(f"  threads {th}, round {r + 1}/{rounds}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in row.items()))
    ms = {th: {k: round(statistics.median(v), 1) for k, v in row.items()} for th, row in results.items()}
    one = ms[threads[0]]
    by_cubes = {n: {"default": one[_step_name("default", n, cubes)], "exact": one[_step_name("exact", n, cubes)],
                    "threads": threads[0], "appearance_cubes_in_use": pair["exact"].mems["appearance"].used,
                    "memory_bytes": int(pair[cfg.memory_search].nbytes()),
                    "exact_memory_bytes": int(pair["exact"].nbytes()), "search": last[n].search_stats()["appearance"]}
                for n, pair in memories.items()}
    return {"machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.processor() or 'cpu'}",
            "input_size": input_size, "frames": frames, "rounds": rounds, "cubes": list(cubes),
            "memory_search": cfg.memory_search, "ms": ms, "step_ms_by_cubes": by_cubes,
            "rounds_ms": {th: {k: [round(x, 1) for x in v] for k, v in row.items()} for th, row in results.items()}}


def _step_name(label: str, n: int, cubes: tuple[int, ...]) -> str:
    name = "memory step (default)" if label == "default" else "memory step, exact"
    return name if len(cubes) == 1 else f"{name}, {n} cubes"


def _rgb(frame) -> torch.Tensor:
    from services.encoder.model import frames_to_tensor
    return frames_to_tensor([frame])


def print_stages(res: dict) -> None:
    print(f"stages bench: bikes.mp4 at {res['input_size']} px, {res['machine']}; median ms per frame over "
          f"{res['frames']} frames, median of {res['rounds']} rounds; memories filled until full with the bundled "
          f"clips in 8 flips and turns; default search: {res['memory_search']}")
    names = list(next(iter(res["ms"].values())))
    print(f"  {'stage':<42}" + "".join(f"{str(th) + ' thread' + ('s' if th > 1 else ''):>12}" for th in res["ms"]))
    for name in names:
        print(f"  {name:<42}" + "".join(f"{res['ms'][th][name]:>12.1f}" for th in res["ms"]))
    for n, f in res["step_ms_by_cubes"].items():
        print(f"  {n} cubes ({f['appearance_cubes_in_use']} in use): the step {f['default']} ms (default, "
              f"{f['memory_bytes'] / 1e6:.0f} MB with its index), {f['exact']} ms (exact, "
              f"{f['exact_memory_bytes'] / 1e6:.0f} MB) at {f['threads']} thread(s)")
