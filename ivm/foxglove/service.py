"""``ivm foxglove``: every camera of a robot as Foxglove channels, live (WebSocket) and/or recorded (MCAP).

Inputs (Zenoh, as a client under the web view's identity): ``camera/*/score`` (each frame's score,
decision and map), ``camera/*/event``, ``camera/*/preview`` (the encoder's JPEGs, at most
``web.preview_fps`` a second and only while someone subscribes: the frames and their novelty
pictures come at that rate; a ring of the newest few, so a slow recorder drops previews, never the
pipeline) and ``memory/*/state`` (polled every ``POLL_S``; the first poll is each memory's
``start``, the one when it stops its ``end``).  The channels are ``channels.py``'s, one set per
camera, advertised for the configured cameras before their first frame.

Outputs: the Foxglove WebSocket server on ``foxglove.host:port`` (:mod:`ivm.foxglove.front`: the
subprotocols ``foxglove.sdk.v1`` and ``foxglove.websocket.v1``, the ``Origin`` checked against
``foxglove.origins``, in front of foxglove-sdk's server on loopback), each client with its own
queue of ``foxglove.backlog`` messages (a slow client loses the oldest, and slows nothing); and/or
one MCAP file (``--mcap FILE``, written as ``FILE.part`` and renamed when it is complete, at stop).

Its clients have no login: in a secure deployment it listens on loopback only (reach it through an
SSH tunnel) and refuses to start on another address; a plain one beyond loopback logs a WARNING.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import foxglove
import zenoh

from shared.config import DeployConfig
from shared.keys import Keys
from shared.transport import RemoteError, StopFlag, get, instance_id, log
from shared.wire import Event, MemoryState, Preview, Score, WireError, decode, from_json

from ..remote import client_session
from ..web.auth import is_loopback, plain_exposure
from .channels import Recorder, open_mcap
from .front import Front, throwaway_tls

SERVICE = "foxglove"
PREVIEW_RING = 8
POLL_S = 2.0
MAX_PREVIEW = 4 << 20


class FoxgloveService:
    """The Zenoh side: subscriptions and the memory poll, logged to a Recorder (its sinks set by the caller)."""

    def __init__(self, deploy: DeployConfig, context: foxglove.Context, identity: str | None = None) -> None:
        self.deploy, self.identity = deploy, identity
        self.keys = Keys(deploy.robot, deploy.prefix)
        self.recorder = Recorder(context, deploy.web.map_range)
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.refused = 0
        self.started: set[str] = set()  # memories whose start state is logged
        self.session: zenoh.Session | None = None
        self.token = None
        self._undeclare: list = []
        self._threads: list[threading.Thread] = []
        for cam in deploy.cameras:
            self.recorder.camera(cam.name)

    def start(self) -> None:
        self.session = client_session(self.deploy, self.identity, role="web")
        s, k = self.session, self.keys
        self._undeclare = [s.declare_subscriber(k.score("*"), self._on("score", self._score)),
                           s.declare_subscriber(k.event("*"), self._on("event", self._event))]
        previews = s.declare_subscriber(k.preview("*"), zenoh.handlers.RingChannel(PREVIEW_RING))
        self._undeclare.append(previews)
        # alive once it listens: ivm up waits for this token before it says all is running
        self.token = s.liveliness().declare_token(k.alive(SERVICE, instance_id(SERVICE)))
        self._threads = [threading.Thread(target=self._preview_loop, args=(previews,), daemon=True, name="previews"),
                         threading.Thread(target=self._poll_loop, daemon=True, name="memory-poll")]
        for t in self._threads:
            t.start()

    def run(self, stop: StopFlag, serve: bool, warnings: list[str], mcap: str | None) -> None:
        """Start the server (when ``serve``) and the service, say where, and run until ``stop``; close all."""
        fx, deploy = self.deploy.foxglove, self.deploy
        server = front = None
        try:
            if serve:
                server, front = start_server(deploy, self.recorder.context)
                for line in warnings:  # before the line that says where it listens, which is waited for
                    log(SERVICE, line)
            self.start()
            where = ([f"ws://{fx.host}:{front.port_bound}"] if front is not None else []) + (
                [f"MCAP {mcap}"] if mcap else [])
            k = self.keys
            behind = (f"; browser pages of {', '.join(fx.origins) or 'no origin'} (foxglove-sdk's server behind, on "
                      f"wss://127.0.0.1:{server.port}, a certificate of this run)") if front is not None else ""
            log(SERVICE, f"{' and '.join(where)} (robot {deploy.robot}): /ivm/<camera>/image, novelty, score, event, "
                         f"/ivm/memory/<name>/state; from {k.score()}, {k.preview()}, {k.event()}{behind}")
            while not stop.wait(0.5):
                pass
        finally:
            self.close()
            if front is not None:
                front.stop()
            if server is not None:
                server.stop()

    def close(self) -> None:
        """Stop listening, log each memory's end state, close the session."""
        self.stop.set()
        for t in self._threads:
            t.join(timeout=5)
        for d in self._undeclare:
            d.undeclare()
        if self.session is not None:
            self.poll("end")
            if self.token is not None:
                self.token.undeclare()
            self.session.close()

    # ------------------------------------------------------------------ inputs
    def _on(self, what: str, handle):
        def callback(sample: zenoh.Sample) -> None:
            try:
                handle(sample)
            except (WireError, ValueError) as e:
                self.refused += 1
                log(SERVICE, f"refused a {what} on {sample.key_expr}: {str(e).splitlines()[0]}")
            except Exception as e:  # noqa: BLE001 - keep recording the other messages
                log(SERVICE, f"error on {sample.key_expr}: {type(e).__name__}: {e}")
        return callback

    def _camera(self, sample: zenoh.Sample, camera: str) -> str:
        if camera != self.keys.camera_of(str(sample.key_expr)):
            raise WireError(f"camera {camera!r} does not match the key")
        return camera

    def _score(self, sample: zenoh.Sample) -> None:
        s = from_json(sample.payload.to_bytes(), Score)
        with self.lock:
            self.recorder.score(self._camera(sample, s.camera), s.seq, s.capture_time, s.score, s.raw, s.rank,
                                s.window, s.interesting, s.map, s.latency_ms)

    def _event(self, sample: zenoh.Sample) -> None:
        e = from_json(sample.payload.to_bytes(), Event)
        with self.lock:
            self.recorder.event(self._camera(sample, e.camera), e.seq, e.capture_time, e.score, e.rank)

    def _preview(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        if len(data) > MAX_PREVIEW:
            raise WireError(f"preview of {len(data)} bytes: more than {MAX_PREVIEW}")
        msg, body = decode(data, Preview)
        if body is None:
            raise WireError("preview without a JPEG")
        with self.lock:
            self.recorder.frame(self._camera(sample, msg.camera), msg.seq, msg.capture_time, body.tobytes(),
                                msg.width, msg.height)

    def _preview_loop(self, sub) -> None:
        handle = self._on("preview", self._preview)
        while not self.stop.is_set():
            sample = sub.try_recv()
            if sample is None:
                self.stop.wait(0.02)
            else:
                handle(sample)

    def poll(self, phase: str | None = None) -> None:
        """Log every memory's state (``start`` the first time a memory answers, else ``poll``, or ``phase``)."""
        try:
            replies = get(self.session, self.keys.memory("*", "state"), timeout=2.0, all_replies=True)
        except RemoteError:
            return  # no memory (yet)
        now = time.time()
        for _, data in replies:
            try:
                st = from_json(data, MemoryState)
            except WireError as e:
                log(SERVICE, f"refused a memory state: {str(e).splitlines()[0]}")
                continue
            first = st.name not in self.started
            self.started.add(st.name)
            with self.lock:
                self.recorder.memory(st.model_dump(mode="json", exclude={"kind"}),
                                     "start" if first else (phase or "poll"), now)

    def _poll_loop(self) -> None:
        while not self.stop.is_set():
            try:
                self.poll()
            except Exception as e:  # noqa: BLE001 - keep polling
                log(SERVICE, f"memory state poll: {type(e).__name__}: {e}")
            self.stop.wait(POLL_S)


def check_exposure(deploy: DeployConfig) -> list[str]:
    """The Foxglove server's address checked before it listens: ValueError in one line for a secure
    deployment's beyond loopback (its clients have no login); the WARNING lines of a plain one's."""
    host = deploy.foxglove.host
    if is_loopback(host):
        return []
    tunnel = f"ssh -L {deploy.foxglove.port or 8765}:127.0.0.1:{deploy.foxglove.port or 8765} ROBOT"
    if deploy.security is not None:
        raise ValueError(f"foxglove.host {host}: in a secure deployment the Foxglove server listens on loopback only "
                         f"(its clients have no login and no TLS): keep 127.0.0.1 and reach it through `{tunnel}`")
    return [plain_exposure(host, "WebSocket (ws://)", False, False,
                           f"use foxglove.host: 127.0.0.1 and `{tunnel}`, or a secure deployment")]


def start_server(deploy: DeployConfig, context: foxglove.Context) -> tuple[foxglove.WebSocketServer, Front]:
    """foxglove-sdk's server on loopback (wss, a certificate of this run only) and the front on
    ``foxglove.host:port``; RuntimeError in one line if either cannot listen."""
    fx = deploy.foxglove
    cert, key = throwaway_tls()
    try:
        server = foxglove.start_server(name=f"ivm {deploy.robot}", host="127.0.0.1", port=0, context=context,
                                       message_backlog_size=fx.backlog, tls_cert=cert, tls_key=key)
    except Exception as e:  # noqa: BLE001 - the SDK raises its own error types
        raise RuntimeError(f"Foxglove server: foxglove-sdk's server cannot start ({e})") from None
    front = Front(fx.host, fx.port, server.port, cert, fx.origins, lambda line: log(SERVICE, line), fx.backlog)
    try:
        front.start()
    except OSError as e:
        server.stop()
        front.stop()
        raise RuntimeError(f"Foxglove server: cannot listen on {fx.host}:{fx.port} ({e.strerror or e})") from None
    return server, front


class McapRecording:
    """The ``--mcap FILE`` recording: written as ``FILE.part`` and renamed to FILE once closed, so that a FILE is
    always complete; the ``.part`` of a recorder that died (``ivm up`` restarts it) is kept aside, unfinished."""

    def __init__(self, mcap: str, context: foxglove.Context) -> None:
        self.path = Path(mcap)
        self.part = self.path.with_name(self.path.name + ".part")
        if self.part.exists():
            tries = (self.part.with_name(f"{self.path.name}.{i}.part") for i in range(1, 10_000))
            kept = next(p for p in tries if not p.exists())
            self.part.replace(kept)
            log(SERVICE, f"{self.part} of a recorder that stopped without closing it: kept as {kept}")
        self.writer = open_mcap(self.part, context)

    def close(self) -> None:
        self.writer.close()
        self.part.replace(self.path)


def main(deploy: DeployConfig, mcap: str | None = None, serve: bool = True, identity: str | None = None,
         stop: StopFlag | None = None) -> None:
    """Serve (and/or record) until SIGTERM/SIGINT."""
    if not serve and not mcap:
        raise ValueError("nothing to do (--no-server and no --mcap FILE)")
    warnings = check_exposure(deploy) if serve else []
    stop = StopFlag.given(stop)
    context = foxglove.Context()
    recording = McapRecording(mcap, context) if mcap else None
    svc = FoxgloveService(deploy, context, identity)
    try:
        svc.run(stop, serve, warnings, mcap)
    finally:
        if recording is not None:
            recording.close()
        c = svc.recorder.counts
        log(SERVICE, f"stopped: {c['image']} frames, {c['novelty']} maps, {c['score']} scores, {c['event']} events, "
                     f"{c['state']} memory states" + (f", {svc.refused} refused" if svc.refused else ""))
