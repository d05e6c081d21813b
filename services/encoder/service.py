"""Encoder service: reads one or more cameras and publishes their feature tensors.

Inputs: the configured cameras (video file, image folder, camera index, rtsp/http URL, ROS bag,
``zenoh/KEY``: framed Image messages or JPEG/PNG bytes published on a Zenoh key, or
``ros2:/TOPIC``: sensor_msgs Image or CompressedImage over rmw_zenoh, see ``ros2.py``).
Outputs: ``camera/<cam>/features`` (framed Features, congestion control BLOCK, since DROP
can lose large fragmented messages), ``camera/<cam>/status`` (JSON CameraStatus, published
on change and answered as a query), ``camera/<cam>/preview`` (framed Preview: a small JPEG, at
most ``web.preview_fps`` a second and only while someone subscribes, congestion control DROP:
a slow viewer loses previews, never slows the pipeline).

Flow control: the encoder also listens to ``camera/<cam>/raw`` (the memory's score of each
frame) and keeps at most ``encoder.in_flight`` frames of a camera, and ``encoder.in_flight_total``
over all its cameras, sent and not yet scored (default 2 and 2: one being stepped, one waiting;
the camera served least recently goes next).  Beyond that a file waits, and a live camera's
newest frame waits in its slot while older ones are dropped there: an encoder faster than
the memory no longer fills the memory's queue (where frames waited and were dropped).  A frame
unscored for ``encoder.ack_timeout`` seconds stops counting; a camera whose scores never came
back (no memory yet, only another subscriber of its features, no access to its raw key) runs
without flow control until one does, each switch said in the log.

On a CPU one frame is encoded at a time, the least recently served camera's (a batch costs more per
frame there); on an accelerator the waiting cameras' frames go in one pass.  Each camera keeps
one frame at most (see ``cameras.py``): when the service falls behind, live cameras drop
their older frames instead of queueing them.  A file read frame by frame is pulled: its reader
decodes ahead, and offers (and stamps) its next frame when the encoder asks for it, that is when
it would be encoded at once; so it never waits in the slot while another frame is encoded.

Links that drop: each time a memory starts listening to a camera (at start, and after a link,
router or memory came back) the encoder asks ``memory/*/last`` where that camera's stream
stands.  A file read frame by frame waits while nobody listens, then resumes right after the
last frame the memory has (the frames lost in the cut are sent again; a restarted encoder does
not start again at frame 0).  A live camera (or a file played in real time) goes on while
nobody listens: those frames, and the ones sent that never arrived, are counted in its status
(``lost_frames``), and its frames are numbered after the memory's last one.  The memory refuses
a frame it has already, so nothing is written twice.

Run it with ``ivm encoder --config FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np
import torch
import zenoh

from shared import ros2
from shared.config import CameraSettings, DeployConfig
from shared.ros2_node import RosNode
from shared.transport import (
    FRAMED,
    JSON,
    RemoteError,
    StopFlag,
    get,
    guarded,
    instance_id,
    log,
    reply_json,
    service_session,
)
from shared.wire import (
    CameraStatus,
    Features,
    Image,
    Preview,
    RawScore,
    StreamPositions,
    WireError,
    decode,
    encode,
    from_json,
    to_json,
)

from .cameras import CameraReader, Frame, LatestSlot, file_source, prepare_view
from .extract import build_extractor
from .ros2 import Ros2Images, ros2_topic
from .sources import SourceError, decode_image, jpeg_preview

SERVICE = "encoder"
MAX_BATCH = 16
SYNC_TRIES, SYNC_EVERY = 10, 0.3  # asking the memory where a stream stands: tries, seconds apart
STATUS_EVERY = 1.0  # seconds between status publications while the counters change
ASK_WAIT = 0.1  # seconds a pulled file's frame, asked for, keeps its place in the batch (then others go)
SENT_KEPT = 4096  # sequence numbers of a live camera's frames sent since the memory last answered


def memory_last(session: zenoh.Session, keys, camera: str, timeout: float = 2.0) -> int | None:
    """The last frame of ``camera`` the memories have (-1: none), or None when no memory answered."""
    try:
        replies = get(session, keys.last("*", camera), timeout=timeout, all_replies=True)
    except RemoteError:
        return None
    return max(from_json(data, StreamPositions).last.get(camera, -1) for _, data in replies)


_ROS_NODES: dict[int, RosNode] = {}


def ros_node(session: zenoh.Session, deploy: DeployConfig) -> RosNode:
    """The ROS 2 node ``<ros2.node>_encoder`` of this session, whose subscriptions ROS tools see (made once; its
    tokens go with the session)."""
    if id(session) not in _ROS_NODES:
        cfg = deploy.ros2
        _ROS_NODES[id(session)] = RosNode(session, ros2.domain_id() if cfg.domain_id is None else cfg.domain_id,
                                          f"{cfg.node}_encoder", humble=cfg.distro == "humble")
    return _ROS_NODES[id(session)]


def decode_camera_image(data: bytes, what: str) -> tuple[np.ndarray, Image | None]:
    """An image published on a Zenoh key: a framed Image (rgb8/bgr8) or JPEG/PNG bytes."""
    if data[:3] == b"IVM":
        msg, arr = decode(data, Image)
        if arr is None or arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
            raise WireError(f"{what}: expected a (H, W, 3) uint8 image, got "
                            f"{None if arr is None else (list(arr.shape), str(arr.dtype))}")
        return (arr[..., ::-1] if msg.encoding == "bgr8" else arr), msg
    try:
        return decode_image(data, what), None
    except SourceError as e:
        raise WireError(str(e)) from None


class Camera:
    """One camera: its slot, its reader (or Zenoh subscriber), its publishers and status."""

    def __init__(self, cam: CameraSettings, deploy: DeployConfig, session: zenoh.Session, keys, notify,
                 stop: threading.Event) -> None:
        self.cfg, self.name = cam, cam.name
        self.session, self.keys = session, keys
        size = deploy.settings.input_size
        self.slot = LatestSlot(notify)
        self.status = CameraStatus(camera=cam.name, state="dropped", message="not opened yet")
        self.pub = session.declare_publisher(keys.features(cam.name), encoding=FRAMED,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.status_lock = threading.RLock()  # the reader thread and the main loop both publish the status
        # BLOCK: a status is small and is not sent again until it changes (a dropped "finished" stays lost)
        self.status_pub = session.declare_publisher(keys.status(cam.name), encoding=JSON,
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        self.preview_pub = session.declare_publisher(keys.preview(cam.name), encoding=FRAMED,
                                                     congestion_control=zenoh.CongestionControl.DROP,
                                                     priority=zenoh.Priority.DATA_LOW)
        self.preview_every = 1.0 / deploy.web.preview_fps if deploy.web.preview_fps > 0 else None
        self.preview_width = deploy.web.preview_width
        self.next_preview = 0.0
        self.reader: CameraReader | None = None
        self.sub = None
        self.puller: threading.Thread | None = None
        self.size = size
        self.published = 0
        self.lost = 0  # live frames the memory never got (see the module's docstring)
        self.last_sent = -1
        self.sent: collections.deque[int] = collections.deque(maxlen=SENT_KEPT)
        self.connected = False  # a memory listens
        self.synced = False  # ... and said where this stream stands
        self._sync_tries, self._sync_at = 0, 0.0
        self._published_status: tuple = ()
        # flow control: frames sent and not yet scored (their raw score seen), oldest first
        self.in_flight, self.ack_timeout = deploy.encoder.in_flight, deploy.encoder.ack_timeout
        self.served_at = 0.0  # when a frame was last taken from its slot (the least recently served goes next)
        self.asked_at: float | None = None  # a pulled file: when its reader was asked for the frame to come
        self.tracked = bool(self.in_flight or deploy.encoder.in_flight_total)  # False: off, or no scores come back
        self.flight: collections.deque[tuple[int, float]] = collections.deque()
        self.flight_lock = threading.Lock()
        self.acked, self.acks_seen, self.unscored = -1, False, 0
        self.notify = notify
        topic = ros2_topic(cam.source)
        if topic is not None:
            self._count = 0
            self.sub = Ros2Images(session, topic, lambda line: log(SERVICE, f"camera {self.name}: {line}"),
                                  node=ros_node(session, deploy))
            self.set_status("dropped", f"waiting for ROS 2 images on {topic} ({', '.join(self.sub.keys)})")
            self.puller = threading.Thread(target=self._pull_ros_images, args=(stop,), name=f"ros2-{cam.name}",
                                           daemon=True)
        elif cam.source.startswith("zenoh/"):
            self._count = 0
            self.sub = session.declare_subscriber(cam.source.removeprefix("zenoh/"), self._on_image)
            self.set_status("dropped", f"waiting for images on {cam.source.removeprefix('zenoh/')}")
        else:
            opener, fps, period = file_source(cam.source, None, cam.stride, cam.topic)
            realtime = cam.live if cam.realtime is None else cam.realtime
            self.reader = CameraReader(cam.name, opener, self.slot, live=cam.live, realtime=realtime,
                                       loop=cam.loop, fps=fps, stop=stop, on_status=self.set_status, period=period,
                                       limit=cam.limit, stride=cam.stride,
                                       prep=lambda im: prepare_view(im, size, self.preview_width))
        # a file read frame by frame waits for the memory to listen, so that no frame is lost, and is pulled:
        # its frame is offered when it can be encoded at once (``take_frames`` asks for it)
        self.lockstep = self.reader is not None and not self.reader.realtime
        self.slot.pull = self.lockstep
        self._waiting_logged = False
        self.ack_sub = session.declare_subscriber(keys.raw(cam.name), self._on_raw) if self.tracked else None

    def ready(self) -> bool:
        """Whether a frame may be taken now: lock-step cameras wait for a memory that said where they stand,
        and every camera for its frames in flight to be scored (at most ``encoder.in_flight``)."""
        self.check_link()
        if self.lockstep and not (self.connected and self.synced):
            if not self._waiting_logged:
                log(SERVICE, f"camera {self.name}: waiting for a subscriber of {self.keys.features(self.name)}")
                self._waiting_logged = True
            return False
        return not (self.tracked and self.in_flight) or self._flying() < self.in_flight

    def ask(self) -> int:
        """Ask a pulled camera's reader for its next frame: 1 while its answer is due (a frame to come in
        the room of the batch), 0 for other cameras, a finished file, or a reader slow to answer (reopening)."""
        if not self.slot.pull or self.reader is None or self.reader.finished.is_set():
            return 0
        now = time.monotonic()
        if self.asked_at is None:
            self.asked_at = now
            self.slot.ask()
        return int(now - self.asked_at < ASK_WAIT)

    def in_flight_now(self) -> int:
        """Frames of this camera sent and not yet scored (0 without flow control)."""
        return self._flying() if self.tracked else 0

    def _on_raw(self, sample: zenoh.Sample) -> None:
        """A memory scored a frame of this camera: it is no longer in flight."""
        try:
            seq = from_json(sample.payload.to_bytes(), RawScore).seq
        except WireError:
            return  # not ours to judge: the scorer reports bad raw scores
        with self.flight_lock:
            if seq > self.last_sent:  # a score for a frame never sent: forged or of another encoder
                return
            self.acked, self.acks_seen = max(self.acked, seq), True
            if not self.tracked:  # scores come back (again): flow control on
                self.tracked, self.flight = True, collections.deque()
                log(SERVICE, f"camera {self.name}: raw scores come back; flow control on")
        self.notify.set()

    def _flying(self) -> int:
        """Frames in flight now: those scored leave, so do those unscored for ``ack_timeout`` seconds."""
        now = time.monotonic()
        with self.flight_lock:
            while self.flight and (self.flight[0][0] <= self.acked or now - self.flight[0][1] > self.ack_timeout):
                seq, _ = self.flight.popleft()
                if seq > self.acked:
                    self.unscored += 1
                    if not self.acks_seen:
                        log(SERVICE, f"camera {self.name}: no raw score came back on {self.keys.raw(self.name)} "
                                     f"within {self.ack_timeout:g} s; flow control off until one does")
                        self.tracked = False
                        self.flight.clear()
            return len(self.flight)

    def check_link(self) -> None:
        """Follow whether a memory listens; when one (again) does, ask it where this stream stands."""
        now = self.pub.matching_status.matching
        if now != self.connected:
            self.connected, self.synced, self._sync_tries = now, False, 0
            with self.flight_lock:
                self.flight.clear()  # what was in flight is lost or will be scored; nothing to wait for
            if not now and self.published:
                log(SERVICE, f"camera {self.name}: no memory listens (link, router or memory down); "
                             + ("waiting" if self.lockstep else "counting the frames lost"))
            self.publish_status()
        if self.connected and not self.synced and time.monotonic() >= self._sync_at:
            self.sync()

    def sync(self) -> None:
        last = memory_last(self.session, self.keys, self.name)
        self._sync_tries += 1
        if last is None:
            self._sync_at = time.monotonic() + SYNC_EVERY
            if self._sync_tries >= SYNC_TRIES:
                log(SERVICE, f"camera {self.name}: no memory says where the stream stands; going on from frame "
                             f"{self.last_sent + 1}")
                self.synced = True
            return
        self.synced = True
        if self.reader is None:  # a Zenoh image topic numbers its own frames
            return
        if self.lockstep:
            if last != self.last_sent:  # frames lost in a cut (sent again), or a restarted encoder
                log(SERVICE, f"camera {self.name}: the memory has up to frame {last}; resuming at frame {last + 1}")
                self.reader.seek(last + 1)
                self.last_sent = last
        else:
            lost = sum(1 for s in self.sent if s > last)
            if lost:
                log(SERVICE, f"camera {self.name}: {lost} frames sent were lost in the cut")
            self.lost += lost
            self.reader.renumber(last + 1)
        self.sent.clear()

    def current(self, f: Frame) -> bool:
        """Whether a frame taken from the slot is to be encoded: not of before a seek, not lost."""
        if self.reader is not None and f.generation != self.reader.generation:
            return False
        if not self.connected and not self.lockstep:  # nobody to send it to: a live frame lost
            self.lost += 1
            return False
        return True

    def sent_frame(self, seq: int) -> None:
        self.published += 1
        with self.flight_lock:
            self.last_sent = seq
            if self.tracked:
                self.flight.append((seq, time.monotonic()))
        if not self.lockstep:
            self.sent.append(seq)

    def publish_status(self, force: bool = False) -> None:
        """The status again, quietly, when its counters changed (under the status lock: a state that the
        reader thread sets meanwhile, such as "finished", is never overwritten by an older one)."""
        with self.status_lock:
            if force or self._counts() != self._published_status:
                self.set_status(self.status.state, self.status.message, quiet=True)

    def _counts(self) -> tuple:
        """What the status counts now (published again when it changes)."""
        r = self.reader
        return (r.frames if r else self._count, r.last_seq if r else -1,
                self.slot.dropped + getattr(self.sub, "dropped", 0), self.lost, self.connected, self.unscored)

    def send_preview(self, f: Frame) -> None:
        """A JPEG of this frame, if a preview is due and someone (``ivm web``) subscribes."""
        now = time.monotonic()
        if (self.preview_every is None or now < self.next_preview or f.image is None
                or not self.preview_pub.matching_status.matching):
            return
        self.next_preview = now + self.preview_every
        jpeg, w, h = jpeg_preview(f.image if f.view is None else f.view, self.preview_width)
        self.preview_pub.put(encode(Preview(camera=self.name, seq=f.seq, capture_time=f.capture_time, width=w,
                                            height=h), jpeg))

    def _on_image(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            img, msg = decode_camera_image(sample.payload.to_bytes(), f"image on {key}")
            seq = msg.seq if msg and msg.seq else self._count
            model, view = prepare_view(img, self.size, self.preview_width)
            self.slot.put(Frame(seq, (msg.capture_time if msg and msg.capture_time else time.time()), model,
                                view=view))
            if self._count == 0:
                self.set_status("open", f"images on {key}")
            self._count += 1
        except WireError as e:
            log(SERVICE, f"camera {self.name}: refused {e}")
        except Exception as e:  # noqa: BLE001 - one bad image must not silence the camera
            log(SERVICE, f"camera {self.name}: refused an image on {key} ({type(e).__name__}: {e})")

    def _pull_ros_images(self, stop: threading.Event) -> None:
        """Decode the newest ROS 2 message each time the slot is free (older ones are dropped undecoded)."""
        while not stop.is_set():
            if not self.slot.wait_empty(0.5):
                continue
            got = self.sub.next(0.5)
            if got is None:
                continue
            image, stamp, _ = got
            model, view = prepare_view(image, self.size, self.preview_width)
            self.slot.put(Frame(self._count, stamp or time.time(), model, view=view))
            if self._count == 0:
                self.set_status("open", f"ROS 2 images on {self.cfg.source.removeprefix('ros2:')}")
            self._count += 1

    def set_status(self, state: str, message: str, quiet: bool = False) -> None:
        with self.status_lock:
            counts = self._published_status = self._counts()
            frames, last_seq, dropped, lost, connected, unscored = counts
            self.status = CameraStatus(camera=self.name, state=state, message=message, frames=frames,
                                       last_seq=last_seq, dropped_frames=dropped, lost_frames=lost,
                                       connected=connected, unscored_frames=unscored)
            self.status_pub.put(to_json(self.status))
        if quiet:
            return
        if state != "open" or message:
            log(SERVICE, f"camera {self.name}: {state}{' (' + message + ')' if message else ''}")
        else:
            log(SERVICE, f"camera {self.name}: open ({self.cfg.source})")

    @property
    def done(self) -> bool:
        return self.reader is not None and self.reader.finished.is_set() and self.slot.frame is None


def take_frames(cams: list[Camera], chunk: int, total: int) -> list[tuple[Camera, Frame]]:
    """The frames to encode next: those of the cameras that may send, the least recently served first, at most
    ``chunk`` (one on a CPU: the others stay in their slots, where a live camera's frame is replaced by a
    newer one meanwhile) and at most ``total`` frames in flight over all cameras (0: no such limit)."""
    room = MAX_BATCH if not total else total - sum(c.in_flight_now() for c in cams)
    batch, asked = [], 0
    for cam in sorted((c for c in cams if c.ready()), key=lambda c: c.served_at):
        if len(batch) + asked >= min(chunk, room):
            break
        if cam.slot.frame is None:
            asked += cam.ask()  # a pulled file: its reader offers the next frame now, taken on the next look
            continue
        f = cam.slot.take()
        cam.served_at, cam.asked_at = time.monotonic(), None
        if f is not None and cam.current(f):
            batch.append((cam, f))
    return batch


def encode_and_publish(encoder, part: list[tuple[Camera, Frame]], wire: type) -> None:
    """Encode frames of some cameras in one forward pass and publish each one's features (and preview)."""
    try:
        feats = encoder([f.image for _, f in part], [c.name for c, _ in part])
    except Exception as e:  # noqa: BLE001 - one bad batch must not stop the service
        log(SERVICE, f"encoding failed for {', '.join(c.name for c, _ in part)}: {e}")
        return
    sent = time.time()
    for (cam, f), x in zip(part, feats, strict=True):
        msg = Features(camera=cam.name, seq=f.seq, capture_time=f.capture_time, backbone=encoder.name,
                       encoder=encoder.fingerprint, sent_time=sent)
        cam.pub.put(encode(msg, x.numpy().astype(wire, copy=False)))
        cam.sent_frame(f.seq)
        try:
            cam.send_preview(f)
        except Exception as e:  # noqa: BLE001 - a preview must never stop the features
            log(SERVICE, f"camera {cam.name}: preview failed ({type(e).__name__}: {e})")


@torch.no_grad()
def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Read, encode and publish every camera until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = stop or StopFlag().install()
    if not deploy.cameras:
        raise ValueError("encoder: no cameras configured (cameras: [{name, source}] or --camera NAME=SOURCE)")
    if deploy.torch_threads:
        torch.set_num_threads(deploy.torch_threads)
    cfg = deploy.settings
    encoder = build_extractor(cfg)  # the backbone, and motion channels per camera in local mode
    notify = threading.Event()
    # a token per camera, under it: a camera board's access control lets it declare its own cameras' only
    tokens = [f"{instance_id(SERVICE)}/{c.name}" for c in deploy.cameras]
    with service_session(deploy, SERVICE, tokens) as (session, keys):
        cams = [Camera(c, deploy, session, keys, notify, stop.event) for c in deploy.cameras]

        def status_answer(cam: Camera):
            return guarded(SERVICE, lambda query: reply_json(query, keys.status(cam.name), cam.status))

        # one queryable per camera: a camera board's access control allows it its own cameras' keys only
        qbls = [session.declare_queryable(keys.status(cam.name), status_answer(cam)) for cam in cams]
        for cam in cams:
            for t in (cam.reader, cam.puller):
                if t is not None:
                    t.start()
        log(SERVICE, f"{encoder.name} on {cfg.device}, input {cfg.input_size}px, cameras "
                     + ", ".join(f"{c.name}={c.cfg.source}" for c in cams) + f"; publishing {keys.features()}")
        announced = False
        wire = np.float16 if cfg.wire_dtype == "float16" else np.float32
        status_at = time.monotonic() + STATUS_EVERY
        try:
            while not stop:
                notify.wait(0.2)
                notify.clear()
                if time.monotonic() >= status_at:
                    status_at = time.monotonic() + STATUS_EVERY
                    for cam in cams:
                        cam.publish_status()
                batch = take_frames(cams, encoder.chunk, deploy.encoder.in_flight_total)
                if not batch:
                    if not announced and all(c.done for c in cams):
                        for cam in cams:
                            cam.publish_status(force=True)
                        log(SERVICE, "every camera finished; serving status until stopped")
                        announced = True
                    continue
                encode_and_publish(encoder, batch, wire)
                notify.set()  # look again at once: other frames may be waiting
        finally:
            stop.set()
            for cam in cams:
                cam.publish_status(force=True)  # the final counters
            for q in qbls:
                q.undeclare()
            for cam in cams:
                for t in (cam.reader, cam.puller):
                    if t is not None:
                        t.join(timeout=5)
                for sub in (cam.sub, cam.ack_sub):
                    if sub is not None:
                        sub.undeclare()
            log(SERVICE, "stopped: " + ", ".join(f"{c.name} {c.published} frames published, {c.lost} lost, "
                                                 f"{c.slot.dropped} dropped, {c.unscored} unscored" for c in cams))
