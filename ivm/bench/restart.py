"""A benchmark, run as ``ivm bench restart``: how long the memory service is gone when it dies under ``ivm up``.

A router, and ``ivm up`` running the memory service (``--preset paper`` at n = 1000 by default, its
file saved every ``save_every`` seconds, its log compacted by ``replay_budget``).  An outside Zenoh
session streams the bundled clip's real features into it at ``--fps``; every ``--interval``
seconds the memory process is killed (SIGKILL), and the time from the kill until it answers a
state query again is measured: ``ivm up`` sees the death, waits its back-off (0.5 s, doubled for
each restart within 60 s: reported, and taken off), starts the service again (in its standby
process, or a new one with ``--no-standby``), which loads its file, replays its log and opens its
Zenoh session.  Also checked: it holds every write it held before.

Both ways in turn, each from a fresh memory, on the same machine::

    ivm bench restart --kills 3          # or: from ivm.bench.restart import bench_restart; bench_restart()
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from ..cli_procs import stop_processes
from ..netutil import free_port
from .pipeline import IVM, start_router


def _real_features(settings: dict, frames: int) -> tuple[list[np.ndarray], str]:
    """The first ``frames`` frames of the bundled clip through the settings' encoder, as published (float32)."""
    import torch

    from services.encoder import FrameSource
    from services.encoder.extract import build_extractor
    from shared.config import IvmConfig

    from ..data import bundled_video
    cfg = IvmConfig(**settings)
    ex = build_extractor(cfg)
    clip = [f for _, f in FrameSource(bundled_video(), cfg.input_size)][:frames]
    with torch.no_grad():
        x = torch.cat([ex(clip[i:i + 8], ["bench"] * len(clip[i:i + 8])) for i in range(0, len(clip), 8)])
    return [a.numpy().astype(np.float32) for a in x], cfg.backbone


def _one_way(standby: bool, kills: int, interval: float, fps: float, feats: list[np.ndarray], backbone: str,
             settings: dict, save_every: float, log) -> list[dict]:
    import zenoh

    from shared.config import ZenohSettings
    from shared.keys import Keys
    from shared.transport import RemoteError, get, zenoh_config
    from shared.wire import Features, MemoryState, encode, from_json
    tmp = Path(tempfile.mkdtemp(prefix="ivm-bench-restart-"))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot = f"restart{os.getpid()}"
    keys = Keys(robot)
    cfg = {"robot": robot, "hub": None, "zenoh": {"connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
           "services": ["memory"], "memories": [{"name": "main", "file": str(tmp / "main.npz"),
                                                 "save_every": save_every}], "settings": settings}
    (tmp / "bench.yaml").write_text(yaml.safe_dump(cfg))
    router, env = start_router(endpoint, robot)
    up, out = None, []
    try:
        time.sleep(1.0)
        with zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))) as session:
            with (tmp / "up.log").open("w") as up_log:
                up = subprocess.Popen([*IVM, "up", "-c", str(tmp / "bench.yaml"), "--run-dir", str(tmp / "run"),
                                       "--max-restarts", str(kills + 1), *([] if standby else ["--no-standby"])],
                                      env=env, stdout=up_log, stderr=subprocess.STDOUT)

            def state(timeout: float) -> MemoryState | None:
                try:
                    return from_json(get(session, keys.memory("main", "state"), timeout=timeout)[0][1], MemoryState)
                except RemoteError:
                    return None

            def pid() -> int | None:
                for r in session.liveliness().get(keys.alive("memory"), timeout=2):
                    if r.ok is not None:
                        return int(str(r.ok.key_expr).rsplit("-", 1)[1])
                return None

            end = time.monotonic() + 180
            while state(1.0) is None:
                if up.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(f"bench restart: the memory service did not start (see {tmp / 'run'})")
                time.sleep(0.2)
            sent = 0
            for k in range(kills):
                t_end = time.monotonic() + interval
                while time.monotonic() < t_end:  # the stream, at fps
                    msg = Features(camera="cam", seq=sent, capture_time=time.time(), backbone=backbone)
                    session.put(keys.features("cam"), encode(msg, feats[sent % len(feats)]))
                    sent += 1
                    time.sleep(1.0 / fps)
                time.sleep(1.0)  # the last frames written
                before, victim = state(5.0), pid()
                if before is None or victim is None:
                    raise RuntimeError("bench restart: the memory service does not answer before the kill")
                t0 = time.monotonic()
                os.kill(victim, signal.SIGKILL)
                while (after := state(0.25)) is None:
                    if time.monotonic() - t0 > 120:
                        raise RuntimeError(f"bench restart: the memory service did not come back (see {tmp})")
                    time.sleep(0.05)  # a query nobody answers returns at once: a loop of them took a core from it
                gone = time.monotonic() - t0
                waits = [ln for ln in (tmp / "up.log").read_text().splitlines() if "restarting it in " in ln]
                backoff = float(waits[-1].split("restarting it in ")[1].split("s")[0]) if waits else 0.0
                loaded = [ln for ln in (tmp / "run" / "memory.log").read_text().splitlines() if "loaded from" in ln]
                replayed = int(loaded[-1].split(" frames of them replayed")[0].rsplit(", ", 1)[1]) if loaded else 0
                out.append({"kill": k + 1, "gone_s": round(gone, 2), "backoff_s": backoff,
                            "restart_s": round(gone - backoff, 2), "writes_before": before.writes,
                            "writes_after": after.writes, "replayed": replayed})
                log(f"  {'standby' if standby else 'no standby'}: kill {k + 1}/{kills}: answering again after "
                    f"{gone:.2f}s ({backoff:.1f}s of it ivm up's back-off), writes {before.writes} before, "
                    f"{after.writes} after, {replayed} frames replayed from the log")
    finally:
        if up is not None:
            stop_processes([("ivm up", up)], 60, signal.SIGINT, "bench restart")
        router.terminate()
        router.wait(30)
    return out


def bench_restart(kills: int = 3, interval: float = 20.0, fps: float = 10.0, settings: dict | None = None,
                  save_every: float = 5.0, log=lambda m: print(m, file=sys.stderr, flush=True)) -> dict:
    """Each way (with ``ivm up``'s standby, then without) from a fresh memory: ``kills`` kills, ``interval`` s of
    streaming at ``fps`` before each.  ``settings``: changes to ``--preset paper`` at n = 1000."""
    settings = {"preset": "paper", "memory_size": 1000, **(settings or {})}
    log("  encoding the bundled clip's first 100 frames")
    feats, backbone = _real_features(settings, 100)
    res = {"settings": settings, "save_every": save_every, "fps": fps, "interval_s": interval,
           "machine": f"{os.uname().machine}, {os.cpu_count()} cores"}
    for standby in (True, False):
        rows = _one_way(standby, kills, interval, fps, feats, backbone, settings, save_every, log)
        res["standby" if standby else "no_standby"] = {
            "kills": rows, "median_gone_s": float(np.median([r["gone_s"] for r in rows])),
            "median_restart_s": float(np.median([r["restart_s"] for r in rows])),
            "lost_writes": sum(max(0, r["writes_before"] - r["writes_after"]) for r in rows)}
    return res


def print_restart(res: dict) -> str:
    lines = [f"restart bench: memory {res['settings']}, save_every {res['save_every']} s, {res['fps']:.0f} fps "
             f"streamed for {res['interval_s']:.0f} s before each kill, {res['machine']}"]
    for way in ("standby", "no_standby"):
        r = res[way]
        lines.append(f"  {way.replace('_', ' '):11s} gone after kill -9: " + ", ".join(
            f"{k['gone_s']:.2f}" for k in r["kills"]) + " s; less ivm up's back-off: " + ", ".join(
            f"{k['restart_s']:.2f}" for k in r["kills"]) + f" s (median {r['median_restart_s']:.2f}); frames "
            "replayed: " + ", ".join(str(k["replayed"]) for k in r["kills"]) + f"; writes lost: {r['lost_writes']}")
    return "\n".join(lines)
