"""Foxglove: MCAP recordings read back with the independent ``mcap`` reader, and the live WebSocket server
spoken to by a minimal foxglove.websocket.v1 client of our own (``websockets``), not the SDK's helpers."""

from __future__ import annotations

import base64
import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
import zenoh
from mcap.reader import make_reader

from ivm.netutil import free_port
from shared.config import ZenohSettings
from shared.keys import Keys
from shared.transport import zenoh_config
from shared.wire import Score, from_json
from tests.conftest import IVM, clean_env, run_ivm, wait_for

IMAGE_SCHEMA = "foxglove.CompressedImage"


# ---------------------------------------------------------------------------- protobuf, by hand
def varint(buf: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = buf[i]
        out |= (b & 0x7F) << shift
        i, shift = i + 1, shift + 7
        if not b & 0x80:
            return out, i


def proto_fields(buf: bytes) -> dict[int, bytes | int]:
    """The top-level fields of a protobuf message (varints and length-delimited only: what CompressedImage uses)."""
    out: dict[int, bytes | int] = {}
    i = 0
    while i < len(buf):
        tag, i = varint(buf, i)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            out[field], i = varint(buf, i)
        elif wire == 2:
            n, i = varint(buf, i)
            out[field], i = bytes(buf[i:i + n]), i + n
        else:
            raise AssertionError(f"unexpected wire type {wire}")
    return out


def compressed_image(data: bytes) -> tuple[int, str, bytes, str]:
    """(timestamp ns, frame_id, data, format) of a foxglove.CompressedImage (fields 1 timestamp {1 sec, 2 nsec},
    2 data, 3 format, 4 frame_id: foxglove's CompressedImage.proto)."""
    f = proto_fields(data)
    ts = proto_fields(f.get(1, b""))
    return ts.get(1, 0) * 10**9 + ts.get(2, 0), f.get(4, b"").decode(), f[2], f[3].decode()


def read_mcap(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, bytes]]]]:
    """({topic: schema name}, {topic: [(log time, data), ...]}) of an MCAP file."""
    schemas, messages = {}, {}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=False):
            schemas[channel.topic] = schema.name if schema else ""
            messages.setdefault(channel.topic, []).append((msg.log_time, msg.data))
    return schemas, messages


# ---------------------------------------------------------------------------- ivm run --mcap
def test_ivm_run_records_one_mcap_that_foxglove_and_the_mcap_reader_read(tmp_path, bikes, one_torch_thread):
    n = 40
    out, mcap = tmp_path / "out", tmp_path / "run.mcap"
    run_ivm("run", str(bikes), "--out", str(out), "--limit", str(n), "--input-size", "160", "--mcap", str(mcap))
    assert not mcap.with_name("run.mcap.part").exists()
    schemas, msgs = read_mcap(mcap)
    assert schemas == {"/ivm/run/image": IMAGE_SCHEMA, "/ivm/run/novelty": IMAGE_SCHEMA, "/ivm/run/score": "ivm.Score",
                       "/ivm/run/event": "ivm.Event", "/ivm/memory/run/state": "ivm.MemoryState"}
    assert [len(msgs[f"/ivm/run/{t}"]) for t in ("image", "novelty", "score")] == [n, n, n]
    for topic, ms in msgs.items():
        times = [t for t, _ in ms]
        assert times == sorted(times), topic
    # the video's own clock: 25 fps from the run's start
    st = [t for t, _ in msgs["/ivm/run/score"]]
    assert np.allclose(np.diff(st), 40e6, atol=1e3)

    results = [line.split() for line in (out / "results.txt").read_text().splitlines()]
    scores = [json.loads(d) for _, d in msgs["/ivm/run/score"]]
    assert [s["seq"] for s in scores] == [int(i) for i, _ in results]
    assert [f"{s['score']:.6f}" for s in scores] == [v for _, v in results]
    summary = json.loads((out / "summary.json").read_text())
    assert [s["seq"] for s in scores if s["decision"] == 1] == summary["interesting"]
    assert [json.loads(d)["seq"] for _, d in msgs["/ivm/run/event"]] == summary["interesting"] == [0, 30]

    for (t_img, img), (t_nov, nov), t_score in zip(msgs["/ivm/run/image"], msgs["/ivm/run/novelty"], st,
                                                   strict=True):
        assert t_img == t_nov == t_score
        stamp, frame_id, data, fmt = compressed_image(img)
        assert (stamp, frame_id, fmt) == (t_img, "run", "jpeg")
        frame = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert frame.shape == (272, 640, 3)  # bikes.mp4 as it is, not the model's square
        heat = cv2.imdecode(np.frombuffer(compressed_image(nov)[2], np.uint8), cv2.IMREAD_COLOR)
        assert heat.shape == frame.shape
    # frame 0 of a fresh memory is all new: red somewhere; a familiar frame's map is blue (no red at all)
    maps = [cv2.imdecode(np.frombuffer(compressed_image(d)[2], np.uint8), cv2.IMREAD_COLOR) for _, d in
            msgs["/ivm/run/novelty"]]
    red = [int(((m[..., 2] > 100) & (m[..., 0] < 60)).sum()) for m in maps]  # JET: hi is dark red, lo dark blue
    assert red[0] > 0 and min(red) == 0

    states = [json.loads(d) for _, d in msgs["/ivm/memory/run/state"]]
    assert [s["phase"] for s in states] == ["start", "end"]
    assert states[0]["writes"] == 0 < states[1]["writes"]
    assert msgs["/ivm/memory/run/state"][0][0] == st[0] and msgs["/ivm/memory/run/state"][1][0] == st[-1]


# ---------------------------------------------------------------------------- foxglove.websocket.v1, by hand
# foxglove-sdk's server (0.30) asks for the subprotocol name "foxglove.sdk.v1" in the handshake; its messages are
# foxglove.websocket.v1's (ws-protocol's spec: serverInfo, advertise, subscribe, binary messageData), as Foxglove
# says of the two names (and the ROS 2 foxglove_bridge 3.x does the same). ivm's front answers both names:
# Lichtblick and older Foxglove Studio offer only "foxglove.websocket.v1".
SUBPROTOCOL = "foxglove.sdk.v1"
LEGACY = "foxglove.websocket.v1"
MESSAGE_DATA = 0x01  # server binary opcode: uint32 subscription id, uint64 log time (ns), payload (all LE)


class FoxgloveClient:
    """A minimal client of the foxglove.websocket.v1 messages: serverInfo, advertise, subscribe, binary messageData."""

    def __init__(self, url: str, subprotocol: str = SUBPROTOCOL, origin: str | None = None) -> None:
        from websockets.sync.client import connect
        self.stack = contextlib.ExitStack()
        self.ws = self.stack.enter_context(connect(url, subprotocols=[subprotocol], open_timeout=20, max_size=None,
                                                   origin=origin, proxy=None))
        assert self.ws.subprotocol == subprotocol
        self.info: dict = {}
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.subs: dict[int, str] = {}  # subscription id -> topic

    def wait_channels(self, topics: list[str], timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while not set(topics) <= set(self.channels):
            assert time.monotonic() < end, f"not advertised: {set(topics) - set(self.channels)}"
            self.recv(end - time.monotonic())

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for t in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = t
            subs.append({"id": sid, "channelId": self.channels[t]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def recv(self, timeout: float) -> tuple[str, int, bytes] | None:
        """The next message data (topic, log time, payload); control messages are taken in on the way."""
        msg = self.ws.recv(timeout=max(0.01, timeout))
        if isinstance(msg, str):
            op = json.loads(msg)
            if op["op"] == "serverInfo":
                self.info = op
            elif op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})
            return None
        assert msg[0] == MESSAGE_DATA, msg[:1]
        sid, log_time = struct.unpack_from("<IQ", msg, 1)
        return self.subs[sid], log_time, bytes(msg[13:])

    def collect(self, seconds: float, until_bytes: int | None = None,
                until: Callable[[list[tuple[str, int, bytes]]], bool] | None = None) -> list[tuple[str, int, bytes]]:
        """Messages (topic, log time, data) for at most ``seconds``, or until their data reach ``until_bytes``, or
        until ``until(messages so far)``."""
        out, end, size = [], time.monotonic() + seconds, 0
        while (time.monotonic() < end and (until_bytes is None or size < until_bytes)
               and (until is None or not until(out))):
            try:
                got = self.recv(end - time.monotonic())
            except TimeoutError:
                break
            if got is not None:
                out.append(got)
                size += len(got[2])
        return out

    def close(self) -> None:
        self.stack.close()


def stalled_client(port: int, channel_ids: list[int]) -> socket.socket:
    """A client that subscribes and then never reads (a tiny receive buffer): the slowest client there is."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
               f"Sec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:
        head += s.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    body = json.dumps({"op": "subscribe", "subscriptions": [{"id": i + 1, "channelId": c}
                                                            for i, c in enumerate(channel_ids)]}).encode()
    mask = os.urandom(4)
    assert len(body) < 126
    s.sendall(bytes([0x81, 0x80 | len(body)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(body)))
    return s


@pytest.fixture(scope="module")
def foxglove_up(tmp_path_factory, bikes):
    """``ivm up --foxglove --mcap`` on the clip in a loop at its own rate, as a live camera (previews 640 px, as
    fast as they come); browser pages of ``http://127.0.0.1:<page_port>`` may connect (and Foxglove's app), others
    not."""
    tmp = tmp_path_factory.mktemp("fox")
    port, fport, page_port = free_port(), free_port(), free_port()
    robot = f"fox{os.getpid()}"
    cfg = {"robot": robot, "hub": None, "router": [f"tcp/127.0.0.1:{port}"],
           "zenoh": {"connect": [f"tcp/127.0.0.1:{port}"]},
           "cameras": [{"name": "front", "source": str(bikes), "loop": True, "realtime": True}],
           "settings": {"input_size": 160}, "web": {"preview_fps": 30, "preview_width": 640},
           "foxglove": {"backlog": 8, "origins": ["https://app.foxglove.dev", f"http://127.0.0.1:{page_port}"]}}
    (tmp / "up.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    mcap = tmp / "up.mcap"
    up = subprocess.Popen([*IVM, "up", "-c", str(tmp / "up.yaml"), "--foxglove", "--foxglove-port", str(fport),
                           "--mcap", str(mcap), "--run-dir", str(tmp / "run")], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in up.stdout:
        lines.append(line)
        if "all running" in line or "exited" in line:
            break
    assert any("all running" in line for line in lines), "".join(lines)
    conf = zenoh_config(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[]))
    session = zenoh.open(conf)
    scores: dict[int, float] = {}
    sub = session.declare_subscriber(Keys(robot).score("front"),
                                     lambda s: scores.__setitem__(*(lambda m: (m.seq, m.score))(
                                         from_json(s.payload.to_bytes(), Score))))
    state = {"up": up, "url": f"ws://127.0.0.1:{fport}", "port": fport, "mcap": mcap, "scores": scores,
             "run": tmp / "run", "page_port": page_port}
    try:
        yield state
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            try:
                state["out"] = up.communicate(timeout=90)[0]
            except subprocess.TimeoutExpired:
                up.kill()
        sub.undeclare()
        session.close()


TOPICS = ["/ivm/front/image", "/ivm/front/novelty", "/ivm/front/score", "/ivm/front/event"]


def test_a_foxglove_client_sees_every_channel_and_decodes_the_messages(foxglove_up):
    c = FoxgloveClient(foxglove_up["url"])
    try:
        c.wait_channels(TOPICS)
        assert c.info["name"].startswith("ivm fox")
        ch = c.channels
        assert (ch["/ivm/front/image"]["schemaName"], ch["/ivm/front/image"]["encoding"]) == (IMAGE_SCHEMA, "protobuf")
        assert (ch["/ivm/front/score"]["schemaName"], ch["/ivm/front/score"]["encoding"]) == ("ivm.Score", "json")
        props = json.loads(ch["/ivm/front/score"]["schema"])["properties"]
        assert {"score", "decision", "interesting", "seq"} <= set(props)
        c.subscribe(TOPICS[:3])
        enough = {"/ivm/front/score": 21, "/ivm/front/image": 4, "/ivm/front/novelty": 1}
        got = c.collect(300.0, until=lambda got: all(sum(t == topic for t, _, _ in got) >= n
                                                      for topic, n in enough.items()))
    finally:
        c.close()
    by = {t: [(lt, d) for tt, lt, d in got if tt == t] for t in TOPICS[:3]}
    assert all(len(by[t]) >= n for t, n in enough.items()), {t: len(v) for t, v in by.items()}
    scores = [json.loads(d) for _, d in by["/ivm/front/score"]]
    assert all(s["decision"] in (0, 1) and isinstance(s["score"], float) for s in scores)
    _the_scores_are_those_on_zenoh(scores, foxglove_up)
    for lt, d in by["/ivm/front/image"]:
        stamp, frame_id, data, fmt = compressed_image(d)
        assert stamp == lt and frame_id == "front" and fmt == "jpeg"
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (272, 640, 3)
    heat = cv2.imdecode(np.frombuffer(compressed_image(by["/ivm/front/novelty"][-1][1])[2], np.uint8),
                        cv2.IMREAD_COLOR)
    assert heat.shape == (272, 640, 3)


def test_a_client_offering_only_foxglove_websocket_v1_gets_the_same_channels_and_messages(foxglove_up):
    """What Lichtblick and older Foxglove Studio offer: the subprotocol name foxglove.websocket.v1 alone."""
    sdk, legacy = FoxgloveClient(foxglove_up["url"]), FoxgloveClient(foxglove_up["url"], LEGACY)
    try:
        sdk.wait_channels(TOPICS)
        legacy.wait_channels(TOPICS)
        assert legacy.info["name"] == sdk.info["name"]
        assert legacy.channels == sdk.channels  # the same channels: ids, schemas, encodings
        legacy.subscribe(["/ivm/front/score", "/ivm/front/image"])
        got = legacy.collect(30.0, until_bytes=1)
        while not {"/ivm/front/score", "/ivm/front/image"} <= {t for t, _, _ in got}:
            more = legacy.collect(30.0, until_bytes=1)
            assert more, f"nothing more after {[t for t, _, _ in got]}"
            got += more
    finally:
        sdk.close()
        legacy.close()
    scores = [json.loads(d) for t, _, d in got if t == "/ivm/front/score"]
    assert all(s["decision"] in (0, 1) for s in scores)
    _the_scores_are_those_on_zenoh(scores, foxglove_up)
    lt, d = next((lt, d) for t, lt, d in got if t == "/ivm/front/image")
    stamp, frame_id, data, fmt = compressed_image(d)
    assert (stamp, frame_id, fmt) == (lt, "front", "jpeg")
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (272, 640, 3)


def _the_scores_are_those_on_zenoh(scores: list[dict], up: dict) -> None:
    """Each Foxglove score of a frame the test's own Zenoh subscriber heard is the score published there; the two
    must share frames (none in common would compare nothing)."""
    heard = up["scores"]
    wait_for(lambda: max(s["seq"] for s in scores) <= max(heard, default=-1), 60, "Zenoh's scores of those frames",
             (up["up"],))
    common = [s for s in scores if s["seq"] in heard]
    assert common, ([s["seq"] for s in scores], sorted(heard)[-5:])
    assert all(s["score"] == pytest.approx(heard[s["seq"]], abs=1e-9) for s in common), common


def handshake(url: str, **kwargs) -> tuple[int, str]:
    """(HTTP status, body) of a WebSocket handshake the server refused; AssertionError if it accepted it."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect
    try:
        with connect(url, open_timeout=20, proxy=None, **kwargs):
            pass
    except InvalidStatus as e:
        return e.response.status_code, e.response.body.decode()
    raise AssertionError(f"accepted: {kwargs}")


def test_a_page_of_another_origin_or_a_foreign_subprotocol_is_refused_in_one_logged_line(foxglove_up):
    url, log = foxglove_up["url"], foxglove_up["run"] / "foxglove.log"
    # the positive controls on the same path: no Origin (an app, not a page), and an allowed page's Origin
    for origin in (None, "https://app.foxglove.dev", f"http://127.0.0.1:{foxglove_up['page_port']}"):
        c = FoxgloveClient(url, LEGACY, origin=origin)
        c.wait_channels(TOPICS[:1])
        c.close()
    before = log.read_text().count("refused a client")
    assert before == 0  # the controls were not refused
    status, body = handshake(url, subprotocols=[LEGACY], origin="http://attacker.example")
    assert status == 403 and "Origin 'http://attacker.example' is not allowed" in body
    status, body = handshake(url, subprotocols=["foxglove.websocket.v2"])
    assert status == 400 and "foxglove.websocket.v2" in body and LEGACY in body
    status, body = handshake(url)  # no subprotocol at all
    assert status == 400 and "subprotocols offered: none" in body
    def refusals() -> list[str]:
        return [x for x in log.read_text().splitlines() if "refused a client" in x]
    wait_for(lambda: len(refusals()) >= before + 3, 30, "three refusals logged", (foxglove_up["up"],))
    new = refusals()[before:]
    assert len(new) == 3  # one line each
    assert "HTTP 403" in new[0] and "attacker.example" in new[0] and "foxglove.origins" in new[0]
    assert "HTTP 400" in new[1] and "foxglove.websocket.v2" in new[1] and "HTTP 400" in new[2]
    # the SDK's own server behind the front: on loopback, and only over TLS with a certificate nobody else trusts
    sdk_port = int(log.read_text().split("wss://127.0.0.1:")[1].split(",")[0].split(")")[0])
    import ssl

    from websockets.sync.client import connect
    with pytest.raises(ssl.SSLCertVerificationError):
        connect(f"wss://127.0.0.1:{sdk_port}", subprotocols=[SUBPROTOCOL], open_timeout=20, proxy=None)
    with pytest.raises(Exception) as plain:  # noqa: PT011 - a TLS server answers a plain request with no handshake
        connect(f"ws://127.0.0.1:{sdk_port}", subprotocols=[SUBPROTOCOL], open_timeout=20, proxy=None)
    assert "101" not in str(plain.value)
    c = FoxgloveClient(url)  # and the front still serves
    c.wait_channels(TOPICS)
    c.close()
    assert foxglove_up["up"].poll() is None


PAGE = "<!doctype html><title>a page</title><link rel=icon href='data:,'><p>a page</p>"
OPEN_SOCKET = """url => new Promise(done => {
    const ws = new WebSocket(url, ["foxglove.websocket.v1"]);
    ws.onmessage = e => { done(["message", JSON.parse(e.data).op]); ws.close(); };
    ws.onerror = () => done(["error"]);
})"""


def test_a_browser_page_of_another_site_cannot_read_the_cameras(foxglove_up, browser, tmp_path):
    """What the red team did, in Chromium: a page of another origin opens the Foxglove WebSocket. The allowed page's
    (the same server, 127.0.0.1 and the port foxglove.origins names) gets the server's messages; the other's not."""
    import functools
    import threading
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
    (tmp_path / "index.html").write_text(PAGE)
    server = ThreadingHTTPServer(("127.0.0.1", foxglove_up["page_port"]),
                                 functools.partial(SimpleHTTPRequestHandler, directory=str(tmp_path)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    context = browser.new_context()
    try:
        page = context.new_page()
        page.goto(f"http://127.0.0.1:{foxglove_up['page_port']}/")
        assert page.evaluate(OPEN_SOCKET, foxglove_up["url"]) == ["message", "serverInfo"]  # the positive control
        page.goto(f"http://attacker.example:{foxglove_up['page_port']}/")
        assert page.inner_text("body") == "a page"  # the same page, of another origin
        assert page.evaluate(OPEN_SOCKET, foxglove_up["url"]) == ["error"]
        page.goto(f"http://127.0.0.1:{foxglove_up['page_port']}/")
        assert page.evaluate(OPEN_SOCKET, foxglove_up["url"]) == ["message", "serverInfo"]  # nothing broken
    finally:
        context.close()
        server.shutdown()
        server.server_close()
    log = (foxglove_up["run"] / "foxglove.log").read_text()
    assert f"Origin 'http://attacker.example:{foxglove_up['page_port']}' is not allowed" in log


def test_the_handshake_policy_and_the_exposure_checks():
    from ivm.foxglove.front import choose_subprotocol, handshake_refusal
    from ivm.foxglove.service import check_exposure
    from shared.config import DeployConfig
    ok = ["https://app.foxglove.dev"]
    assert handshake_refusal(None, [LEGACY], ok) is None and handshake_refusal(ok[0], [SUBPROTOCOL], ok) is None
    assert handshake_refusal("https://app.foxglove.dev.evil.example", [LEGACY], ok)[0] == 403
    assert handshake_refusal("null", [LEGACY], ok)[0] == 403  # a sandboxed frame of any site says null
    assert handshake_refusal(None, ["x", "y"], ok) == (400, "subprotocols offered: x, y; this server speaks "
                                                           "foxglove.sdk.v1 or foxglove.websocket.v1")
    assert choose_subprotocol([LEGACY, SUBPROTOCOL]) == SUBPROTOCOL and choose_subprotocol([LEGACY]) == LEGACY
    from ivm.foxglove.front import Outbox
    box = Outbox(backlog=2)
    data = [b"\x01" + bytes([i]) for i in range(4)]
    assert box.put('{"op":"advertise"}') and box.put(data[0]) and box.put(data[1]) and box.put(data[2])
    assert box.put(b"\x02time")  # binary, but not message data: kept
    assert box.dropped == 1 and [box.get() for _ in range(4)] == ['{"op":"advertise"}', data[1], data[2], b"\x02time"]
    assert box.get() is None and box.data == 0
    assert box.put("a") and box.put("b") and not box.put("c")  # a third control message waiting: disconnect
    assert check_exposure(DeployConfig()) == []
    [loud] = check_exposure(DeployConfig(foxglove={"host": "0.0.0.0"}))
    assert loud.startswith("WARNING: listening on 0.0.0.0, beyond loopback, over plain WebSocket (ws://) with no "
                           "login: anyone on the network reads the cameras; use foxglove.host: 127.0.0.1")


def test_a_plain_server_beyond_loopback_says_so_loudly():
    """The web view's WARNING, for the Foxglove server listening on every interface of a plain deployment."""
    fx = subprocess.Popen([*IVM, "foxglove", "--host", "0.0.0.0", "--port", "0"], env=clean_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in fx.stdout:
            lines.append(line)
            if "ws://0.0.0.0:" in line:
                break
    finally:
        fx.send_signal(signal.SIGINT)
        fx.communicate(timeout=60)
    assert fx.returncode == 0 and "ws://0.0.0.0:" in lines[-1], lines
    assert "WARNING: listening on 0.0.0.0, beyond loopback, over plain WebSocket (ws://) with no login" in lines[-2]


def test_a_stalled_client_loses_messages_and_slows_nobody(foxglove_up):
    fast = FoxgloveClient(foxglove_up["url"])
    try:
        fast.wait_channels(TOPICS)
        slow = stalled_client(foxglove_up["port"], [fast.channels[t]["id"] for t in TOPICS[:3]])
        fast.subscribe(TOPICS[:3])
        # enough for the stalled client to overflow what the kernel buffers for it (its server's send
        # buffer at most tcp_wmem's maximum): beyond that, what it misses is the server's dropping
        wmem = int(Path("/proc/sys/net/ipv4/tcp_wmem").read_text().split()[2])
        got = fast.collect(60.0, until_bytes=3 * wmem)
    finally:
        fast.close()
    # the fast client kept getting frames and scores at the pipeline's pace, the whole time
    assert sum(len(d) for *_, d in got) >= 3 * wmem, "the pipeline sent too little to fill the kernel's buffers"
    fast_scores = [json.loads(d)["seq"] for t, _, d in got if t == "/ivm/front/score"]
    assert len(fast_scores) > 20, len(fast_scores)
    # the stalled one, drained now: what the kernel's buffers held, then its queue (8 messages, the newest):
    # the rest was dropped for it alone.  It reads until a score of a frame after the fast client's last one comes:
    # everything of the fast client's period has come by then
    data, later = b"", False
    slow.settimeout(120)
    while not later and (chunk := slow.recv(1 << 20)):  # it reads now: new messages keep coming
        data += chunk
        later = any(op == 2 and struct.unpack_from("<I", p, 1)[0] == 3 and json.loads(p[13:])["seq"] > fast_scores[-1]
                    for op, p in server_frames(data))
    slow.close()
    assert later, "the stalled client's connection ended"
    slow_scores = [seq for op, p in server_frames(data) if op == 2 and struct.unpack_from("<I", p, 1)[0] == 3
                   and (seq := json.loads(p[13:])["seq"]) <= fast_scores[-1]]  # the same period as the fast one's
    # every frame scored in its period, in order (the camera plays live: a frame it dropped while the pipeline was
    # behind was never scored; the scores published are those heard on Zenoh)
    published = sorted(q for q in list(foxglove_up["scores"]) if fast_scores[0] <= q <= fast_scores[-1])
    assert fast_scores == sorted(set(fast_scores)) and set(published) <= set(fast_scores), (fast_scores, published)
    assert len(published) > 20, published  # heard on Zenoh too: the check above is not of an empty set
    assert len(slow_scores) < 0.8 * len(fast_scores), (len(slow_scores), len(fast_scores))
    # dropped, not delayed: a client that is only behind has, by its first score of a later frame, every one since
    # its first; this one misses some
    assert slow_scores, "the stalled client got no score"
    missed = sorted({q for q in published if q >= slow_scores[0]} - set(slow_scores))
    assert missed, (slow_scores[0], slow_scores[-1], fast_scores[-1])


def server_frames(data: bytes) -> list[tuple[int, bytes]]:
    """(opcode, payload) of the unmasked WebSocket frames a server sent (a torn last one left out)."""
    out, i = [], 0
    while i + 2 <= len(data):
        op, n, j = data[i] & 0x0F, data[i + 1] & 0x7F, i + 2
        size = {126: 2, 127: 8}.get(n, 0)  # an extended length follows
        if j + size > len(data):
            break  # torn within its header
        if size:
            n, j = struct.unpack_from(">H" if size == 2 else ">Q", data, j)[0], j + size
        if j + n > len(data):
            break
        out.append((op, data[j:j + n]))
        i = j + n
    return out


def test_ivm_up_records_every_camera_into_one_mcap(foxglove_up):
    up = foxglove_up["up"]
    wait_for(lambda: len(foxglove_up["scores"]) > 60, 120, "60 scores heard", (up,))
    up.send_signal(signal.SIGINT)
    foxglove_up["out"] = up.communicate(timeout=90)[0]
    assert up.returncode == 0, foxglove_up["out"]
    schemas, msgs = read_mcap(foxglove_up["mcap"])
    assert {t: schemas[t] for t in TOPICS[:3]} == {TOPICS[0]: IMAGE_SCHEMA, TOPICS[1]: IMAGE_SCHEMA,
                                                   TOPICS[2]: "ivm.Score"}
    for topic, ms in msgs.items():
        times = [t for t, _ in ms]
        assert times == sorted(times), topic
    scores = [json.loads(d) for _, d in msgs["/ivm/front/score"]]
    heard = foxglove_up["scores"]
    common = [s for s in scores if s["seq"] in heard]
    assert len(common) > 0.9 * len(scores) > 50
    assert all(s["score"] == pytest.approx(heard[s["seq"]], abs=1e-9) for s in common)
    # the first frame scored (a live camera's first frames go by while the encoder starts) is the first event
    assert [json.loads(d)["seq"] for _, d in msgs["/ivm/front/event"]][:1] == [scores[0]["seq"]]
    states = [json.loads(d) for _, d in msgs["/ivm/memory/main/state"]]
    assert states[0]["phase"] == "start" and states[-1]["phase"] == "end" and states[-1]["writes"] > 0
    imgs = msgs["/ivm/front/image"]
    assert len(imgs) > 10 and len(msgs["/ivm/front/novelty"]) > 0.8 * len(imgs)
    log = (foxglove_up["run"] / "foxglove.log").read_text()
    assert "stopped:" in log


def test_a_recorder_keeps_the_unfinished_file_of_one_that_died(tmp_path):
    """ivm up restarts a recorder that died with the same --mcap: what the dead one wrote is kept beside it."""
    mcap = tmp_path / "m.mcap"
    (tmp_path / "m.mcap.part").write_bytes(b"what a killed recorder wrote")
    (tmp_path / "m.mcap.1.part").write_bytes(b"an older one")
    rec = subprocess.Popen([*IVM, "foxglove", "--no-server", "--mcap", str(mcap)], env=clean_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        for line in rec.stdout:
            lines.append(line)
            if f"MCAP {mcap}" in line:
                break
        assert any("kept as" in x and "m.mcap.2.part" in x for x in lines), "".join(lines)
    finally:
        rec.send_signal(signal.SIGINT)
        out = rec.communicate(timeout=60)[0]
    assert rec.returncode == 0, out
    assert (tmp_path / "m.mcap.2.part").read_bytes() == b"what a killed recorder wrote"
    assert (tmp_path / "m.mcap.1.part").read_bytes() == b"an older one"
    assert read_mcap(mcap)[0] == {}  # its own recording, finished: a valid MCAP (nothing was published)


def layout_topics(node) -> set[str]:
    """The topics a Foxglove layout (JSON) reads."""
    out: set[str] = set()
    if isinstance(node, dict):
        for k, v in node.items():
            if k in ("imageTopic", "topic", "topicPath") and isinstance(v, str):
                out.add(v)
            elif k == "value" and isinstance(v, str) and v.startswith("/"):
                out.add(v.rsplit(".", 1)[0])
            else:
                out |= layout_topics(v)
    elif isinstance(node, list):
        for v in node:
            out |= layout_topics(v)
    return out


def test_the_shipped_layouts_are_what_ivm_writes_and_read_ivms_channels(tmp_path):
    from ivm.foxglove.channels import Recorder
    root = Path(__file__).parent.parent / "deploy" / "foxglove"
    for name, cams in (("bikes", ["bikes"]), ("run", ["run"]), ("front-rear", ["front", "rear"])):
        out = tmp_path / f"{name}.json"
        run_ivm("foxglove", "--layout", str(out), *[a for c in cams for a in ("--layout-camera", c)])
        assert out.read_text() == (root / f"{name}.json").read_text(), f"deploy/foxglove/{name}.json is stale"
        lay = json.loads(out.read_text())
        shown = layout_topics(lay)
        assert shown <= {t for c in cams for t in Recorder.topics(c)}
        assert {f"/ivm/{c}/{w}" for c in cams for w in ("image", "novelty", "score")} <= shown
        panels = json.dumps(lay)
        assert '"panelType": "Plot"' in panels and '"overlayTopics"' in panels


def test_bad_foxglove_and_mcap_flags_are_one_line_errors(tmp_path, bikes):
    from tests.conftest import ivm
    for args, says in ((["foxglove", "--no-server"], "nothing to do"),
                       (["foxglove", "--layout", str(tmp_path / "l.json"), "--layout-camera", "a b"], "camera 'a b'"),
                       (["run", str(bikes), "--out", str(tmp_path / "o"), "--limit", "2", "--input-size", "160",
                         "--mcap", "/proc/nope/x.mcap"], "--mcap /proc/nope/x.mcap: cannot be written")):
        out = ivm(*args, timeout=120)
        assert out.returncode != 0 and says in out.stderr.strip().splitlines()[-1], out.stderr
        assert all(line.startswith("ivm ") for line in out.stderr.strip().splitlines())
    assert not (tmp_path / "o" / "results.txt").exists()


def test_ivm_up_refuses_a_secure_foxglove_beyond_loopback_before_starting_anything(tmp_path, certs):
    """The same file with Foxglove on loopback passes the check (the control), and on 0.0.0.0 ``ivm up`` says why in
    one line and starts no service (a refusal in the child alone would be restarted until ``ivm up`` gave up)."""
    import yaml

    from ivm.foxglove.service import check_exposure
    from ivm.netutil import free_port
    from shared.config import DeployConfig

    from .conftest import ivm, secure_config
    cfg = secure_config(tmp_path, certs["ours"], free_port(), foxglove={"host": "127.0.0.1", "port": free_port()})
    data = yaml.safe_load(cfg.read_text())
    assert check_exposure(DeployConfig.model_validate(data)) == []
    data["foxglove"]["host"] = "0.0.0.0"
    cfg.write_text(yaml.safe_dump(data))
    run = tmp_path / "run"
    out = ivm("up", "-c", str(cfg), "--foxglove", "--run-dir", str(run))
    assert out.returncode != 0 and "foxglove.host 0.0.0.0: in a secure deployment" in out.stderr, out.stderr
    assert len(out.stderr.strip().splitlines()) == 1 and not list(run.glob("*.log")), out.stderr
