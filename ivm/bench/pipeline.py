"""A benchmark, run as ``ivm bench pipeline``: the three services under load, measured from outside as a user sees
them.

A router and ``ivm up`` (encoder, memory, scorer as separate processes) with N cameras that
each play the bundled clip in a loop, at its own frame rate (``--realtime``) or as fast as
the encoder takes frames; an outside Zenoh session takes every published score.  After a
warm-up, per camera: frames scored per second, capture-to-score latency (p50/p95/p99, the
scorer's ``latency_ms``), frames dropped (gaps in the sequence numbers); per service: RSS
sampled over the run (its growth after the warm-up shows leaks).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import yaml

from ..cli_procs import stop_processes
from ..data import bundled_video
from ..netutil import free_port


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _service_pids(run_dir: Path) -> dict[str, int]:
    """The pids of the services that ivm up started with this run folder's config."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if str(run_dir / "deploy.json").encode() in cmd:
            for svc in (b"encoder", b"memory", b"scorer"):
                if svc in cmd:
                    out[svc.decode()] = int(d.name)
    return out


IVM = [sys.executable, "-m", "ivm"]  # the command line, as a process


def start_router(endpoint: str, robot: str) -> tuple[subprocess.Popen, dict[str, str]]:
    """A router of a benchmark's own on ``endpoint``, and the environment its ``ivm`` processes run in (this
    one's, without IVM_* settings: they read only the benchmark's config)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("IVM_")}
    router = subprocess.Popen([*IVM, "router", "-l", endpoint, "--robot", robot], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return router, env


class _Scores:
    """Every score a benchmark's session takes: camera -> [(arrival, seq, latency ms)], added on Zenoh's thread."""

    def __init__(self) -> None:
        self.got: dict[str, list[tuple[float, int, float]]] = {}
        self.lock = threading.Lock()

    def on_score(self, sample) -> None:
        from shared.wire import Score, from_json
        s = from_json(sample.payload.to_bytes(), Score)
        with self.lock:
            self.got.setdefault(s.camera, []).append((time.monotonic(), s.seq, s.latency_ms))

    def cameras(self) -> int:
        with self.lock:
            return len(self.got)


def _bench_deploy(tmp: Path, endpoint: str, robot: str, *, cameras: int, realtime: bool, stride: int,
                  settings: dict | None, torch_threads: int, in_flight: int | None,
                  in_flight_total: int | None) -> dict:
    """The deploy file of the benchmark's ``ivm up``: ``cameras`` cameras looping the bundled clip, its memory
    in ``tmp``, its sessions joined to the benchmark's router at ``endpoint``."""
    video = str(bundled_video())
    cfg = {"robot": robot, "hub": None, "zenoh": {"connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
           "cameras": [{"name": f"cam{i}", "source": video, "realtime": realtime, "loop": True, "stride": stride}
                       for i in range(cameras)],
           "memories": [{"name": "main", "file": str(tmp / "main.npz")}], "settings": settings or {},
           "torch_threads": torch_threads}
    cfg["encoder"] = {k: v for k, v in (("in_flight", in_flight), ("in_flight_total", in_flight_total))
                      if v is not None}
    return cfg


def _sample(up: subprocess.Popen, scores: _Scores, run_dir: Path, cameras: int, warmup: float, seconds: float,
            log) -> tuple[float, dict[str, list[tuple[float, float]]]]:
    """Once a second, until ``warmup + seconds`` after every camera's first score: each service's RSS.

    Returns (when every camera had scores, service -> [(seconds since then, RSS MB)]); raises RuntimeError
    when ``up`` exits or no scores come within 300 s."""
    rss: dict[str, list[tuple[float, float]]] = {}
    t_first = None
    deadline = time.monotonic() + 300 + warmup + seconds
    while time.monotonic() < deadline:
        time.sleep(1.0)
        if up.poll() is not None:
            raise RuntimeError(f"bench pipeline: ivm up exited with {up.returncode} (see {run_dir})")
        if scores.cameras() == cameras and t_first is None:
            t_first = time.monotonic()
            log(f"  scores of every camera arriving; warm-up {warmup:.0f}s, then {seconds:.0f}s measured")
        if t_first is not None:
            now = time.monotonic()
            for svc, pid in _service_pids(run_dir).items():
                v = _rss_mb(pid)
                if v is not None:
                    rss.setdefault(svc, []).append((now - t_first, v))
            if now - t_first >= warmup + seconds:
                break
    if t_first is None:
        raise RuntimeError("bench pipeline: no scores within 300 s")
    return t_first, rss


def _measure(tmp: Path, endpoint: str, robot: str, env: dict[str, str], cameras: int, warmup: float,
             seconds: float, log) -> tuple[dict, dict, float]:
    """``ivm up`` of ``tmp/bench.yaml`` run while a session of the router at ``endpoint`` takes every score,
    then stopped: (:class:`_Scores`' ``got``, the RSS series, when every camera had scores)."""
    import zenoh

    from shared.config import ZenohSettings
    from shared.keys import Keys
    from shared.transport import zenoh_config
    scores = _Scores()
    up = None
    try:
        time.sleep(1.0)
        with zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))) as session:
            sub = session.declare_subscriber(Keys(robot).score("*"), scores.on_score)
            up = subprocess.Popen([*IVM, "up", "-c", str(tmp / "bench.yaml"), "--run-dir", str(tmp / "run")], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            t_first, rss = _sample(up, scores, tmp / "run", cameras, warmup, seconds, log)
            sub.undeclare()
    finally:
        if up is not None:
            stop_processes([("ivm up", up)], 60, signal.SIGINT, "bench pipeline")
    return scores.got, rss, t_first


def _per_camera(got: dict[str, list[tuple[float, int, float]]], t0: float, seconds: float, stride: int) -> dict:
    """Per camera, of the scores that arrived in [t0, t0 + seconds]: frames, fps, latency percentiles, drops."""
    per_cam = {}
    for cam, rows in sorted(got.items()):
        rows = [r for r in rows if t0 <= r[0] <= t0 + seconds]
        if len(rows) < 2:
            per_cam[cam] = {"frames": len(rows)}
            continue
        seqs = np.array([r[1] for r in rows])
        lat = np.array([r[2] for r in rows])
        steps = np.diff(seqs) // stride  # frame numbers of the clip: a stride apart
        per_cam[cam] = {"frames": len(rows), "fps": round(len(rows) / seconds, 2),
                        "latency_ms": {q: round(float(np.percentile(lat, int(q[1:]))), 1) for q in ("p50", "p95",
                                                                                                 "p99")},
                        "dropped": int(steps[steps > 0].sum() - (steps > 0).sum())}  # gaps (loops restart at 0)
    return per_cam


def _rss_summary(rss: dict[str, list[tuple[float, float]]], warmup: float, seconds: float) -> dict:
    """Per service, its RSS after the warm-up: first, last, max, growth, and the medians of the first and last
    minute (MB)."""
    mem = {}
    for svc, series in rss.items():
        after = [v for t, v in series if t >= warmup]
        if after:
            head = [v for t, v in series if warmup <= t < warmup + 60]
            tail = [v for t, v in series if t >= warmup + seconds - 60]
            first, last = float(np.median(head or after)), float(np.median(tail or after))
            mem[svc] = {"mb_start": round(after[0], 1), "mb_end": round(after[-1], 1), "mb_max": round(max(after), 1),
                        "growth_pct": round(100 * (after[-1] - after[0]) / after[0], 1),
                        "first_minute_mb": round(first, 1), "last_minute_mb": round(last, 1),
                        "minute_growth_pct": round(100 * (last - first) / first, 1)}
    return mem


def bench_pipeline(cameras: int = 1, realtime: bool = False, seconds: float = 60.0, warmup: float = 15.0,
                   settings: dict | None = None, log=print, torch_threads: int = 0, in_flight: int | None = None,
                   in_flight_total: int | None = None, stride: int = 1) -> dict:
    """Run the services with ``cameras`` looping cameras for ``warmup + seconds`` of scores (each camera every
    ``stride``-th frame of the clip: at the clip's 25 fps / stride with ``realtime``)."""
    from shared.config import DeployConfig
    tmp = Path(tempfile.mkdtemp(prefix="ivm-bench-pipeline-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot = f"bench{os.getpid()}"
    cfg = _bench_deploy(tmp, endpoint, robot, cameras=cameras, realtime=realtime, stride=stride, settings=settings,
                        torch_threads=torch_threads, in_flight=in_flight, in_flight_total=in_flight_total)
    flow = DeployConfig.model_validate(cfg).encoder  # checked before anything starts
    (tmp / "bench.yaml").write_text(yaml.safe_dump(cfg))
    router, env = start_router(endpoint, robot)
    try:
        got, rss, t_first = _measure(tmp, endpoint, robot, env, cameras, warmup, seconds, log)
    finally:
        router.terminate()
        router.wait(30)
    per_cam = _per_camera(got, t_first + warmup, seconds, stride)
    return {"cameras": cameras, "realtime": realtime, "stride": stride, "seconds": seconds, "warmup": warmup,
            "total_fps": round(sum(c.get("fps", 0) for c in per_cam.values()), 2), "per_camera": per_cam,
            "rss": _rss_summary(rss, warmup, seconds), "settings": settings or {}, "torch_threads": torch_threads,
            "in_flight": flow.in_flight, "in_flight_total": flow.in_flight_total,
            "machine": f"{os.cpu_count()} cores"}


def print_report(res: dict) -> None:
    stride = res.get("stride", 1)
    rate = "as fast as the encoder takes them"
    if res["realtime"]:
        rate = f"at the clip rate (25 fps{f' / stride {stride}' if stride > 1 else ''})"
    print(f"pipeline bench: {res['cameras']} camera(s) of bikes.mp4 in a loop, "
          f"{rate}, "
          f"{res['seconds']:.0f}s measured after {res['warmup']:.0f}s, {res['machine']}, torch threads per service "
          f"{res['torch_threads'] or 'default'}, frames in flight at most {res.get('in_flight')} per camera "
          f"and {res.get('in_flight_total')} in all, "
          f"settings {json.dumps(res['settings'])}")
    print(f"  total {res['total_fps']} frames scored per second")
    for cam, c in res["per_camera"].items():
        if "fps" not in c:
            print(f"  {cam}: {c['frames']} frames")
            continue
        lat = c["latency_ms"]
        print(f"  {cam}: {c['fps']} fps, capture-to-score latency p50 {lat['p50']} ms, p95 {lat['p95']} ms, "
              f"p99 {lat['p99']} ms, dropped {c['dropped']}")
    for svc, m in res["rss"].items():
        print(f"  {svc} RSS {m['mb_start']} -> {m['mb_end']} MB after the warm-up (max {m['mb_max']}, "
              f"{m['growth_pct']:+.1f}%); median of the first minute {m['first_minute_mb']} MB, of the last "
              f"{m['last_minute_mb']} MB ({m['minute_growth_pct']:+.1f}%)")
