"""Clients of running services: ``ivm memory state|snapshot|restore|reset|rates`` and ``ivm watch``.

They open a peer session that connects to ``-e/--connect`` (or the config's endpoints) and
only send queries or subscribe: they hold no state of their own.

Example (with services running)::

    ivm memory state -e tcp/127.0.0.1:7447
    ivm memory snapshot mem.snap --name main -e tcp/10.0.0.2:7447
    ivm watch front --events
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path

import zenoh

from shared.config import DeployConfig
from shared.keys import Keys
from shared.transport import NoReply, RemoteError, deploy_config, get, open_session
from shared.wire import (
    CameraStatus,
    Event,
    FleetEvent,
    MemoryState,
    MergeReply,
    MergeRequest,
    RatesRequest,
    ResetRequest,
    Score,
    Snapshot,
    WireError,
    decode,
    encode,
    from_json,
    to_json,
)

from .camstate import CameraWatch, condition


def client_session(deploy: DeployConfig, identity: str | None = None, role: str = "client") -> zenoh.Session:
    """A peer that listens on loopback only and connects where the config says; in a secure
    deployment a TLS client under ``identity`` (default: the role's, ``security.identities.client``:
    viewer).  Role ``web`` (``ivm web``) waits for a router that is still starting."""
    z = deploy.zenoh.model_copy(update={"mode": "peer" if deploy.zenoh.mode == "router" else deploy.zenoh.mode})
    conf = deploy_config(deploy.model_copy(update={"zenoh": z}), role,
                         listen=["tcp/127.0.0.1:0"] if z.mode == "peer" else [], identity=identity)
    return open_session(conf, role)


def refused(deploy: DeployConfig, identity: str | None, what: str, e: NoReply) -> RemoteError:
    """No reply in a secure deployment: most likely the router's access control; say so in one line."""
    if deploy.security is None:
        return e
    who = identity or deploy.security.identity("client")
    return RemoteError(f"{what}: refused or no reply: identity {who!r} may not do this (the router's access control "
                       f"lets only {', '.join(deploy.security.operators)} reset, restore, change rates or snapshot), "
                       "or no memory is running")


def wait_for_memory(session: zenoh.Session, keys: Keys, name: str, timeout: float) -> list[tuple[str, bytes]]:
    """The memories' state replies; right after open a queryable may not be known yet: retry."""
    end = time.monotonic() + timeout
    while True:
        try:
            return get(session, keys.memory(name, "state"), timeout=min(2.0, timeout), all_replies=name == "*")
        except RemoteError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def _request_payload(action: str, args: argparse.Namespace, name: str) -> bytes | None:
    """The request of a restore, reset or rates, checked before anything is sent."""
    if action == "restore":
        if not args.file:
            raise ValueError("memory restore: give the snapshot FILE to send")
        try:
            data = Path(args.file).read_bytes()
        except OSError as e:
            raise ValueError(f"memory restore: cannot read {args.file} ({e.strerror})") from None
        return data if data[:3] == b"IVM" else encode(Snapshot(memory=name), data)  # a plain memory file: wrap it
    if action == "reset":
        return to_json(ResetRequest(seed=args.seed))
    if action == "rates":
        if args.set_read_rate is None and args.set_write_rate is None:
            raise ValueError("memory rates: give --set-read-rate and/or --set-write-rate")
        return to_json(from_json(json.dumps({"kind": "rates", "read_rate": args.set_read_rate,
                                             "write_rate": args.set_write_rate}).encode(), RatesRequest))
    if action == "merge":
        if not args.peer:
            raise ValueError("memory merge: give --from ROBOT (the peer or base whose memory is merged)")
        return to_json(MergeRequest(robot=args.peer, memory=args.peer_memory))
    if action == "snapshot" and not args.file:
        raise ValueError("memory snapshot: give the FILE to write")
    return None


def memory_client(deploy: DeployConfig, args: argparse.Namespace) -> None:
    """Run one memory client action and print its JSON answer."""
    keys = Keys(deploy.robot, deploy.prefix)
    action, names = args.action, args.name or []
    name = names[0] if names else ("*" if action == "state" else deploy.memories[0].name)
    payload = _request_payload(action, args, name)
    identity = getattr(args, "identity", None)
    with client_session(deploy, identity) as session:
        try:
            # secure: a refused query gets no reply at once; retry only briefly for a memory just started
            states = wait_for_memory(session, keys, name, min(args.timeout, 15.0 if deploy.security is None else 4.0))
        except NoReply as e:
            raise refused(deploy, identity, f"memory state of {name!r}", e) from None
        if action == "state":
            for _, data in states:
                print(json.dumps(json.loads(data)))
            return
        try:
            _memory_action(session, keys, action, name, payload, args)
        except NoReply as e:
            raise refused(deploy, identity, f"memory {action} of {name!r}", e) from None


def _memory_action(session: zenoh.Session, keys: Keys, action: str, name: str, payload: bytes | None,
                   args: argparse.Namespace) -> None:
    """snapshot, restore, reset or rates: query and print the answer."""
    if action == "snapshot":
        [(_, data)] = get(session, keys.memory(name, "snapshot"), timeout=args.timeout)[:1]
        msg, body = decode(data, Snapshot)
        from shared.files import atomic_write
        atomic_write(Path(args.file), lambda p: p.write_bytes(data))
        print(json.dumps({"memory": msg.memory, "writes": msg.writes, "file": args.file,
                          "bytes": len(data), "state_bytes": 0 if body is None else int(body.size)}))
        return
    [(_, data)] = get(session, keys.memory(name, action), payload=payload, timeout=args.timeout)[:1]
    model = MergeReply if action == "merge" else MemoryState
    print(json.dumps(json.loads(from_json(data, model).model_dump_json())))


def watch(deploy: DeployConfig, camera: str = "*", count: int | None = None, events: bool = False,
          seconds: float | None = None, as_json: bool = False, identity: str | None = None,
          fleet: bool = False) -> int:
    """Print scores (or only events) as they come; returns how many were printed.

    ``fleet``: the events every robot sent the base station (``fleet.base``), with a robot column."""
    keys = Keys(deploy.robot, deploy.prefix)
    if fleet:
        keys, events = Keys(deploy.fleet.base, deploy.prefix), True
    done = threading.Event()
    lock = threading.Lock()
    printed = 0

    def show(sample: zenoh.Sample) -> None:
        nonlocal printed
        try:
            msg = from_json(sample.payload.to_bytes(), FleetEvent if fleet else Event if events else Score)
        except WireError as e:
            print(f"ivm watch: refused a message on {sample.key_expr}: {e}", file=sys.stderr)
            return
        with lock:
            if done.is_set():
                return
            if as_json:
                print(msg.model_dump_json(), flush=True)
            elif fleet:
                if camera not in ("*", msg.camera):
                    return
                print(f"{msg.robot:>10s} {msg.camera:>10s} frame {msg.frame:6d}  score {msg.score:.4f}  rank "
                      f"{msg.rank}  event {msg.seq}  {msg.jpeg_bytes} B JPEG", flush=True)
            elif events:
                print(f"{msg.camera:>10s} frame {msg.seq:6d}  score {msg.score:.4f}  rank {msg.rank}  INTERESTING",
                      flush=True)
            else:
                star = "  *" if msg.interesting else ""
                print(f"{msg.camera:>10s} frame {msg.seq:6d}  raw {msg.raw:.4f}  score {msg.score:.4f}  "
                      f"rank {msg.rank:3d}/{msg.window}  {msg.latency_ms:7.1f} ms{star}", flush=True)
            printed += 1
            if count and printed >= count:
                done.set()

    with client_session(deploy, identity) as session:
        sec = deploy.security
        if sec is not None and (identity or sec.identity("client")) not in sec.viewers + sec.operators:
            # the router would drop the subscription without a word: say it now
            raise RemoteError(f"watch: identity {identity or sec.identity('client')!r} may not subscribe to scores "
                              "or events (only security.viewers and security.operators may)")
        key = keys.fleet("*", "event") if fleet else keys.event(camera) if events else keys.score(camera)
        sub = session.declare_subscriber(key, show)
        print(f"ivm watch: {key} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        cams = None if fleet else camera_states(session, keys, camera)
        try:
            done.wait(seconds)
        except KeyboardInterrupt:
            pass
        done.set()
        sub.undeclare()
        if cams is not None:
            cams.undeclare()
    return printed


def camera_states(session: zenoh.Session, keys: Keys, camera: str):
    """``ivm watch``'s camera lines on stderr (``ivm.camstate``): each camera's condition when first heard of
    (asked of the encoder at once where it answers), then as it changes: retrying and why, streaming again,
    ended.  Returns the subscriber."""
    seen, shown, lock = CameraWatch(), set(), threading.Lock()

    def said(data: bytes) -> None:
        try:
            st = from_json(data, CameraStatus)
        except WireError as e:
            print(f"ivm watch: refused a camera status: {e}", file=sys.stderr)
            return
        with lock:
            line = seen.update(st, time.monotonic())
            if line is None and st.camera not in shown:
                word, reason = condition(st.state, st.message)
                line = f"camera {st.camera}: {word}" + (f" ({reason})" if reason else "")
            shown.add(st.camera)
        if line:
            print(f"ivm watch: {line}", file=sys.stderr, flush=True)

    sub = session.declare_subscriber(keys.status(camera), lambda sample: said(sample.payload.to_bytes()))
    try:
        for _, data in get(session, keys.status(camera), timeout=2.0, all_replies=True):
            said(data)
    except RemoteError:
        pass  # no encoder answers yet (or, secure, only an operator may ask): its next status comes on the subscriber
    return sub
