"""A benchmark, run as ``ivm bench memory``: the plain equations against the production memory, c=512, 10x10.

Each (implementation, n) runs in its own process so that its peak RSS is its own.  The
workload: a memory of noisy copies of 50 random "scenes" and a stream of noisy, shifted
scenes (what a memory after short-term learning sees).  The memory bandwidth is measured in
the same run as one matrix-vector pass over a state-sized matrix.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time

C, H, W = 512, 10, 10


def _times_ms(fn, keys) -> list[float]:
    ts = []
    for x in keys:
        t = time.perf_counter()
        fn(x)
        ts.append(1e3 * (time.perf_counter() - t))
    return ts


def _median_ms(fn, keys) -> float:
    ts = sorted(_times_ms(fn, keys))
    return ts[len(ts) // 2]


def _rss_mb(field: str) -> float:
    """VmRSS or VmHWM (peak) of this process from /proc, in MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _reset_peak() -> None:
    """Give freed heap back to the system and restart the peak-RSS count (Linux)."""
    import ctypes
    import gc
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        pass


def _workload(n: int, steps: int, dwells: tuple[int, ...] = (1,)):
    """A memory of noisy copies of 50 scenes, and one stream of keys per dwell: noisy, shifted
    scenes, each one held for ``dwell`` steps (1: a different scene every step, the worst case
    for the sparse reading; 10: a camera that stays on a scene for 10 frames)."""
    import torch
    g = torch.Generator().manual_seed(0)
    scenes = torch.rand(50, C, H, W, generator=g) ** 3
    state = scenes[torch.arange(n) % 50] + 0.05 * torch.rand(n, C, H, W, generator=g)
    streams = [[torch.roll(scenes[(i // d) % 50], (i % 3, i % 2), (-2, -1)) + 0.05 * torch.rand(C, H, W, generator=g)
                for i in range(steps)] for d in dwells]
    return state, *streams


def run_one(impl: str, n: int, steps: int) -> dict:
    """Time one implementation at one n; the step's own memory is the peak RSS during the
    steps (set-up peaks excluded) minus the RSS before the memory was built."""
    import torch
    torch.set_num_threads(2)
    from services.memory import VisualMemory
    from services.memory.reference import PlainMemory
    state, keys, dwell_keys = _workload(n, steps, dwells=(1, 10))
    _reset_peak()
    base = _rss_mb("VmRSS") - state.numel() * 4 / 2**20  # as if the workload's copy did not exist
    if impl == "plain":
        mem = PlainMemory(state)
    else:
        dtype = {"fast": torch.float32, "fast-bf16": torch.bfloat16, "fast-f64": torch.float64}[impl]
        mem = VisualMemory(n, C, H, W, seed=0, dtype=dtype)
        mem.state = state
        del state
    _reset_peak()
    out = {"impl": impl, "n": n, "steps": len(keys)}
    for name in ("read", "write", "online", "learn"):
        fn = {"read": mem.read, "write": mem.write, "online": mem.online_step, "learn": mem.learn_step}[name]
        ts = _times_ms(fn, keys)
        out[name] = sorted(ts)[len(ts) // 2]
        out[name + "_mean"] = sum(ts) / len(ts)
    if impl != "plain":
        out["online_over_own_pass"] = _step_over_pass(mem, keys)
        batch = (torch.stack([keys[(i + k) % len(keys)] for k in range(4)]) for i in range(len(keys)))  # lazily
        out["online_batch4"] = _median_ms(mem.online_step_batch, batch)
        out["online_dwell10"] = _median_ms(mem.online_step, dwell_keys)
        out["active_read_cubes"] = int((mem.read(keys[0]).weights > mem.read_eps / n).sum())
    out["state_mb"] = n * C * H * W * 4 / 2**20
    out["peak_rss_mb"] = _rss_mb("VmHWM")
    out["rss_before_mb"] = base
    out["footprint_mb"] = out["peak_rss_mb"] - base
    return out


def _step_over_pass(mem, keys) -> float:
    """Median over the stream of (online step) / (one pass over this memory's own state, timed
    right after the step): both under the same load, where the machine's bandwidth drifts."""
    import torch
    spec = mem.store.spec.view(-1, 2 * mem.n)
    reals = mem.store.reals.view(-1, mem.n)
    v2, v1 = torch.ones(2 * mem.n, dtype=spec.dtype), torch.ones(mem.n, dtype=spec.dtype)
    ratios = []
    for x in keys:
        t0 = time.perf_counter()
        mem.online_step(x)
        t1 = time.perf_counter()
        torch.mv(spec, v2)
        torch.mv(reals, v1)
        ratios.append((t1 - t0) / (time.perf_counter() - t1))
    return sorted(ratios)[len(ratios) // 2]


def half_precision(n: int = 1000, steps: int = 60) -> dict:
    """Accuracy cost of a bfloat16 / float16 state against float64 (itself equal to the plain
    equations to 1e-9), on the benchmark's stream: scores and readings, step by step."""
    import torch
    torch.set_num_threads(2)
    from services.memory import VisualMemory
    state, keys = _workload(n, steps)
    mems = {d: VisualMemory(n, C, H, W, seed=0, dtype=getattr(torch, d)) for d in ("float64", "float32", "bfloat16",
                                                                                  "float16")}
    for m in mems.values():
        m.state = state
    del state
    err = {d: {"score_abs": 0.0, "reading_rel": 0.0, "ms": []} for d in mems if d != "float64"}
    for x in keys:
        ref = mems["float64"].online_step_batch(x.double())
        for d, e in err.items():
            t = time.perf_counter()
            res = mems[d].online_step_batch(x.to(getattr(torch, d)) if d != "bfloat16" else x)
            e["ms"].append(1e3 * (time.perf_counter() - t))
            e["score_abs"] = max(e["score_abs"], float((res.scores.double() - ref.scores).abs().max()))
            scale = float(ref.reading.features.abs().max())
            diff = float((res.reading.features.double() - ref.reading.features).abs().max())
            e["reading_rel"] = max(e["reading_rel"], diff / scale)
    for e in err.values():
        e["online_ms"] = sorted(e.pop("ms"))[steps // 2]
    return {"n": n, "steps": steps, "vs_float64": err}


def bandwidth(n: int = 1000) -> dict:
    """One pass over a state-sized float32 matrix (n x 51200) as a matrix-vector product."""
    import torch
    torch.set_num_threads(2)
    a = torch.rand(n, C * H * W)
    v = torch.rand(C * H * W)
    ts = []
    for _ in range(20):
        t = time.perf_counter()
        a @ v
        ts.append(time.perf_counter() - t)
    ms = 1e3 * sorted(ts)[10]
    return {"pass_ms_per_1000": ms * 1000 / n, "gb_per_s": a.numel() * 4 / (ms / 1e3) / 1e9}


def _cpu_times() -> list[int] | None:
    """The machine's cpu line of /proc/stat (user, nice, system, idle, iowait, irq, softirq, steal...)."""
    try:
        with open("/proc/stat") as f:
            return [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return None


def _steal(before: list[int] | None, after: list[int] | None) -> float | None:
    """Share of CPU time the hypervisor gave to others (steal) between two readings, or None."""
    if not before or not after or len(before) < 8:
        return None
    d = [b - a for a, b in zip(before, after, strict=False)]
    return d[7] / sum(d[:8]) if sum(d[:8]) > 0 else None


def _child(impl: str, n: int, steps: int) -> dict:
    cmd = [sys.executable, "-m", "ivm.bench.memory", impl, str(n), str(steps)]
    t0 = _cpu_times()
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "2"})
    if res.returncode:
        raise RuntimeError(f"bench {impl} n={n} failed: {res.stderr.strip().splitlines()[-1:]}")
    out = json.loads(res.stdout.strip().splitlines()[-1])
    out["cpu_steal"] = _steal(t0, _cpu_times())
    return out


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.0f}%"


def _median_run(runs: list[dict]) -> dict:
    """Per figure, the median over rounds (the round itself for one round)."""
    out = dict(runs[len(runs) // 2])
    for k, v in runs[0].items():
        if isinstance(v, float):
            vals = [r[k] for r in runs if r.get(k) is not None]
            out[k] = statistics.median(vals) if vals else None
    return out


def patch_bench(sizes=(4096, 8192), steps: int = 40, cells: int = 400, c: int = 232, motion: int = 12) -> list[dict]:
    """The local mode's step (appearance + motion patch memories, 20x20 cells) beside the paper's.

    The workload: 2,000 random patch "prototypes"; each frame's 400 cells are noisy copies of
    prototypes, 5% of them new each frame (a moving scene); the memories are filled first
    (every cube in use, the LRU recycling included)."""
    import torch

    from services.memory.local import LocalNovelty
    torch.set_num_threads(2)
    g = torch.Generator().manual_seed(0)
    protos = torch.rand(2000, c, generator=g) ** 3

    def frame() -> torch.Tensor:
        pick = protos[torch.randint(0, 2000, (cells,), generator=g)]
        fresh = torch.rand(cells, c, generator=g) ** 3
        keys = torch.where(torch.rand(cells, 1, generator=g) < 0.05, fresh, pick)
        keys = keys + 0.02 * torch.rand(cells, c, generator=g)
        mot = torch.rand(cells, motion, generator=g)
        side = int(cells ** 0.5)
        return torch.cat([keys, mot], 1).T.reshape(c + motion, side, side)

    rows = []
    for n in sizes:
        mem = LocalNovelty(c, motion, memory_size=n, map_horizon=100)
        while mem.mems["appearance"].used < n:
            mem.step(frame())
        frames = [frame() for _ in range(steps)]
        rows.append({"n": n, "c": c, "cells": cells, "online": _median_ms(mem.step, frames),
                     "read": _median_ms(mem.read, frames), "used": mem.mems["appearance"].used})
    return rows


def _row(n: int, steps: int, oracle_max: int, rounds: int, bw: dict) -> dict:
    """The table's row of ``n``: both implementations in turn ``rounds`` times (the plain one only up to
    ``oracle_max``), each figure the median over rounds, ``bw`` the machine's :func:`bandwidth`."""
    fasts, plains, ratios = [], [], []
    for k in range(max(1, rounds)):
        print(f"  n={n} ..." + (f" round {k + 1}/{rounds}" if rounds > 1 else ""), file=sys.stderr, flush=True)
        order = ("fast", "plain") if k % 2 == 0 else ("plain", "fast")  # neither always runs first
        got = {impl: _child(impl, n, steps if impl == "fast" else min(steps, 6))
               for impl in order if impl == "fast" or n <= oracle_max}
        fasts.append(got["fast"])
        if "plain" in got:
            plains.append(got["plain"])
            ratios.append(got["plain"]["online"] / got["fast"]["online"])
    fast, plain = _median_run(fasts), _median_run(plains) if plains else None
    pass_ms = bw["pass_ms_per_1000"] * n / 1000
    return {"n": n, "fast": fast, "plain": plain, "pass_ms": pass_ms, "rounds": len(fasts),
            "online_over_pass": fast["online"] / pass_ms,
            "online_over_own_pass": fast["online_over_own_pass"],
            "speedup_online": statistics.median(ratios) if ratios else None,
            "speedup_rounds": ratios,
            "peak_rss_over_state": fast["footprint_mb"] / fast["state_mb"],
            "batch4_over_one": fast["online_batch4"] / fast["online"]}


def _half_run() -> dict:
    """:func:`half_precision` of n=1000 over 60 steps, in a process of its own (2 threads)."""
    print("  half precision ...", file=sys.stderr, flush=True)
    cmd = [sys.executable, "-m", "ivm.bench.memory", "half", "1000", "60"]
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "2"})
    if res.returncode:
        raise RuntimeError(f"bench half precision failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def print_memory(result: dict, rounds: int) -> None:
    """:func:`main`'s result as the table (``rounds``: as main was given it)."""
    bw, rows = result["bandwidth"], result["rows"]
    print(f"memory bench: c={C}, {H}x{W}, 2 threads, {result['machine']}; "
          f"bandwidth {bw['gb_per_s']:.1f} GB/s (one pass over n=1000: {bw['pass_ms_per_1000']:.1f} ms)")
    print(f"{'n':>5} {'impl':>6} {'read':>8} {'write':>8} {'online':>8} {'(mean)':>8} {'dwell10':>8} {'learn':>8} "
          f"{'batch4':>8} {'memory':>8} {'state':>7} {'steal':>6} {'x state':>7} {'x pass':>7} {'x pass*':>7} "
          f"{'speedup':>8}")
    for r in rows:
        for impl in ("plain", "fast"):
            d = r[impl]
            if d is None:
                print(f"{r['n']:>5} {impl:>6} {'(skipped: slow)':>35}")
                continue
            b4 = f"{d['online_batch4']:8.1f}" if "online_batch4" in d else f"{'':>8}"
            dw = f"{d['online_dwell10']:8.1f}" if "online_dwell10" in d else f"{'':>8}"
            extra = (f" {r['peak_rss_over_state']:7.2f} {r['online_over_pass']:7.2f} {r['online_over_own_pass']:7.2f} "
                     + (f"{r['speedup_online']:7.0f}x" if r["speedup_online"] else f"{'-':>8}")
                     if impl == "fast" else "")
            print(f"{r['n']:>5} {impl:>6} {d['read']:8.1f} {d['write']:8.1f} {d['online']:8.1f} "
                  f"{d['online_mean']:8.1f} {dw} {d['learn']:8.1f} {b4} {d['footprint_mb']:7.0f}M "
                  f"{d['state_mb']:6.0f}M {_pct(d.get('cpu_steal')):>6}{extra}")
    print("times: median ms per step (mean for online) over the stream, a different scene every step; dwell10: "
          "online step, each scene held 10 steps; memory: peak RSS during the steps minus RSS before the memory; "
          "x pass: online step / one pass over the state (bandwidth above); x pass*: median of each step / a pass "
          "over the memory's own state timed right after it (same load); steal: CPU time the hypervisor took for other "
          "machines during the run (figures with a large steal are not the machine's own)"
          + ("; each figure: the median of the rounds, speed-up: the median of the rounds' (all: "
             + ", ".join(f"n={r['n']} " + " ".join(f"{x:.0f}x" for x in r["speedup_rounds"]) for r in rows
                         if r["speedup_rounds"]) + ")" if rounds > 1 else ""))
    if "half_precision" in result:
        hp = result["half_precision"]
        print(f"state precision vs float64, n={hp['n']}, {hp['steps']} online steps:")
        for d, e in hp["vs_float64"].items():
            print(f"  {d:9s} max |score diff| {e['score_abs']:.2e}, max reading diff {e['reading_rel']:.2e} "
                  f"(of the reading's max), online step {e['online_ms']:.1f} ms")
    for r in result.get("patch", []):
        print(f"local mode: {r['cells']} cells of {r['c']} + 12 motion channels, appearance memory n={r['n']} (full): "
              f"online step {r['online']:.1f} ms, read {r['read']:.1f} ms (median)")


def main(sizes=(100, 1000, 2000, 5000), steps: int = 130, as_json: bool = False, oracle_max: int = 2000,
         half: bool = True, rounds: int = 1, patch_sizes=(4096, 8192)) -> dict:
    """The table of the fast-memory issue.  ``steps`` >= twice the 64 pending keys, so that
    the folds of pending keys into the state are in the figures.  With ``rounds`` > 1 the
    two implementations run in turn that many times (this VM's host load drifts within
    minutes): each figure is the median over rounds, the speed-up the median of the rounds'."""
    bw = bandwidth()
    rows = [_row(n, steps, oracle_max, rounds, bw) for n in sizes]
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, torch threads 2",
              "c_h_w": [C, H, W], "bandwidth": bw, "rows": rows}
    if half:
        result["half_precision"] = _half_run()
    if patch_sizes:
        print("  local mode (patch memories) ...", file=sys.stderr, flush=True)
        result["patch"] = patch_bench(patch_sizes)
    if as_json:
        print(json.dumps(result))
        return result
    print_memory(result, rounds)
    return result


if __name__ == "__main__":
    impl, n, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    print(json.dumps(half_precision(n, steps) if impl == "half" else run_one(impl, n, steps)))
