"""What the web view shows, aggregated from the services' messages (pure: no Zenoh, no HTTP).

Per camera: the last score, a rolling timeline (bounded), the latest preview with its novelty
map over it (on the fixed colour range ``map_range``, the same for every frame), and the camera's
status; a gallery of interesting events, newest first (bounded): one tile per event, the scorer's
events of a camera at most ``separation`` frames apart being one event (the highest score kept),
and events scoring ``min_score`` or less (no more novel than a normal frame) left out; per memory
its last state and the frames per second between two states.  Every ``add_*`` returns the events
to push to the browsers (dicts with a ``type``).

A preview usually comes before its frame's score (the memory and the scorer take a while): it
waits (at most ``PENDING`` per camera, ``PREVIEW_WAIT`` seconds) for the score and its map, and is
then composed.  Each camera's last ``PICTURES`` composed previews are kept, older ones than the frame
shown included: the encoder sends the picture of a frame whose score rises (what may start an event)
once its score is back, so that an event's tile is its own frame with its own map.  Until that
picture comes (or when none does) the tile shows the first preview after the event, and ``thumb_seq``
says which frame that is.

Example::

    >>> from shared.wire import Event, Score
    >>> st = WebState(timeline=3, gallery=2, separation=10)
    >>> for seq in range(5):
    ...     _ = st.add_score(Score(camera="front", seq=seq, capture_time=0.0, raw=0.1, score=0.1 * seq,
    ...                            rank=1, window=5, interesting=seq % 2 == 0), now=0.0)
    >>> for seq in (0, 2, 30):
    ...     _ = st.add_event(Event(camera="front", seq=seq, capture_time=0.0, score=0.5, rank=1))
    >>> [p["seq"] for p in st.timeline("front")], [(g["seq"], g["frames"]) for g in st.gallery_json()]
    ([2, 3, 4], [(30, 1), (0, 2)])
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

from shared.overlay import MAP_RANGE, compose
from shared.wire import CameraStatus, MemoryState, Preview, Score
from shared.wire import Event as EventMsg

from ..camstate import condition

PENDING = 8  # previews per camera waiting for their score
PICTURES = 32  # composed previews per camera kept for the gallery (an event's picture comes after newer frames)
MAPS = 32  # recent maps per camera, for a preview that comes after its score
PREVIEW_WAIT = 2.0  # seconds a preview waits for its score; then it is shown without a map
LATENCIES = 30  # scores per camera averaged for the latency shown
CAMERAS_SHOWN = 64  # cameras the page follows, those heard from most recently

Event = dict[str, Any]


@dataclass
class CameraView:
    """One camera as the page shows it."""

    name: str
    timeline: deque
    last: Score | None = None
    status: CameraStatus | None = None
    frame: bytes | None = None  # the latest composed preview (JPEG)
    frame_seq: int = -1
    frames_shown: int = 0
    pending: OrderedDict = field(default_factory=OrderedDict)  # seq -> (arrival time, jpeg)
    maps: OrderedDict = field(default_factory=OrderedDict)  # seq -> map (or None)
    pictures: OrderedDict = field(default_factory=OrderedDict)  # seq -> composed JPEG, the last PICTURES
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCIES))

    def latency_ms(self) -> float | None:
        return round(sum(self.latencies) / len(self.latencies), 1) if self.latencies else None

    def json(self) -> Event:
        s, st = self.last, self.status
        return {"name": self.name, "seq": s.seq if s else None, "score": s.score if s else None,
                "raw": s.raw if s else None, "interesting": s.interesting if s else False,
                "rank": s.rank if s else None, "window": s.window if s else None,
                "capture_time": s.capture_time if s else None, "latency_ms": self.latency_ms(),
                "frame_seq": self.frame_seq if self.frame is not None else None, "frames_shown": self.frames_shown,
                "state": st.state if st else None, "status": st.message if st else "",
                "condition": condition(st.state, st.message)[0] if st else "starting",
                "reason": condition(st.state, st.message)[1] if st else "",
                "counts": {"dropped": st.dropped_frames, "lost": st.lost_frames, "unscored": st.unscored_frames}
                if st else {}}


@dataclass
class GalleryEntry:
    """One interesting event of a camera: its first frame (``seq``), its last, its best score."""

    id: int
    robot: str
    camera: str
    seq: int
    capture_time: float
    score: float
    rank: int
    last_seq: int
    frames: int = 1  # the scorer's events merged into it
    thumb: bytes | None = None
    thumb_seq: int | None = None

    def json(self) -> Event:
        return {"id": self.id, "robot": self.robot, "camera": self.camera, "seq": self.seq,
                "capture_time": self.capture_time, "score": self.score, "rank": self.rank, "last_seq": self.last_seq,
                "frames": self.frames, "thumb": self.thumb is not None, "thumb_seq": self.thumb_seq}


class WebState:
    """Thread-safe aggregate of scores, previews, statuses and memory states."""

    def __init__(self, timeline: int = 600, gallery: int = 48, separation: int = 10, min_score: float = 0.0,
                 map_range: tuple[float, float] = MAP_RANGE, robot: str = "robot") -> None:
        self.timeline_len = timeline
        self.separation, self.min_score, self.map_range, self.robot = separation, min_score, tuple(map_range), robot
        self.cameras: dict[str, CameraView] = {}
        self.gallery: deque[GalleryEntry] = deque(maxlen=gallery)  # newest first
        self.memories: dict[str, Event] = {}
        self._last_frames: dict[str, tuple[int, float]] = {}  # memory -> (frames, when) of the previous state
        self._ids = 0
        self.refused = 0  # messages that could not be used (bad map, bad JPEG)
        self.lock = threading.Lock()

    def _camera(self, name: str) -> CameraView:
        """The camera's view, the one heard from most recently last; beyond ``CAMERAS_SHOWN`` the one heard from
        least recently goes (a flood of names on the topics costs no unbounded memory)."""
        cam = self.cameras.pop(name, None) or CameraView(name, deque(maxlen=self.timeline_len))
        self.cameras[name] = cam
        while len(self.cameras) > CAMERAS_SHOWN:
            self.cameras.pop(next(iter(self.cameras)))
        return cam

    # ------------------------------------------------------------------ inputs
    def add_score(self, s: Score, now: float) -> list[Event]:
        """A frame's score: the timeline, and its waiting preview."""
        with self.lock:
            cam = self._camera(s.camera)
            cam.last = s
            cam.timeline.append((s.seq, s.score, s.interesting))
            cam.latencies.append(s.latency_ms)
            cam.maps[s.seq] = s.map
            while len(cam.maps) > MAPS:
                cam.maps.popitem(last=False)
            events: list[Event] = [{"type": "score", "camera": s.camera, "seq": s.seq, "score": s.score,
                                    "raw": s.raw, "interesting": s.interesting, "rank": s.rank,
                                    "window": s.window, "latency_ms": cam.latency_ms(),
                                    "capture_time": s.capture_time}]
            for seq in [q for q in cam.pending if q <= s.seq]:  # scores come in order: older ones never will
                _, jpeg = cam.pending.pop(seq)
                if seq == s.seq:
                    events += self._show(cam, seq, jpeg, s.map)
            return events

    def add_event(self, e: EventMsg) -> list[Event]:
        """An interesting frame (the scorer's event): a new gallery tile, or part of its camera's last event."""
        if e.score <= self.min_score:
            return []  # flagged in a quiet window, yet no more novel than a normal frame
        with self.lock:
            last = next((g for g in self.gallery if g.camera == e.camera), None)
            if last is not None and last.last_seq <= e.seq <= last.last_seq + self.separation:
                last.last_seq, last.frames = e.seq, last.frames + 1
                if e.score > last.score:
                    last.score, last.rank = e.score, e.rank
            else:
                self._ids += 1
                self.gallery.appendleft(GalleryEntry(self._ids, self.robot, e.camera, e.seq, e.capture_time, e.score,
                                                     e.rank, e.seq))
                cam, g = self.cameras.get(e.camera), self.gallery[0]
                if cam is not None and e.seq in cam.pictures:
                    g.thumb, g.thumb_seq = cam.pictures[e.seq], e.seq  # its own frame, composed already
                elif cam is not None:  # for now the first picture after it; its own replaces it when it comes
                    g.thumb_seq = next((q for q in sorted(cam.pictures) if q > e.seq), None)
                    g.thumb = None if g.thumb_seq is None else cam.pictures[g.thumb_seq]
            return [self._gallery_event()]

    def add_preview(self, p: Preview, jpeg: bytes, now: float) -> list[Event]:
        """A preview: composed at once if its score is known, else kept until it comes."""
        with self.lock:
            cam = self._camera(p.camera)
            events: list[Event] = []
            if p.seq in cam.maps:
                return self._show(cam, p.seq, jpeg, cam.maps[p.seq])
            if cam.last is not None and p.seq < cam.last.seq:
                return self._show(cam, p.seq, jpeg, None)  # its score is gone (or never came)
            cam.pending[p.seq] = (now, jpeg)
            while len(cam.pending) > PENDING:
                cam.pending.popitem(last=False)
            for seq, (t, old) in list(cam.pending.items()):
                if now - t > PREVIEW_WAIT and seq != p.seq:  # no score for it: no scorer running?
                    del cam.pending[seq]
                    events += self._show(cam, seq, old, None)
            return events

    def add_status(self, st: CameraStatus) -> list[Event]:
        with self.lock:
            cam = self._camera(st.camera)
            cam.status = st
            return [{"type": "camera", "camera": cam.json()}]

    def set_memories(self, states: list[MemoryState], now: float) -> list[Event]:
        """The memories' states as polled; fps from the frames stepped since the previous poll."""
        with self.lock:
            for m in states:
                prev = self._last_frames.get(m.name)
                fps = None
                if prev is not None and now > prev[1] and m.frames >= prev[0]:
                    fps = round((m.frames - prev[0]) / (now - prev[1]), 2)
                elif prev is not None:
                    fps = self.memories.get(m.name, {}).get("fps")
                self._last_frames[m.name] = (m.frames, now)
                lat = [c.latency_ms() for name, c in self.cameras.items() if name in m.cameras and c.latencies]
                self.memories[m.name] = {
                    "name": m.name, "n": m.n, "shape": [m.c, m.h, m.w], "writes": m.writes,
                    "cubes_in_use": m.cubes_in_use, "frames": m.frames, "refused": m.refused, "dropped": m.dropped,
                    "read_rate": m.read_rate, "write_rate": m.write_rate, "cameras": m.cameras, "fps": fps,
                    "latency_ms": round(max(lat), 1) if lat else None, "backbone": m.backbone,
                    "file": m.file, "polled": now, "feedback": m.feedback, "pinned": m.pinned}
            return [{"type": "memory", "memories": list(self.memories.values())}]

    # ------------------------------------------------------------------ composing
    def _show(self, cam: CameraView, seq: int, jpeg: bytes, nmap) -> list[Event]:
        """Compose a preview with its map, keep it, make it the camera's frame if newer, fill the thumbnails of its
        event (its own frame) or of the events before it still without one."""
        if seq in cam.pictures or (len(cam.pictures) >= PICTURES and seq < min(cam.pictures)):
            return []  # composed already, or older than every picture kept
        try:
            out = compose(jpeg, nmap, self.map_range)
        except ValueError:
            self.refused += 1
            try:
                out = compose(jpeg, None)  # a bad map: the frame alone
            except ValueError:
                return []  # not an image at all
        cam.pictures[seq] = out
        for q in sorted(cam.pictures)[:max(0, len(cam.pictures) - PICTURES)]:
            del cam.pictures[q]
        events: list[Event] = []
        if seq > cam.frame_seq:
            cam.frame, cam.frame_seq = out, seq
            cam.frames_shown += 1
            events.append({"type": "frame", "camera": cam.name, "seq": seq})
        filled = False
        for g in self.gallery:
            if g.camera != cam.name or g.thumb_seq == g.seq or seq < g.seq:
                continue
            if seq == g.seq or g.thumb is None or seq < (g.thumb_seq or seq):
                g.thumb, g.thumb_seq, filled = out, seq, True
        if filled:
            events.append(self._gallery_event())
        return events

    # ------------------------------------------------------------------ views
    def _gallery_event(self) -> Event:
        return {"type": "gallery", "gallery": [g.json() for g in self.gallery]}

    def frame(self, camera: str) -> tuple[bytes, int] | None:
        with self.lock:
            cam = self.cameras.get(camera)
            return (cam.frame, cam.frame_seq) if cam is not None and cam.frame is not None else None

    def thumb(self, entry: int) -> bytes | None:
        with self.lock:
            return next((g.thumb for g in self.gallery if g.id == entry), None)

    def timeline(self, camera: str) -> list[Event]:
        with self.lock:
            cam = self.cameras.get(camera)
            return [] if cam is None else [{"seq": q, "score": s, "interesting": i} for q, s, i in cam.timeline]

    def cameras_json(self) -> list[Event]:
        with self.lock:
            return [c.json() for _, c in sorted(self.cameras.items())]

    def gallery_json(self) -> list[Event]:
        with self.lock:
            return [g.json() for g in self.gallery]

    def memories_json(self) -> list[Event]:
        with self.lock:
            return list(self.memories.values())

    def snapshot(self) -> Event:
        """Everything a page needs when it (re)connects."""
        cams = self.cameras_json()
        return {"type": "snapshot", "cameras": cams, "timelines": {c["name"]: self.timeline(c["name"]) for c in cams},
                "gallery": self.gallery_json(), "memories": self.memories_json()}
