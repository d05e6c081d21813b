"""The live web view: its pure parts, then a real browser against ``ivm up --web`` (secure deployment).

The browser is Debian's headless Chromium driven by Playwright (no browser download): the
``chromium`` fixture installs the package where it is missing (CI runs as root with apt).
``ivm up --web`` streams the bundled clip in a loop (160 px input, every frame) through the TLS
router, its web view under the ``operator`` identity; a second ``ivm web`` runs as ``viewer``.
"""

from __future__ import annotations

import functools
import http.cookiejar
import json
import os
import ssl
import stat
import subprocess
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from ivm.netutil import free_port
from ivm.web.state import PENDING, WebState
from shared.overlay import check_map, compose
from shared.wire import Event, MemoryState, Preview, Score
from tests.conftest import IVM, clean_env, ivm, secure_config, wait_for
from tests.test_services import CUTS

SHOT = Path(__file__).parent / "out" / "web.png"
CLIP = 250  # frames of bikes.mp4: the loop starts again at seq 250, 500, ...


def jpeg(value: int = 0, size: int = 40) -> bytes:
    return cv2.imencode(".jpg", np.full((size, size, 3), value, np.uint8))[1].tobytes()


def score(seq: int, interesting: bool = False, nmap=None, camera: str = "front") -> Score:
    return Score(camera=camera, seq=seq, capture_time=1000.0 + seq, raw=0.1, score=0.1, rank=1, window=100,
                 interesting=interesting, latency_ms=10.0 + seq, map=nmap)


def preview(seq: int, camera: str = "front") -> Preview:
    return Preview(camera=camera, seq=seq, capture_time=1000.0 + seq, width=40, height=40)


def decoded(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


# ---------------------------------------------------------------------------- pure parts
def test_the_overlay_puts_the_map_where_the_novelty_is():
    out = decoded(compose(jpeg(100), [[0.0, 0.0], [0.0, 2.0]], vrange=(0.0, 1.0)))  # bottom right novel (clipped)
    assert out.shape == (40, 40, 3)
    assert abs(int(out[5, 5].astype(int).sum()) - 300) < 12  # no novelty: the frame as it was
    b, g, r = out[35, 35].astype(int)
    assert r - b > 60 and r - g > 60  # full novelty: (JET's dark) red over grey
    assert compose(jpeg(), None) == jpeg()
    for bad, why in (([[1.0], [1.0, 2.0]], "rows of different lengths"), ([[float("nan")]], "NaN"),
                     ([], "expected"), ([[0.0] * 300], "expected")):
        with pytest.raises(ValueError, match=why):
            check_map(bad)
    with pytest.raises(ValueError, match="not a decodable JPEG"):
        compose(b"not a jpeg", None)


def test_the_colour_scale_is_absolute_the_same_for_every_frame():
    """A familiar cell (<= lo) is never red, whatever the rest of its frame; a cell's colour is its value's."""
    grey = decoded(jpeg(100))[20, 20].astype(int)
    calm = decoded(compose(jpeg(100), [[-0.5, 0.0], [-2.0, 0.0]]))  # a frame with nothing novel: left as it is
    assert np.abs(calm.astype(int) - grey).max() < 12
    lone = decoded(compose(jpeg(100), [[0.0, 0.5], [0.0, 0.0]]))[5, 35]  # 0.5 alone in its frame ...
    among = decoded(compose(jpeg(100), [[3.0, 0.5], [3.0, 3.0]]))[5, 35]  # ... and beside far more novel cells
    assert np.abs(lone.astype(int) - among.astype(int)).max() < 12  # the same colour: no per-frame scaling
    hot = decoded(compose(jpeg(100), [[0.0, 0.0], [0.0, 1.5]], vrange=(0.0, 3.0)))[35, 35].astype(int)
    assert hot[2] - hot[0] < 60  # 1.5 on a range of 0..3 is half way: not red
    with pytest.raises(ValueError, match="lo < hi"):
        compose(jpeg(), [[0.0]], vrange=(1.0, 1.0))


def test_a_preview_waits_for_its_score_and_is_composed_with_its_map():
    st = WebState()
    assert st.add_preview(preview(3), jpeg(100), now=0.0) == []  # its score has not come yet
    events = st.add_score(score(3, nmap=[[6.0]]), now=0.1)
    assert [e["type"] for e in events] == ["score", "frame"]
    frame, seq = st.frame("front")
    b, _, r = decoded(frame)[20, 20].astype(int)
    assert seq == 3 and r - b > 60  # the map over it: red
    # a preview after its score is composed at once; an older one than the frame shown is not shown
    st.add_score(score(4), now=0.2)
    assert [e["type"] for e in st.add_preview(preview(4), jpeg(50), now=0.3)] == ["frame"]
    assert st.add_preview(preview(2), jpeg(50), now=0.3) == [] and st.frame("front")[1] == 4
    # previews whose score never comes: bounded, and shown without a map after a while
    for q in range(10, 10 + PENDING + 3):
        st.add_preview(preview(q), jpeg(), now=1.0)
    assert len(st.cameras["front"].pending) == PENDING
    shown = st.add_preview(preview(99), jpeg(), now=5.0)  # 13 leaves the full queue; the rest shown in order
    assert [e["seq"] for e in shown] == list(range(14, 10 + PENDING + 3)) and st.frame("front")[1] == 20
    # a bad JPEG is counted and shows nothing
    st.add_score(score(100), now=5.0)
    assert st.add_preview(preview(100), b"garbage", now=5.1) == [] and st.frame("front")[1] == 20
    assert st.refused == 1


def test_the_page_follows_a_bounded_number_of_cameras_those_heard_from_most_recently():
    from ivm.web.state import CAMERAS_SHOWN
    st = WebState()
    st.add_score(score(0), now=0.0)
    for i in range(2 * CAMERAS_SHOWN):  # a flood of camera names on the score topic, while front goes on
        st.add_score(score(0, camera=f"x{i}"), now=1.0 + i)
        st.add_score(score(i + 1), now=1.5 + i)
    names = [c["name"] for c in st.cameras_json()]
    assert len(names) == CAMERAS_SHOWN and "front" in names and "x0" not in names
    assert f"x{2 * CAMERAS_SHOWN - 1}" in names
    assert st.cameras["front"].last.seq == 2 * CAMERAS_SHOWN  # its view kept whole


def event(seq: int, score: float = 0.5, camera: str = "front") -> Event:
    return Event(camera=camera, seq=seq, capture_time=1000.0 + seq, score=score, rank=1)


def test_the_gallery_has_one_tile_per_event_newest_first_bounded_with_the_first_preview_at_or_after_it():
    st = WebState(timeline=5, gallery=3, separation=10, robot="rover")
    for seq in range(60):
        st.add_score(score(seq), now=float(seq))
    # the scorer's interesting frames: 0, 4, 8 are one event (10 frames apart at most), 30 another, 41 a third;
    # 50 scored below a normal frame is left out; another camera's events are their own
    for e in (event(0, 0.3), event(4, 0.9), event(8, 0.4), event(30), event(41), event(50, -0.2),
              event(5, 1.0, "rear")):
        st.add_event(e)
    gallery = st.gallery_json()
    assert [(g["camera"], g["seq"], g["last_seq"], g["frames"]) for g in gallery] == [
        ("rear", 5, 5, 1), ("front", 41, 41, 1), ("front", 30, 30, 1)]  # bounded: the first event fell out
    assert all(g["robot"] == "rover" and not g["thumb"] for g in gallery)
    st = WebState(gallery=5, separation=10)
    for e in (event(0, 0.3), event(4, 0.9), event(12)):
        st.add_event(e)
    [g] = st.gallery_json()
    assert (g["seq"], g["last_seq"], g["frames"], g["score"]) == (0, 12, 3, 0.9)  # the best score of the event
    st.add_score(score(13), now=20.0)
    st.add_preview(preview(13), jpeg(), now=20.0)  # the first preview after it
    assert st.gallery_json()[0]["thumb_seq"] == 13 and st.thumb(st.gallery[0].id) is not None
    assert st.thumb(12345) is None
    cam = st.cameras_json()[0]
    assert cam["seq"] == 13 and cam["frame_seq"] == 13


def test_memory_fps_is_frames_stepped_between_two_polls():
    st = WebState()
    state = dict(name="main", n=100, c=320, h=10, w=10, dtype="float32", device="cpu", read_rate=5.0,
                 write_rate=5.0, writes=10, last_write_time=None, backbone="b", cubes_in_use=7, nbytes=1,
                 cameras=["front"], frames=10, refused=1, dropped=2, file=None, saved_time=None)
    st.add_score(score(0), now=0.0)
    [first] = st.set_memories([MemoryState(**state)], now=100.0)[0]["memories"]
    assert first["fps"] is None and first["latency_ms"] == 10.0 and first["refused"] == 1
    [second] = st.set_memories([MemoryState(**{**state, "frames": 40})], now=102.0)[0]["memories"]
    assert second["fps"] == 15.0 and second["cubes_in_use"] == 7


def test_a_slow_browser_loses_events_and_nobody_else_waits():
    import asyncio

    from ivm.web.service import CLIENT_QUEUE, WebService
    from shared.config import DeployConfig
    svc = WebService(DeployConfig())
    slow, fast = asyncio.Queue(CLIENT_QUEUE), asyncio.Queue(CLIENT_QUEUE * 4)
    svc.clients = {slow, fast}
    svc._fan_out([{"type": "score", "seq": i} for i in range(CLIENT_QUEUE + 10)])
    assert slow.qsize() == CLIENT_QUEUE and fast.qsize() == CLIENT_QUEUE + 10 and svc.dropped_events == 10


def test_web_users_are_scrypt_hashed_in_a_0600_file_and_checked(tmp_path):
    from ivm.web.auth import check_password, exposure_warnings, host_names, load_users
    users = tmp_path / "users.json"
    add_users(users)
    assert stat.S_IMODE(users.stat().st_mode) == 0o600
    loaded = load_users(users)
    assert {u: e["identity"] for u, e in loaded.items()} == {"olga": "operator", "victor": "viewer"}
    assert PASSWORDS["olga"] not in users.read_text() and loaded["olga"]["hash"].startswith("scrypt$16384$8$1$")
    assert check_password(PASSWORDS["olga"], loaded["olga"]["hash"])
    assert not check_password(PASSWORDS["victor"], loaded["olga"]["hash"]) and not check_password("x", "garbage")
    env = clean_env()
    short = subprocess.run([*IVM, "web-user", str(users), "mallory", "--identity", "operator"], input="short\n",
                           env=env, capture_output=True, text=True, timeout=60)
    assert short.returncode == 2 and "at least 8 characters" in short.stderr and "mallory" not in users.read_text()
    gone = subprocess.run([*IVM, "web-user", str(users), "victor", "--remove"], env=env, capture_output=True,
                          text=True, timeout=60)
    assert gone.returncode == 0 and list(load_users(users)) == ["olga"]
    assert host_names("0.0.0.0", ["Main-Board.local"]) == {"localhost", "127.0.0.1", "::1", "main-board.local"}
    assert exposure_warnings("127.0.0.1", False, False, []) == exposure_warnings("::1", False, False, []) == []
    [loud] = exposure_warnings("0.0.0.0", False, False, ["main-board.local"])
    assert loud.startswith("WARNING: listening on 0.0.0.0, beyond loopback, over plain HTTP with no login")
    assert exposure_warnings("10.0.0.1", True, True, ["main-board.local"]) == []


def test_the_login_throttle_waits_longer_after_each_failure_per_key_and_forgets_on_success():
    """The pure throttle on an injected clock: FREE_TRIES failures free, then 1 s, 2 s, 4 s ... up to MAX_WAIT_S."""
    from ivm.web.auth import FORGET_S, FREE_TRIES, MAX_WAIT_S, Throttle
    now = [1000.0]
    t = Throttle(clock=lambda: now[0], max_keys=4)
    for _ in range(FREE_TRIES):
        assert t.attempt("user:olga", "client:a") == 0.0  # allowed, counted as a failure at once
    assert t.attempt("user:olga", "client:b") == pytest.approx(1.0)  # the account waits, from any client
    assert t.attempt("user:victor", "client:a") == pytest.approx(1.0)  # the client waits, for any account
    assert t.attempt("user:victor", "client:b") == 0.0  # neither has failed before: allowed
    assert t.failures["user:olga"][0] == FREE_TRIES  # a refused try counted nothing
    waits = []
    for _ in range(12):
        now[0] += t.wait("user:olga")
        waits.append(round(now[0] - t.failures["user:olga"][1], 6))
        assert t.attempt("user:olga") == 0.0
    assert waits == [1, 2, 4, 8, 16, 32, 64, 128, 256, MAX_WAIT_S, MAX_WAIT_S, MAX_WAIT_S]
    now[0] += MAX_WAIT_S - 0.5
    assert t.attempt("user:olga") == pytest.approx(0.5)
    t.succeeded("user:olga")
    assert t.attempt("user:olga") == 0.0 and t.failures["user:olga"][0] == 1  # forgotten: a fresh start
    assert list(t.failures) == ["client:a", "user:victor", "client:b", "user:olga"]
    assert t.attempt("client:c") == 0.0  # a fifth key: bounded, the one tried longest ago is forgotten
    assert list(t.failures) == ["user:victor", "client:b", "user:olga", "client:c"]
    for _ in range(FREE_TRIES - 1):
        t.attempt("client:c")
    assert t.wait("client:c") == pytest.approx(1.0) and t.failures["client:c"][0] == FREE_TRIES
    now[0] += FORGET_S - 1
    assert t.attempt("client:c") == 0.0 and t.failures["client:c"][0] == FREE_TRIES + 1  # not forgotten yet
    now[0] += FORGET_S
    assert t.wait("client:c") == 0.0 and "client:c" not in t.failures  # an hour without a try: afresh


def test_sessions_are_bounded_per_user_and_in_all_without_dropping_anyone_elses():
    from ivm.web.auth import SESSION_S, Sessions, User
    now = [0.0]
    s = Sessions(clock=lambda: now[0], limit=4, per_user=2)
    olga, victor, mallory = (User(n, n, "viewer") for n in ("olga", "victor", "mallory"))
    v = s.open(victor)
    o1, o2 = s.open(olga), s.open(olga)
    assert s.user(o1) == s.user(o2) == olga and s.user(v) == victor
    o3 = s.open(olga)  # her third: her own oldest goes
    assert s.user(o1) is None and s.user(o2) == s.user(o3) == olga and s.user(v) == victor
    m = s.open(mallory)
    assert s.user(m) == mallory and len(s.by_token) == 4
    for _ in range(10):  # full: a fourth user's logins are refused, and nobody is logged out for them
        assert s.open(User("eve", "eve", "viewer")) is None
    assert s.user(o2) == s.user(o3) == olga and s.user(v) == victor and s.user(m) == mallory
    m2 = s.open(mallory)  # full, but she has one: her own oldest makes room
    assert s.user(m2) == mallory and s.user(m) is None and len(s.by_token) == 4
    assert s.user(o2) == s.user(o3) == olga and s.user(v) == victor
    now[0] += SESSION_S + 1  # all expired: room again
    assert s.open(User("eve", "eve", "viewer")) is not None and len(s.by_token) == 1


class GateServer:
    """ivm web's app (its routes over an unstarted service, the real gate) in a real uvicorn on a loopback port,
    with a users file's entries, the gate's clock injected, and its password check wrapped to be observed."""

    def __init__(self, users: dict[str, dict], clock) -> None:
        import asyncio

        import uvicorn

        from ivm.web.auth import check_password
        from ivm.web.service import WebService, build_app, listen_socket
        from shared.config import DeployConfig
        self.checks: list[str] = []  # the hashes checked, in order
        self.hold = threading.Event()
        self.hold.set()
        self.entered = threading.Event()

        def check(password: str, stored: str) -> bool:
            self.checks.append(stored)
            self.entered.set()
            self.hold.wait(60)
            return check_password(password, stored)

        self.sock = listen_socket("127.0.0.1", 0)
        self.base = f"http://127.0.0.1:{self.sock.getsockname()[1]}"
        app = build_app(WebService(DeployConfig()), users=users, clock=clock, check=check)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=lambda: asyncio.run(self.server.serve(sockets=[self.sock])),
                                       daemon=True)
        self.thread.start()
        wait_for(lambda: self.server.started or not self.thread.is_alive(), 60, "uvicorn to start")
        assert self.server.started, "uvicorn's thread ended before it started"

    def login(self, user: str, password: str) -> tuple[int, bytes, dict]:
        req = urllib.request.Request(self.base + "/login", method="POST", headers={
            "Origin": self.base, "Content-Type": "application/x-www-form-urlencoded"},
            data=urllib.parse.urlencode({"user": user, "password": password}).encode())
        try:
            with urllib.request.build_opener(_NoRedirect).open(req, timeout=60) as r:
                return r.status, r.read(), dict(r.headers)
        except urllib.error.HTTPError as e:
            return e.code, e.read(), dict(e.headers)

    def close(self) -> None:
        self.hold.set()
        self.server.should_exit = True
        self.thread.join(30)
        self.sock.close()


def test_a_real_login_is_throttled_per_account_and_client_with_the_same_work_for_unknown_users(tmp_path):
    from ivm.web.auth import FREE_TRIES, hash_password
    users = {"olga": {"identity": "operator", "hash": hash_password(PASSWORDS["olga"])},
             "victor": {"identity": "viewer", "hash": hash_password(PASSWORDS["victor"])}}
    now = [0.0]
    srv = GateServer(users, lambda: now[0])
    try:
        code, _, headers = srv.login("olga", PASSWORDS["olga"])  # the positive control: the right password
        assert code == 303 and "ivm_session=" in headers["set-cookie"]
        for _ in range(FREE_TRIES):
            assert srv.login("olga", "wrong-password")[0] == 401
        checked = len(srv.checks)
        code, body, headers = srv.login("olga", PASSWORDS["olga"])  # now even the right one waits
        assert code == 429 and headers["retry-after"] == "1" and b"too many failed logins" in body
        assert srv.login("victor", PASSWORDS["victor"])[0] == 429  # the same client, another account
        assert len(srv.checks) == checked  # a throttled try checks no password
        now[0] += 1.0
        assert srv.login("olga", PASSWORDS["olga"])[0] == 303  # its wait over: in, and the counts forgotten
        assert srv.login("victor", PASSWORDS["victor"])[0] == 303
        # a name that is no user costs the same scrypt, against a hash of the same parameters
        assert srv.login("nobody", "wrong-password")[0] == 401
        assert srv.checks[-1] != users["olga"]["hash"]
        assert srv.checks[-1].split("$")[:4] == users["olga"]["hash"].split("$")[:4] == ["scrypt", "16384", "8", "1"]
        # a password check in progress holds up no page: the login waits in the pool, /login is served meanwhile
        srv.hold.clear()
        srv.entered.clear()
        answer: list = []
        waiting = threading.Thread(target=lambda: answer.append(srv.login("olga", PASSWORDS["olga"])[0]))
        waiting.start()
        assert srv.entered.wait(60)
        with urllib.request.urlopen(srv.base + "/login", timeout=60) as r:
            assert r.status == 200 and b"log in" in r.read()
        assert answer == []  # still checking
        srv.hold.set()
        waiting.join(60)
        assert answer == [303]
    finally:
        srv.close()


# ---------------------------------------------------------------------------- in a real browser
def wait_line(proc: subprocess.Popen, needle: str, what: str) -> list[str]:
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"{what} ended before '{needle}': {''.join(lines)}")


class Client:
    """A person's HTTP client of ivm web: same-origin requests (its Origin header), the session cookie of a login,
    and over HTTPS the web view's certificate checked against the deployment's web-ca.pem."""

    def __init__(self, base: str, ca: Path | None = None) -> None:
        self.base = base
        handlers: list = [urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar())]
        if ca is not None:
            handlers.append(urllib.request.HTTPSHandler(context=ssl.create_default_context(cafile=str(ca))))
        self.opener = urllib.request.build_opener(_NoRedirect, *handlers)

    def __call__(self, path: str, method: str = "GET", body: dict | str | None = None,
                 headers: dict | None = None) -> tuple[int, bytes]:
        data = None if body is None else (body if isinstance(body, str) else json.dumps(body)).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method, headers={
            "Content-Type": "application/json", "Origin": self.base, **(headers or {})})
        try:
            with self.opener.open(req, timeout=40) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.read()

    def login(self, user: str, password: str) -> Client:
        code, _ = self("/login", "POST", urllib.parse.urlencode({"user": user, "password": password}),
                       headers={"Content-Type": "application/x-www-form-urlencoded"})
        assert code == 303, f"login of {user}: HTTP {code}"
        return self


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kwargs):
        return None  # a 303 is returned as it is


PASSWORDS = {"olga": "olga-operator-pw", "victor": "victor-viewer-pw"}


def add_users(users: Path) -> None:
    """The web view's people, with ``ivm web-user`` (the password on stdin): olga an operator, victor a viewer."""
    env = clean_env()
    for user, identity in (("olga", "operator"), ("victor", "viewer")):
        out = subprocess.run([*IVM, "web-user", str(users), user, "--identity", identity], input=PASSWORDS[user] + "\n",
                             env=env, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr


@pytest.fixture(scope="module")
def web(tmp_path_factory, certs, bikes):
    """``ivm up --web`` (secure; web identity operator) on the clip in a loop, and ``ivm web`` as viewer; both
    over HTTPS with a login (the users file at its default place, the certificate folder's https/users.json)."""
    tmp = tmp_path_factory.mktemp("web")
    port, op_port, viewer_port, fox_port = free_port(), free_port(), free_port(), free_port()
    # the front camera plays at the clip's own rate, as a live one does (as fast as it goes it took the cores from
    # the other tests: 17 s more CPU over this module), the rear one every frame
    cameras = [{"name": "front", "source": str(bikes), "loop": True, "realtime": True},
               {"name": "rear", "source": str(bikes), "limit": 40}]
    memories = [{"name": "main", "cameras": ["front"]}, {"name": "rear", "cameras": ["rear"]}]
    cfg = secure_config(tmp, certs["ours"], port, cameras=cameras, memories=memories, settings={"input_size": 160},
                        web={"port": op_port}, foxglove={"port": fox_port})
    data = yaml.safe_load(cfg.read_text())
    data["security"]["identities"]["web"] = "operator"
    cfg.write_text(yaml.safe_dump(data))
    add_users(certs["ours"] / "https" / "users.json")
    env = clean_env()
    up = subprocess.Popen([*IVM, "up", "-c", str(cfg), "--web", "--foxglove", "--run-dir", str(tmp / "run")], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    viewer = None
    try:
        lines = wait_line(up, "all running", "ivm up")
        viewer = subprocess.Popen([*IVM, "web", "-c", str(cfg), "--identity", "viewer", "--port", str(viewer_port)],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        wait_line(viewer, "https://", "ivm web --identity viewer")
        ca = certs["ours"] / "web-ca.pem"
        op, vw = f"https://127.0.0.1:{op_port}", f"https://127.0.0.1:{viewer_port}"
        yield {"cfg": cfg, "operator": op, "viewer": vw, "up_lines": lines, "ca": ca,
               "olga": Client(op, ca).login("olga", PASSWORDS["olga"]),
               "victor": Client(vw, ca).login("victor", PASSWORDS["victor"]),
               "foxglove": f"ws://127.0.0.1:{fox_port}"}
    finally:
        for p in (viewer, up):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(60)
                except subprocess.TimeoutExpired:
                    p.kill()


@pytest.fixture(scope="module")
def plain_web(tmp_path_factory, bikes):
    """A plain ``ivm up --web`` on loopback as users run it today (no TLS, no login): 30 frames into the memory."""
    tmp = tmp_path_factory.mktemp("plain-web")
    hub, web_port = free_port(), free_port()
    cfg = {"robot": f"plain{os.getpid()}", "hub": [f"tcp/127.0.0.1:{hub}"],
           "zenoh": {"connect": [f"tcp/127.0.0.1:{hub}"], "listen": ["tcp/127.0.0.1:0"], "multicast_scouting": False},
           "cameras": [{"name": "front", "source": str(bikes), "limit": 30}], "settings": {"input_size": 160},
           "web": {"port": web_port}}
    (tmp / "plain.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    up = subprocess.Popen([*IVM, "up", "-c", str(tmp / "plain.yaml"), "--web", "--run-dir", str(tmp / "run")],
                          env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_line(up, "all running", "ivm up")
        base = f"http://127.0.0.1:{web_port}"
        client = Client(base)
        wait_for(lambda: '"writes":30' in client("/api/state")[1].decode(), 120,
                 "the memory's 30 frames in the view's state", [up])
        assert writes(client) == 30
        yield {"base": base, "client": client, "port": web_port}
    finally:
        up.terminate()
        try:
            up.wait(60)
        except subprocess.TimeoutExpired:
            up.kill()


def open_page(browser, url: str, login: str | None = None, bypass_csp: bool = True, scale: float = 1.0):
    """A page of a fresh browser context (its own cookies), logged in through the form when ``login`` names a user.

    The web view's certificate is of the deployment's own web CA, which this Chromium does not know: its errors
    are ignored here, and ``Client`` checks the chain with web-ca.pem.  ``bypass_csp``: the tests' own probes
    (``wait_for_function``) evaluate strings, which the page's Content-Security-Policy forbids; ``scale``: the
    screen's device pixel ratio."""
    context = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True,
                                  ignore_https_errors=True, bypass_csp=bypass_csp, device_scale_factor=scale)
    page = context.new_page()
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("response", lambda r: problems.append(f"HTTP {r.status} {r.url}") if r.status >= 400 else None)
    page.goto(url)
    if login:
        assert page.url == f"{url}/login"  # no session: the login page
        page.fill("input[name=user]", login)
        page.fill("input[name=password]", PASSWORDS[login])
        page.click("button[type=submit]")
        page.wait_for_url(f"{url}/")
    return page, problems


def writes(client: Client, memory: str = "main", field: str = "writes") -> int:
    return memory_state(client, memory)[field]


def memory_state(client: Client, memory: str = "main") -> dict:
    """The view's last polled state of ``memory`` (its ``polled``: the time of that poll, on this machine)."""
    status, body = client("/api/state")
    assert status == 200, body
    return {m["name"]: m for m in json.loads(body)["memories"]}[memory]


def after_polls(client: Client, memory: str = "main", until=lambda m: True, seen: list | None = None,
                timeout: float = 60) -> dict:
    """The view's state of ``memory`` once the view has polled it twice since this call, and ``until`` holds of it:
    the second poll's query went out after the first poll ended, so after this call, and shows whatever a request
    answered before this call did to the memory.  Each state read meanwhile is appended to ``seen``; a timeout
    names the last state read."""
    start, stamps, last = time.time(), set(), {}

    def fresh() -> bool:
        last.update(memory_state(client, memory))
        if seen is not None:
            seen.append(dict(last))
        if last["polled"] > start:
            stamps.add(last["polled"])
        return len(stamps) >= 2 and until(last)
    try:
        wait_for(fresh, timeout, f"two polls of memory {memory}'s state by the view since {start:.2f}, as expected")
    except AssertionError as e:
        raise AssertionError(f"{e}; polls seen {len(stamps)}, the last state {last}") from None
    return last


def test_the_page_shows_frames_timeline_gallery_and_memory_and_the_operator_resets(web, browser):
    page, problems = open_page(browser, web["operator"], login="olga")
    cookie = next(c for c in page.context.cookies() if "ivm_session" in c["name"])
    assert cookie["httpOnly"] and cookie["secure"] and cookie["sameSite"] == "Strict"
    assert cookie["name"] == "__Host-ivm_session"
    page.wait_for_function("document.querySelector('#cam-front canvas')?.dataset.points >= 20", timeout=60_000)
    # the timeline's axis: symmetric-log once a score passes 10 units (a stream's first frames), else linear; frame
    # ticks along it, the interest floor drawn, the canvas drawn at the size it is shown (no squashed text)
    scale, peak, ticks, floor, size = page.eval_on_selector("#cam-front canvas", "c => [c.dataset.scale, "
                                                            "Number(c.dataset.peak), c.dataset.ticks, c.dataset.floor, "
                                                            "[c.width, c.height, c.clientWidth, c.clientHeight]]")
    assert scale == ("symlog" if peak > 10 else "linear"), (scale, peak)
    assert len(ticks.split(",")) >= 2 and floor == "1.5" and size[:2] == size[2:], (ticks, floor, size)
    # the camera's badge is its state, not a grey "interesting"
    page.wait_for_function("document.querySelector('#cam-front .cstate').textContent === 'streaming'",
                           timeout=30_000)
    assert page.query_selector("#cam-front .flag") is None
    legend = page.eval_on_selector("#legend", "l => [l.querySelector('img').naturalWidth, l.textContent]")
    assert legend[0] > 0 and "1 familiar" in legend[1] and "6+ new" in legend[1], legend
    page.wait_for_selector("#cam-front img[data-seq]", timeout=30_000)
    first = int(page.get_attribute("#cam-front img", "data-seq"))
    # the frame as it is (bikes.mp4 is 640x272: a 320x136 preview), not the model's square, and shown so: read in the
    # same evaluation that sees a later frame loaded (the page swaps in the next frame at any moment, and until it
    # has loaded the image reads 0 x 0)
    nat = page.wait_for_function(
        f"(() => {{ const i = document.querySelector('#cam-front img'); return Number(i.dataset.seq) > {first} && "
        "i.complete && i.naturalWidth > 0 ? [i.naturalWidth, i.naturalHeight, i.clientWidth, i.clientHeight] : null "
        "})()", timeout=30_000).json_value()
    assert nat[:2] == [320, 136] and abs(nat[2] / nat[3] - 320 / 136) < 0.03, nat
    cuts = [0, *CUTS]
    # a scene cut (or the clip's first frame, flagged too) in the gallery, its tile the event's own frame (the
    # picture the encoder sent once the score rose, not the next preview), loaded
    page.wait_for_function(f"[...document.querySelectorAll('.gallery-item.own')].some(g => {cuts}.includes("
                           f"g.dataset.seq % {CLIP}) && g.dataset.thumbSeq === g.dataset.seq && "
                           "g.querySelector('img')?.naturalWidth > 0)", timeout=60_000)
    own = [g for g in json.loads(web["olga"]("/api/gallery")[1])["gallery"] if g["seq"] % CLIP in cuts]
    assert own and all(g["thumb_seq"] == g["seq"] for g in own if g["seq"] % CLIP == 30), own
    page.wait_for_function("document.querySelector('#mem-main')?.dataset.writes > 100", timeout=30_000)
    assert "olga (operator)" in page.inner_text("#who") and "identity operator" in page.inner_text("#who")
    olga = web["olga"]
    # the gallery: one tile per event (a camera's tiles more than top_separation frames apart), newest first,
    # with robot, camera, time and score; thumbnails in their aspect ratio
    tiles = page.eval_on_selector_all(".gallery-item", "gs => gs.map(g => [g.dataset.camera, Number(g.dataset.seq), "
                                      "g.querySelector('figcaption').textContent, g.querySelector('img') ? "
                                      "g.querySelector('img').naturalWidth / g.querySelector('img').naturalHeight "
                                      ": 0])")
    robot = yaml.safe_load(web["cfg"].read_text())["robot"]
    for cam in ("front", "rear"):
        seqs = [seq for c, seq, _, _ in tiles if c == cam]
        assert seqs == sorted(seqs, reverse=True) and all(a - b > 10 for a, b in zip(seqs, seqs[1:], strict=False)), \
            (cam, seqs)
    assert all(cap.startswith(f"{robot} · ") and "score " in cap and ":" in cap for _, _, cap, _ in tiles), tiles
    assert all(r == 0 or abs(r - 640 / 272) < 0.05 for *_, r in tiles), tiles
    # feedback on the live frame: "not interesting" is learned, "interesting" kept, both counted in the state; the
    # answer beside the frame clicked, in words (no Zenoh key), and nothing at the top of the page
    page.click("#cam-front .fb-no")
    page.wait_for_function("document.querySelector('#cam-front .answer').textContent.startsWith('Learned: memory "
                           "main')", timeout=30_000)
    page.click("#cam-front .fb-yes")
    page.wait_for_function("document.querySelector('#cam-front .answer').textContent.startsWith('Kept: memory main')",
                           timeout=30_000)
    assert "ivm/" not in page.inner_text("#cam-front .answer") and page.is_hidden("#message")
    page.wait_for_function("JSON.parse(document.querySelector('#mem-main').dataset.feedback || '{}')"
                           ".interesting >= 1", timeout=30_000)
    st = {m["name"]: m for m in json.loads(olga("/api/state")[1])["memories"]}["main"]
    assert st["feedback"] == {"interesting": 1, "not_interesting": 1} and st["pinned"] > 0
    # and on a gallery tile: its event's frame, or one line saying it is no longer kept, in that tile
    # (the tile clicked, wherever a newer event moves it)
    cam, seq = page.eval_on_selector(".gallery-item", "g => [g.dataset.camera, g.dataset.seq]")
    clicked = f'.gallery-item[data-camera="{cam}"][data-seq="{seq}"]'
    page.click(f"{clicked} .fb-no")
    page.wait_for_function("/^(Learned: memory main|Not taken: frame .* is not kept)/.test(document.querySelector("
                           f"'{clicked} .answer').textContent)", timeout=30_000)
    assert "ivm/" not in page.inner_text(f"{clicked} .answer")
    # two cameras, two memories: the rear camera played its 40 frames into its own memory, each written or, on a
    # loaded machine, counted as dropped by a memory that fell behind (its queue is bounded)
    page.wait_for_function("document.querySelector('#cam-rear .cstate')?.textContent === 'ended' && "
                           "Number(document.querySelector('#mem-rear')?.dataset.writes) + "
                           "Number(document.querySelector('#mem-rear')?.dataset.dropped) == 40", timeout=180_000)
    assert writes(olga, "rear") > 0
    cams = {c["name"]: c for c in json.loads(olga("/api/cameras")[1])["cameras"]}
    assert sorted(cams) == ["front", "rear"] and cams["front"]["seq"] > 30 and cams["front"]["state"] == "open"
    assert cams["rear"]["seq"] == 39 and cams["rear"]["state"] == "finished" and cams["rear"]["condition"] == "ended"
    rear_writes = writes(olga, "rear")
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(SHOT), full_page=True)
    print(f"screenshot: {SHOT}")
    # reset asks first, naming the memory and what it loses; only the confirmation resets
    page.click("#mem-main .reset")
    page.wait_for_selector("#mem-main .confirm", state="visible", timeout=10_000)
    what = page.inner_text("#mem-main .confirm")
    assert what.startswith("Reset memory main?") and " writes " in what and "feedback" in what, what
    assert "reset main" in page.inner_text("#mem-main .confirm-reset")
    before = writes(olga)
    page.click("#mem-main .confirm-reset")
    page.wait_for_function("document.querySelector('#mem-main .answer').textContent.startsWith('Memory main is "
                           "reset')", timeout=30_000)
    assert "(writes 0)" in page.inner_text("#mem-main .answer") and page.is_hidden("#mem-main .confirm")
    # the stream goes on: the panel's writes start again from 0
    page.wait_for_function(f"document.querySelector('#mem-main').dataset.writes < {before}", timeout=10_000)
    assert writes(olga, "rear") == rear_writes  # the other memory is left as it was
    # asked again and cancelled: nothing is reset, the writes go on growing from where they were
    page.wait_for_function("document.querySelector('#mem-main').dataset.writes > 20", timeout=30_000)
    page.click("#mem-main .reset")
    page.wait_for_selector("#mem-main .confirm", state="visible", timeout=10_000)
    page.click("#mem-main .cancel-reset")
    assert page.is_hidden("#mem-main .confirm")
    kept, seen = writes(olga), []
    after_polls(olga, until=lambda m: m["writes"] > kept, seen=seen)  # a reset sent on the click is in these polls
    assert min(m["writes"] for m in seen) >= kept, (kept, seen)  # never fell back: not reset
    assert page.inner_text("#mem-main .answer").startswith("Memory main is reset")  # still the first one's answer
    page.fill("#mem-main .read", "2.5")
    page.click("#mem-main .rates")
    page.wait_for_function("document.querySelector('#mem-main .answer').textContent.includes('γr 2.5 and writes at "
                           "γw 5')", timeout=30_000)
    with page.expect_download() as dl:
        page.click("#mem-main .snapshot")
    assert Path(dl.value.path()).read_bytes()[:3] == b"IVM"
    # a tile's frame no longer kept (feedback on it answered 409), and Chromium's console line about each such answer
    answers = [p for p in problems if p.startswith("HTTP ")]
    assert all("409" in p and "/api/feedback" in p for p in answers), problems
    lines = [p for p in problems if p not in answers]
    assert all("status of 409" in p for p in lines) and len(lines) <= len(answers), problems
    page.click("#logout button")  # and out: the session is gone
    page.wait_for_url(f"{web['operator']}/login")
    assert page.request.get(f"{web['operator']}/api/state").status == 401
    page.context.close()


def test_a_hostile_camera_name_shows_as_text_and_runs_nothing(web, browser):
    """Names are data: a memory whose camera list holds markup (the services refuse such names at the wire, so it
    is handed to the page's own code here) is shown as text, and markup put in the page anyway runs no script: the
    page's Content-Security-Policy allows no inline script (without it this handler would run)."""
    page, problems = open_page(browser, web["operator"], login="olga", bypass_csp=False)
    policy = page.goto(web["operator"] + "/").headers["content-security-policy"]
    assert "script-src 'self'" in policy and "unsafe-inline" not in policy, policy
    page.wait_for_selector("#mem-main table tr", timeout=60_000)
    hostile = '<img src=x onerror="window.__pwned = 1">'
    page.evaluate("""h => showMemories([{name: "main", n: 1, shape: [1], writes: 0, cubes_in_use: 0, frames: 0,
        refused: 0, dropped: 0, fps: 0, latency_ms: 0, read_rate: 1, write_rate: 1, cameras: [h], feedback: {},
        pinned: 0}])""", hostile)
    assert hostile in page.inner_text("#mem-main") and page.query_selector("#mem-main img") is None
    with page.expect_console_message(lambda m: "Content Security Policy" in m.text, timeout=10_000):  # refused
        page.evaluate("h => { const d = document.createElement('div'); d.innerHTML = h; document.body.append(d); }",
                      hostile)
    assert page.evaluate("() => window.__pwned") is None
    page.context.close()


def test_the_viewer_sees_no_controls_and_its_posts_are_refused(web, browser):
    page, problems = open_page(browser, web["viewer"], login="victor")
    page.wait_for_function("document.querySelector('#mem-main')?.dataset.writes > 0", timeout=30_000)
    assert "victor (viewer)" in page.inner_text("#who")
    assert page.query_selector_all(".controls, .reset, .rates, .snapshot") == []
    victor = web["victor"]
    before = writes(victor)
    t0 = time.monotonic()
    for op in ("reset", "rates"):  # what the buttons would send, from the page itself (same origin, its cookie)
        out = page.evaluate(f"""fetch("/api/memory/main/{op}", {{method: "POST", headers: {{"Content-Type":
            "application/json"}}, body: JSON.stringify({{write_rate: 0.001}})}}).then(async r => [r.status,
            (await r.json()).error])""")
        assert out[0] == 403 and "'victor' (viewer, a viewer) may not" in out[1], out
    assert time.monotonic() - t0 < 10
    assert victor("/api/memory/main/snapshot")[0] == 403
    # an operator's login on a view whose own identity is viewer: no controls either, and the router refuses
    olga = Client(web["viewer"], web["ca"]).login("olga", PASSWORDS["olga"])
    assert json.loads(olga("/api/info")[1])["operator"] is False
    status, body = olga("/api/memory/main/reset", "POST", {})
    assert status == 403 and "memory reset of 'main': refused" in json.loads(body)["error"]
    assert "'viewer'" in json.loads(body)["error"]
    status, body = olga("/api/memory/main/snapshot")
    assert status == 403 and "refused" in json.loads(body)["error"]
    # the memory went on writing, it was not reset: its writes never fell below what they were
    seen: list[dict] = []
    after_polls(victor, until=lambda m: m["writes"] > before, seen=seen)  # polled after every refusal above
    assert min(m["writes"] for m in seen) >= before, (before, seen)
    assert writes(victor, field="write_rate") == 5.0
    out = page.evaluate("""fetch("/api/feedback", {method: "POST", headers: {"Content-Type": "application/json"},
        body: JSON.stringify({camera: "front", seq: 1, interesting: false})}).then(r => r.status)""")
    assert out == 403  # feedback changes the memory: an operator's
    assert all("403" in p for p in problems), problems  # the refusals (and Chromium's lines about them) only
    page.context.close()


ATTACK = """<!doctype html><title>a page of another site</title><link rel="icon" href="data:,">
<form id="f" method="post" action="{target}/api/memory/{memory}/reset" enctype="text/plain">
<input name='{{"a":"' value='"}}'></form>
<script>
fetch("{target}/api/memory/{memory}/rates", {{method: "POST", mode: "no-cors",
      headers: {{"Content-Type": "text/plain"}}, body: JSON.stringify({{write_rate: 0.001}})}})
  .finally(() => document.getElementById("f").submit());
</script>"""


def attacker_site(tmp: Path, target: str, memory: str = "main") -> tuple[ThreadingHTTPServer, str]:
    """Another site (attacker.example, resolved to loopback by the browser) whose page posts to ``target``: a
    rates change and a reset of ``memory``."""
    (tmp / "index.html").write_text(ATTACK.format(target=target, memory=memory))
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(SimpleHTTPRequestHandler, directory=str(tmp)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://attacker.example:{server.server_address[1]}/"


def submitted(page, target: str, memory: str = "main") -> None:
    """Wait for the attacker page's form to have gone to ``target`` (and been answered)."""
    page.wait_for_url(f"{target}/api/memory/{memory}/reset", timeout=30_000)


def test_on_a_high_density_screen_the_timeline_is_drawn_at_its_shown_size_times_the_pixel_ratio(plain_web, browser):
    """A 2x screen: the canvas has twice the pixels of the box it is shown in (its text drawn at the size it is
    read, not scaled down from 640 px); a camera whose file ended says so on its badge."""
    page, problems = open_page(browser, plain_web["base"], scale=2.0)
    page.wait_for_function("document.querySelector('#cam-front canvas')?.dataset.points >= 20", timeout=60_000)
    w, h, cw, ch, ticks = page.eval_on_selector("#cam-front canvas", "c => [c.width, c.height, c.clientWidth, "
                                                "c.clientHeight, c.dataset.ticks]")
    assert (w, h) == (2 * cw, 2 * ch) and cw > 300 and ticks.split(",")[0] == "0", (w, h, cw, ch, ticks)
    page.wait_for_function("document.querySelector('#cam-front .cstate').textContent === 'ended'", timeout=60_000)
    assert "30 frames" in page.get_attribute("#cam-front .cstate", "title")
    assert problems == [], problems
    page.context.close()


def test_a_cross_site_post_and_dns_rebinding_are_refused_on_plain_loopback(plain_web, browser, tmp_path):
    """The plain local view (no TLS, no login) as users run it: another site's form POST and no-cors fetch,
    and a page of evil.example resolved to 127.0.0.1, reach the port and are refused; the memory (its 30 frames
    played: nothing else changes it) is unchanged.  Its own page's requests, down the same route, pass first."""
    base, client = plain_web["base"], plain_web["client"]
    rate = writes(client, field="read_rate") + 0.5  # this test's own change, whatever ran before it
    status, body = client("/api/memory/main/rates", "POST", {"read_rate": rate})  # same origin: passes
    assert status == 200 and json.loads(body)["read_rate"] == rate
    before = after_polls(client, until=lambda m: m["read_rate"] == rate)
    assert before["writes"] == 30
    server, url = attacker_site(tmp_path, base)
    try:
        page, _ = open_page(browser, url)
        submitted(page, base)
        assert "cross-site request refused" in page.inner_text("body")
        page.context.close()
    finally:
        server.shutdown()
    rebound = f"http://evil.example:{plain_web['port']}"
    page, _ = open_page(browser, rebound)
    assert "is not a name of this server" in page.inner_text("body")
    out = page.evaluate("""fetch("/api/memory/main/reset", {method: "POST", body: "{}"}).then(r => r.status)""")
    assert out == 403
    page.context.close()
    for headers, why in (({"Origin": "http://evil.example"}, "cross-site"), ({"Origin": ""}, "cross-site"),
                         ({"Host": "evil.example"}, "not a name")):
        status, body = client("/api/memory/main/reset", "POST", {}, headers=headers)
        assert status == 403 and why in json.loads(body)["error"], body
    after = after_polls(client)  # polled after every refusal above was answered
    fields = ("writes", "cubes_in_use", "frames", "read_rate", "write_rate")
    assert {f: after[f] for f in fields} == {f: before[f] for f in fields}


def test_a_cross_site_post_to_the_secure_view_is_refused_even_logged_in(web, browser, tmp_path):
    """Another site's page, in a browser where olga is logged in, posts a rates change and a reset of the rear
    memory: refused.  The rear camera's 40 frames are played, so nothing else changes that memory: a rates change
    from the page's own origin, down the same route, changes it first (the positive control; the operator's reset
    from the page is the page's test's), then the cross-site requests leave it exactly as it was, in a state the
    view polled after they were answered."""
    olga, fields = web["olga"], ("writes", "cubes_in_use", "frames", "read_rate", "write_rate")
    # every frame taken: it rests (its 40 frames are played as fast as the services go, slower while the suite runs)
    after_polls(olga, "rear", until=lambda m: m["writes"] + m["dropped"] == 40, timeout=180)
    status, body = olga("/api/memory/rear/rates", "POST", {"read_rate": 4.0, "write_rate": 4.0})  # same origin
    assert status == 200 and json.loads(body)["write_rate"] == 4.0, body
    before = after_polls(olga, "rear", until=lambda m: m["write_rate"] == 4.0)
    assert before["writes"] > 0 and before["cubes_in_use"] > 0  # a reset would show
    server, url = attacker_site(tmp_path, web["operator"], memory="rear")
    try:
        page, _ = open_page(browser, web["operator"], login="olga")  # olga is logged in, in this browser
        page.goto(url)
        submitted(page, web["operator"], memory="rear")  # the fetch before it was answered too
        assert "cross-site request refused" in page.inner_text("body")
        page.context.close()
    finally:
        server.shutdown()
    after = after_polls(olga, "rear")
    assert {f: after[f] for f in fields} == {f: before[f] for f in fields}  # neither reset nor its rates changed
    status, body = olga("/", headers={"Host": "evil.example"})
    assert status == 403 and "not a name" in json.loads(body)["error"]
    assert Client(web["operator"], web["ca"])("/api/state")[0] == 401  # no login: nothing
    status, body = Client(web["operator"], web["ca"])("/login", "POST", "user=olga&password=wrong-password",
                                                      headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert status == 401 and b"wrong user or password" in body


def test_foxglove_serves_a_secure_deployment_as_a_viewer(web):
    """``ivm up --foxglove`` in the secure deployment: its server (identity viewer) gets every camera's scores."""
    from tests.test_foxglove import FoxgloveClient
    c = FoxgloveClient(web["foxglove"])
    try:
        c.wait_channels(["/ivm/front/score", "/ivm/rear/score", "/ivm/front/image"])
        c.subscribe(["/ivm/front/score", "/ivm/front/image"])
        got = c.collect(4.0)
    finally:
        c.close()
    assert sum(t == "/ivm/front/score" for t, _, _ in got) > 10 and any(t == "/ivm/front/image" for t, _, _ in got)
    # its clients have no login: beyond loopback it refuses to start, in one line (the one above, on loopback, runs)
    out = ivm("foxglove", "-c", str(web["cfg"]), "--host", "0.0.0.0", "--port", "0", timeout=120)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "foxglove.host 0.0.0.0: in a secure deployment the Foxglove server listens on loopback only" in out.stderr
    assert "ssh -L" in out.stderr


def test_bad_requests_get_one_line_errors_and_the_server_keeps_serving(web):
    olga = web["olga"]
    for body, status, why in (({"read_rate": -1}, 400, "read_rate"), ("not json", 400, "not JSON"),
                              ({"gamma": 1}, 400, "expected")):
        code, out = olga("/api/memory/main/rates", "POST", body)
        assert code == status and why in json.loads(out)["error"], out
    for body, why in (({"camera": "front", "seq": -1, "interesting": True}, "seq"),
                      ({"camera": "front"}, "expected an object with camera, interesting, seq"),
                      ({"camera": "a b", "seq": 1, "interesting": False}, "camera 'a b'"),
                      ({"camera": "front", "seq": 10**9, "interesting": False}, "is not kept")):
        code, out = olga("/api/feedback", "POST", body)
        assert code in (400, 409) and why in json.loads(out)["error"], out
    code, out = olga("/api/memory/bad%20name/reset", "POST", {})
    assert code == 400 and "memory 'bad name'" in json.loads(out)["error"]
    assert olga("/api/frame/nosuch.jpg")[0] == 404
    assert olga("/api/memory/main/explode", "POST", {})[0] == 404
    assert olga("/api/cameras")[0] == 200
    busy = web["operator"].rsplit(":", 1)[1]
    out = ivm("web", "-c", str(web["cfg"]), "--port", busy, timeout=60)
    assert out.returncode == 1 and "cannot listen on 127.0.0.1:" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1
    out = ivm("web", "--port", "99999", timeout=60)
    assert out.returncode == 2 and "'web.port' (flag)" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    out = ivm("web", "-c", str(web["cfg"]), "--identity", "nosuch", "--port", "0", timeout=60)
    assert out.returncode == 2 and "nosuch/nosuch.pem is missing" in out.stderr, out.stderr
    missing = web["cfg"].with_name("no-users.yaml")
    data = yaml.safe_load(web["cfg"].read_text())
    data["web"]["users"] = str(missing.with_suffix(".json"))
    missing.write_text(yaml.safe_dump(data))
    out = ivm("web", "-c", str(missing), "--port", "0", timeout=60)
    assert out.returncode == 2 and "web users file" in out.stderr and "is missing" in out.stderr, out.stderr


def test_an_events_tile_is_its_own_frame_with_its_map_once_its_picture_comes():
    """Previews come a few times a second; the encoder sends the event's own frame once its score rose. Until it
    comes the tile shows the first preview after the event, then its own frame, composed with its own map."""
    st = WebState(gallery=4, separation=10)
    for seq in range(30, 34):
        st.add_score(score(seq, interesting=seq == 30, nmap=[[6.0]] if seq == 30 else [[0.0]]), now=float(seq))
    st.add_preview(preview(32), jpeg(100), now=32.0)  # the preview at its rate: frame 32, familiar
    st.add_event(event(30, 7.5))
    [g] = st.gallery_json()
    assert (g["seq"], g["thumb_seq"]) == (30, 32)  # for now, the next preview
    grey = decoded(st.thumb(g["id"]))[20, 20].astype(int)
    assert abs(int(grey[2]) - int(grey[0])) < 12  # no colour on it: frame 32's map is familiar
    assert [e["type"] for e in st.add_preview(preview(30), jpeg(100), now=33.5)] == ["gallery"]  # no live frame
    [g] = st.gallery_json()
    b, _, r = decoded(st.thumb(g["id"]))[20, 20].astype(int)
    assert g["thumb_seq"] == 30 and r - b > 60 and st.frame("front")[1] == 32  # its own frame and map; live as was
    st.add_preview(preview(33), jpeg(50), now=34.0)
    assert st.gallery_json()[0]["thumb_seq"] == 30  # a later preview replaces it no more
    st.add_event(event(45, 3.0))  # an event whose picture came before it: its own at once
    st.add_score(score(45, nmap=[[4.0]]), now=45.0)
    st.add_preview(preview(45), jpeg(100), now=45.0)
    assert st.gallery_json()[0]["thumb_seq"] == 45
    cam = st.cameras_json()[0]
    assert (cam["condition"], cam["reason"]) == ("starting", "")
