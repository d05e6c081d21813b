"""``ivm web``: the live web view, a Starlette app served by uvicorn that subscribes over Zenoh.

Inputs (Zenoh, as a client under the server's identity): ``camera/*/score``, ``camera/*/status``,
``camera/*/preview`` (a ring of the newest few: a slow server drops previews, never the
pipeline) and ``memory/*/state`` (polled once a second).  The state lives in
:class:`ivm.web.state.WebState`; this module only moves bytes.

HTTP: ``/`` the page (static files of ``ivm/web/static/``, no CDN), ``/api/events`` server-sent
events (a bounded queue per browser: a slow one loses events, the latest frame is fetched
when it is ready), ``GET /api/state`` (memory states), ``GET /api/cameras``, ``/api/gallery``,
``/api/timeline/{camera}``, ``/api/frame/{camera}.jpg``, ``/api/thumb/{id}.jpg``, at a base station
``/api/fleet/{robot}/{seq}.jpg`` (a robot's event as the base stored it, its map over it), and the
controls ``POST /api/memory/{name}/reset``, ``POST /api/memory/{name}/rates``,
``GET /api/memory/{name}/snapshot``, done with the server's identity: in a secure deployment
the router refuses them unless it is an operator, and the page says so.

Every route sits behind :class:`ivm.web.auth.Gate` (Host and Origin checks; with a users file, a
login and each user's role): a route added here is covered without a line of its own.  In a
secure deployment the view is served over HTTPS (``DIR/https/``) and needs a users file.
"""

from __future__ import annotations

import asyncio
import contextlib
import html
import json
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import zenoh
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from shared.config import DeployConfig
from shared.keys import Keys, check_name
from shared.overlay import compose
from shared.transport import NoReply, RemoteError, get, instance_id, log
from shared.wire import (
    CameraStatus,
    Event,
    FeedbackRequest,
    FleetEvents,
    FleetPictureRequest,
    MemoryState,
    Preview,
    RatesRequest,
    ResetRequest,
    Score,
    WireError,
    decode,
    from_json,
    to_json,
)

from ..remote import client_session, refused
from .auth import NOBODY, Gate, User, exposure_warnings, host_names, load_users
from .state import WebState

SERVICE = "web"
STATIC = Path(__file__).parent / "static"
CLIENT_QUEUE = 256  # events waiting per browser; beyond, they are dropped for that browser
PREVIEW_RING = 8  # previews waiting in the server; beyond, the oldest are dropped
POLL_S = 1.0  # memory state poll period
KEEPALIVE_S = 15.0


class WebService:
    """The Zenoh side: subscriptions, the memory poll, the controls, and the fan-out to browsers."""

    def __init__(self, deploy: DeployConfig, identity: str | None = None) -> None:
        self.deploy, self.identity = deploy, identity
        self.keys = Keys(deploy.robot, deploy.prefix)
        self.state = WebState(deploy.web.timeline, deploy.web.gallery, deploy.settings.top_separation,
                              deploy.web.gallery_min_score, deploy.web.map_range, deploy.robot)
        self.stop = threading.Event()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[asyncio.Queue] = set()
        self.dropped_events = 0
        self.session: zenoh.Session | None = None
        self._undeclare: list = []
        self._threads: list[threading.Thread] = []
        self.fleet_maps: OrderedDict[tuple[str, int], list | None] = OrderedDict()  # the listed events' maps
        self.fleet_pictures: OrderedDict[tuple[str, int], bytes] = OrderedDict()  # composed, the newest few

    @property
    def who(self) -> str | None:
        sec = self.deploy.security
        return None if sec is None else (self.identity or sec.identity("web"))

    def info(self, user: User = NOBODY) -> dict:
        """What the page shows of who it is; ``operator``: whether it shows the controls (the user's role, and
        in a secure deployment the server's identity too)."""
        sec = self.deploy.security
        return {"robot": self.deploy.robot, "identity": self.who, "secure": sec is not None,
                "user": user.name, "role": user.role,
                "operator": user.role == "operator" and (sec is None or self.who in sec.operators),
                "memories": [m.name for m in self.deploy.memories],
                "fleet": self.deploy.robot == self.deploy.fleet.base,  # a base station's page: its fleet's events
                "map_range": list(self.deploy.web.map_range), "floor": self.deploy.settings.interest_floor}

    def role_of(self, identity: str) -> str:
        """A user's role from the identity the users file maps it to."""
        sec = self.deploy.security
        return "operator" if identity in (sec.operators if sec is not None else ["operator"]) else "viewer"

    def users_file(self) -> str | None:
        """The users file: ``web.users``; in a secure deployment by default ``DIR/https/users.json``."""
        sec, users = self.deploy.security, self.deploy.web.users
        return users or (None if sec is None else str(sec.folder() / "https" / "users.json"))

    # ------------------------------------------------------------------ Zenoh
    def start(self) -> None:
        self.session = client_session(self.deploy, self.identity, role=SERVICE)  # a missing certificate: here
        sec = self.deploy.security
        if sec is not None and self.who not in sec.viewers + sec.operators:
            self.session.close()
            raise ValueError(f"identity {self.who!r} may not subscribe to scores or previews (only security.viewers "
                             "and security.operators may)")
        s, k = self.session, self.keys
        self._undeclare = [
            s.liveliness().declare_token(k.alive(SERVICE, instance_id(SERVICE))),
            s.declare_subscriber(k.score("*"), self._on(Score, lambda m, now: self.state.add_score(m, now))),
            s.declare_subscriber(k.status("*"), self._on(CameraStatus, lambda m, now: self.state.add_status(m))),
            s.declare_subscriber(k.event("*"), self._on(Event, lambda m, now: self.state.add_event(m))),
        ]
        previews = s.declare_subscriber(k.preview("*"), zenoh.handlers.RingChannel(PREVIEW_RING))
        self._undeclare.append(previews)
        self._threads = [threading.Thread(target=self._preview_loop, args=(previews,), daemon=True, name="previews"),
                         threading.Thread(target=self._poll_loop, daemon=True, name="memory-poll")]
        for t in self._threads:
            t.start()

    def close(self) -> None:
        self.stop.set()
        for t in self._threads:
            t.join(timeout=5)
        for d in self._undeclare:
            d.undeclare()
        if self.session is not None:
            self.session.close()

    def _on(self, model, handle):
        def callback(sample: zenoh.Sample) -> None:
            try:
                msg = from_json(sample.payload.to_bytes(), model)
                if msg.camera != self.keys.camera_of(str(sample.key_expr)):
                    raise WireError(f"camera {msg.camera!r} does not match the key")
                self.push(handle(msg, time.time()))
            except (WireError, ValueError) as e:
                log(SERVICE, f"refused a publication on {sample.key_expr}: {e}")
            except Exception as e:  # noqa: BLE001 - keep serving the other messages
                log(SERVICE, f"error on {sample.key_expr}: {type(e).__name__}: {e}")
        return callback

    def _preview_loop(self, sub) -> None:
        while not self.stop.is_set():
            sample = sub.try_recv()
            if sample is None:
                self.stop.wait(0.02)
                continue
            try:
                msg, body = decode(sample.payload.to_bytes(), Preview)
                if msg.camera != self.keys.camera_of(str(sample.key_expr)) or body is None:
                    raise WireError(f"camera {msg.camera!r} does not match the key, or no JPEG")
                self.push(self.state.add_preview(msg, body.tobytes(), time.time()))
            except (WireError, ValueError) as e:
                log(SERVICE, f"refused a preview on {sample.key_expr}: {e}")
            except Exception as e:  # noqa: BLE001 - keep showing the other previews
                log(SERVICE, f"error on {sample.key_expr}: {type(e).__name__}: {e}")

    def _poll_loop(self) -> None:
        while not self.stop.wait(POLL_S):
            try:
                replies = get(self.session, self.keys.memory("*", "state"), timeout=2.0, all_replies=True)
                states = [from_json(data, MemoryState) for _, data in replies]
                self.push(self.state.set_memories(states, time.time()))
            except RemoteError:
                pass  # no memory (yet): the panel says when it last heard of one
            except Exception as e:  # noqa: BLE001 - keep polling
                log(SERVICE, f"memory state poll: {type(e).__name__}: {e}")

    # ------------------------------------------------------------------ browsers
    def push(self, events: list[dict]) -> None:
        """From any thread: hand events to every browser's queue (dropped for a browser that is behind)."""
        if events and self.loop is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self._fan_out, events)

    def _fan_out(self, events: list[dict]) -> None:
        for q in self.clients:
            for e in events:
                try:
                    q.put_nowait(e)
                except asyncio.QueueFull:
                    self.dropped_events += 1

    async def events(self, request: Request) -> AsyncIterator[str]:
        q: asyncio.Queue = asyncio.Queue(CLIENT_QUEUE)
        self.clients.add(q)
        try:
            yield _sse({**self.state.snapshot(), "info": self.info(getattr(request.state, "user", NOBODY))})
            while not self.stop.is_set():
                try:
                    e = await asyncio.wait_for(q.get(), KEEPALIVE_S)
                except asyncio.TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                yield _sse(e)
        finally:
            self.clients.discard(q)

    # ------------------------------------------------------------------ controls
    def control(self, name: str, op: str, payload: bytes | None) -> bytes:
        """A memory operation with the server's identity; the reply's bytes, or RemoteError in one line."""
        check_name(name, "memory")
        try:
            [(_, data)] = get(self.session, self.keys.memory(name, op), payload=payload, timeout=30.0)[:1]
        except NoReply as e:
            raise refused(self.deploy, self.who, f"memory {op} of {name!r}", e) from None
        return data


    def feedback(self, body: bytes) -> tuple[FeedbackRequest, bytes]:
        """The operator's word on a frame, to the memory that serves its camera: (the request, the reply's bytes)."""
        sec = self.deploy.security
        req = from_json(json.dumps({"kind": "feedback", **_object(body, {"camera", "seq", "interesting"})}).encode(),
                        FeedbackRequest)
        if sec is not None and self.who not in sec.operators:
            raise PermissionError(f"feedback: refused: identity {self.who!r} is a viewer; only "
                                  f"{', '.join(sec.operators)} may teach the memory")
        check_name(req.camera, "camera")
        mem = next((m.name for m in self.deploy.memories if m.serves(req.camera)), None)
        if mem is None:
            raise ValueError(f"feedback: no memory serves camera {req.camera!r}")
        return req, self.control(mem, "feedback", to_json(req))


FLEET_MAPS, FLEET_PICTURES = 4096, 256  # events' maps remembered, composed pictures cached (about 20 kB each)


def fleet_events(svc: WebService, robot: str) -> dict:
    """``GET /api/events?robot=R`` (R or '*'): the events the fleet's base station (``fleet.base``) stored."""
    if robot != "*":
        check_name(robot, "robot")
    key = Keys(svc.deploy.fleet.base, svc.deploy.prefix).fleet(robot, "events")
    [(_, data)] = get(svc.session, key, timeout=10.0)[:1]
    events = from_json(data, FleetEvents).events
    for e in events:  # a picture is composed with its event's map
        svc.fleet_maps[(e.robot, e.seq)] = e.map
        svc.fleet_maps.move_to_end((e.robot, e.seq))
    while len(svc.fleet_maps) > FLEET_MAPS:
        svc.fleet_maps.popitem(last=False)
    return json.loads(FleetEvents(events=events).model_dump_json())


def fleet_picture(svc: WebService, robot: str, seq: int) -> bytes:
    """``GET /api/fleet/R/N.jpg``: robot R's event N as the base stored it, its novelty map over it (the page's
    colour scale); RemoteError when the base has none, KeyError for an event not listed yet."""
    check_name(robot, "robot")
    if (robot, seq) in svc.fleet_pictures:
        return svc.fleet_pictures[(robot, seq)]
    nmap = svc.fleet_maps[(robot, seq)]
    key = Keys(svc.deploy.fleet.base, svc.deploy.prefix).fleet(robot, "events")
    [(_, jpeg)] = get(svc.session, key, payload=to_json(FleetPictureRequest(seq=seq)), timeout=10.0)[:1]
    try:
        out = compose(jpeg, nmap, tuple(svc.deploy.web.map_range))
    except ValueError:
        out = compose(jpeg, None)  # a bad map: the picture alone (a bad JPEG: ValueError to the caller)
    svc.fleet_pictures[(robot, seq)] = out
    while len(svc.fleet_pictures) > FLEET_PICTURES:
        svc.fleet_pictures.popitem(last=False)
    return out


def legend(vrange: tuple[float, float], width: int = 320, height: int = 24) -> bytes:
    """The page's colour legend: a grey bar under a map rising from ``lo`` (left) to ``hi`` (right), composed as
    every preview is (``shared.overlay.compose``), so that its colours are those of the frames."""
    bar = cv2.imencode(".jpg", np.full((height, width, 3), 110, np.uint8))[1].tobytes()
    return compose(bar, [list(np.linspace(vrange[0], vrange[1], 64))], vrange)


def plain(message: str) -> str:
    """A service's error in the page's words: its first line without the Zenoh keys and operation names it
    starts with (``ivm/r/memory/main/feedback: feedback: frame 3 ...`` -> ``frame 3 ...``)."""
    text = message.splitlines()[0] if message else ""
    while True:
        head, sep, rest = text.partition(": ")
        if not sep or " " in head or not ("/" in head or head in ("feedback", "reset", "rates", "snapshot")):
            return text
        text = rest


def _sse(event: dict) -> str:
    return f"event: {event['type']}\ndata: {json.dumps(event, separators=(',', ':'))}\n\n"


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def build_app(svc: WebService, tls: bool = False, users: dict[str, dict] | None = None,
              **gate: Any) -> Starlette:
    """The HTTP routes over a started (or, for tests of the routes, unstarted) service, behind the gate
    (``gate``: more of :class:`ivm.web.auth.Gate`'s options, e.g. its ``clock``)."""

    async def page(request: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-store"})

    async def events(request: Request) -> Response:
        if "robot" in request.query_params:  # a base station's view of its fleet: the events a robot sent it
            try:
                return JSONResponse(await run_in_threadpool(fleet_events, svc, request.query_params["robot"]))
            except ValueError as e:
                return _error(400, str(e).splitlines()[0])
            except RemoteError as e:
                return _error(502, str(e).splitlines()[0])
        return StreamingResponse(svc.events(request), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})

    async def api_state(request: Request) -> Response:
        return JSONResponse({"robot": svc.deploy.robot, "memories": svc.state.memories_json()})

    async def api_cameras(request: Request) -> Response:
        return JSONResponse({"robot": svc.deploy.robot, "cameras": svc.state.cameras_json()})

    async def api_gallery(request: Request) -> Response:
        return JSONResponse({"gallery": svc.state.gallery_json()})

    async def api_info(request: Request) -> Response:
        return JSONResponse(svc.info(getattr(request.state, "user", NOBODY)))

    async def api_timeline(request: Request) -> Response:
        return JSONResponse({"camera": request.path_params["camera"],
                             "points": svc.state.timeline(request.path_params["camera"])})

    async def frame(request: Request) -> Response:
        got = svc.state.frame(request.path_params["camera"])
        if got is None:
            return _error(404, f"camera {request.path_params['camera']!r}: no preview yet")
        return Response(got[0], media_type="image/jpeg",
                        headers={"Cache-Control": "no-store", "X-Frame-Seq": str(got[1])})

    legend_jpeg = legend(tuple(svc.deploy.web.map_range))

    async def legend_route(request: Request) -> Response:
        return Response(legend_jpeg, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    async def fleet_jpeg(request: Request) -> Response:
        robot, seq = request.path_params["robot"], request.path_params["seq"]
        try:
            data = await run_in_threadpool(fleet_picture, svc, robot, seq)
        except KeyError:
            return _error(404, f"event {seq} of robot {robot}: not listed (yet)")
        except ValueError as e:
            return _error(400, str(e).splitlines()[0])
        except RemoteError as e:
            return _error(404, plain(str(e)))
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    async def thumb(request: Request) -> Response:
        data = svc.state.thumb(request.path_params["id"])
        if data is None:
            return _error(404, f"gallery entry {request.path_params['id']}: no thumbnail")
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    async def control(request: Request) -> Response:
        name, op = request.path_params["name"], request.path_params["op"]
        try:
            if op == "reset":
                payload = to_json(ResetRequest())
            elif op == "rates":
                body = await request.body()
                payload = to_json(from_json(json.dumps({"kind": "rates", **_object(body)}).encode(), RatesRequest))
            else:
                return _error(404, f"memory operation {op!r}: reset, rates or snapshot")
            data = await run_in_threadpool(svc.control, name, op, payload)
            return JSONResponse(json.loads(from_json(data, MemoryState).model_dump_json()))
        except (WireError, ValueError) as e:
            return _error(400, str(e).splitlines()[0])
        except RemoteError as e:
            return _error(403 if "refused" in str(e) else 502, plain(str(e)))

    async def feedback(request: Request) -> Response:
        try:
            req, data = await run_in_threadpool(svc.feedback, await request.body())
            st = from_json(data, MemoryState)
            return JSONResponse({"camera": req.camera, "seq": req.seq, "interesting": req.interesting,
                                 "memory": st.name, "feedback": st.feedback, "pinned": st.pinned, "writes": st.writes})
        except PermissionError as e:
            return _error(403, str(e))
        except (WireError, ValueError) as e:
            return _error(400, str(e).splitlines()[0])
        except RemoteError as e:
            msg = plain(str(e))
            return _error(403 if "refused" in msg else 409 if "not kept" in msg else 502, msg)

    async def snapshot(request: Request) -> Response:
        name = request.path_params["name"]
        try:
            data = await run_in_threadpool(svc.control, name, "snapshot", None)
        except ValueError as e:
            return _error(400, str(e).splitlines()[0])
        except RemoteError as e:
            return _error(403 if "refused" in str(e) else 502, str(e).splitlines()[0])
        return Response(data, media_type="application/octet-stream", headers={
            "Content-Disposition": f'attachment; filename="{svc.deploy.robot}-{name}.ivm"'})

    routes = [
        Route("/", page), Route("/api/events", events), Route("/api/state", api_state),
        Route("/api/cameras", api_cameras), Route("/api/gallery", api_gallery), Route("/api/info", api_info),
        Route("/api/timeline/{camera}", api_timeline), Route("/api/frame/{camera}.jpg", frame),
        Route("/api/thumb/{id:int}.jpg", thumb), Route("/api/fleet/{robot}/{seq:int}.jpg", fleet_jpeg),
        Route("/api/legend.jpg", legend_route),
        Route("/api/memory/{name}/snapshot", snapshot),
        Route("/api/memory/{name}/{op}", control, methods=["POST"]),
        Route("/api/feedback", feedback, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette) -> AsyncIterator[None]:
        svc.loop = asyncio.get_running_loop()
        yield
        svc.stop.set()

    login = (STATIC / "login.html").read_text()
    middleware = Middleware(Gate, names=host_names(svc.deploy.web.host, svc.deploy.web.names), tls=tls, users=users,
                            role_of=svc.role_of, login_page=lambda message: login.replace(
                                "{robot}", html.escape(svc.deploy.robot)).replace("{message}", html.escape(message)),
                            **gate)
    return Starlette(routes=routes, lifespan=lifespan, middleware=[middleware])


def _object(body: bytes, fields: set[str] | None = None) -> dict:
    """A request's JSON object body with only ``fields`` (default the rates'); ValueError in one line otherwise."""
    try:
        obj = json.loads(body or b"{}")
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise ValueError(f"request body: not JSON ({len(body)} bytes)") from None
    if fields is not None:
        if not isinstance(obj, dict) or set(obj) != fields:
            raise ValueError(f"request body: expected an object with {', '.join(sorted(fields))}")
        return obj
    if not isinstance(obj, dict) or not set(obj) <= {"read_rate", "write_rate"}:
        raise ValueError("request body: expected {\"read_rate\": R, \"write_rate\": W} (either may be left out)")
    return obj


def listen_socket(host: str, port: int) -> socket.socket:
    """The HTTP socket, bound now so that a port in use is one clear line (and port 0 gets a free one)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise RuntimeError(f"cannot listen on {host}:{port} ({e.strerror})") from None
    sock.listen(128)
    return sock


def main(deploy: DeployConfig, identity: str | None = None) -> None:
    """Serve the web view until SIGTERM/SIGINT (HTTPS and a login in a secure deployment)."""
    import uvicorn

    svc = WebService(deploy, identity)
    sec, web = deploy.security, deploy.web
    users_file = svc.users_file()
    users = load_users(users_file) if users_file else None  # a missing or bad file: one line, before listening
    tls = {} if sec is None else {"ssl_certfile": sec.own("https", "pem"), "ssl_keyfile": sec.own("https", "key")}
    sock = listen_socket(web.host, web.port)
    svc.start()
    try:
        host, port = sock.getsockname()[:2]
        scheme = "https" if tls else "http"
        log(SERVICE, f"{scheme}://{host}:{port}/ (robot {deploy.robot}"
                     + (f", identity {svc.who}" if svc.who else "")
                     + (f", login: {len(users)} users of {users_file}" if users is not None else ", no login")
                     + f"): {svc.keys.score()}, {svc.keys.preview()}, {svc.keys.memory('*', 'state')}")
        for line in exposure_warnings(host, bool(tls), users is not None, web.names):
            log(SERVICE, line)
        config = uvicorn.Config(build_app(svc, tls=bool(tls), users=users), log_level="warning", access_log=False,
                                lifespan="on", timeout_graceful_shutdown=2, **tls)
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        svc.close()
        sock.close()
