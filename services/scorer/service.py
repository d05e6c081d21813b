"""Scorer service: per camera, smoothing and sliding-window ranking of the memory's raw scores.

Inputs: ``camera/*/raw`` (JSON RawScore, from the memory service).
Outputs: ``camera/<cam>/score`` (JSON Score, every frame), ``camera/<cam>/event`` (JSON Event,
each interesting frame), queryables ``scorer/<cam>/top`` and ``scorer/<cam>/window`` (JSON;
``*`` for every camera), and optionally ``<results_dir>/<cam>.txt`` in the SubT results format.

Run it with ``ivm scorer --config FILE`` or ``python -m services.scorer.service``.
"""

from __future__ import annotations

import threading

import zenoh

from shared.config import DeployConfig
from shared.transport import JSON, StopFlag, guarded, instance_id, log, reply_json, service_session
from shared.wire import RawScore, WireError, from_json, to_json

from .node import ScorerNode

SERVICE = "scorer"


def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Rank every camera's frames until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = stop or StopFlag().install()
    node = ScorerNode(deploy.settings, deploy.scorer.results_dir, cameras=[c.name for c in deploy.cameras])
    lock = threading.Lock()
    with service_session(deploy, SERVICE, instance_id(SERVICE)) as (session, keys):
        pubs: dict[str, tuple[zenoh.Publisher, zenoh.Publisher]] = {}

        def on_raw(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                raw = from_json(sample.payload.to_bytes(), RawScore)
                if raw.camera != keys.camera_of(key):
                    raise WireError(f"camera {raw.camera!r} does not match the key")
                with lock:
                    score, event = node.push(raw)
                if raw.camera not in pubs:
                    pubs[raw.camera] = tuple(session.declare_publisher(  # type: ignore[assignment]
                        k, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
                        for k in (keys.score(raw.camera), keys.event(raw.camera)))
                pubs[raw.camera][0].put(to_json(score))
                if event is not None:
                    pubs[raw.camera][1].put(to_json(event))
            except (WireError, ValueError) as e:
                log(SERVICE, f"refused a publication on {key}: {e}")
            except Exception as e:  # noqa: BLE001 - keep ranking the other frames and cameras
                log(SERVICE, f"error on {key}: {type(e).__name__}: {e}")

        def on_query(query: zenoh.Query) -> None:
            parts = str(query.key_expr).split("/")
            cam_pat, what = parts[-2], parts[-1]
            if what not in ("top", "window", "*"):
                raise ValueError(f"scorer query {what!r}: top or window")
            with lock:
                cams = [c for name, c in node.cameras.items() if cam_pat in ("*", name)]
                for cam in cams:
                    for w in (("top", "window") if what == "*" else (what,)):
                        reply_json(query, keys.scorer(cam.camera, w), cam.top() if w == "top" else cam.window())
            if not cams:
                raise ValueError(f"scorer: no frames scored yet for camera {cam_pat!r}")

        sub = session.declare_subscriber(keys.raw("*"), on_raw)
        qbl = session.declare_queryable(f"{keys.root}/scorer/**", guarded(SERVICE, on_query))
        log(SERVICE, f"ranking {keys.raw()} (window {deploy.settings.window}, top {deploy.settings.top_k}), "
                     f"publishing {keys.score()} and {keys.event()}")
        try:
            while not stop.wait(0.5):
                pass
        finally:
            sub.undeclare()
            qbl.undeclare()
            with lock:
                node.close()
            log(SERVICE, "stopped: " + ", ".join(f"{c.camera} {c.ranker.frames} frames"
                                                 for c in node.cameras.values()))


if __name__ == "__main__":  # python -m services.scorer.service [flags of `ivm scorer`]
    import sys

    from ivm.cli import main as cli_main
    raise SystemExit(cli_main(["scorer", *sys.argv[1:]]))
