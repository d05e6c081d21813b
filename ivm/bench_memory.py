"""``ivm bench memory``: the plain equations against the production memory, c=512, 10x10.

Each (implementation, n) runs in its own process so that its peak RSS is its own.  The
workload: a memory of noisy copies of 50 random "scenes" and a stream of noisy, shifted
scenes (what a memory after short-term learning sees).  The memory bandwidth is measured in
the same run as one matrix-vector pass over a state-sized matrix.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys
import time

C, H, W = 512, 10, 10


def _median_ms(fn, keys) -> float:
    ts = []
    for x in keys:
        t = time.perf_counter()
        fn(x)
        ts.append(time.perf_counter() - t)
    ts.sort()
    return 1e3 * ts[len(ts) // 2]


def _workload(n: int, steps: int):
    import torch
    g = torch.Generator().manual_seed(0)
    scenes = torch.rand(50, C, H, W, generator=g) ** 3
    state = scenes[torch.arange(n) % 50] + 0.05 * torch.rand(n, C, H, W, generator=g)
    keys = [torch.roll(scenes[i % 50], (i % 3, i % 2), (-2, -1)) + 0.05 * torch.rand(C, H, W, generator=g)
            for i in range(steps)]
    return state, keys


def run_one(impl: str, n: int, steps: int) -> dict:
    import torch
    torch.set_num_threads(2)
    from services.memory import VisualMemory
    from services.memory.reference import PlainMemory
    state, keys = _workload(n, steps)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if impl == "plain":
        mem = PlainMemory(state)
    else:
        mem = VisualMemory(n, C, H, W, seed=0, dtype={"fast": torch.float32, "fast-bf16": torch.bfloat16}[impl])
        mem.state = state
    del state
    out = {"impl": impl, "n": n}
    for name in ("read", "write", "online", "learn"):
        fn = {"read": mem.read, "write": mem.write, "online": mem.online_step, "learn": mem.learn_step}[name]
        out[name] = _median_ms(fn, keys)
    if impl != "plain":
        batch = [torch.stack([keys[(i + k) % len(keys)] for k in range(4)]) for i in range(len(keys))]
        out["online_batch4"] = _median_ms(mem.online_step_batch, batch)
        out["active_read_cubes"] = int((mem.read(keys[0]).weights > mem.read_eps / n).sum())
    out["state_mb"] = n * C * H * W * 4 / 1e6
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out["rss_before_mb"] = base / 1024
    return out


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


def _child(impl: str, n: int, steps: int) -> dict:
    cmd = [sys.executable, "-m", "ivm.bench_memory", impl, str(n), str(steps)]
    res = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "2"})
    if res.returncode:
        raise RuntimeError(f"bench {impl} n={n} failed: {res.stderr.strip().splitlines()[-1:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(sizes=(100, 1000, 2000, 5000), steps: int = 20, as_json: bool = False, oracle_max: int = 2000) -> dict:
    bw = bandwidth()
    rows = []
    for n in sizes:
        print(f"  n={n} ...", file=sys.stderr, flush=True)
        fast = _child("fast", n, steps)
        plain = _child("plain", n, max(3, steps // 4)) if n <= oracle_max else None
        pass_ms = bw["pass_ms_per_1000"] * n / 1000
        row = {"n": n, "fast": fast, "plain": plain, "pass_ms": pass_ms,
               "online_over_pass": fast["online"] / pass_ms,
               "speedup_online": plain["online"] / fast["online"] if plain else None,
               "peak_rss_over_state": (fast["peak_rss_mb"] - fast["rss_before_mb"]) / fast["state_mb"],
               "batch4_over_one": fast["online_batch4"] / fast["online"]}
        rows.append(row)
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, torch threads 2",
              "c_h_w": [C, H, W], "bandwidth": bw, "rows": rows}
    if as_json:
        print(json.dumps(result))
        return result
    print(f"memory bench: c={C}, {H}x{W}, 2 threads, {result['machine']}; "
          f"bandwidth {bw['gb_per_s']:.1f} GB/s (one pass over n=1000: {bw['pass_ms_per_1000']:.1f} ms)")
    print(f"{'n':>5} {'impl':>6} {'read':>8} {'write':>8} {'online':>8} {'learn':>8} {'batch4':>8} "
          f"{'peakRSS':>8} {'state':>7} {'x pass':>7} {'speedup':>8}")
    for r in rows:
        for impl in ("plain", "fast"):
            d = r[impl]
            if d is None:
                print(f"{r['n']:>5} {impl:>6} {'(skipped: slow)':>35}")
                continue
            b4 = f"{d['online_batch4']:8.1f}" if "online_batch4" in d else f"{'':>8}"
            extra = (f" {r['online_over_pass']:7.2f} {r['speedup_online'] or float('nan'):7.0f}x"
                     if impl == "fast" else "")
            print(f"{r['n']:>5} {impl:>6} {d['read']:8.1f} {d['write']:8.1f} {d['online']:8.1f} {d['learn']:8.1f} "
                  f"{b4} {d['peak_rss_mb']:7.0f}M {d['state_mb']:6.0f}M{extra}")
    print("times: median ms per step; peakRSS: whole process (torch itself ~"
          f"{rows[0]['fast']['rss_before_mb']:.0f} MB before the memory); "
          "x pass: online step / one pass over the state")
    return result


if __name__ == "__main__":
    impl, n, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    print(json.dumps(run_one(impl, n, steps)))
