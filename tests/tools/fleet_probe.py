"""One Zenoh client of a secure router under a chosen identity, for the fleet's attack tests (tests/test_fleet.py).

    python tests/tools/fleet_probe.py CONFIG CERTS IDENTITY get KEY [PAYLOAD]     # one JSON line: replies or error
    python tests/tools/fleet_probe.py CONFIG CERTS IDENTITY uplink KEY ROBOT SEQ  # an UplinkEvent query; as get
    python tests/tools/fleet_probe.py CONFIG CERTS IDENTITY put KEY PAYLOAD       # then a round trip: {"done": true}
    python tests/tools/fleet_probe.py CONFIG CERTS IDENTITY serve KEY REPLY       # answers KEY until stdin closes
    python tests/tools/fleet_probe.py CONFIG CERTS IDENTITY sub KEY               # each sample, until stdin closes
    python tests/tools/fleet_probe.py CONFIG CERTS - batch JSON                   # one JSON line: {"results": [...]}

CONFIG is a deploy file with a ``security:`` section (its ``zenoh.connect`` is the router dialled), CERTS
the certificate folder (as ``IVM_CERTS``), IDENTITY the certificate used.  ``batch`` takes a JSON list of
``[IDENTITY, ACTION, KEY, ...]`` (``get``, ``uplink`` or ``put``), runs them at once, each in a session of its
own, and prints their results in order (one process and one wait for the refused ones, not one each).
``serve`` and ``sub`` print ``{"ready": true}`` once their declaration has reached the router, then one line
per query or sample; each line ``sync`` on stdin is answered ``{"synced": true}`` after a round trip through
the router, so that every sample the router forwarded before it has been printed.  The round trip is a liveliness
query of ``alive/**`` under the config's root, which every identity may make.
"""

from __future__ import annotations

import json
import sys
import threading
import time

from shared.config import load_deploy
from shared.keys import Keys
from shared.security import CERTS_ENV
from shared.transport import RemoteError, deploy_config, get, open_session
from shared.wire import UplinkEvent, encode

lock = threading.Lock()


def emit(**body: object) -> None:
    with lock:  # callbacks run on Zenoh's threads: one whole line at a time
        sys.stdout.write(json.dumps(body) + "\n")
        sys.stdout.flush()


def round_trip(session, keys: Keys) -> None:
    """A liveliness query through the router: messages sent (or forwarded) before it are past the router."""
    list(session.liveliness().get(f"{keys.root}/alive/**", timeout=10.0))


def shown(payload: bytes) -> str:
    """A small text payload whole (a state's JSON), else its first 64 bytes."""
    try:
        return payload.decode() if len(payload) < 8192 else payload[:64].decode("latin-1")
    except UnicodeDecodeError:
        return payload[:64].decode("latin-1")


def answers(session, key: str, payload: bytes | None, out=emit) -> None:
    try:
        replies = get(session, key, payload=payload, timeout=3.0, all_replies=True)
        out(replies=[[k, shown(v)] for k, v in replies], sizes=[len(v) for _, v in replies])
    except RemoteError as e:
        out(error=str(e).splitlines()[0], refused=type(e).__name__ == "NoReply")


def once(deploy, keys: Keys, identity: str, action: str, key: str, rest: list[str], out=emit) -> None:
    """A one-shot ``get``, ``uplink`` or ``put`` in a session of its own; its result to ``out``."""
    session = open_session(deploy_config(deploy, "client", identity=identity), identity)
    try:
        if action == "get":
            answers(session, key, rest[0].encode() if rest else None, out)
        elif action == "uplink":
            robot, seq = rest[0], int(rest[1])
            ev = UplinkEvent(robot=robot, seq=seq, camera="front", frame=seq, capture_time=time.time(),
                             queued_time=time.time(), score=9.0, rank=1)
            answers(session, key, encode(ev, b"\xff\xd8hostile"), out)
        elif action == "put":
            session.put(key, rest[0].encode())
            round_trip(session, keys)
            out(done=True)
        else:
            raise SystemExit(f"fleet_probe: unknown one-shot action {action!r}")
    finally:
        session.close()


def batch(deploy, keys: Keys, actions: list[list[str]]) -> None:
    results: list[dict] = [{} for _ in actions]
    threads = [threading.Thread(target=once, args=(deploy, keys, identity, action, key, rest),
                                kwargs={"out": lambda i=i, **body: results[i].update(body)})
               for i, (identity, action, key, *rest) in enumerate(actions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    emit(results=results)


def main() -> None:
    config, certs, identity, action, key, *rest = sys.argv[1:]
    deploy = load_deploy(config, environ={CERTS_ENV: certs})
    keys = Keys(deploy.robot, deploy.prefix)
    if action in ("get", "uplink", "put"):
        return once(deploy, keys, identity, action, key, rest)
    if action == "batch":
        return batch(deploy, keys, json.loads(key))
    session = open_session(deploy_config(deploy, "client", identity=identity), identity)
    held = []
    if action in ("serve", "sub"):
        if action == "serve":
            reply = rest[0].encode()

            def on_query(q) -> None:
                emit(query=str(q.key_expr))
                q.reply(q.key_expr, reply)
                q.drop()
            held.append(session.declare_queryable(key, on_query))
        else:
            held.append(session.declare_subscriber(key, lambda s: emit(sample=str(s.key_expr),
                                                                         payload=s.payload.to_bytes()[:64].decode(
                                                                             "latin-1"))))
        round_trip(session, keys)
        emit(ready=True)
        for line in sys.stdin:
            if line.strip() == "sync":
                round_trip(session, keys)
                emit(synced=True)
        for h in held:
            h.undeclare()
    else:
        raise SystemExit(f"fleet_probe: unknown action {action!r}")
    session.close()


if __name__ == "__main__":
    main()
