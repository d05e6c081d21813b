"""A fleet robot's outbox: its interesting events waiting for the base station, on disk, under a budget.

No Zenoh here (``uplink.py`` moves the bytes).  Each event is one file ``e-<id>.evt`` (a framed
``UplinkEvent``, written atomically), so the outbox survives a restart or kill -9; ``state.json``
(atomic too) holds the next uplink number and the event in flight.

* **Numbers.**  An event gets its uplink number ``seq`` when it is chosen to go (not when it is
  queued): the base sees 0, 1, 2, ... with no gap, whatever the order of choice.  The choice is
  written to ``state.json`` before the event is sent, and it is sent again with the same number
  until the base acknowledges it (the base keeps one copy of each number).
* **Order and budget.**  A token bucket of ``kbps`` (a burst of 2 s, or one event) decides when the
  next event may go.  While the budget sends the whole backlog within ``horizon_s`` the oldest
  event goes first (time order); beyond that the highest score first.
* **Bound.**  At most ``max_events`` events and ``max_bytes`` bytes wait; beyond, the lowest-scored
  waiting event (not the one in flight) is shed and counted in ``shed``.

Example::

    >>> import tempfile
    >>> from shared.wire import UplinkEvent
    >>> box = Outbox(tempfile.mkdtemp(), kbps=1000)
    >>> ev = UplinkEvent(robot="r1", seq=0, camera="c", frame=5, capture_time=0, queued_time=0, score=1, rank=1)
    >>> box.add(ev, b"")
    []
    >>> seq, data = box.next()
    >>> seq, box.waiting
    (0, 1)
    >>> box.acked(0), box.waiting
    (True, 0)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

from shared.files import atomic_write_bytes
from shared.wire import UplinkEvent, WireError, decode, encode

STATE = "state.json"
BURST_S = 2.0  # the bucket holds this many seconds of budget (or one event, if larger)


@dataclass
class Waiting:
    """An event in the outbox (its bytes stay on disk)."""

    id: int
    score: float
    size: int


class Outbox:
    """Events waiting for the base (see the module's docstring); used from one thread at a time."""

    def __init__(self, folder: str | Path, kbps: float = 256.0, horizon_s: float = 60.0, max_events: int = 1000,
                 max_bytes: int = 64 << 20, clock=time.monotonic) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.rate = kbps * 1000.0 / 8.0  # bytes a second
        self.horizon_s, self.max_events, self.max_bytes = horizon_s, max_events, max_bytes
        self.clock = clock
        self.events: dict[int, Waiting] = {}
        self.found_frames: dict[str, int] = {}  # per camera, the last frame of the events found waiting at start
        state = self._read_state()
        self.next_id, self.next_seq = int(state.get("next_id", 0)), int(state.get("next_seq", 0))
        self.inflight: tuple[int, int] | None = tuple(state["inflight"]) if state.get("inflight") else None
        self.sent, self.shed = int(state.get("sent", 0)), int(state.get("shed", 0))
        self.unreadable = 0  # events found spoilt on disk, dropped
        for p in self.folder.glob(".e-*"):  # temporaries of a crash while adding
            p.unlink(missing_ok=True)
        for p in sorted(self.folder.glob("e-*.evt")):
            try:
                msg, _ = decode(p.read_bytes(), UplinkEvent)
            except (OSError, WireError):
                p.unlink(missing_ok=True)  # not an event this outbox wrote whole
                self.unreadable += 1
                continue
            i = int(p.stem[2:])
            self.events[i] = Waiting(i, msg.score, p.stat().st_size)
            self.found_frames[msg.camera] = max(self.found_frames.get(msg.camera, -1), msg.frame)
            self.next_id = max(self.next_id, i + 1)
        if self.inflight and self.inflight[0] not in self.events:  # acknowledged, then a crash before the state
            self.next_seq = max(self.next_seq, self.inflight[1] + 1)
            self.inflight = None
        self.tokens, self._t = self.capacity(), clock()

    # ------------------------------------------------------------------ state
    def _read_state(self) -> dict:
        try:
            data = json.loads((self.folder / STATE).read_text())
            return data if isinstance(data, dict) else {}
        except (OSError, ValueError):
            return {}

    def _write_state(self) -> None:
        atomic_write_bytes(self.folder / STATE, json.dumps(
            {"next_id": self.next_id, "next_seq": self.next_seq, "inflight": self.inflight, "sent": self.sent,
             "shed": self.shed}).encode())

    def _path(self, i: int) -> Path:
        return self.folder / f"e-{i:012d}.evt"

    @property
    def waiting(self) -> int:
        return len(self.events)

    @property
    def waiting_bytes(self) -> int:
        return sum(e.size for e in self.events.values())

    def capacity(self) -> float:
        biggest = max((e.size for e in self.events.values()), default=0)
        return max(self.rate * BURST_S, float(biggest))

    # ------------------------------------------------------------------ in
    def add(self, event: UplinkEvent, jpeg: bytes) -> list[int]:
        """Queue an event (on disk before this returns); returns the ids shed to keep the bound."""
        data = encode(event, jpeg if jpeg else None)
        i = self.next_id
        self.next_id += 1
        atomic_write_bytes(self._path(i), data)
        self.events[i] = Waiting(i, event.score, len(data))
        shed = []
        while len(self.events) > self.max_events or self.waiting_bytes > self.max_bytes:
            victims = [e for e in self.events.values() if not self.inflight or e.id != self.inflight[0]]
            if not victims:
                break
            low = min(victims, key=lambda e: (e.score, -e.id))  # the lowest score; of equals, the oldest goes last
            self._path(low.id).unlink(missing_ok=True)
            del self.events[low.id]
            shed.append(low.id)
        self.shed += len(shed)
        self._write_state()
        return shed

    # ------------------------------------------------------------------ out
    def _refill(self, now: float) -> None:
        self.tokens = min(self.capacity(), self.tokens + (now - self._t) * self.rate)
        self._t = now

    def choose(self) -> int | None:
        """The id of the event to send next: the one in flight, else by time or by score (the budget)."""
        if self.inflight:
            return self.inflight[0]
        if not self.events:
            return None
        if self.waiting_bytes <= self.rate * self.horizon_s:
            return min(self.events)
        return max(self.events.values(), key=lambda e: (e.score, -e.id)).id

    def wait_time(self, now: float | None = None) -> float:
        """Seconds until the budget lets the next event go (0: now; inf: nothing waits)."""
        i = self.choose()
        if i is None:
            return float("inf")
        self._refill(self.clock() if now is None else now)
        return max(0.0, (self.events[i].size - self.tokens) / self.rate)

    def next(self, now: float | None = None) -> tuple[int, bytes] | None:
        """(seq, framed event) to send now, or None (nothing waits, or the budget says wait).

        The event in flight comes back with its number until ``acked``; a new one is given the next
        number, written to disk before it is returned."""
        now = self.clock() if now is None else now
        if self.wait_time(now) > 0:
            return None
        i = self.choose()
        if not self.inflight:
            self.inflight = (i, self.next_seq)
            self._write_state()
        seq = self.inflight[1]
        try:
            msg, body = decode(self._path(i).read_bytes(), UplinkEvent)
        except (OSError, WireError) as e:  # gone or spoilt on disk: dropped (its number goes to the next event)
            self._path(i).unlink(missing_ok=True)
            self.events.pop(i, None)
            self.inflight, self.unreadable = None, self.unreadable + 1
            self._write_state()
            raise WireError(f"outbox: event file {self._path(i).name} cannot be read back ({e}); dropped") from None
        data = encode(msg.model_copy(update={"seq": seq, "tensor": None}), None if body is None else body.tobytes())
        self.tokens -= len(data)
        self.sent += 1
        return seq, data

    def acked(self, seq: int) -> bool:
        """The base has event ``seq``: it leaves the outbox.  False if that is not the one in flight."""
        if not self.inflight or self.inflight[1] != seq:
            return False
        i = self.inflight[0]
        self._path(i).unlink(missing_ok=True)
        self.events.pop(i, None)
        self.inflight, self.next_seq = None, seq + 1
        self._write_state()
        return True
