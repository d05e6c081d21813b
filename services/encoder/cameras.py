"""Cameras of the encoder service: one reader thread each, latest frame wins.

A ``CameraReader`` opens its source, reads frames into a one-frame ``LatestSlot`` and, when
the source drops, reopens it with exponential back-off (0.5 s doubling to 30 s) while the
other cameras go on.  A live source (camera index, URL, Zenoh topic) or a file played in
``realtime`` overwrites the slot when the encoder is behind: the newest frame wins and the
overwritten one is counted as dropped; a file or folder otherwise waits until the encoder
took the previous frame (every frame, in order).  No queue grows.

Example::

    >>> slot = LatestSlot()
    >>> slot.put(Frame(0, 0.0, None)); slot.put(Frame(1, 0.0, None))
    >>> slot.take(0).seq, slot.dropped
    (1, 1)
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from shared import ros2

from .sources import FrameSource, SourceError, resize

BACKOFF_START, BACKOFF_MAX = 0.5, 30.0


@dataclass
class Frame:
    seq: int
    capture_time: float
    image: np.ndarray | None  # RGB uint8 (H, W, 3)


class LatestSlot:
    """Holds at most one frame; ``put(block=False)`` overwrites, ``put(block=True)`` waits."""

    def __init__(self, notify: threading.Event | None = None) -> None:
        self.notify = notify  # set on every put, so that one waiter can watch many slots
        self.cond = threading.Condition()
        self.frame: Frame | None = None
        self.dropped = 0
        self.closed = False

    def put(self, frame: Frame, block: bool = False, stop: threading.Event | None = None) -> None:
        """Offer a frame; with ``block`` wait until the previous one was taken, and stamp the frame's
        capture time then (a file's frame enters the pipeline when it is offered, not when it was decoded)."""
        with self.cond:
            while block and self.frame is not None and not self.closed and not (stop and stop.is_set()):
                self.cond.wait(0.1)
            if block:
                frame.capture_time = time.time()
            if self.frame is not None:
                self.dropped += 1
            self.frame = frame
            self.cond.notify_all()
        if self.notify is not None:
            self.notify.set()

    def wait_empty(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for the slot to be taken; whether it is empty."""
        with self.cond:
            if self.frame is not None and not self.closed:
                self.cond.wait(timeout)
            return self.frame is None

    def take(self, timeout: float = 0.0) -> Frame | None:
        with self.cond:
            if self.frame is None and timeout:
                self.cond.wait(timeout)
            f, self.frame = self.frame, None
            self.cond.notify_all()
            return f


OpenFn = Callable[[], Iterator[tuple[int, np.ndarray]]]


class CameraReader(threading.Thread):
    """Reads one camera into its slot; reopens it with back-off when it drops.

    ``on_status(state, message)`` is called with "open", "dropped" or "finished".
    """

    def __init__(self, name: str, open_frames: OpenFn, slot: LatestSlot, live: bool, realtime: bool,
                 loop: bool = False, fps: float = 0.0, stop: threading.Event | None = None,
                 on_status: Callable[[str, str], None] | None = None) -> None:
        super().__init__(name=f"camera-{name}", daemon=True)
        self.cam, self.open_frames, self.slot = name, open_frames, slot
        self.live, self.realtime, self.loop, self.fps = live, realtime, loop, fps
        self.stop = stop or threading.Event()
        self.on_status = on_status or (lambda state, msg: None)
        self.frames = 0
        self.last_seq = -1
        self.finished = threading.Event()

    def run(self) -> None:
        backoff, offset = BACKOFF_START, 0
        while not self.stop.is_set():
            got = 0
            try:
                start = time.monotonic()
                for i, image in self.open_frames():
                    if got == 0:
                        self.on_status("open", "")
                        backoff = BACKOFF_START
                    got += 1
                    if self.realtime and self.fps > 0 and not self.live:  # play a file at its own rate
                        delay = start + got / self.fps - time.monotonic()
                        if delay > 0:
                            self.stop.wait(delay)
                    seq = offset + i if not self.live else self.frames
                    self.slot.put(Frame(seq, time.time(), image), block=not self.realtime, stop=self.stop)
                    self.frames += 1
                    self.last_seq = seq
                    if self.stop.is_set():
                        return
                if not self.live:
                    if self.loop and got:
                        offset = self.last_seq + 1
                        continue
                    self.on_status("finished", f"{self.frames} frames")
                    self.finished.set()
                    return
                raise SourceError("stream ended")
            except SourceError as e:
                self.on_status("dropped", f"{e}; retrying in {backoff:.1f}s")
            except Exception as e:  # noqa: BLE001 - a broken camera must not stop the others
                self.on_status("dropped", f"{type(e).__name__}: {e}; retrying in {backoff:.1f}s")
            self.stop.wait(backoff)
            backoff = min(backoff * 2, BACKOFF_MAX)


def file_source(spec: str, size: int, stride: int = 1, limit: int | None = None,
                topic: str | None = None) -> tuple[OpenFn, float]:
    """An opener for a video file, image folder, camera index, URL or ROS bag (``topic``), and its frame rate.

    The source is opened anew at each call of the opener, so a file that is missing now
    (a mount not ready, a camera unplugged) is tried again by the reader's back-off.
    """
    fps = 0.0
    if ros2.is_bag(spec):
        fps = 0.0
    elif Path(spec).is_file():
        cap = cv2.VideoCapture(spec)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) / stride
        cap.release()
    elif Path(spec).is_dir():
        fps = 10.0 / stride
    return (lambda: iter(FrameSource(spec, size, stride=stride, limit=limit, topic=topic))), fps


def prepare(image: np.ndarray, size: int) -> np.ndarray:
    """Any (H, W, 3) uint8 RGB image to the encoder's input size."""
    return resize(image, size)
