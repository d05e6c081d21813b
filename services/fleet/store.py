"""The base station's store of the fleet's events: one copy of each robot's event number, on disk.

No Zenoh here (``base.py`` moves the bytes).  Per robot a folder ``<robot>/`` with
``events.jsonl`` (one ``FleetEvent`` a line, appended and fsync'ed: the line is the commit) and
``<seq>.jpg`` (written atomically before its line).  An event whose number the robot has sent
already is acknowledged again and not stored twice (``duplicates``); a number beyond the next one
expected is stored and counted in ``gaps`` (the base lost its store, or a robot its outbox), unless it
jumps further than ``shared/seqs.py`` allows (refused and counted in ``refused``, not adopted: one
forged number would make every later real event look like a duplicate).  An event is checked whole
(names, finite numbers) before anything of it is written; a stored line that cannot be read back is
skipped and counted in ``unreadable``.  The ``held`` robots heard from most recently are held in
memory (their numbers and latest events); another is read back from its folder when it is heard from
or asked for again, so that a flood of robot names costs disk, never unbounded memory, and never
silences a robot (``reclaimed`` counts those let go).

Example::

    >>> import tempfile
    >>> from shared.wire import UplinkEvent
    >>> store = FleetStore(tempfile.mkdtemp())
    >>> ev = UplinkEvent(robot="r1", seq=0, camera="c", frame=5, capture_time=0, queued_time=0, score=1, rank=1)
    >>> store.take(ev, b"").duplicate, store.take(ev, b"").duplicate
    (False, True)
    >>> [e.frame for e in store.events("r1")]
    [5]
"""

from __future__ import annotations

import collections
import os
import time
from pathlib import Path

from pydantic import ValidationError

from shared.files import atomic_write_bytes
from shared.keys import check_name
from shared.seqs import Seq, judge_seq, too_far
from shared.wire import FleetEvent, UplinkAck, UplinkEvent, WireError

RECENT = 1000  # events per robot kept in memory for queries (all stay on disk)
ROBOTS_HELD = 256  # robots held in memory, those heard from most recently (the others are read back when heard)


def _heard(folder: Path) -> float:
    """When a robot's folder last stored an event (0 for none)."""
    path = folder / "events.jsonl"
    return path.stat().st_mtime if path.exists() else 0.0


class FleetStore:
    """Events of every robot (see the module's docstring); used from one thread at a time."""

    def __init__(self, folder: str | Path, held: int = ROBOTS_HELD) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.held = held
        self.last: dict[str, int] = {}
        self.last_time: dict[str, float] = {}  # unix time the robot's last event was received
        self.recent: collections.OrderedDict[str, collections.deque[FleetEvent]] = collections.OrderedDict()
        self.duplicates = self.gaps = self.refused = self.unreadable = self.reclaimed = 0
        folders = [d for d in self.folder.iterdir() if d.is_dir()]
        for d in folders:
            for p in d.glob(".*"):
                p.unlink(missing_ok=True)  # temporaries of a crash
        # the robots heard from most recently are held; the others are read back when heard from again
        for d in sorted(folders, key=_heard)[-held:]:
            self._hold(d.name)

    def _hold(self, robot: str) -> None:
        """The robot held (its number, time and latest events read back from its folder if not held), the most
        recently used last; the one used least recently let go beyond ``held`` (its events stay on disk)."""
        if robot in self.recent:
            self.recent.move_to_end(robot)
            return
        self.recent[robot] = collections.deque(maxlen=RECENT)
        path = self.folder / robot / "events.jsonl"
        for line in path.read_text().splitlines() if path.exists() else []:
            try:
                ev = FleetEvent.model_validate_json(line)
                check_name(ev.robot, "robot")
            except ValueError:  # a torn last line (never acknowledged: it comes again), or a line no event
                self.unreadable += 1
                continue
            self._keep(ev)
        while len(self.recent) > self.held:
            gone, _ = self.recent.popitem(last=False)
            self.last.pop(gone, None)
            self.last_time.pop(gone, None)
            self.reclaimed += 1

    def _keep(self, ev: FleetEvent) -> None:
        self.last[ev.robot] = max(self.last.get(ev.robot, -1), ev.seq)
        self.last_time[ev.robot] = max(self.last_time.get(ev.robot, 0.0), ev.received_time)
        self.recent[ev.robot].append(ev)

    def take(self, msg: UplinkEvent, jpeg: bytes, now: float | None = None) -> UplinkAck:
        """Store an event once; the acknowledgement to send back.  WireError (nothing written) for a bad name, a
        number that jumps too far, or a value that is not finite."""
        robot = check_name(msg.robot, "robot")
        now = time.time() if now is None else now
        self._hold(robot)
        last = self.last.get(robot, -1)
        elapsed = now - self.last_time.get(robot, now)
        verdict = judge_seq(last, msg.seq, elapsed)
        if verdict is Seq.OLD:
            self.duplicates += 1
            return UplinkAck(robot=robot, seq=msg.seq, duplicate=True)
        if verdict is Seq.TOO_FAR:
            self.refused += 1
            raise WireError(too_far(f"uplink event of robot {robot}", msg.seq, last, elapsed))
        try:  # validated whole (finite numbers, names) before anything is written: it is what is read back
            ev = FleetEvent(robot=robot, seq=msg.seq, camera=msg.camera, frame=msg.frame,
                            capture_time=msg.capture_time, score=msg.score, rank=msg.rank, received_time=now,
                            jpeg_bytes=len(jpeg), map=msg.map)
        except ValidationError as e:
            self.refused += 1
            err = e.errors()[0]
            raise WireError(f"uplink event {msg.seq} of robot {robot}: field '{'.'.join(map(str, err['loc']))}': "
                            f"{err['msg']}") from None
        if msg.seq > last + 1:
            self.gaps += 1
        d = self.folder / robot
        if jpeg:
            atomic_write_bytes(d / f"{msg.seq}.jpg", jpeg)
        d.mkdir(parents=True, exist_ok=True)
        with open(d / "events.jsonl", "ab") as fh:
            fh.write(ev.model_dump_json().encode() + b"\n")
            fh.flush()
            os.fsync(fh.fileno())
        self._keep(ev)
        return UplinkAck(robot=robot, seq=msg.seq)

    def events(self, robot: str | None = None, limit: int = RECENT) -> list[FleetEvent]:
        """The stored events of a robot (or of all, by time received), oldest first, at most ``limit``."""
        if robot is not None:
            if not (self.folder / check_name(robot, "robot")).is_dir():
                return []
            self._hold(robot)
            return list(self.recent[robot])[-limit:]
        every = sorted((e for q in self.recent.values() for e in q), key=lambda e: e.received_time)
        return every[-limit:]

    def jpeg(self, robot: str, seq: int) -> bytes:
        path = self.folder / check_name(robot, "robot") / f"{int(seq)}.jpg"
        if not path.exists():
            raise WireError(f"no picture of event {seq} of robot {robot}")
        return path.read_bytes()
