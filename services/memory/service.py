"""Memory service: holds one or more named visual memories and serves them over Zenoh.

Inputs: ``camera/*/features`` (framed Features, from the encoder) and the queryables
``memory/<name>/{read,write,step,learn,state,snapshot,restore,reset,rates,feedback}`` (feedback: the
operator's word on one of the camera's last ``feedback_frames`` frames, whose features it keeps).
Outputs: ``camera/<cam>/raw`` (JSON RawScore, to the scorer) and the query replies.

Each memory has a worker thread that owns it: Zenoh callbacks only decode, check and queue
(the features of a camera cross the network once).  The worker answers queued queries,
then steps the waiting frames (at most one per camera, so several cameras sharing a memory
go through it in one pass), then saves the memory atomically when it changed and
``save_every`` seconds passed.  On SIGTERM it finishes the work in hand and saves.

Run it with ``ivm memory --config FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from collections.abc import Callable

import torch
import zenoh

from services.memory.build import describe_memory
from shared.config import DeployConfig, MemorySettings
from shared.features import published_shape
from shared.keys import Keys, check_name
from shared.transport import (
    FRAMED,
    JSON,
    StopFlag,
    get,
    guarded,
    instance_id,
    log,
    payload_bytes,
    query_payload,
    reply_error,
    reply_json,
    service_session,
)
from shared.wire import Features, MergeRequest, WireError, decode, from_json, to_json

from .node import DuplicateFrame, MemoryNode, answer
from .routes import Route, route_query

SERVICE = "memory"
MERGE_TIMEOUT = 120.0  # seconds to fetch a peer's snapshot over a thin link


class MemoryWorker(threading.Thread):
    """The thread that owns one MemoryNode."""

    def __init__(self, node: MemoryNode, session: zenoh.Session, keys: Keys, stop: StopFlag) -> None:
        super().__init__(name=f"memory-{node.name}", daemon=True)
        self.node, self.session, self.keys, self.stop = node, session, keys, stop
        self.frames: collections.deque = collections.deque()
        self.queries: queue.SimpleQueue = queue.SimpleQueue()
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.publishers: dict[str, zenoh.Publisher] = {}

    # called on Zenoh threads ------------------------------------------------------------
    def offer_frame(self, msg: Features, x: torch.Tensor) -> None:
        with self.lock:
            self.node.take(msg)  # WireError for a frame it has already: never written twice
            self.frames.append((msg, x))
            while len(self.frames) > self.node.settings.queue:
                old, _ = self.frames.popleft()
                self.node.dropped += 1
                log(SERVICE, f"memory {self.node.name} fell behind: dropped frame {old.seq} of camera {old.camera}")
        self.wake.set()

    def positions(self):
        with self.lock:
            return self.node.positions()

    def offer_query(self, op: str, query: zenoh.Query, extra: object = None) -> None:
        self.queries.put((op, query, extra))
        self.wake.set()

    # the worker ---------------------------------------------------------------------------
    def _batch(self) -> list:
        """The oldest waiting frame of each camera, in arrival order."""
        with self.lock:
            taken, cams, rest = [], set(), collections.deque()
            while self.frames:
                item = self.frames.popleft()
                (rest if item[0].camera in cams else taken).append(item)
                cams.add(item[0].camera)
            self.frames = rest
            return taken

    def _answer(self, op: str, query: zenoh.Query, extra: object = None) -> None:
        reply = answer(self.node, op, query_payload(query), extra)
        query.reply(self.keys.memory(self.node.name, op), reply.payload, encoding=FRAMED if reply.framed else JSON)
        if reply.note:
            log(SERVICE, reply.note)

    def _publish(self, camera: str, payload: bytes) -> None:
        if camera not in self.publishers:
            self.publishers[camera] = self.session.declare_publisher(
                self.keys.raw(camera), encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
        self.publishers[camera].put(payload)

    def run(self) -> None:
        while True:
            try:
                if self._cycle():
                    return
            except Exception as e:  # noqa: BLE001 - the worker must outlive any one failure
                log(SERVICE, f"memory {self.node.name}: {type(e).__name__}: {e}")
                self.stop.wait(0.5)

    def _cycle(self) -> bool:
        """One round: queued queries, one batch of frames, a save if due.  True: stopped."""
        node = self.node
        self.wake.wait(0.5)
        self.wake.clear()
        while not self.queries.empty():
            op, query, extra = self.queries.get()
            guarded(SERVICE, lambda q, op=op, extra=extra: self._answer(op, q, extra))(query)
        batch = self._batch()
        if batch:
            try:
                for raw in node.online(batch):
                    self._publish(raw.camera, to_json(raw))
            except Exception as e:  # noqa: BLE001 - a bad batch must not stop the service
                node.refused += len(batch)
                log(SERVICE, f"memory {node.name}: step failed ({type(e).__name__}: {e})")
            if self.frames:
                self.wake.set()
        try:
            node.save_if_due(force=bool(self.stop) and not self.frames)
        except Exception as e:  # noqa: BLE001 - keep serving; the previous file is intact (atomic save)
            log(SERVICE, f"memory {node.name}: cannot save to {node.file} ({type(e).__name__}: {e}); will retry")
        return bool(self.stop) and not self.frames and self.queries.empty()


def build_nodes(deploy: DeployConfig, names: list[str] | None = None) -> list[MemoryNode]:
    """The configured memories (all, or those named), loaded from their files when present."""
    cfg = deploy.settings
    c, H, W = published_shape(cfg)
    chosen: list[MemorySettings] = [m for m in deploy.memories if not names or m.name in names]
    if names and len(chosen) != len(set(names)):
        missing = set(names) - {m.name for m in chosen}
        raise ValueError(f"memory {', '.join(sorted(missing))}: not in the config "
                         f"(configured: {', '.join(m.name for m in deploy.memories)})")
    return [MemoryNode(m, cfg, c, (H, W), backbone=cfg.backbone) for m in chosen]


class MemoryService:
    """The memory service: a worker per memory served, and the Zenoh callbacks that feed them
    (``on_features``, ``on_query``; a query's route is ``routes.route_query``'s)."""

    def __init__(self, deploy: DeployConfig, nodes: list[MemoryNode], session: zenoh.Session, keys: Keys,
                 stop: StopFlag, ident: str = "") -> None:
        self.deploy, self.session, self.keys, self.stop = deploy, session, keys, stop
        self.ident = ident or instance_id(SERVICE)  # its liveliness token's id, declared once it serves
        self.workers = {n.name: MemoryWorker(n, session, keys, stop) for n in nodes}
        self.configured = [m.name for m in deploy.memories]

    # ------------------------------------------------------------------ features
    def on_features(self, sample: zenoh.Sample) -> None:
        """A camera's frame: checked here (on Zenoh's thread), then queued for the worker of its memory."""
        key = str(sample.key_expr)
        try:  # a name is data: checked where it enters, before it is stored, logged as a camera or shown
            camera = check_name(key.split("/")[-2], "camera")
        except ValueError as e:
            log(SERVICE, f"refused a publication on {key!r}: {e}")
            return
        m = self.deploy.memory_for(camera)
        worker = self.workers.get(m.name) if m else None
        if worker is None:
            return  # a camera that another memory service serves
        try:
            data = payload_bytes(sample.payload, worker.node.max_payload, f"features of camera {camera}")
            msg, arr = decode(data, Features)
            if msg.camera != camera:
                raise WireError(f"header camera {msg.camera!r} does not match the key's {camera!r}")
            worker.node.check_features(msg)
            x = worker.node.frames_tensor(arr, f"features of camera {camera}")
            if x.shape[0] != 1:  # refused as one, before anything is written
                raise WireError(f"features of camera {camera}: a publication carries one frame, this one "
                                f"{x.shape[0]}")
            worker.offer_frame(msg, x)
        except DuplicateFrame as e:  # counted in the node's duplicates
            log(SERVICE, str(e))
        except Exception as e:  # noqa: BLE001 - bad bytes are refused; the service goes on
            worker.node.refused += 1
            log(SERVICE, f"refused a publication on {key}: {e}")

    # ------------------------------------------------------------------ queries, one method per route
    def on_query(self, query: zenoh.Query) -> None:
        """Any query on ``memory/**``: answered at once, or handed to a worker (which answers and drops it)."""
        try:
            route = route_query(self.keys, str(query.key_expr), list(self.workers), self.configured)
            if getattr(self, f"_{route.kind}")(route, query):
                return  # handed on: answered and dropped there
        except Exception as e:  # noqa: BLE001 - always answer
            reply_error(query, str(e).splitlines()[0] if str(e) else type(e).__name__)
        query.drop()

    def _matching(self, route: Route) -> list[MemoryWorker]:
        return [w for w in self.workers.values() if route.memory in ("*", w.node.name)]

    def _camera(self, route: Route, query: zenoh.Query) -> bool:
        for w in self._matching(route):
            pos = w.positions()
            reply_json(query, self.keys.last(w.node.name, route.camera), pos.model_copy(
                update={"last": {c: s for c, s in pos.last.items() if c == route.camera}}))
        return False

    def _positions(self, route: Route, query: zenoh.Query) -> bool:
        for w in self._matching(route):
            reply_json(query, self.keys.memory(w.node.name, route.op), w.positions())
        return False

    def _every(self, route: Route, query: zenoh.Query) -> bool:
        for w in self._matching(route):
            reply_json(query, self.keys.memory(w.node.name, route.op),
                       w.node.state() if route.op == "state" else w.node.recent_scores())
        return False

    def _merge(self, route: Route, query: zenoh.Query) -> bool:
        threading.Thread(target=self.fetch_peer, args=(self.workers[route.memory], query), daemon=True).start()
        return True

    def _worker(self, route: Route, query: zenoh.Query) -> bool:
        self.workers[route.memory].offer_query(route.op, query)
        return True

    def _elsewhere(self, route: Route, query: zenoh.Query) -> bool:
        return False  # another memory service answers

    def fetch_peer(self, worker: MemoryWorker, query: zenoh.Query) -> None:
        """A merge: the peer's snapshot over Zenoh (the existing snapshot query), then to the worker."""
        try:
            req = from_json(query_payload(query), MergeRequest)
            if req.robot == self.keys.robot and req.memory == worker.node.name:
                raise ValueError(f"merge: memory {req.memory} of {req.robot} is this memory")
            peer = Keys(req.robot, self.deploy.prefix).memory(req.memory, "snapshot")
            data = get(self.session, peer, timeout=MERGE_TIMEOUT)[0][1]
            worker.offer_query("merge", query, (req.robot, data))
        except Exception as e:  # noqa: BLE001 - always answer, in one line
            log(SERVICE, f"memory {worker.node.name}: merge refused: {e}")
            reply_error(query, str(e).splitlines()[0] if str(e) else type(e).__name__)
            query.drop()

    # ------------------------------------------------------------------ running
    def run(self) -> None:
        """Serve until ``stop``; then finish the queued work and save."""
        keys = self.keys
        for w in self.workers.values():
            w.start()
        sub = self.session.declare_subscriber(keys.features("*"), self.on_features)
        qbl = self.session.declare_queryable(f"{keys.root}/memory/**", self.on_query)
        # alive once it answers: a client that sees the token (a restart watched for) may query the state at once
        token = self.session.liveliness().declare_token(keys.alive(SERVICE, self.ident))
        log(SERVICE, f"serving {', '.join(self.workers)} on {keys.root}/memory/<name>/<op>, stepping "
                     f"{keys.features()}")
        sec = self.deploy.security
        if sec is not None:  # a queryable is not told who asked: the router's access control decides
            log(SERVICE, f"secure: a TLS client of the router as {sec.identity(SERVICE)!r}, no listener; "
                         f"reset, restore, rates and snapshot only for {', '.join(sec.operators)} "
                         "(the router's access control)")
        try:
            while not self.stop.wait(0.5):
                pass
        finally:
            log(SERVICE, "stopping: finishing queued work and saving")
            token.undeclare()
            sub.undeclare()
            qbl.undeclare()
            for w in self.workers.values():
                w.wake.set()
                w.join(timeout=120)
                if w.node.file:
                    log(SERVICE, f"memory {w.node.name}: {w.node.memory.writes} writes, saved to {w.node.file}")


def open_nodes(deploy: DeployConfig, names: list[str] | None = None) -> list[MemoryNode]:
    """``build_nodes``, each memory described in one line (its size, device, file, cameras)."""
    t0 = time.monotonic()
    nodes = build_nodes(deploy, names)
    opened = time.monotonic() - t0
    for n in nodes:
        m = n.memory
        src = (f"loaded from {n.file} ({m.writes} writes, {n.replayed} frames of them replayed from its log; "
               f"{opened:.2f}s to open)" if n.saved_time else "fresh")
        log(SERVICE, f"memory {n.name}: {describe_memory(m)} on {m.device}, {src}, cameras "
                     f"{', '.join(n.settings.cameras)}")
    return nodes


def main(deploy: DeployConfig, names: list[str] | None = None, stop: StopFlag | None = None,
         encoder_fingerprint: Callable[[], str] | None = None) -> None:
    """Serve the configured memories until SIGTERM/SIGINT (or ``stop`` is set).  ``encoder_fingerprint``: the
    settings' encoder's, for a memory that has taken no frame yet to check a merge against."""
    stop = StopFlag.given(stop)
    if deploy.torch_threads:
        torch.set_num_threads(deploy.torch_threads)
    nodes = open_nodes(deploy, names)
    for n in nodes:
        n.encoder_fingerprint = encoder_fingerprint
    ident = instance_id(SERVICE, "-".join(n.name for n in nodes))
    with service_session(deploy, SERVICE, [], stop) as (session, keys):  # its token declared by ``run``
        MemoryService(deploy, nodes, session, keys, stop, ident).run()
    time.sleep(0.05)
