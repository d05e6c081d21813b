"""Cameras of the encoder service: one reader thread each, latest frame wins.

A ``CameraReader`` opens its source, reads frames into a one-frame ``LatestSlot`` and, when
the source drops, reopens it with exponential back-off (0.5 s doubling to 30 s) while the
other cameras go on.  A live source (camera index, URL, Zenoh topic) or a file played in
``realtime`` overwrites the slot when the encoder is behind: the newest frame wins and the
overwritten one is counted as dropped; a file or folder otherwise is pulled: its next frame is
decoded ahead and offered when the encoder asks for it (every frame, in order, none waiting in
the slot while the encoder is busy with another).  No queue grows.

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

from shared import rmw

from .sources import FrameSource, SourceError, resize

BACKOFF_START, BACKOFF_MAX = 0.5, 30.0


@dataclass
class Frame:
    seq: int
    capture_time: float
    image: np.ndarray | None  # RGB uint8 (H, W, 3), the encoder's input
    generation: int = 0  # the reader's generation when it was read (see CameraReader.seek)
    view: np.ndarray | None = None  # the frame as captured (its aspect ratio), at most the preview's width


class LatestSlot:
    """Holds at most one frame; ``put(block=False)`` overwrites, ``put(block=True)`` waits.

    ``pull``: a blocking put also waits for the consumer to ``ask`` (a file is read like a triggered
    camera, fired when its frame can be encoded at once, instead of when the slot empties)."""

    def __init__(self, notify: threading.Event | None = None, pull: bool = False) -> None:
        self.notify = notify  # set on every put, so that one waiter can watch many slots
        self.cond = threading.Condition()
        self.frame: Frame | None = None
        self.dropped = 0
        self.closed = False
        self.pull, self.asked = pull, False

    def ask(self) -> None:
        """The consumer can take a frame now: a blocked ``put`` of a pulled slot goes through."""
        with self.cond:
            self.asked = True
            self.cond.notify_all()

    def put(self, frame: Frame, block: bool = False, stop: threading.Event | None = None) -> None:
        """Offer a frame; with ``block`` wait until the previous one was taken (and, pulled, until asked),
        and stamp the frame's capture time then (a file's frame enters the pipeline when it is offered,
        not when it was decoded)."""
        with self.cond:
            while (block and (self.frame is not None or (self.pull and not self.asked)) and not self.closed
                   and not (stop and stop.is_set())):
                self.cond.wait(0.1)
            if block:
                frame.capture_time = time.time()
                self.asked = False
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


OpenFn = Callable[..., Iterator[tuple[int, np.ndarray]]]  # opener(start=0)


class CameraReader(threading.Thread):
    """Reads one camera into its slot; reopens it with back-off when it drops.

    ``on_status(state, message)`` is called with "open", "dropped" or "finished".

    Sequence numbers: a file's frame is its index in the file (``period`` more per replay when it
    loops); a live camera numbers the frames it reads, from ``renumber``'s value on.  ``seek(seq)``
    (files) reopens the source at that frame, ``start`` is where the first opening begins: an
    encoder restarted on a file resumes after the last frame the memory has.  ``limit``: a file
    stops at frame ``limit * stride``, a live camera after ``limit`` frames read.  Every frame put
    carries the reader's ``generation``, raised by each seek, so that a frame read before a seek is
    told apart.
    """

    def __init__(self, name: str, open_frames: OpenFn, slot: LatestSlot, live: bool, realtime: bool,
                 loop: bool = False, fps: float = 0.0, stop: threading.Event | None = None,
                 on_status: Callable[[str, str], None] | None = None, period: int = 0, limit: int | None = None,
                 stride: int = 1, start: int = 0,
                 make_frame: Callable[[int, np.ndarray, int], Frame] | None = None) -> None:
        super().__init__(name=f"camera-{name}", daemon=True)
        # (seq, image as read, generation) -> the frame put in the slot; None: the image as read is the encoder input
        self.make_frame = make_frame
        self.cam, self.open_frames, self.slot = name, open_frames, slot
        self.live, self.realtime, self.loop, self.fps = live, realtime, loop, fps
        self.period, self.limit, self.stride = period, limit, max(1, stride)
        self.stop = stop or threading.Event()
        self.on_status = on_status or (lambda state, msg: None)
        self.frames = 0
        self.last_seq = -1
        self.generation = 0
        self.finished = threading.Event()
        self._lock = threading.Lock()
        self._seek: int | None = None
        self._next = max(0, start)  # files: the next frame to open at; live: the next sequence number

    def seek(self, seq: int) -> None:
        """Files: read on from frame ``seq`` (frames read before it are of an older generation)."""
        with self._lock:
            self._seek = max(0, seq)
            self.generation += 1
        self.slot.take()  # a frame of the old generation waiting there; a blocked put goes through
        if self.slot.notify is not None:
            self.slot.notify.set()

    def renumber(self, seq: int) -> None:
        """Live cameras: number the next frame at least ``seq`` (after the last one the memory has)."""
        with self._lock:
            self._next = max(self._next, seq)

    def _open(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        return self.open_frames(start) if start else self.open_frames()

    def run(self) -> None:
        backoff = BACKOFF_START
        while not self.stop.is_set():
            with self._lock:
                if self._seek is not None:
                    self._next, self._seek = self._seek, None
                gen, nxt = self.generation, self._next
            offset, first = (nxt // self.period * self.period, nxt % self.period) if (
                self.loop and self.period and not self.live) else (0, nxt)
            got = 0
            try:
                start = time.monotonic()
                for i, image in self._open(0 if self.live else first):
                    if got == 0:
                        self.on_status("open", "")
                        backoff = BACKOFF_START
                    got += 1
                    if self.realtime and self.fps > 0 and not self.live:  # play a file at its own rate
                        delay = start + got / self.fps - time.monotonic()
                        if delay > 0:
                            self.stop.wait(delay)
                    with self._lock:
                        if self._seek is not None:
                            break
                        if self.live:
                            seq, self._next = self._next, self._next + 1
                        else:
                            seq = offset + i
                            self._next = seq + 1
                    if self._ended(seq):
                        self._finish()
                        return
                    frame = (self.make_frame(seq, image, gen) if self.make_frame is not None
                             else Frame(seq, time.time(), image, gen))
                    self.slot.put(frame, block=not self.realtime, stop=self.stop)
                    self.frames += 1
                    self.last_seq = seq
                    if self.stop.is_set():
                        return
                else:
                    if not self.live:
                        if self.loop and got:
                            with self._lock:
                                if self._seek is None:
                                    self._next = offset + (self.period or (self.last_seq - offset + 1))
                            continue
                        self._finish()
                        return
                    raise SourceError("stream ended")
                continue  # a seek: reopen at once
            except SourceError as e:
                self.on_status("dropped", f"{e}; retrying in {backoff:.1f}s")
            except Exception as e:  # noqa: BLE001 - a broken camera must not stop the others
                self.on_status("dropped", f"{type(e).__name__}: {e}; retrying in {backoff:.1f}s")
            self.stop.wait(backoff)
            backoff = min(backoff * 2, BACKOFF_MAX)

    def _ended(self, seq: int) -> bool:
        if not self.limit:
            return False
        return self.frames >= self.limit if self.live else seq >= self.limit * self.stride

    def _finish(self) -> None:
        self.on_status("finished", f"{self.frames} frames")
        self.finished.set()


def file_source(spec: str, size: int | None, stride: int = 1, topic: str | None = None) -> tuple[OpenFn, float, int]:
    """An opener for a video file, image folder, camera index, URL or ROS bag (``topic``), its frame rate and
    its period.

    The source is opened anew at each call of the opener (``opener(start)`` skips the frames
    before index ``start``), so a file that is missing now (a mount not ready, a camera
    unplugged) is tried again by the reader's back-off.  The period is the frame numbers one
    pass of a file spans (0: a live source, or not known yet).
    """
    fps, period = 0.0, 0
    if rmw.is_bag(spec):
        fps = 0.0
    elif Path(spec).is_file():
        cap = cv2.VideoCapture(spec)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) / stride
        cap.release()
    elif Path(spec).is_dir():
        fps = 10.0 / stride
    if Path(spec).exists():
        try:
            n = len(FrameSource(spec, None, stride=stride, topic=topic))
            period = (n - 1) * stride + 1 if n else 0
        except SourceError:
            period = 0
    return (lambda start=0: iter(FrameSource(spec, size, stride=stride, start=start, topic=topic))), fps, period


def prepare(image: np.ndarray, size: int) -> np.ndarray:
    """Any (H, W, 3) uint8 RGB image to the encoder's input size."""
    return resize(image, size)


def prepare_view(image: np.ndarray, size: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(the encoder's input, the frame as captured at most ``width`` wide: what previews are made of)."""
    h, w = image.shape[:2]
    view = image if w <= width else cv2.resize(image, (width, max(1, round(h * width / w))),
                                               interpolation=cv2.INTER_AREA)
    return resize(image, size), view
