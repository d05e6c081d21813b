"""The web view's gate: who may ask what, and from where (an ASGI middleware over every route).

* **Host**: a request whose ``Host`` is not one of the configured names is refused (DNS
  rebinding: a page of ``evil.example`` resolved to 127.0.0.1 still says ``Host: evil.example``).
* **Origin**: every state-changing request (any method but GET, HEAD, OPTIONS) must carry an
  ``Origin`` equal to this server's own (``scheme://Host``); a browser always sends it on a
  cross-site POST and a page cannot forge it.  A cross-site fetch of ``/api/`` (``Sec-Fetch-Site:
  cross-site``) is refused too.  Both hold with or without a login, on loopback as well.
* **Login** (with a users file, always in a secure deployment): people log in at ``/login`` with a
  password checked against its scrypt hash; the session is a random token in a cookie that is
  HttpOnly, SameSite=Strict and, over TLS, Secure (``__Host-`` prefixed).  Every route but the
  login page needs a session.  Guessing is throttled per account and per client address
  (:class:`Throttle`: after ``FREE_TRIES`` failures each try waits twice as long as the last, up to
  ``MAX_WAIT_S``; a throttled try is answered 429 without a password check).  An unknown user costs
  the same scrypt as a known one (a dummy hash), and scrypt runs in a small thread pool, never on
  the event loop.  Sessions are bounded per user (``SESSIONS_PER_USER``: that user's oldest goes)
  and in all (``MAX_SESSIONS``: a new login is refused, nobody else's session is dropped).
* **Role**: each user is mapped to an identity; an operator's may change the memory, a viewer's
  not: every state-changing request and every route of ``OPERATOR_GETS`` needs the operator role,
  unless its path is in ``VIEWER_MAY``.

A route added later is covered by all of it without a line of its own: the gate sits in front of
the whole app.  The users file (``ivm web-user FILE NAME --identity IDENTITY``) is JSON:
``{"users": {NAME: {"identity": ..., "hash": "scrypt$N$r$p$SALT$HASH"}}}``, mode 0600.
"""

from __future__ import annotations

import asyncio
import base64
import functools
import hashlib
import hmac
import ipaddress
import json
import secrets
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import parse_qs

from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.types import ASGIApp, Receive, Scope, Send

from shared.files import atomic_write_bytes
from shared.keys import check_name

SCRYPT = {"n": 2**14, "r": 8, "p": 1}  # 16 MiB and ~50 ms a try: the cost of every password guess
SESSION_S = 12 * 3600  # a login lasts this long
MAX_SESSIONS = 1000  # beyond, a new login is refused (nobody's session is dropped for it)
SESSIONS_PER_USER = 16  # beyond, that user's oldest session is dropped
FREE_TRIES = 5  # failed logins of an account (or from a client address) before the waits begin
FIRST_WAIT_S = 1.0  # the wait after the first failure beyond FREE_TRIES; each further one doubles it
MAX_WAIT_S = 300.0  # the longest wait: a locked-out operator is back within 5 minutes
FORGET_S = 3600.0  # a key with no try for this long starts afresh
THROTTLE_KEYS = 10_000  # accounts and addresses remembered; beyond, the one failed longest ago is forgotten
SCRYPT_THREADS = 2  # password checks at once (16 MiB each); more wait in the pool's queue, the pages do not
SAFE = frozenset({"GET", "HEAD", "OPTIONS"})
# reachable without a session (the Host and Origin checks still hold)
OPEN_PATHS = frozenset({"/login", "/static/style.css"})
OPERATOR_GETS = ("/api/memory/{}/snapshot",)  # reads that copy out the memory: operators only
VIEWER_MAY = ("/logout",)  # state-changing paths a viewer may use (``{}``: any one path segment)
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


def hash_password(password: str) -> str:
    """A scrypt hash with a random salt, as ``scrypt$N$r$p$SALT$HASH`` (base64)."""
    if len(password) < 8:
        raise ValueError("password: at least 8 characters")
    salt = secrets.token_bytes(16)
    digest = hashlib.scrypt(password.encode(), salt=salt, dklen=32, **SCRYPT)
    b64 = base64.b64encode
    return f"scrypt${SCRYPT['n']}${SCRYPT['r']}${SCRYPT['p']}${b64(salt).decode()}${b64(digest).decode()}"


def check_password(password: str, stored: str) -> bool:
    """Whether ``password`` matches a ``hash_password`` string (constant-time compare)."""
    try:
        kind, n, r, p, salt, digest = stored.split("$")
        if kind != "scrypt":
            return False
        got = hashlib.scrypt(password.encode(), salt=base64.b64decode(salt), n=int(n), r=int(r), p=int(p),
                             dklen=len(base64.b64decode(digest)))
    except (ValueError, TypeError):
        return False
    return hmac.compare_digest(got, base64.b64decode(digest))


@functools.cache
def dummy_hash() -> str:
    """A hash of a random password, with the same scrypt cost: an unknown user's login checks against it."""
    return hash_password(secrets.token_urlsafe(16))


class Throttle:
    """Failed logins per key (an account, a client address); pure, its clock injected.

    A try is allowed when the key's wait is over; an allowed try counts as a failure at once (so that
    tries sent together cannot all pass before the first fails) and :meth:`succeeded` forgets the key.
    After ``free`` failures the wait is ``first_s`` doubled for each further failure, at most ``max_s``,
    counted from the last try; a key not tried for ``forget_s`` starts afresh.  At most ``max_keys`` keys:
    beyond, the one tried longest ago is forgotten.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic, free: int = FREE_TRIES,
                 first_s: float = FIRST_WAIT_S, max_s: float = MAX_WAIT_S, max_keys: int = THROTTLE_KEYS,
                 forget_s: float = FORGET_S) -> None:
        self.clock, self.free, self.first_s, self.max_s, self.max_keys = clock, free, first_s, max_s, max_keys
        self.forget_s = forget_s
        self.failures: OrderedDict[str, tuple[int, float]] = OrderedDict()  # key -> (failures, last try)

    def wait(self, key: str) -> float:
        """Seconds until ``key`` may try again (0: now)."""
        n, last = self.failures.get(key, (0, 0.0))
        if n and self.clock() - last >= self.forget_s:
            del self.failures[key]
            return 0.0
        if n < self.free:
            return 0.0
        return max(0.0, last + min(self.max_s, self.first_s * 2 ** (n - self.free)) - self.clock())

    def attempt(self, *keys: str) -> float:
        """A try for all of ``keys``: 0 and counted as a failure of each, or the longest wait (nothing counted)."""
        wait = max(self.wait(k) for k in keys)
        if wait > 0:
            return wait
        now = self.clock()
        for k in keys:
            self.failures[k] = (self.failures.get(k, (0, 0.0))[0] + 1, now)
            self.failures.move_to_end(k)
        while len(self.failures) > self.max_keys:
            self.failures.popitem(last=False)
        return 0.0

    def succeeded(self, *keys: str) -> None:
        for k in keys:
            self.failures.pop(k, None)


@dataclass(frozen=True)
class User:
    """Who is asking: ``name`` None when the view has no login (plain, loopback); ``role`` operator or viewer."""

    name: str | None
    identity: str | None
    role: str


NOBODY = User(None, None, "operator")  # no users file: whoever reaches the port may act (the Origin check still holds)


def load_users(path: str | Path) -> dict[str, dict]:
    """The users file: name -> {"identity", "hash"}; ValueError in one line when it is not one."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        users = data["users"]
        for name, u in users.items():
            check_name(name, "user")
            check_name(u["identity"], "identity")
            if not str(u["hash"]).startswith("scrypt$"):
                raise ValueError(f"user {name!r}: not a scrypt hash")
    except FileNotFoundError:
        raise ValueError(f"web users file {path} is missing (make it with `ivm web-user {path} NAME "
                         "--identity viewer`)") from None
    except (ValueError, KeyError, TypeError, AttributeError) as e:
        raise ValueError(f"web users file {path}: not a users file of `ivm web-user` ({e})") from None
    return users


def set_user(path: str | Path, name: str, identity: str | None, password: str | None) -> None:
    """Add or change a user (``password`` hashed here), or remove it (``identity`` None); the file is 0600."""
    path = Path(path)
    users = load_users(path) if path.exists() else {}
    check_name(name, "user")
    if identity is None:
        if users.pop(name, None) is None:
            raise ValueError(f"user {name!r}: not in {path}")
    else:
        users[name] = {"identity": check_name(identity, "identity"), "hash": hash_password(password or "")}
    atomic_write_bytes(path, (json.dumps({"users": users}, indent=1, sort_keys=True) + "\n").encode(), private=True)


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def exposure_warnings(host: str, tls: bool, login: bool, names: Iterable[str]) -> list[str]:
    """The loud lines a view listening on ``host`` logs at start: beyond loopback without TLS (or a login)."""
    if is_loopback(host):
        return []
    out = []
    if not tls:
        out.append(plain_exposure(host, "HTTP", login, True,
                                  "use a secure deployment (HTTPS, login) or web.host: 127.0.0.1"))
    if not list(names):
        out.append("WARNING: web.names is empty: only requests to a loopback name are served")
    return out


def plain_exposure(host: str, protocol: str, login: bool, controls: bool, fix: str) -> str:
    """The loud line of a server listening on ``host`` beyond loopback over plain ``protocol`` (the web view's,
    the Foxglove server's); ``controls``: whether its clients may change the memory."""
    return (f"WARNING: listening on {host}, beyond loopback, over plain {protocol}" + ("" if login else " with no "
            "login") + ": anyone on the network reads the cameras" + ("" if login or not controls else " and may "
            "reset the memory") + f"; {fix}")


def host_names(bound: str, names: Iterable[str]) -> set[str]:
    """The names a request's Host may carry: the configured ones, loopback's, and the bound address."""
    out = {*LOOPBACK_NAMES, *(n.lower() for n in names)}
    if bound not in ("0.0.0.0", "::", ""):
        out.add(bound.lower())
    return out


def _hostname(host: str) -> str:
    """``Host`` without its port: ``[::1]:80`` -> ``::1``, ``a.b:80`` -> ``a.b``."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


class Sessions:
    """Logged-in sessions: a random token -> (user, expiry), in memory (a restart logs everyone out).

    Bounded without taking anyone's session away: a user's ``per_user``-th login drops that user's
    oldest session; with ``limit`` sessions open (expired ones dropped first) the login of a user who has
    one replaces that user's oldest, anyone else's is refused."""

    def __init__(self, clock: Callable[[], float] = time.monotonic, limit: int = MAX_SESSIONS,
                 per_user: int = SESSIONS_PER_USER) -> None:
        self.clock, self.limit, self.per_user = clock, limit, per_user
        self.by_token: dict[str, tuple[User, float]] = {}  # in the order opened

    def open(self, user: User) -> str | None:
        """A new session's token, or None when ``limit`` sessions of others are open."""
        now = self.clock()
        for t in [t for t, (_, end) in self.by_token.items() if end < now]:
            del self.by_token[t]
        own = [t for t, (u, _) in self.by_token.items() if u.name == user.name]
        full = len(self.by_token) >= self.limit
        for t in own[:max(int(full), len(own) - self.per_user + 1)]:  # full: this user's own oldest makes room
            del self.by_token[t]
        if len(self.by_token) >= self.limit:
            return None
        token = secrets.token_urlsafe(32)
        self.by_token[token] = (user, now + SESSION_S)
        return token

    def user(self, token: str | None) -> User | None:
        got = self.by_token.get(token or "")
        if got is None or got[1] < self.clock():
            self.by_token.pop(token or "", None)
            return None
        return got[0]

    def close(self, token: str | None) -> None:
        self.by_token.pop(token or "", None)


def _refuse(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


# Every answer: no script but the page's own file (an injected name could not run even if it reached markup), no
# framing, no plugin, no MIME sniffing.
POLICY = [(b"content-security-policy", b"default-src 'self'; script-src 'self'; object-src 'none'; base-uri 'none'; "
                                        b"frame-ancestors 'none'; form-action 'self'; img-src 'self' data: blob:"),
          (b"x-content-type-options", b"nosniff")]


class Gate:
    """The ASGI middleware in front of every route (see the module's docstring)."""

    def __init__(self, app: ASGIApp, *, names: set[str], tls: bool, users: dict[str, dict] | None,
                 role_of: Callable[[str], str], login_page: Callable[[str], str],
                 clock: Callable[[], float] = time.monotonic,
                 check: Callable[[str, str], bool] = check_password) -> None:
        self.app, self.names, self.tls, self.users = app, names, tls, users
        self.role_of, self.login_page, self.check_password = role_of, login_page, check
        self.sessions = Sessions(clock)
        self.throttle = Throttle(clock)
        self.pool = ThreadPoolExecutor(SCRYPT_THREADS, thread_name_prefix="scrypt")
        if users is not None:
            self.pool.submit(dummy_hash)  # made before the first login that needs it, off the event loop
        self.cookie = "__Host-ivm_session" if tls else "ivm_session"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def send_with_policy(message: dict) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *POLICY]}
            await send(message)

        await self._serve(scope, receive, send_with_policy)

    async def _serve(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive)
        response = self.check(request)
        if response is None and request.url.path in ("/login", "/logout") and request.method == "POST":
            response = await (self.login(request) if request.url.path == "/login" else self.logout(request))
        if response is None and request.url.path == "/login":
            response = HTMLResponse(self.login_page(""), headers={"Cache-Control": "no-store"})
        if response is not None:
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)

    def check(self, request: Request) -> Response | None:
        """A refusal, or None with ``request.state.user`` set."""
        host = request.headers.get("host", "")
        if _hostname(host) not in self.names:
            return _refuse(403, f"Host {host!r} is not a name of this server (web.names: "
                                f"{', '.join(sorted(self.names))})")
        scheme = "https" if self.tls else "http"
        path, method = request.url.path, request.method
        if method not in SAFE:
            origin = request.headers.get("origin")
            if origin != f"{scheme}://{host}":
                return _refuse(403, f"cross-site request refused: Origin {origin!r}, this server is "
                                    f"{scheme}://{host}")
        elif path.startswith("/api/") and request.headers.get("sec-fetch-site") in ("cross-site", "same-site"):
            return _refuse(403, "cross-site request refused (Sec-Fetch-Site)")
        if self.users is None:
            request.state.user = NOBODY
            return None
        if path in OPEN_PATHS:
            return None
        user = self.sessions.user(request.cookies.get(self.cookie))
        if user is None:
            if method in SAFE and not path.startswith("/api/"):
                return RedirectResponse("/login", status_code=303)
            return _refuse(401, "log in first (/login)")
        request.state.user = user
        operator_only = (method not in SAFE and not any(_matches(path, p) for p in VIEWER_MAY)) or any(
            _matches(path, p) for p in OPERATOR_GETS)
        if operator_only and user.role != "operator":
            return _refuse(403, f"user {user.name!r} ({user.identity}, a viewer) may not do this")
        return None

    async def login(self, request: Request) -> Response:
        form = parse_qs((await request.body()).decode("utf-8", "replace"))
        name, password = form.get("user", [""])[0], form.get("password", [""])[0]
        keys = (f"user:{name[:128]}", f"client:{request.client.host if request.client else ''}")
        wait = self.throttle.attempt(*keys)
        if wait > 0:
            return self._login_refused(429, f"too many failed logins: try again in {wait:.0f} s",
                                       {"Retry-After": str(max(1, round(wait)))})
        entry = (self.users or {}).get(name)
        ok = await asyncio.get_running_loop().run_in_executor(self.pool, self._check, password, entry)
        if entry is None or not ok:
            return self._login_refused(401, "wrong user or password")
        self.throttle.succeeded(*keys)
        token = self.sessions.open(User(name, entry["identity"], self.role_of(entry["identity"])))
        if token is None:
            return self._login_refused(503, f"{self.sessions.limit} sessions are open: log in later")
        response = RedirectResponse("/", status_code=303)
        response.set_cookie(self.cookie, token, max_age=SESSION_S, path="/", httponly=True,
                            secure=self.tls, samesite="strict")
        return response

    def _check(self, password: str, entry: dict | None) -> bool:
        """In the pool: the password against the user's hash, or, for a name that is not a user, the same work."""
        return self.check_password(password, entry["hash"] if entry is not None else dummy_hash())

    def _login_refused(self, status: int, message: str, headers: dict | None = None) -> Response:
        return HTMLResponse(self.login_page(message), status_code=status,
                            headers={"Cache-Control": "no-store", **(headers or {})})

    async def logout(self, request: Request) -> Response:
        self.sessions.close(request.cookies.get(self.cookie))
        response = RedirectResponse("/login", status_code=303)
        response.delete_cookie(self.cookie, path="/", httponly=True, secure=self.tls, samesite="strict")
        return response


def _matches(path: str, pattern: str) -> bool:
    """``/api/memory/main/snapshot`` matches ``/api/memory/{}/snapshot`` (``{}``: one path segment)."""
    a, b = path.split("/"), pattern.split("/")
    return len(a) == len(b) and all(q == "{}" or p == q for p, q in zip(a, b, strict=True))
