"""Encoder service: reads one or more cameras and publishes their feature tensors.

Inputs: the configured cameras (video file, image folder, camera index, rtsp/http URL, ROS bag,
``zenoh/KEY``: framed Image messages or JPEG/PNG bytes published on a Zenoh key, or
``ros2:/TOPIC``: sensor_msgs Image or CompressedImage over rmw_zenoh, see ``ros_images.py``).
Outputs: ``camera/<cam>/features`` (framed Features, congestion control BLOCK, since DROP
can lose large fragmented messages), ``camera/<cam>/status`` (JSON CameraStatus, published
on change and answered as a query), ``camera/<cam>/preview`` (framed Preview: a small JPEG, at
most ``web.preview_fps`` a second and only while someone subscribes, congestion control DROP:
a slow viewer loses previews, never slows the pipeline; and, on the same key, the picture of a frame
whose raw score came back above each of the ``top_separation`` frames before it, what may start an
event, so that an event is shown with its own frame: ``Stream.event_frame``).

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

What is decided about each camera (its source, flow control, resync, status) lives in ``stream.py``,
without Zenoh; this module moves bytes between Zenoh and it.

Run it with ``ivm encoder --config FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch
import zenoh

from shared import rmw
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
from shared.wire import CameraStatus, Features, RawScore, StreamPositions, WireError, encode, from_json, to_json

from .cameras import Frame
from .extract import build_extractor
from .ros_images import Ros2Images, ros2_topic
from .stream import Pushed, Stream, take_frames

SERVICE = "encoder"
STATUS_EVERY = 1.0  # seconds between status publications while the counters change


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
        _ROS_NODES[id(session)] = RosNode(session, rmw.domain_id() if cfg.domain_id is None else cfg.domain_id,
                                          f"{cfg.node}_encoder", humble=cfg.distro == "humble")
    return _ROS_NODES[id(session)]


def camera_log(line: str) -> None:
    """A line of a camera's ``Stream``, in the service's log."""
    log(SERVICE, line)


class Camera:
    """One camera's Zenoh side: its publishers (features, status, preview), its subscribers (images of a
    pushed source, raw scores) and the ``Stream`` (``stream.py``) that decides."""

    def __init__(self, cam: CameraSettings, deploy: DeployConfig, session: zenoh.Session, keys,
                 notify: threading.Event, stop: threading.Event) -> None:
        self.cfg, self.name = cam, cam.name
        self.pub = session.declare_publisher(keys.features(cam.name), encoding=FRAMED,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        # BLOCK: a status is small and is not sent again until it changes (a dropped "finished" stays lost)
        self.status_pub = session.declare_publisher(keys.status(cam.name), encoding=JSON,
                                                    congestion_control=zenoh.CongestionControl.BLOCK)
        self.preview_pub = session.declare_publisher(keys.preview(cam.name), encoding=FRAMED,
                                                     congestion_control=zenoh.CongestionControl.DROP,
                                                     priority=zenoh.Priority.DATA_LOW)
        # an event's own picture: rare (a rise of the score), so it may wait for room rather than be lost
        self.event_pub = session.declare_publisher(keys.preview(cam.name), encoding=FRAMED,
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
        self.sub = None
        pushed = None
        topic = ros2_topic(cam.source)
        if topic is not None:
            self.sub = images = Ros2Images(session, topic, lambda line: log(SERVICE, f"camera {self.name}: {line}"),
                                           node=ros_node(session, deploy))
            pushed = Pushed(f"waiting for ROS 2 images on {topic} ({', '.join(images.keys)})", images.next,
                            f"ROS 2 images on {cam.source.removeprefix('ros2:')}", lambda: images.dropped)
        elif cam.source.startswith("zenoh/"):
            pushed = Pushed(f"waiting for images on {cam.source.removeprefix('zenoh/')}")
        self.stream = Stream(cam, deploy.encoder, keys, size=deploy.settings.input_size,
                             listening=lambda: self.pub.matching_status.matching,
                             where=lambda: memory_last(session, keys, cam.name), on_status=self.put_status,
                             log=camera_log, pushed=pushed, preview_fps=deploy.web.preview_fps,
                             preview_width=deploy.web.preview_width, notify=notify, stop=stop,
                             rise_over=deploy.settings.top_separation)
        if pushed is not None and pushed.next_image is None:
            self.sub = session.declare_subscriber(cam.source.removeprefix("zenoh/"), self.on_image)
        self.ack_sub = session.declare_subscriber(keys.raw(cam.name), self.on_raw) if self.stream.tracked else None

    def put_status(self, status: CameraStatus) -> None:
        self.status_pub.put(to_json(status))

    def on_image(self, sample: zenoh.Sample) -> None:
        """An image on the camera's Zenoh key."""
        self.stream.offer_bytes(sample.payload.to_bytes(), str(sample.key_expr))

    def on_raw(self, sample: zenoh.Sample) -> None:
        """A memory scored a frame of this camera: it is no longer in flight."""
        try:
            raw = from_json(sample.payload.to_bytes(), RawScore)
        except WireError:
            return  # not ours to judge: the scorer reports bad raw scores
        self.stream.scored(raw.seq)
        f = self.stream.event_frame(raw.seq, raw.raw)
        if f is not None and self.event_pub.matching_status.matching:
            try:
                self.event_pub.put(encode(*self.stream.preview(f, due=False)))
            except Exception as e:  # noqa: BLE001 - a picture must never stop the flow control
                log(SERVICE, f"camera {self.name}: event picture failed ({type(e).__name__}: {e})")

    def send_preview(self, f: Frame) -> None:
        """A JPEG of this frame, if a preview is due and someone (``ivm web``) subscribes."""
        if not self.stream.preview_due(f) or not self.preview_pub.matching_status.matching:
            return
        msg, jpeg = self.stream.preview(f)
        self.preview_pub.put(encode(msg, jpeg))

    def close(self) -> None:
        self.stream.join(timeout=5)
        for sub in (self.sub, self.ack_sub):
            if sub is not None:
                sub.undeclare()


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
        if cam.preview_pub.matching_status.matching:
            cam.stream.keep_view(f)  # until its raw score says whether it may be an event (its picture then)
        cam.pub.put(encode(msg, x.numpy().astype(wire, copy=False)))
        cam.stream.sent_frame(f.seq)
        try:
            cam.send_preview(f)
        except Exception as e:  # noqa: BLE001 - a preview must never stop the features
            log(SERVICE, f"camera {cam.name}: preview failed ({type(e).__name__}: {e})")


class EncoderService:
    """The encoder's Zenoh side: its cameras (``Camera``), their status queryables, and the loop that encodes
    the frames ``take_frames`` picks and publishes them."""

    def __init__(self, deploy: DeployConfig, encoder, session: zenoh.Session, keys, stop: StopFlag) -> None:
        self.deploy, self.encoder, self.session, self.keys, self.stop = deploy, encoder, session, keys, stop
        self.notify = threading.Event()  # a camera has a frame (or finished): look again
        self.cams = [Camera(c, deploy, session, keys, self.notify, stop.event) for c in deploy.cameras]
        self.streams = [c.stream for c in self.cams]
        self.by_name = {c.name: c for c in self.cams}
        self.wire = np.float16 if deploy.settings.wire_dtype == "float16" else np.float32
        self.announced = False  # "every camera finished" said
        self.status_at = time.monotonic() + STATUS_EVERY
        self.qbls: list = []

    def on_status_query(self, cam: Camera):
        """The callback answering ``camera/<cam>/status`` with that camera's status."""
        return guarded(SERVICE, lambda query: reply_json(query, self.keys.status(cam.name), cam.stream.status))

    def run(self) -> None:
        """Start the cameras and encode until ``stop``; then publish the final counters and close."""
        # one queryable per camera: a camera board's access control allows it its own cameras' keys only
        self.qbls = [self.session.declare_queryable(self.keys.status(c.name), self.on_status_query(c))
                     for c in self.cams]
        for cam in self.cams:
            cam.stream.start()
        cfg, enc = self.deploy.settings, self.encoder
        log(SERVICE, f"{enc.name} on {cfg.device} ({enc.runtime}), input {cfg.input_size}px, cameras "
                     + ", ".join(f"{c.name}={c.cfg.source}" for c in self.cams)
                     + f"; publishing {self.keys.features()}")
        try:
            while not self.stop:
                self.notify.wait(0.2)
                self.notify.clear()
                self.cycle()
        finally:
            self.close()

    def cycle(self) -> None:
        """One turn of the loop: the status when due, then one batch of frames encoded and published."""
        if time.monotonic() >= self.status_at:
            self.status_at = time.monotonic() + STATUS_EVERY
            for s in self.streams:
                s.publish_status()
        batch = take_frames(self.streams, self.encoder.chunk, self.deploy.encoder.in_flight_total)
        if batch:
            encode_and_publish(self.encoder, [(self.by_name[s.name], f) for s, f in batch], self.wire)
            self.notify.set()  # look again at once: other frames may be waiting
        elif not self.announced and all(s.done for s in self.streams):
            for s in self.streams:
                s.publish_status(force=True)
            log(SERVICE, "every camera finished; serving status until stopped")
            self.announced = True

    def close(self) -> None:
        """Stop the cameras, publish their final counters, undeclare."""
        self.stop.set()
        for s in self.streams:
            s.publish_status(force=True)  # the final counters
        for q in self.qbls:
            q.undeclare()
        for cam in self.cams:
            cam.close()
        log(SERVICE, "stopped: " + ", ".join(f"{s.name} {s.published} frames published, {s.lost} lost, "
                                             f"{s.slot.dropped} dropped, {s.unscored} unscored" for s in self.streams))


@torch.no_grad()
def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Read, encode and publish every camera until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = StopFlag.given(stop)
    if not deploy.cameras:
        raise ValueError("encoder: no cameras configured (cameras: [{name, source}] or --camera NAME=SOURCE)")
    if deploy.torch_threads:
        torch.set_num_threads(deploy.torch_threads)
    encoder = build_extractor(deploy.settings)  # the backbone, and motion channels per camera in local mode
    # a token per camera, under it: a camera board's access control lets it declare its own cameras' only
    tokens = [f"{instance_id(SERVICE)}/{c.name}" for c in deploy.cameras]
    with service_session(deploy, SERVICE, tokens, stop) as (session, keys):
        EncoderService(deploy, encoder, session, keys, stop).run()
