"""Encoder service: reads one or more cameras and publishes their feature tensors.

Inputs: the configured cameras (video file, image folder, camera index, rtsp/http URL, ROS bag,
``zenoh/KEY``: framed Image messages or JPEG/PNG bytes published on a Zenoh key, or
``ros2:/TOPIC``: sensor_msgs Image or CompressedImage over rmw_zenoh, see ``ros2.py``).
Outputs: ``camera/<cam>/features`` (framed Features, congestion control BLOCK, since DROP
can lose large fragmented messages), ``camera/<cam>/status`` (JSON CameraStatus, published
on change and answered as a query), ``camera/<cam>/preview`` (framed Preview: a small JPEG, at
most ``web.preview_fps`` a second and only while someone subscribes, congestion control DROP:
a slow viewer loses previews, never slows the pipeline).

All cameras that have a frame waiting are encoded in one forward pass.  Each camera keeps
one frame at most (see ``cameras.py``): when the service falls behind, live cameras drop
their older frames instead of queueing them.

Run it with ``ivm encoder --config FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import threading
import time

import numpy as np
import torch
import zenoh

from shared.config import CameraSettings, DeployConfig
from shared.transport import FRAMED, JSON, StopFlag, guarded, instance_id, log, reply_json, service_session
from shared.wire import CameraStatus, Features, Image, Preview, WireError, decode, encode, to_json

from .cameras import CameraReader, Frame, LatestSlot, file_source, prepare
from .extract import build_extractor
from .ros2 import Ros2Images, ros2_topic
from .sources import SourceError, decode_image, jpeg_preview

SERVICE = "encoder"
MAX_BATCH = 16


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
        self.status_pub = session.declare_publisher(keys.status(cam.name), encoding=JSON)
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
        topic = ros2_topic(cam.source)
        if topic is not None:
            self._count = 0
            self.sub = Ros2Images(session, topic, lambda line: log(SERVICE, f"camera {self.name}: {line}"))
            self.set_status("dropped", f"waiting for ROS 2 images on {topic} ({', '.join(self.sub.keys)})")
            self.puller = threading.Thread(target=self._pull_ros_images, args=(stop,), name=f"ros2-{cam.name}",
                                           daemon=True)
        elif cam.source.startswith("zenoh/"):
            self._count = 0
            self.sub = session.declare_subscriber(cam.source.removeprefix("zenoh/"), self._on_image)
            self.set_status("dropped", f"waiting for images on {cam.source.removeprefix('zenoh/')}")
        else:
            opener, fps = file_source(cam.source, size, cam.stride, cam.limit, cam.topic)
            realtime = cam.live if cam.realtime is None else cam.realtime
            self.reader = CameraReader(cam.name, opener, self.slot, live=cam.live, realtime=realtime,
                                       loop=cam.loop, fps=fps, stop=stop, on_status=self.set_status)
        # a file read frame by frame waits for the memory to listen, so that no frame is lost
        self.lockstep = self.reader is not None and not self.reader.realtime
        self._waiting_logged = False

    def ready(self) -> bool:
        """Whether a frame may be taken now: lock-step cameras wait for a subscriber."""
        if not self.lockstep or self.pub.matching_status.matching:
            return True
        if not self._waiting_logged:
            log(SERVICE, f"camera {self.name}: waiting for a subscriber of {self.keys.features(self.name)}")
            self._waiting_logged = True
        return False

    def send_preview(self, f: Frame) -> None:
        """A JPEG of this frame, if a preview is due and someone (``ivm web``) subscribes."""
        now = time.monotonic()
        if (self.preview_every is None or now < self.next_preview or f.image is None
                or not self.preview_pub.matching_status.matching):
            return
        self.next_preview = now + self.preview_every
        jpeg, w, h = jpeg_preview(f.image, self.preview_width)
        self.preview_pub.put(encode(Preview(camera=self.name, seq=f.seq, capture_time=f.capture_time, width=w,
                                            height=h), jpeg))

    def _on_image(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            img, msg = decode_camera_image(sample.payload.to_bytes(), f"image on {key}")
            seq = msg.seq if msg and msg.seq else self._count
            self.slot.put(Frame(seq, (msg.capture_time if msg and msg.capture_time else time.time()),
                                prepare(img, self.size)))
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
            self.slot.put(Frame(self._count, stamp or time.time(), prepare(image, self.size)))
            if self._count == 0:
                self.set_status("open", f"ROS 2 images on {self.cfg.source.removeprefix('ros2:')}")
            self._count += 1

    def set_status(self, state: str, message: str) -> None:
        r = self.reader
        self.status = CameraStatus(camera=self.name, state=state, message=message,
                                   frames=r.frames if r else self._count, last_seq=r.last_seq if r else -1,
                                   dropped_frames=self.slot.dropped + getattr(self.sub, "dropped", 0))
        self.status_pub.put(to_json(self.status))
        if state != "open" or message:
            log(SERVICE, f"camera {self.name}: {state}{' (' + message + ')' if message else ''}")
        else:
            log(SERVICE, f"camera {self.name}: open ({self.cfg.source})")

    @property
    def done(self) -> bool:
        return self.reader is not None and self.reader.finished.is_set() and self.slot.frame is None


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
    with service_session(deploy, SERVICE, instance_id(SERVICE)) as (session, keys):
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
        try:
            while not stop:
                notify.wait(0.2)
                notify.clear()
                batch = []
                for cam in cams:
                    if len(batch) < MAX_BATCH and cam.ready() and (f := cam.slot.take()) is not None:
                        batch.append((cam, f))
                if not batch:
                    if not announced and all(c.done for c in cams):
                        log(SERVICE, "every camera finished; serving status until stopped")
                        announced = True
                    continue
                try:
                    feats = encoder([f.image for _, f in batch], [c.name for c, _ in batch])
                except Exception as e:  # noqa: BLE001 - one bad batch must not stop the service
                    log(SERVICE, f"encoding failed for {', '.join(c.name for c, _ in batch)}: {e}")
                    continue
                sent = time.time()
                for (cam, f), x in zip(batch, feats, strict=True):
                    msg = Features(camera=cam.name, seq=f.seq, capture_time=f.capture_time, backbone=encoder.name,
                                   encoder=encoder.fingerprint, sent_time=sent)
                    cam.pub.put(encode(msg, x.numpy()))
                    cam.published += 1
                    try:
                        cam.send_preview(f)
                    except Exception as e:  # noqa: BLE001 - a preview must never stop the features
                        log(SERVICE, f"camera {cam.name}: preview failed ({type(e).__name__}: {e})")
                notify.set()  # look again at once: other frames may be waiting
        finally:
            stop.set()
            for q in qbls:
                q.undeclare()
            for cam in cams:
                for t in (cam.reader, cam.puller):
                    if t is not None:
                        t.join(timeout=5)
                if cam.sub is not None:
                    cam.sub.undeclare()
            log(SERVICE, "stopped: " + ", ".join(f"{c.name} {c.published} frames published" for c in cams))
