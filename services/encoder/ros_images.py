"""Cameras on ROS 2 topics over rmw_zenoh (``ros2:/camera/image_raw``), no ROS installation needed.

A topic is subscribed on its two rmw_zenoh keys, ``<domain>/<topic>/sensor_msgs::msg::dds_::Image_/*``
and ``.../CompressedImage_/*`` (``*``: any type hash, Humble has none), the domain from
``ROS_DOMAIN_ID``.  Each message is decoded from CDR (``shared/rmw.py``); one that cannot be is
refused in one line and the camera goes on.  The session must reach the ROS graph: a client of
the robot's ``rmw_zenohd`` router (``tcp/127.0.0.1:7447``).  With a ``RosNode`` the reader also
declares its subscriptions' liveliness tokens (``MS``, one per image type, best-effort sensor QoS),
so that ROS tools list ivm as a subscriber and drivers that publish only to subscribers send to it.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import zenoh

from shared import rmw
from shared.config import ZenohSettings
from shared.ros2_node import RosNode

from .sources import SourceError, resize

PREFIX = "ros2:"


def ros2_topic(spec: str) -> str | None:
    """The topic of a ``ros2:/topic`` camera source, else None; a malformed name raises SourceError."""
    if not spec.startswith(PREFIX):
        return None
    try:
        return rmw.check_topic(spec[len(PREFIX):])
    except rmw.RosError as e:
        raise SourceError(f"camera source {spec}: {e}") from None


class Ros2Images:
    """A ROS 2 image topic, newest message first, decoded only when asked for (``next``).

    The Zenoh callback only keeps the newest sample (an older one not yet taken is counted in
    ``dropped``), so a camera faster than the model costs no decoding of frames that would be
    dropped anyway.  ``next(timeout)`` decodes the newest sample: (RGB image, header stamp,
    attachment or None), or None when none came or it was refused (``on_error`` gets one line).
    """

    def __init__(self, session: zenoh.Session, topic: str, on_error: Callable[[str], None],
                 domain: int | None = None, node: RosNode | None = None) -> None:
        self.topic, self.on_error = topic, on_error
        self.domain = (node.domain if node is not None else rmw.domain_id()) if domain is None else domain
        self.keys = [rmw.topic_key(topic, t, self.domain) for t in rmw.IMAGE_TYPES]
        self.tokens = [node.subscription(topic, t) for t in rmw.IMAGE_TYPES] if node is not None else []
        self.received = self.refused = self.dropped = 0
        self.reasons: dict[str, int] = {}  # how often each reason was seen: logged the 1st, 2nd, 4th, 8th... time
        self.cond = threading.Condition()
        self.newest: zenoh.Sample | None = None
        self.subs = [session.declare_subscriber(k, self._on_sample) for k in self.keys]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        with self.cond:
            if self.newest is not None:
                self.dropped += 1
            self.newest = sample
            self.received += 1
            self.cond.notify_all()

    def next(self, timeout: float = 0.5) -> tuple[np.ndarray, float, rmw.Attachment | None] | None:
        with self.cond:
            if self.newest is None:
                self.cond.wait(timeout)
            sample, self.newest = self.newest, None
        if sample is None:
            return None
        key = str(sample.key_expr)
        try:
            msgtype = rmw.parse_topic_key(key).msgtype
            image, stamp = rmw.decode_image(sample.payload.to_bytes(), msgtype)
            att = None
            if sample.attachment is not None:
                try:
                    att = rmw.Attachment.decode(sample.attachment.to_bytes())
                except rmw.RosError:
                    att = None  # an older rmw_zenoh's attachment: the image is still good
            return image, stamp, att
        except rmw.RosError as e:
            self._refuse(key, str(e))
        except Exception as e:  # noqa: BLE001 - one bad message must not silence the camera
            self._refuse(key, f"{type(e).__name__}: {e}")
        return None

    def _refuse(self, key: str, reason: str) -> None:
        """One line per refusal; a reason that repeats (a camera in an unknown encoding) is logged less and less."""
        self.refused += 1
        n = self.reasons[reason] = self.reasons.get(reason, 0) + 1
        if n & (n - 1) == 0:
            self.on_error(f"refused a message on {key}: {reason}" + (f" ({n} times so far)" if n > 1 else ""))

    def undeclare(self) -> None:
        for s in self.subs:
            s.undeclare()


class Ros2Source:
    """Frames of a ROS 2 topic for ``ivm run ros2:/topic``: its own Zenoh session, latest frame wins.

    Iterates (index, RGB frame) until ``limit`` frames or Ctrl-C (the frame in hand is finished, so the
    run's outputs are written; a second Ctrl-C interrupts at once); ``stamps`` keeps each frame's header
    stamp.  ``idle`` seconds without a message (0: wait for ever) also end it.
    """

    def __init__(self, spec: str, zenoh_settings: ZenohSettings, size: int | None = 320, stride: int = 1,
                 limit: int | None = None, idle: float = 0.0, log: Callable[[str], None] = print,
                 node: str = "ivm_run", humble: bool = False) -> None:
        self.spec, self.size, self.stride, self.limit, self.idle = spec, size, max(1, stride), limit, idle
        self.node, self.humble = node, humble
        self.topic = ros2_topic(spec)
        if self.topic is None:
            raise SourceError(f"source {spec}: expected ros2:/TOPIC")
        self.zenoh, self.log = zenoh_settings, log
        if self.stride > 1:
            log(f"{spec}: --stride is not applied to a live topic (the newest message is taken when the model is free)")
        self.errors: list[str] = []
        self.stamps: dict[int, tuple[float, int]] = {}
        self.kind = "ros2"

    def __len__(self) -> int:
        return 0

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        from shared.transport import open_session, zenoh_config
        count = 0
        stop = threading.Event()
        previous = None
        if threading.current_thread() is threading.main_thread():
            def on_sigint(*_) -> None:
                stop.set()
                signal.signal(signal.SIGINT, previous)  # a second Ctrl-C interrupts at once
                self.log("Ctrl-C: stopping after this frame")
            previous = signal.signal(signal.SIGINT, on_sigint)
        with open_session(zenoh_config(self.zenoh), "ros2 source") as session:
            node = RosNode(session, rmw.domain_id(), self.node, humble=self.humble)
            subs = Ros2Images(session, self.topic, self.log, node=node)
            self.log(f"subscribed to {', '.join(subs.keys)}")
            waited, since = 0.0, time.monotonic()
            try:
                while not (self.limit and count >= self.limit) and not stop.is_set():
                    got = subs.next(0.5)
                    if got is None:
                        waited = time.monotonic() - since
                        if self.idle and waited >= self.idle:
                            self.log(f"no message on {self.topic} for {self.idle:.0f}s: ending")
                            return
                        continue
                    since = time.monotonic()
                    image, stamp, _ = got
                    self.stamps[count] = (stamp, 0)
                    yield count, resize(image, self.size) if self.size else image
                    count += 1
            finally:
                if previous is not None and not stop.is_set():
                    signal.signal(signal.SIGINT, previous)
                subs.undeclare()
                node.close()
                if subs.dropped:
                    self.errors.append(f"{subs.dropped} messages dropped while the model was busy (latest wins)")
                if subs.refused:
                    self.errors.append(f"{subs.refused} messages refused")

