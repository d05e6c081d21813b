"""One camera's stream in the encoder, without Zenoh: its source, flow control, resync and status.

A ``Stream`` owns what the encoder decides about a camera; ``service.py`` moves bytes between
Zenoh and it.  Whatever it needs from the network comes as plain callables: ``listening()``
(whether a memory subscribes to the camera's features), ``where()`` (the last frame of the
camera the memories have, -1 for none, None when no memory answered) and ``on_status(status)``
(publish a ``CameraStatus``).

Sources: a file, folder, camera index, URL or bag is read by a ``CameraReader`` thread (see
``cameras.py``); images that come to the encoder (a Zenoh key's, a ROS topic's) are handed to
``offer``, or, for a source that keeps its newest message undecoded, pulled by a thread of the
stream each time the slot is free (``Pushed.next_image``).  Every image, from any of them,
becomes a frame (its encoder input and preview view) in ``frame``.

Flow control: at most ``in_flight`` frames sent (``sent_frame``) and not yet scored
(``scored``); a frame unscored for ``ack_timeout`` seconds stops counting, and while no score
ever came back the limit is off (see the service's docstring).  ``take_frames`` picks the next
frames over several streams.

Resync: when a memory (again) listens, ``where()`` says where the stream stands; a file read
frame by frame seeks to the frame after it, a live camera counts the frames sent since that
never arrived (``lost_frames``) and numbers its frames after it.

Example (a pushed source, no memory listening yet)::

    >>> import numpy as np
    >>> from shared.config import CameraSettings, EncoderSettings
    >>> from shared.keys import Keys
    >>> s = Stream(CameraSettings(name="c", source="zenoh/k"), EncoderSettings(), Keys("r"), size=32,
    ...            listening=lambda: False, where=lambda: None, pushed=Pushed("waiting"), log=lambda line: None)
    >>> s.offer(np.zeros((48, 64, 3), np.uint8), None, 1.0, "images on k").image.shape
    (32, 32, 3)
    >>> s.status.state, s.counts()[0]  # the frames so far (the "open" status was published before it counted)
    ('open', 1)
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from shared.config import CameraSettings, EncoderSettings
from shared.keys import Keys
from shared.wire import CameraStatus, Image, Preview, WireError, decode

from .cameras import CameraReader, Frame, LatestSlot, file_source, prepare_view
from .sources import SourceError, decode_image, jpeg_preview

MAX_BATCH = 16
SYNC_TRIES, SYNC_EVERY = 10, 0.3  # asking the memory where a stream stands: tries, seconds apart
ASK_WAIT = 0.1  # seconds a pulled file's frame, asked for, keeps its place in the batch (then others go)
SENT_KEPT = 4096  # sequence numbers of a live camera's frames sent since the memory last answered
VIEWS_KEPT = 24  # frames sent whose view is kept for an event's picture (their raw scores come back within these)

NextImage = Callable[[float], "tuple[np.ndarray, float, object] | None"]  # timeout -> (RGB image, stamp, extra)


def decode_camera_image(data: bytes, what: str) -> tuple[np.ndarray, Image | None]:
    """An image published on a Zenoh key: a framed Image (rgb8/bgr8) or JPEG/PNG bytes, as RGB uint8 (H, W, 3)."""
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


@dataclass
class Pushed:
    """A source whose images come to the encoder instead of being read by it (a Zenoh key, a ROS topic).

    ``waiting``: the status message until the first image; ``next_image``: a source that keeps its
    newest message undecoded (ROS), pulled each time the slot is free (None: images are ``offer``-ed);
    ``opened``: the status message at its first image; ``dropped``: the messages it dropped undecoded."""

    waiting: str
    next_image: NextImage | None = None
    opened: str = ""
    dropped: Callable[[], int] = lambda: 0


class Stream:
    """One camera: its slot and source, its frames in flight, where its stream stands, and its status."""

    def __init__(self, cam: CameraSettings, flow: EncoderSettings, keys: Keys, *, size: int,
                 listening: Callable[[], bool], where: Callable[[], int | None],
                 log: Callable[[str], None], on_status: Callable[[CameraStatus], None] = lambda status: None,
                 pushed: Pushed | None = None, preview_fps: float = 0.0,
                 preview_width: int = 320, notify: threading.Event | None = None,
                 stop: threading.Event | None = None, clock: Callable[[], float] = time.monotonic,
                 rise_over: int = 10) -> None:
        self.cfg, self.name, self.keys = cam, cam.name, keys
        self.size, self.preview_width = size, preview_width
        self.listening, self.where, self.on_status, self.log, self.clock = listening, where, on_status, log, clock
        self.notify = notify or threading.Event()
        self.stop = stop or threading.Event()
        self.slot = LatestSlot(self.notify)
        self.status = CameraStatus(camera=cam.name, state="dropped", message="not opened yet")
        self.status_lock = threading.RLock()  # the reader thread and the main loop both publish the status
        self._published_status: tuple = ()
        self.preview_every = 1.0 / preview_fps if preview_fps > 0 else None
        self.next_preview = 0.0
        self.views: collections.OrderedDict[int, Frame] = collections.OrderedDict()  # seq -> frame (keep_view)
        self.raws: collections.deque[float] = collections.deque(maxlen=max(1, rise_over))
        self.previewed: collections.deque[int] = collections.deque(maxlen=VIEWS_KEPT)
        self.pushed = pushed
        self.reader: CameraReader | None = None
        self.puller: threading.Thread | None = None
        self.published = 0
        self.lost = 0  # live frames the memory never got (see the service's docstring)
        self.last_sent = -1
        self.sent: collections.deque[int] = collections.deque(maxlen=SENT_KEPT)
        self.connected = False  # a memory listens
        self.synced = False  # ... and said where this stream stands
        self._sync_tries, self._sync_at = 0, 0.0
        # flow control: frames sent and not yet scored (their raw score seen), oldest first
        self.in_flight, self.ack_timeout = flow.in_flight, flow.ack_timeout
        self.served_at = 0.0  # when a frame was last taken from its slot (the least recently served goes next)
        self.asked_at: float | None = None  # a pulled file: when its reader was asked for the frame to come
        self.tracked = bool(self.in_flight or flow.in_flight_total)  # False: off, or no scores come back
        self.flight: collections.deque[tuple[int, float]] = collections.deque()
        self.flight_lock = threading.Lock()
        self.acked, self.acks_seen, self.unscored = -1, False, 0
        self._count = 0  # images of a pushed source made frames
        if pushed is not None:
            self.set_status("dropped", pushed.waiting)
            if pushed.next_image is not None:
                self.puller = threading.Thread(target=self._pull, args=(pushed.next_image,), name=f"ros2-{cam.name}",
                                               daemon=True)
        else:
            opener, fps, period = file_source(cam.source, None, cam.stride, cam.topic)
            realtime = cam.live if cam.realtime is None else cam.realtime
            self.reader = CameraReader(cam.name, opener, self.slot, live=cam.live, realtime=realtime,
                                       loop=cam.loop, fps=fps, stop=self.stop, on_status=self.set_status,
                                       period=period, limit=cam.limit, stride=cam.stride,
                                       make_frame=lambda seq, image, gen: self.frame(image, seq, None, gen))
        # a file read frame by frame waits for the memory to listen, so that no frame is lost, and is pulled:
        # its frame is offered when it can be encoded at once (``take_frames`` asks for it)
        self.lockstep = self.reader is not None and not self.reader.realtime
        self.slot.pull = self.lockstep
        self._waiting_logged = False

    # the source --------------------------------------------------------------------------
    def start(self) -> None:
        """Start the source's thread (a reader, or the puller of a ROS topic), if it has one."""
        for t in (self.reader, self.puller):
            if t is not None:
                t.start()

    def join(self, timeout: float) -> None:
        for t in (self.reader, self.puller):
            if t is not None and t.is_alive():
                t.join(timeout=timeout)

    def frame(self, image: np.ndarray, seq: int, capture_time: float | None, generation: int = 0) -> Frame:
        """The one place where an image, read or received (RGB uint8 (H, W, 3)), becomes a frame: its encoder
        input (size, size, 3) and its view (the frame as captured, at most ``preview_width`` wide: what previews
        are made of), stamped ``capture_time`` (None or 0: now; a pulled file's frame is stamped again when
        offered) and the reader's ``generation``."""
        model, view = prepare_view(image, self.size, self.preview_width)
        return Frame(seq, capture_time or time.time(), model, generation, view)

    def offer(self, image: np.ndarray, seq: int | None, capture_time: float | None, source: str) -> Frame:
        """An image of a pushed source (RGB uint8 (H, W, 3)) as this camera's newest frame: numbered ``seq``
        (None or 0: the images made frames so far), stamped ``capture_time`` (None or 0: now).  ``source``
        says where it came from in the "open" status of the first one."""
        f = self.frame(image, seq or self._count, capture_time)
        self.slot.put(f)
        if self._count == 0:
            self.set_status("open", source)
        self._count += 1
        return f

    def offer_bytes(self, data: bytes, key: str) -> None:
        """An image published on a Zenoh key (framed Image, or JPEG/PNG bytes); a bad one is refused in one line."""
        try:
            img, msg = decode_camera_image(data, f"image on {key}")
            self.offer(img, msg.seq if msg else None, msg.capture_time if msg else None, f"images on {key}")
        except WireError as e:
            self.log(f"camera {self.name}: refused {e}")
        except Exception as e:  # noqa: BLE001 - one bad image must not silence the camera
            self.log(f"camera {self.name}: refused an image on {key} ({type(e).__name__}: {e})")

    def _pull(self, next_image: NextImage) -> None:
        """Decode the newest message each time the slot is free (older ones are dropped undecoded)."""
        assert self.pushed is not None
        while not self.stop.is_set():
            if not self.slot.wait_empty(0.5):
                continue
            got = next_image(0.5)
            if got is None:
                continue
            image, stamp, _ = got
            self.offer(image, None, stamp, self.pushed.opened)

    @property
    def done(self) -> bool:
        """A finite source read to its end, its last frame taken."""
        return self.reader is not None and self.reader.finished.is_set() and self.slot.frame is None

    # flow control ------------------------------------------------------------------------
    def ready(self) -> bool:
        """Whether a frame may be taken now: lock-step cameras wait for a memory that said where they stand,
        and every camera for its frames in flight to be scored (at most ``encoder.in_flight``)."""
        self.check_link()
        if self.lockstep and not (self.connected and self.synced):
            if not self._waiting_logged:
                self.log(f"camera {self.name}: waiting for a subscriber of {self.keys.features(self.name)}")
                self._waiting_logged = True
            return False
        return not (self.tracked and self.in_flight) or self._flying() < self.in_flight

    def ask(self) -> int:
        """Ask a pulled camera's reader for its next frame: 1 while its answer is due (a frame to come in
        the room of the batch), 0 for other cameras, a finished file, or a reader slow to answer (reopening)."""
        if not self.slot.pull or self.reader is None or self.reader.finished.is_set():
            return 0
        now = self.clock()
        # asked again once an answer is overdue and nothing waits in the slot: a seek after a cut takes the
        # frame that answered, and the reader, reopened, waits for an ask that would otherwise never come
        if self.asked_at is None or (now - self.asked_at >= ASK_WAIT and self.slot.frame is None):
            self.asked_at = now
            self.slot.ask()
        return int(now - self.asked_at < ASK_WAIT)

    def take(self) -> Frame | None:
        """The frame in the slot, if it is to be encoded (this camera counts as served either way)."""
        f = self.slot.take()
        self.served_at, self.asked_at = self.clock(), None
        return f if f is not None and self.current(f) else None

    def in_flight_now(self) -> int:
        """Frames of this camera sent and not yet scored (0 without flow control)."""
        return self._flying() if self.tracked else 0

    def scored(self, seq: int) -> None:
        """A memory scored frame ``seq`` (its raw score seen): it is no longer in flight."""
        with self.flight_lock:
            if seq > self.last_sent:  # a score for a frame never sent: forged or of another encoder
                return
            self.acked, self.acks_seen = max(self.acked, seq), True
            if not self.tracked:  # scores come back (again): flow control on
                self.tracked, self.flight = True, collections.deque()
                self.log(f"camera {self.name}: raw scores come back; flow control on")
        self.notify.set()

    def _flying(self) -> int:
        """Frames in flight now: those scored leave, so do those unscored for ``ack_timeout`` seconds."""
        now = self.clock()
        with self.flight_lock:
            while self.flight and (self.flight[0][0] <= self.acked or now - self.flight[0][1] > self.ack_timeout):
                seq, _ = self.flight.popleft()
                if seq > self.acked:
                    self.unscored += 1
                    if not self.acks_seen:
                        self.log(f"camera {self.name}: no raw score came back on {self.keys.raw(self.name)} "
                                 f"within {self.ack_timeout:g} s; flow control off until one does")
                        self.tracked = False
                        self.flight.clear()
            return len(self.flight)

    def sent_frame(self, seq: int) -> None:
        """Frame ``seq`` was published: it is in flight until scored."""
        self.published += 1
        with self.flight_lock:
            self.last_sent = seq
            if self.tracked:
                self.flight.append((seq, self.clock()))
        if not self.lockstep:
            self.sent.append(seq)

    # where the stream stands -------------------------------------------------------------
    def check_link(self) -> None:
        """Follow whether a memory listens; when one (again) does, ask it where this stream stands."""
        now = self.listening()
        if now != self.connected:
            self.connected, self.synced, self._sync_tries = now, False, 0
            with self.flight_lock:
                self.flight.clear()  # what was in flight is lost or will be scored; nothing to wait for
            if not now and self.published:
                self.log(f"camera {self.name}: no memory listens (link, router or memory down); "
                         + ("waiting" if self.lockstep else "counting the frames lost"))
            self.publish_status()
        if self.connected and not self.synced and self.clock() >= self._sync_at:
            self.sync()

    def sync(self) -> None:
        """Ask where the stream stands; a file resumes after the memory's last frame, a live camera counts the
        frames sent that never arrived and numbers its frames after it.  No answer: asked again
        ``SYNC_EVERY`` s later, and after ``SYNC_TRIES`` the stream goes on where it is."""
        last = self.where()
        self._sync_tries += 1
        if last is None:
            self._sync_at = self.clock() + SYNC_EVERY
            if self._sync_tries >= SYNC_TRIES:
                self.log(f"camera {self.name}: no memory says where the stream stands; going on from frame "
                         f"{self.last_sent + 1}")
                self.synced = True
            return
        self.synced = True
        if self.reader is None:  # a pushed source numbers its own frames
            return
        if self.lockstep:
            if last != self.last_sent:  # frames lost in a cut (sent again), or a restarted encoder
                self.log(f"camera {self.name}: the memory has up to frame {last}; resuming at frame {last + 1}")
                self.reader.seek(last + 1)
                self.last_sent = last
        else:
            lost = sum(1 for s in self.sent if s > last)
            if lost:
                self.log(f"camera {self.name}: {lost} frames sent were lost in the cut")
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

    # status and previews -----------------------------------------------------------------
    def counts(self) -> tuple[int, int, int, int, bool, int]:
        """What the status counts now: (frames, last_seq, dropped, lost, connected, unscored)."""
        r = self.reader
        dropped = self.slot.dropped + (self.pushed.dropped() if self.pushed is not None else 0)
        return (r.frames if r else self._count, r.last_seq if r else -1, dropped, self.lost, self.connected,
                self.unscored)

    def set_status(self, state: str, message: str, quiet: bool = False) -> None:
        """A new status, published (and, unless ``quiet``, logged)."""
        with self.status_lock:
            counts = self._published_status = self.counts()
            frames, last_seq, dropped, lost, connected, unscored = counts
            self.status = CameraStatus(camera=self.name, state=state, message=message, frames=frames,
                                       last_seq=last_seq, dropped_frames=dropped, lost_frames=lost,
                                       connected=connected, unscored_frames=unscored)
            self.on_status(self.status)
        if quiet:
            return
        if state != "open" or message:
            self.log(f"camera {self.name}: {state}{' (' + message + ')' if message else ''}")
        else:
            self.log(f"camera {self.name}: open ({self.cfg.source})")

    def publish_status(self, force: bool = False) -> None:
        """The status again, quietly, when its counters changed (under the status lock: a state that the
        reader thread sets meanwhile, such as "finished", is never overwritten by an older one)."""
        with self.status_lock:
            if force or self.counts() != self._published_status:
                self.set_status(self.status.state, self.status.message, quiet=True)

    def keep_view(self, f: Frame) -> None:
        """A frame sent while previews are watched: its view is kept until its raw score says whether it may be
        an event (the last :data:`VIEWS_KEPT` frames)."""
        with self.flight_lock:
            self.views[f.seq] = f
            while len(self.views) > VIEWS_KEPT:
                self.views.popitem(last=False)

    def event_frame(self, seq: int, raw: float) -> Frame | None:
        """A frame's raw score came back: the kept frame, when its picture should go out although no preview of it
        was due (a rise above each of the ``rise_over`` frames before it: what may start an event), else None.

        The scorer alone decides what is interesting, and its decision comes later; a rise is what every event
        decision needs (with ``decision: event``), so the web view and the uplink have the event's own frame
        instead of the next preview.  With i.i.d. noise, one frame in ``rise_over + 1`` rises."""
        with self.flight_lock:
            before = list(self.raws)
            self.raws.append(raw)
            f = self.views.pop(seq, None)
            for old in [q for q in self.views if q < seq]:
                del self.views[old]  # scores come in order: an older frame's never will
        if f is None or seq in self.previewed or (before and raw <= max(before)):
            return None
        return f

    def preview_due(self, f: Frame) -> bool:
        """Whether a preview of this frame is due (at most ``preview_fps`` a second)."""
        return self.preview_every is not None and self.clock() >= self.next_preview and f.image is not None

    def preview(self, f: Frame, due: bool = True) -> tuple[Preview, bytes]:
        """The preview of a frame (its message and JPEG); ``due`` (the rate's own): the next one is due
        ``1 / preview_fps`` s later (an event's picture, not ``due``, leaves the rate as it was)."""
        if due:
            self.next_preview = self.clock() + (self.preview_every or 0.0)
            self.previewed.append(f.seq)
        jpeg, w, h = jpeg_preview(f.image if f.view is None else f.view, self.preview_width)
        return Preview(camera=self.name, seq=f.seq, capture_time=f.capture_time, width=w, height=h), jpeg


def take_frames(streams: list[Stream], chunk: int, total: int) -> list[tuple[Stream, Frame]]:
    """The frames to encode next: those of the cameras that may send, the least recently served first, at most
    ``chunk`` (one on a CPU: the others stay in their slots, where a live camera's frame is replaced by a
    newer one meanwhile) and at most ``total`` frames in flight over all cameras (0: no such limit)."""
    room = MAX_BATCH if not total else total - sum(s.in_flight_now() for s in streams)
    batch, asked = [], 0
    for s in sorted((s for s in streams if s.ready()), key=lambda s: s.served_at):
        if len(batch) + asked >= min(chunk, room):
            break
        if s.slot.frame is None:
            asked += s.ask()  # a pulled file: its reader offers the next frame now, taken on the next look
            continue
        f = s.take()
        if f is not None:
            batch.append((s, f))
    return batch
