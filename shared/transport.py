"""Zenoh plumbing shared by the services: session config, liveliness, safe query handling.

Only the services and the CLI import this; the pure cores (memory, models, ranking) never do.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import zenoh

from .config import DeployConfig, ZenohSettings
from .keys import Keys
from .security import check_endpoints, zenoh_entries
from .wire import PROTOCOL_VERSION, Msg, WireError, error_body, error_text, to_json

JSON = zenoh.Encoding.APPLICATION_JSON
FRAMED = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(f"ivm/{PROTOCOL_VERSION}")


def zenoh_config(z: ZenohSettings, listen: list[str] | None = None) -> zenoh.Config:
    """A zenoh.Config from the settings; multicast scouting off unless asked, listen explicit.

    With ``config_file`` the file is used as written: ivm's mode, endpoints and scouting are applied
    only where they were set explicitly (in the deploy file, the environment or a flag) or, for
    ``listen``, passed by the caller.  ``cfg`` (``KEY:VALUE``, JSON5 values) is applied last.
    """
    if z.config_file:
        try:
            conf = zenoh.Config.from_file(z.config_file)
        except zenoh.ZError as e:
            raise RuntimeError(f"Zenoh config {z.config_file}: {str(e).split(' at /')[0].strip()}") from None
        given = z.model_fields_set
    else:
        conf, given = zenoh.Config(), {"mode", "multicast_scouting", "listen", "connect"}
    if "mode" in given:
        conf.insert_json5("mode", json.dumps(z.mode))
    if "multicast_scouting" in given:
        conf.insert_json5("scouting/multicast/enabled", json.dumps(z.multicast_scouting))
    if listen is not None or "listen" in given:
        conf.insert_json5("listen/endpoints", json.dumps(z.listen if listen is None else listen))
    if "connect" in given:
        conf.insert_json5("connect/endpoints", json.dumps(z.connect))
    if z.lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", json.dumps(z.lease_ms))
    if z.shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(z.shared_memory))
    if z.reconnect_ms is not None:
        conf.insert_json5("connect/retry", json.dumps({"period_init_ms": min(250, z.reconnect_ms),
                                                       "period_max_ms": z.reconnect_ms,
                                                       "period_increase_factor": 2}))
    for item in z.cfg:
        key, _, value = item.partition(":")
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as e:
            raise RuntimeError(f"Zenoh --cfg {item!r}: {str(e).split(' at /')[0].strip()}") from None
    return conf


# the largest message each service takes, enforced by Zenoh before it allocates (larger ones are dropped):
# the scorer only takes JSON (at most wire.MAX_JSON); the encoder camera images (a 4K RGB frame is 25 MB)
MAX_MESSAGE = {"scorer": 16 << 20, "encoder": 128 << 20, "ros2": 16 << 20}  # ros2: JSON scores, previews


def deploy_config(deploy: DeployConfig, role: str, listen: list[str] | None = None,
                  identity: str | None = None) -> zenoh.Config:
    """The Zenoh config of one process of a deployment; a secure one adds TLS, auth and (router) ACL.

    ``role`` is router, memory, scorer, encoder, up or client; ``identity`` overrides the role's.
    """
    z = deploy.zenoh
    if role == "router":  # in a fleet, joined to the other routers (router-to-router routing)
        z = z.model_copy(update={"mode": "router", "connect": list(deploy.fleet.connect)})
    conf = zenoh_config(z, listen)
    if role in MAX_MESSAGE:
        conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE[role]))
    if z.mode == "client" and role not in ("router", "client") and deploy.security is None:
        # a service started beside its router (ivm up, systemd) may open first: it waits, as a secure one does
        conf.insert_json5("connect/timeout_ms", str(z.wait_for_router_ms))
    if deploy.security is not None:
        if role == "router":
            check_endpoints(z.listen if listen is None else listen, "router")
        for key, value in zenoh_entries(deploy.security, Keys(deploy.robot, deploy.prefix), role, identity,
                                        z.wait_for_router_ms).items():
            conf.insert_json5(key, json.dumps(value))
    elif identity:
        raise ValueError(f"identity {identity!r}: only a secure deployment has identities (a config with security:, "
                         "e.g. deploy/secure/local.yaml)")
    return conf


class Stopped(Exception):
    """SIGTERM / SIGINT (a :class:`StopFlag`) came while a service still waited for its router."""


def open_session(conf: zenoh.Config, what: str = "ivm", stop: StopFlag | None = None) -> zenoh.Session:
    """zenoh.open, with its error (a port in use, a bad endpoint, a refused TLS) as one line.

    With ``stop``, the open runs in a thread and :class:`Stopped` is raised as soon as ``stop`` is set: a
    service waits up to ``connect/timeout_ms`` (30 s) for its router inside zenoh.open, where Python runs no
    signal handler, so a SIGTERM would otherwise wait that long (``ivm up`` stopping, systemd, a supervisor)."""
    if stop is None:
        return _open(conf, what)
    box: list[zenoh.Session | Exception] = []

    def run() -> None:
        try:
            box.append(_open(conf, what))
        except Exception as e:  # noqa: BLE001 - raised again in the caller's thread
            box.append(e)
    opener = threading.Thread(target=run, name=f"{what} open", daemon=True)
    opener.start()
    while opener.is_alive():
        if stop.wait(0.05):  # the session, were it to open later, goes with the process
            raise Stopped(f"{what}: stopped while waiting for the router")
    if isinstance(box[0], Exception):
        raise box[0]
    return box[0]


def _open(conf: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        text = str(e).split(" at /")[0].strip()
        raise RuntimeError(f"{what}: cannot open the Zenoh session: {text}") from None


def log(service: str, message: str) -> None:
    """One line on stderr, prefixed by the service name and time."""
    print(f"{time.strftime('%H:%M:%S')} ivm {service}: {message}", file=sys.stderr, flush=True)


def instance_id(service: str, name: str = "") -> str:
    host = socket.gethostname().split(".")[0].replace(" ", "-") or "host"
    return f"{name or service}-{host}-{os.getpid()}"


class StopFlag:
    """Set by SIGTERM / SIGINT (or by code); services poll or wait on it."""

    def __init__(self) -> None:
        self.event = threading.Event()

    @classmethod
    def given(cls, stop: StopFlag | None) -> StopFlag:
        """The caller's flag, set or not (an unset one is falsy: never ``stop or ...``), else a new one set by
        SIGTERM / SIGINT."""
        return stop if stop is not None else cls().install()

    def install(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: self.event.set())
        return self

    def wait(self, seconds: float) -> bool:
        return self.event.wait(seconds)

    def set(self) -> None:
        self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()


@contextmanager
def service_session(deploy: DeployConfig, service: str, ident: str | list[str] = "",
                    stop: StopFlag | None = None) -> Iterator[tuple[zenoh.Session, Keys]]:
    """Open the session, declare ``alive/<service>/<id>`` (one token per id of a list) and yield (session, keys).
    :class:`Stopped` when ``stop`` is set before the router answered."""
    keys = Keys(deploy.robot, deploy.prefix)
    idents = ident if isinstance(ident, list) else [ident or instance_id(service)]
    with open_session(deploy_config(deploy, service), service, stop) as session:
        tokens = [session.liveliness().declare_token(keys.alive(service, i)) for i in idents]
        try:
            yield session, keys
        finally:
            for token in tokens:
                token.undeclare()


def reply_error(query: zenoh.Query, message: str) -> None:
    try:
        query.reply_err(error_body(message), encoding=JSON)
    except Exception:  # noqa: BLE001 - the caller may be gone; nothing else to do
        pass


def reply_json(query: zenoh.Query, key: str, msg: Msg) -> None:
    query.reply(key, to_json(msg), encoding=JSON)


def guarded(service: str, handler: Callable[[zenoh.Query], None]) -> Callable[[zenoh.Query], None]:
    """Wrap a queryable handler: any exception becomes an error reply, the query is always dropped."""
    def run(query: zenoh.Query) -> None:
        try:
            handler(query)
        except (WireError, ValueError, OSError) as e:
            log(service, f"refused {query.key_expr}: {e}")
            reply_error(query, str(e).splitlines()[0] if str(e) else type(e).__name__)
        except Exception as e:  # noqa: BLE001 - never let Zenoh swallow it and leave the caller waiting
            log(service, f"error answering {query.key_expr}: {type(e).__name__}: {e}")
            reply_error(query, f"internal error: {type(e).__name__}: {e}")
        finally:
            query.drop()
    return run


def payload_bytes(payload: zenoh.ZBytes, limit: int, what: str) -> bytes:
    """The payload's bytes, or WireError when it is longer than ``limit`` (refused before it is copied;
    the memory a large one took is handed back to the system)."""
    n = len(payload)
    if n > limit:
        threading.Timer(0.2, trim_heap).start()  # once the sample (and its buffer) is gone
        raise WireError(f"{what}: {n} bytes, more than such a message may have ({limit})")
    return payload.to_bytes()


def trim_heap() -> None:
    """Give freed heap memory back to the system (glibc keeps it otherwise): after large refused payloads."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def query_payload(query: zenoh.Query) -> bytes:
    return query.payload.to_bytes() if query.payload is not None else b""


class RemoteError(RuntimeError):
    """A service answered with an error, or nobody answered."""


class NoReply(RemoteError):
    """Nobody answered: no service, or (in a secure deployment) the router's access control refused the query."""


def get(session: zenoh.Session, key: str, payload: bytes | None = None, timeout: float = 10.0,
        all_replies: bool = False) -> list[tuple[str, bytes]]:
    """Query and return [(key, payload)]; an error reply or no reply raises RemoteError."""
    kw = dict(timeout=timeout)
    if payload is not None:
        kw["payload"] = payload
    if all_replies:
        kw["consolidation"] = zenoh.ConsolidationMode.NONE
        kw["target"] = zenoh.QueryTarget.ALL
    out, errors = [], []
    for reply in session.get(key, **kw):
        if reply.ok is not None:
            out.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        else:
            errors.append(error_text(reply.err.payload.to_bytes()))
    if errors and not out:
        raise RemoteError(f"{key}: {errors[0]}")
    if not out:
        raise NoReply(f"{key}: no service answered (is it running and reachable?)")
    return out


def ask_at_start(session: zenoh.Session, key: str, payload: bytes | None, stop: StopFlag, tries: int = 4,
                 timeout: float = 3.0) -> list[tuple[str, bytes]]:
    """Every service's answer to ``key`` ([] when none answers after ``tries``): a session just opened may not
    see the queryables yet, so no answer is asked again, half a second later, until ``stop``."""
    for _ in range(tries):
        try:
            return get(session, key, payload, timeout=timeout, all_replies=True)
        except RemoteError:
            if stop.wait(0.5):
                break
    return []
