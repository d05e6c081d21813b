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

from .node import DuplicateFrame, MemoryNode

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
        node, key = self.node, self.keys.memory(self.node.name, op)
        data = query_payload(query)
        if op in ("read", "write", "step", "learn"):
            query.reply(key, node.request(data), encoding=FRAMED)
        elif op == "state":
            reply_json(query, key, node.state())
        elif op == "recent":
            reply_json(query, key, node.recent_scores())
        elif op == "snapshot":
            query.reply(key, node.snapshot(), encoding=FRAMED)
        elif op == "restore":
            reply_json(query, key, node.restore(data))
            log(SERVICE, f"memory {node.name} restored from a snapshot ({node.memory.writes} writes)")
        elif op == "reset":
            reply_json(query, key, node.reset(data))
            log(SERVICE, f"memory {node.name} reset")
        elif op == "feedback":
            st = node.feedback(data)
            reply_json(query, key, st)
            log(SERVICE, f"memory {node.name} took the operator's feedback (now {st.feedback}, {st.pinned} cubes kept)")
        elif op == "merge":  # extra: (peer, its snapshot), fetched off this thread
            reply = node.merge(extra[1], extra[0])
            reply_json(query, key, reply)
            log(SERVICE, f"memory {node.name}: merged {extra[0]}'s memory ({reply.snapshot_bytes} bytes; keys written "
                         f"{', '.join(f'{c} {k}' for c, k in reply.cubes.items())})")
        elif op == "rates":
            reply_json(query, key, node.rates(data))
            log(SERVICE, f"memory {node.name} rates now {node.memory.read_rate}/{node.memory.write_rate}")
        else:
            reply_error(query, f"unknown memory operation {op!r}")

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


def main(deploy: DeployConfig, names: list[str] | None = None, stop: StopFlag | None = None) -> None:
    """Serve the configured memories until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = StopFlag.given(stop)
    if deploy.torch_threads:
        torch.set_num_threads(deploy.torch_threads)
    t0 = time.monotonic()
    nodes = build_nodes(deploy, names)
    opened = time.monotonic() - t0
    for n in nodes:
        m = n.memory
        src = (f"loaded from {n.file} ({m.writes} writes, {n.replayed} frames of them replayed from its log; "
               f"{opened:.2f}s to open)" if n.saved_time else "fresh")
        log(SERVICE, f"memory {n.name}: {describe_memory(m)} on {m.device}, {src}, cameras "
                     f"{', '.join(n.settings.cameras)}")
    ident = instance_id(SERVICE, "-".join(n.name for n in nodes))
    with service_session(deploy, SERVICE, ident, stop) as (session, keys):
        workers = {n.name: MemoryWorker(n, session, keys, stop) for n in nodes}

        def route(camera: str) -> MemoryWorker | None:
            m = deploy.memory_for(camera)
            return workers.get(m.name) if m else None

        def on_features(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:  # a name is data: checked where it enters, before it is stored, logged as a camera or shown
                camera = check_name(key.split("/")[-2], "camera")
            except ValueError as e:
                log(SERVICE, f"refused a publication on {key!r}: {e}")
                return
            worker = route(camera)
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

        def fetch_peer(worker: MemoryWorker, query: zenoh.Query) -> None:
            """A merge: the peer's snapshot over Zenoh (the existing snapshot query), then to the worker."""
            try:
                req = from_json(query_payload(query), MergeRequest)
                if req.robot == keys.robot and req.memory == worker.node.name:
                    raise ValueError(f"merge: memory {req.memory} of {req.robot} is this memory")
                peer = Keys(req.robot, deploy.prefix).memory(req.memory, "snapshot")
                data = get(session, peer, timeout=MERGE_TIMEOUT)[0][1]
                worker.offer_query("merge", query, (req.robot, data))
            except Exception as e:  # noqa: BLE001 - always answer, in one line
                log(SERVICE, f"memory {worker.node.name}: merge refused: {e}")
                reply_error(query, str(e).splitlines()[0] if str(e) else type(e).__name__)
                query.drop()

        def on_query(query: zenoh.Query) -> None:
            try:
                one = keys.last_of(str(query.key_expr))
                if one is not None:  # one camera's position: what a camera board may ask (for its own cameras)
                    check_name(one[1], "camera")
                    for w in workers.values():
                        if one[0] in ("*", w.node.name):
                            pos = w.positions()
                            reply_json(query, keys.last(w.node.name, one[1]), pos.model_copy(
                                update={"last": {c: s for c, s in pos.last.items() if c == one[1]}}))
                    query.drop()
                    return
                name, op = keys.memory_op_of(str(query.key_expr))
                if op == "last" and (name == "*" or name in workers):  # an encoder (re)connecting: quick
                    for w in workers.values():
                        if name in ("*", w.node.name):
                            reply_json(query, keys.memory(w.node.name, op), w.positions())
                elif name == "*":  # a look at every memory: answered here, it is quick
                    if op not in ("state", "recent"):
                        raise ValueError(f"memory '*': name one memory for {op}")
                    for w in workers.values():
                        reply_json(query, keys.memory(w.node.name, op),
                                   w.node.state() if op == "state" else w.node.recent_scores())
                elif name in workers and op == "merge":  # the peer's snapshot is fetched on a thread of its own
                    threading.Thread(target=fetch_peer, args=(workers[name], query), daemon=True).start()
                    return
                elif name in workers:
                    workers[name].offer_query(op, query)  # answered (and dropped) by its worker
                    return
                elif name not in {m.name for m in deploy.memories}:  # nobody serves it: say so
                    raise ValueError(f"no memory named {name!r} (configured: "
                                     f"{', '.join(m.name for m in deploy.memories)})")
            except Exception as e:  # noqa: BLE001 - always answer
                reply_error(query, str(e))
            query.drop()

        for w in workers.values():
            w.start()
        sub = session.declare_subscriber(keys.features("*"), on_features)
        qbl = session.declare_queryable(f"{keys.root}/memory/**", on_query)
        log(SERVICE, f"serving {', '.join(workers)} on {keys.root}/memory/<name>/<op>, stepping {keys.features()}")
        if deploy.security is not None:  # a queryable is not told who asked: the router's access control decides
            log(SERVICE, f"secure: a TLS client of the router as {deploy.security.identity(SERVICE)!r}, no listener; "
                         f"reset, restore, rates and snapshot only for {', '.join(deploy.security.operators)} "
                         "(the router's access control)")
        try:
            while not stop.wait(0.5):
                pass
        finally:
            log(SERVICE, "stopping: finishing queued work and saving")
            sub.undeclare()
            qbl.undeclare()
            for w in workers.values():
                w.wake.set()
                w.join(timeout=120)
            for n in nodes:
                if n.file:
                    log(SERVICE, f"memory {n.name}: {n.memory.writes} writes, saved to {n.file}")
        time.sleep(0.05)
