"""Scorer service: per camera, smoothing and sliding-window ranking of the memory's raw scores.

Inputs: ``camera/*/raw`` (JSON RawScore, from the memory service).
Outputs: ``camera/<cam>/score`` (JSON Score, every frame), ``camera/<cam>/event`` (JSON Event,
each interesting frame), queryables ``scorer/<cam>/top`` and ``scorer/<cam>/window`` (JSON;
``*`` for every camera), and optionally ``<results_dir>/<cam>.txt`` in the SubT results format.

Frames scored while the scorer could not hear the memory (a restart of the scorer, of the
router, or a link between them down) are taken from the memory's recent scores
(``memory/*/recent``): at start, and each time a memory's liveliness token (re)appears.

Run it with ``ivm scorer --config FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import threading

import zenoh

from shared.config import DeployConfig
from shared.transport import (
    JSON,
    RemoteError,
    StopFlag,
    get,
    guarded,
    instance_id,
    log,
    payload_bytes,
    reply_json,
    service_session,
)
from shared.wire import MAX_JSON, RawScore, RecentScores, WireError, from_json, to_json

from .node import ScorerNode

SERVICE = "scorer"
RECOVERY_TRIES = 4
MAX_HELD = 10_000  # live raw scores held while a recovery asks the memory (beyond: not ranked, said in the log)


def fetch_recent(session: zenoh.Session, keys, stop: StopFlag) -> list[RawScore]:
    """Every memory's recent raw scores ([] when no memory answers)."""
    for _ in range(RECOVERY_TRIES):  # a session just opened may not see the memory's queryable yet
        try:
            return [r for _, data in get(session, keys.memory("*", "recent"), timeout=3, all_replies=True)
                    for r in from_json(data, RecentScores).scores]
        except (RemoteError, WireError):
            stop.wait(0.5)  # no memory (yet): nothing to recover
    return []


def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Rank every camera's frames until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = stop or StopFlag().install()
    node = ScorerNode(deploy.settings, deploy.scorer.results_dir, cameras=[c.name for c in deploy.cameras])
    lock = threading.Lock()
    with service_session(deploy, SERVICE, instance_id(SERVICE)) as (session, keys):
        pubs: dict[str, tuple[zenoh.Publisher, zenoh.Publisher]] = {}

        def publish(camera: str, score, event) -> None:
            if camera not in pubs:
                pubs[camera] = tuple(session.declare_publisher(  # type: ignore[assignment]
                    k, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in (keys.score(camera), keys.event(camera)))
            pubs[camera][0].put(to_json(score))
            if event is not None:
                pubs[camera][1].put(to_json(event))

        held: list[RawScore] | None = []  # live frames that come while the recent scores are asked (None: no recovery)

        def on_raw(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                raw = from_json(payload_bytes(sample.payload, MAX_JSON, "RawScore message"), RawScore)
                if raw.camera != keys.camera_of(key):
                    raise WireError(f"camera {raw.camera!r} does not match the key")
                with lock:  # ranked and published in the order pushed (recovered frames come first)
                    if held is not None:
                        if len(held) < MAX_HELD:
                            held.append(raw)
                        return
                    score, event = node.push(raw)
                    publish(raw.camera, score, event)
            except (WireError, ValueError) as e:
                log(SERVICE, f"refused a publication on {key}: {e}")
            except Exception as e:  # noqa: BLE001 - keep ranking the other frames and cameras
                log(SERVICE, f"error on {key}: {type(e).__name__}: {e}")

        def recover() -> tuple[int, int]:
            """The memory's recent scores not heard here, then the live ones held meanwhile: each frame once, in
            order, published before any later live frame.  Returns (recent scores, frames published)."""
            nonlocal held
            recent = fetch_recent(session, keys, stop)
            with lock:
                pending, held = held or [], None
                out, refused = node.recover(recent + pending)
                for score, event in out:
                    publish(score.camera, score, event)
            if len(pending) >= MAX_HELD:
                log(SERVICE, f"held {MAX_HELD} live scores while asking the memory, the most it holds: the later "
                             "ones were not ranked")
            for reason in refused[:3]:
                log(SERVICE, f"refused a recovered score: {reason}")
            return len(recent), len(out)

        def hold() -> None:
            """From now on live frames wait until the next recovery (a memory (re)appeared: the frames it scored
            while unheard come first; a live one heard before them would make the scorer skip them)."""
            nonlocal held
            with lock:
                if held is None:
                    held = []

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

        memory_back = threading.Event()

        def on_memory_token(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:  # after a router restart or a cut: raw scores may have gone
                hold()  # unheard; held here, not in the loop, so that no later live frame is ranked before them
                memory_back.set()

        # the token before the raw scores: after a router restart the memory's token tends to come first
        alive = session.liveliness().declare_subscriber(keys.alive("memory", "**"), on_memory_token)
        sub = session.declare_subscriber(keys.raw("*"), on_raw)
        memory_back.clear()  # a token heard so far is covered by this first recovery
        n_recent, n_out = recover()  # a scorer (re)started while the memory runs: its windows, the frames it missed
        if n_recent:
            log(SERVICE, f"recovered {n_recent} recent scores from the memory ({n_out} frames published that came "
                         "while no scorer ran)")
        qbl = session.declare_queryable(f"{keys.root}/scorer/**", guarded(SERVICE, on_query))
        log(SERVICE, f"ranking {keys.raw()} (window {deploy.settings.window}, top {deploy.settings.top_k}), "
                     f"publishing {keys.score()} and {keys.event()}")
        try:
            while not stop.wait(0.2):
                if memory_back.is_set():
                    memory_back.clear()
                    _, n_out = recover()
                    if n_out:
                        log(SERVICE, f"caught up {n_out} frames after the memory came back (scored while it was "
                                     "unheard, then the live ones held meanwhile)")
        finally:
            alive.undeclare()
            sub.undeclare()
            qbl.undeclare()
            with lock:
                node.close()
            log(SERVICE, "stopped: " + ", ".join(f"{c.camera} {c.ranker.frames} frames"
                                                 for c in node.cameras.values()))
