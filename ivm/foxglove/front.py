"""The Foxglove server's front door: the port Foxglove clients reach, in front of foxglove-sdk's own server.

foxglove-sdk 0.30's server accepts only the subprotocol name ``foxglove.sdk.v1`` (Lichtblick and
older Foxglove Studio offer ``foxglove.websocket.v1`` and are answered 400), takes any ``Origin``
(a page of any site open in a browser may read the cameras) and logs a refused handshake as
"handshake failed" only.  This front, a ``websockets`` server, answers the handshake itself:

* the ``Origin``: none (a client that is not a browser page) or one of ``foxglove.origins``;
  any other is refused 403 (a page of another site, a DNS-rebinding page: theirs is their own);
* the subprotocol: ``foxglove.sdk.v1`` or ``foxglove.websocket.v1`` (the same messages, two names);
* every refused handshake is one log line: who, what they offered, and why.

Each accepted client gets its own connection to the SDK's server, which listens on loopback with
a certificate made for this run only (``wss://``, trusted by this front alone: a browser page that
finds that port cannot complete its TLS handshake), and the two are relayed message for message.
The front reads the SDK at once and keeps each client's own queue, as the SDK does (:class:`Outbox`):
at most ``foxglove.backlog`` message data, a slow client losing its oldest (a relay that merely
stopped reading would leave the SDK's drops behind megabytes of socket buffers: late, not lost);
a client whose control messages (advertise, ...) pile up beyond that is disconnected.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import ipaddress
import ssl
import threading
from collections import deque
from collections.abc import Callable, Iterable

from websockets.asyncio.client import connect
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")  # foxglove-sdk's name first, then the protocol's
UPSTREAM = "foxglove.sdk.v1"  # the only name foxglove-sdk's server accepts
MAX_CLIENT_MESSAGE = 1 << 20  # a client sends subscriptions: small
MESSAGE_DATA = 0x01  # the server's binary opcode of a channel's message: what a slow client may lose


class Outbox:
    """One client's queue (pure): message data beyond ``backlog`` drops the oldest message data; control
    messages (text, and binary other than message data) are never dropped, and :meth:`put` is False when more
    than ``backlog`` of them wait (the client is to be disconnected)."""

    def __init__(self, backlog: int) -> None:
        self.backlog = backlog
        self.items: deque[str | bytes] = deque()
        self.data = 0  # message data waiting
        self.dropped = 0

    @staticmethod
    def is_data(message: str | bytes) -> bool:
        return isinstance(message, bytes) and message[:1] == bytes([MESSAGE_DATA])

    def put(self, message: str | bytes) -> bool:
        self.items.append(message)
        if self.is_data(message):
            self.data += 1
            if self.data > self.backlog:
                oldest = next(i for i, m in enumerate(self.items) if self.is_data(m))
                del self.items[oldest]
                self.data -= 1
                self.dropped += 1
        return len(self.items) - self.data <= self.backlog

    def get(self) -> str | bytes | None:
        if not self.items:
            return None
        message = self.items.popleft()
        self.data -= self.is_data(message)
        return message


def handshake_refusal(origin: str | None, offered: list[str], origins: Iterable[str]) -> tuple[int, str] | None:
    """Why a handshake is refused, as (HTTP status, one line), or None when it may go on (pure).

    ``origin``: the request's ``Origin`` (None: sent none, a client that is not a browser page);
    ``offered``: the subprotocols it offers; ``origins``: the browser origins allowed."""
    allowed = list(origins)
    if origin is not None and origin not in allowed:
        return 403, (f"Origin {origin!r} is not allowed (foxglove.origins: {', '.join(allowed) or 'none'}; "
                     "a client that is not a browser page sends none)")
    if not set(offered) & set(SUBPROTOCOLS):
        return 400, (f"subprotocols offered: {', '.join(offered) or 'none'}; this server speaks "
                     f"{' or '.join(SUBPROTOCOLS)}")
    return None


def choose_subprotocol(offered: list[str]) -> str | None:
    """The subprotocol answered: the first of ours that the client offers."""
    return next((p for p in SUBPROTOCOLS if p in offered), None)


def offered_subprotocols(request: Request) -> list[str]:
    return [p.strip() for h in request.headers.get_all("Sec-WebSocket-Protocol") for p in h.split(",") if p.strip()]


def throwaway_tls() -> tuple[bytes, bytes]:
    """A self-signed certificate for 127.0.0.1 and its key (PEM, PKCS#8), made now and kept in memory only."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "ivm foxglove (this run)")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=3650))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    pem = cert.public_bytes(serialization.Encoding.PEM)
    return pem, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                  serialization.NoEncryption())


class Front:
    """The front server on ``host:port``, relaying to the SDK's server on ``wss://127.0.0.1:upstream_port``.

    ``cert``: the SDK server's certificate (PEM), the only one trusted for it; ``log``: one line a call.
    Runs its own event loop in a thread: :meth:`start` returns once it listens, :meth:`stop` closes it."""

    def __init__(self, host: str, port: int, upstream_port: int, cert: bytes, origins: Iterable[str],
                 log: Callable[[str], None], backlog: int = 64) -> None:
        self.host, self.port, self.upstream_port, self.backlog = host, port, upstream_port, backlog
        self.origins, self.log = list(origins), log
        self.upstream_tls = ssl.create_default_context(cadata=cert.decode())
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True, name="foxglove-front")
        self.server: Server | None = None
        self.port_bound = 0
        self.refused = 0
        self.clients = 0

    def start(self) -> int:
        """Listen (OSError if it cannot) and return the port."""
        self.thread.start()
        self.server = asyncio.run_coroutine_threadsafe(self._serve(), self.loop).result(30)
        self.port_bound = self.server.sockets[0].getsockname()[1]
        return self.port_bound

    async def _serve(self) -> Server:
        return await serve(self._relay, self.host, self.port, process_request=self._check,
                           process_response=self._answered, select_subprotocol=lambda _c, offered:
                           choose_subprotocol(list(offered)), max_size=MAX_CLIENT_MESSAGE, ping_interval=None,
                           compression=None)

    def stop(self) -> None:
        if self.server is not None:
            async def close() -> None:
                self.server.close()
                await self.server.wait_closed()
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)

    # ------------------------------------------------------------------ the handshake
    def _check(self, connection: ServerConnection, request: Request) -> Response | None:
        why = handshake_refusal(request.headers.get("Origin"), offered_subprotocols(request), self.origins)
        return None if why is None else connection.respond(why[0], why[1] + "\n")

    def _answered(self, connection: ServerConnection, request: Request, response: Response) -> None:
        """One line for every handshake refused, ours or the websockets library's (not a WebSocket request, ...)."""
        if response.status_code != 101:
            self.refused += 1
            peer = connection.remote_address
            reason = response.body.decode("utf-8", "replace").strip().splitlines()
            self.log(f"refused a client at {peer[0]}:{peer[1]} (HTTP {response.status_code}, {request.path}): "
                     f"{reason[0] if reason else response.reason_phrase}")

    # ------------------------------------------------------------------ the relay
    async def _relay(self, client: ServerConnection) -> None:
        try:
            upstream = await connect(f"wss://127.0.0.1:{self.upstream_port}/", ssl=self.upstream_tls,
                                     subprotocols=[UPSTREAM], max_size=None, ping_interval=None, compression=None,
                                     open_timeout=10, proxy=None)
        except Exception as e:  # noqa: BLE001 - the SDK's server is gone or refuses (OSError, a timeout, ...)
            self.log(f"a client at {client.remote_address[0]}: the SDK's server did not answer "
                     f"({type(e).__name__}: {e}); closing it")
            await client.close(1011, "the server is not ready")
            return
        self.clients += 1
        outbox, ready = Outbox(self.backlog), asyncio.Event()
        async with upstream:
            tasks = [asyncio.ensure_future(t) for t in (self._take(upstream, client, outbox, ready),
                                                        _deliver(outbox, ready, client), _pump(client, upstream))]
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for task in tasks:
                task.cancel()
            await client.close()
        self.clients -= 1

    async def _take(self, upstream, client: ServerConnection, outbox: Outbox, ready: asyncio.Event) -> None:
        """The SDK's messages for ``client``, read as they come, into its outbox."""
        with contextlib.suppress(ConnectionClosed, asyncio.CancelledError):
            async for message in upstream:
                if not outbox.put(message):
                    self.log(f"a client at {client.remote_address[0]}: more than {self.backlog} control messages "
                             "wait for it (it does not read); disconnected")
                    await client.close(1008, "too slow")
                    return
                ready.set()


async def _deliver(outbox: Outbox, ready: asyncio.Event, client: ServerConnection) -> None:
    """The outbox to the client, each message sent (its buffer drained) before the next is taken."""
    with contextlib.suppress(ConnectionClosed, asyncio.CancelledError):
        while True:
            message = outbox.get()
            if message is None:
                ready.clear()
                await ready.wait()
                continue
            await client.send(message)


async def _pump(source, sink) -> None:
    """Every message of ``source`` to ``sink``, each sent before the next is read (a client's: subscriptions)."""
    with contextlib.suppress(ConnectionClosed, asyncio.CancelledError):
        async for message in source:
            await sink.send(message)
