"""The fleet's two services: ``uplink`` on each robot, ``base`` on the base station.

**uplink** (a client of the robot's own router): subscribes to ``camera/*/score`` (keeps the
interesting ones, with their novelty maps) and ``camera/*/preview`` (the encoder's JPEGs), queues
each interesting frame in its outbox on disk (``outbox.py``) and sends it, under the link's
budget, as a query on ``<prefix>/<robot>/uplink/event``; the event leaves the outbox when the
base's acknowledgement comes back, and is sent again (same number) until then.  The last frame
queued per camera is kept beside the outbox (``queued.json``): an uplink that starts (again) first
asks the scorer for the interesting frames after those (``scorer/*/interesting``), so that what
was scored while it was down goes out too, in order, with its map (its picture is gone).  The robot's
router reaches the base's router by Zenoh's router-to-router routing (``fleet.connect``); when
the link is down the query finds no one, the outbox fills and the robot goes on alone.

**base** (a client of the base's router): answers ``<prefix>/*/uplink/event``, stores each event
once (``store.py``), acknowledges it, publishes it (JSON, no JPEG) on
``<prefix>/<base>/fleet/<robot>/event`` and answers ``<prefix>/<base>/fleet/<robot>/events`` (the stored
events; asked with a ``FleetPictureRequest``, one event's JPEG).

Run them with ``ivm uplink -c FILE`` and ``ivm base -c FILE`` (or ``services: [..., uplink]``).
"""

from __future__ import annotations

import collections
import json
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from shared.config import DeployConfig
from shared.files import atomic_write_bytes
from shared.keys import Keys
from shared.seqs import Seq, judge_seq, too_far
from shared.transport import (
    JSON,
    RemoteError,
    StopFlag,
    ask_at_start,
    get,
    guarded,
    log,
    payload_bytes,
    query_payload,
    reply_json,
    service_session,
)
from shared.wire import (
    FleetEvents,
    FleetPictureRequest,
    InterestingAfter,
    InterestingScores,
    Preview,
    Score,
    UplinkAck,
    UplinkEvent,
    WireError,
    decode,
    from_json,
    to_json,
)

from .events import Pictures, event_of
from .outbox import Outbox
from .store import FleetStore

MAX_EVENT = 2 << 20  # an uplink event's bytes at most (a bounded JPEG, a map, a header)
MAX_PREVIEW = 4 << 20
PICTURE_WAIT = 1.0  # seconds an interesting frame waits for a preview of its camera when none is at hand
MAX_CAMERAS = 256  # cameras whose last frame the uplink keeps (heard, queued); beyond, the least recent goes


def read_queued(path: Path) -> dict[str, int]:
    """The last frame queued per camera ({} for a missing or unreadable file: nothing to skip)."""
    try:
        data = json.loads(path.read_text())
        return {str(k): int(v) for k, v in data.items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def missed_scores(session: zenoh.Session, keys, queued: dict[str, int], stop: StopFlag) -> list[Score]:
    """The scorer's interesting frames after those queued, per camera in order ([] when no scorer answers)."""
    try:
        replies = ask_at_start(session, keys.scorer("*", "interesting"), to_json(InterestingAfter(after=queued)), stop)
        return sorted((s for _, data in replies for s in from_json(data, InterestingScores).scores),
                      key=lambda s: (s.camera, s.seq))
    except WireError:
        return []


class Uplink:
    """A robot's uplink (see the module's docstring): its outbox, the last frames heard and queued per camera, and
    the Zenoh callbacks ``on_preview`` and ``on_score``; ``run`` sends until ``stop``.

    Bad input never stops it: a score or preview that cannot be taken, or an event that cannot be read
    back from the outbox, is one line in the log, counted in ``refused``, and dropped."""

    def __init__(self, deploy: DeployConfig) -> None:
        self.deploy, self.fl = deploy, deploy.fleet
        fl = self.fl
        self.folder = fl.queue_dir or tempfile.mkdtemp(prefix="ivm-uplink-")
        self.box = Outbox(self.folder, fl.uplink_kbps, fl.horizon_s, fl.queue_events, int(fl.queue_mb * 1e6))
        self.pics = Pictures()
        self.queued_file = Path(self.folder) / "queued.json"
        self.queued = collections.OrderedDict(read_queued(self.queued_file))  # the least recently queued first
        for cam, frame in self.box.found_frames.items():  # queued, then killed before queued.json said so
            self.queued[cam] = max(self.queued.get(cam, -1), frame)
        since = self.queued_file.stat().st_mtime if self.queued_file.exists() else time.time()
        # per camera the last frame heard (interesting or not) and when: what a score's number is judged against
        self.heard: collections.OrderedDict[str, tuple[int, float]] = collections.OrderedDict(
            (cam, (frame, since)) for cam, frame in self.queued.items())
        self.lock, self.wake = threading.Lock(), threading.Event()
        self.recovering = True  # live scores wait in ``held`` until the missed ones are queued before them
        self.held: list[tuple[float, Score]] = []  # interesting scores waiting (briefly) for a picture, in order
        self.refused = 0

    # ------------------------------------------------------------------ in: previews and scores (Zenoh's threads)
    def on_preview(self, sample: zenoh.Sample) -> None:
        try:
            msg, body = decode(payload_bytes(sample.payload, MAX_PREVIEW, "preview"), Preview)
            if body is not None:
                with self.lock:
                    self.pics.add(msg.camera, msg.seq, body.tobytes(), msg.width, msg.height)
        except Exception as e:  # noqa: BLE001 - a bad preview is dropped; the uplink goes on
            self.refused += 1
            log("uplink", f"refused a preview on {sample.key_expr}: {e}")

    def on_score(self, sample: zenoh.Sample) -> None:
        try:
            s = from_json(payload_bytes(sample.payload, 1 << 20, "score"), Score)
            with self.lock:  # previews come on another subscriber's thread: the frame's may be a moment behind
                if not self._heard(s, time.time()) or not s.interesting:
                    return
                self.held.append((time.monotonic() + PICTURE_WAIT, s))
                self.queue_held(time.monotonic())
            self.wake.set()
        except Exception as e:  # noqa: BLE001 - a bad score is dropped; the uplink goes on
            self.refused += 1
            log("uplink", f"refused a score on {sample.key_expr}: {e}")

    def _heard(self, s: Score, now: float) -> bool:
        """Whether a live score's number may be taken (``shared/seqs.py``): a jump too far is refused (WireError),
        the camera's last frame kept; a number at or before it is left to ``queue``'s rule.  Under the lock."""
        last, at = self.heard.get(s.camera, (-1, now))
        verdict = judge_seq(last, s.seq, now - at)
        if verdict is Seq.TOO_FAR:
            raise WireError(too_far(f"score of camera {s.camera}", s.seq, last, now - at))
        if verdict is not Seq.OLD:
            self._note(s.camera, s.seq, now)
        return True

    def _note(self, camera: str, seq: int, now: float) -> None:
        """Camera ``camera``'s last frame heard is ``seq``, now (the least recently heard forgotten beyond
        ``MAX_CAMERAS``)."""
        self.heard[camera] = (seq, now)
        self.heard.move_to_end(camera)
        while len(self.heard) > MAX_CAMERAS:
            self.heard.popitem(last=False)

    def queue(self, score: Score, pictures: Pictures) -> None:
        """Queue one interesting score, once: a frame at or before its camera's last queued one is not (under
        the lock)."""
        if score.seq <= self.queued.get(score.camera, -1):
            return
        fl = self.fl
        ev, jpeg = event_of(score, self.deploy.robot, pictures, fl.jpeg_bytes)
        if self.box.add(ev, jpeg):
            log("uplink", f"outbox full ({fl.queue_events} events, {fl.queue_mb:g} MB): shed the "
                          f"lowest-scored event, {self.box.shed} in all")
        self.queued[score.camera] = score.seq
        self.queued.move_to_end(score.camera)
        while len(self.queued) > MAX_CAMERAS:
            self.queued.popitem(last=False)
        atomic_write_bytes(self.queued_file, json.dumps(self.queued).encode())

    def queue_held(self, now: float) -> None:
        """Queue the held scores, in order, once each has its own frame's picture (the encoder sends it once the
        score rose) or waited ``PICTURE_WAIT`` (then the nearest preview goes) (under the lock)."""
        held = self.held
        while not self.recovering and held and (self.pics.exact(held[0][1].camera, held[0][1].seq)
                                                or now >= held[0][0]):
            self.queue(held.pop(0)[1], self.pics)

    def catch_up(self, session: zenoh.Session, keys: Keys, stop: StopFlag) -> None:
        """The scorer's interesting frames after those queued (scored while no uplink ran), queued before the live
        ones held meanwhile; each judged against the camera's last frame as it stood before them."""
        missed = missed_scores(session, keys, dict(self.queued), stop)
        taken = 0
        with self.lock:
            before, now = dict(self.heard), time.time()
            for s in missed:
                try:
                    last, at = before.get(s.camera, (-1, now))
                    if judge_seq(last, s.seq, now - at) is Seq.TOO_FAR:
                        raise WireError(too_far(f"score of camera {s.camera}", s.seq, last, now - at))
                    if s.seq > self.heard.get(s.camera, (-1, now))[0]:
                        self._note(s.camera, s.seq, now)
                    self.queue(s, Pictures())  # no picture: the encoder's previews of those frames are gone
                    taken += 1
                except (WireError, ValueError, OSError) as e:
                    self.refused += 1
                    log("uplink", f"refused a missed score from the scorer: {e}")
            self.recovering = False
            self.queue_held(time.monotonic())
        if missed:
            log("uplink", f"{len(missed)} interesting frame(s) scored while the uplink was down, from the scorer: "
                          f"{taken} queued first, without pictures")

    # ------------------------------------------------------------------ out: one event at a time to the base
    def send_next(self, session: zenoh.Session, keys: Keys, stop: StopFlag, down: bool) -> bool:
        """Send the next event if the budget lets it go (else wait a moment); whether the base is out of reach."""
        with self.lock:
            self.queue_held(time.monotonic())
            item = self.box.next()
            wait = self.box.wait_time() if item is None else 0.0
            if self.held:
                wait = min(wait, 0.1)
        if item is None:
            self.wake.wait(min(wait, 0.5))
            self.wake.clear()
            return down
        seq, data = item
        try:
            ack = from_json(get(session, keys.uplink(), data, timeout=self.fl.ack_timeout)[0][1], UplinkAck)
            if ack.robot != self.deploy.robot or ack.seq != seq:
                raise RemoteError(f"the base acknowledged {ack.robot} {ack.seq}, not {self.deploy.robot} {seq}")
            with self.lock:
                self.box.acked(seq)
            if down:
                log("uplink", f"base reached again: event {seq} acknowledged, {self.box.waiting} waiting")
            return False
        except (RemoteError, WireError) as e:
            if not down:
                log("uplink", f"base not reached ({str(e).splitlines()[0]}): events wait on disk, {self.box.waiting} "
                              "now")
            return True

    def run(self, session: zenoh.Session, keys: Keys, stop: StopFlag) -> None:
        """Hear the scores and previews, catch up with the scorer, then send until ``stop``."""
        subs = [session.declare_subscriber(keys.preview("*"), self.on_preview),
                session.declare_subscriber(keys.score("*"), self.on_score)]
        self.catch_up(session, keys, stop)
        fl = self.fl
        log("uplink", f"events of {keys.score()} to {keys.uplink()} at most {fl.uplink_kbps:g} kbit/s; outbox "
                      f"{self.folder} ({self.box.waiting} waiting, next number {self.box.next_seq})")
        down, backoff = False, 0.25
        while not stop:
            try:
                down = self.send_next(session, keys, stop, down)
            except Exception as e:  # noqa: BLE001 - a spoilt event (dropped by the outbox) or a disk error: go on
                self.refused += 1
                log("uplink", f"{type(e).__name__}: {e}")
                down = True
            if down:
                stop.wait(backoff)
                backoff = min(2.0, backoff * 2)
            else:
                backoff = 0.25
        for s in subs:
            s.undeclare()
        log("uplink", f"stopping: {self.box.waiting} event(s) wait in {self.folder} (sent when it runs again); "
                      f"{self.refused} messages refused")


def uplink_main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Send the robot's interesting events to the base until SIGTERM (see the module's docstring)."""
    stop = StopFlag.given(stop)
    uplink = Uplink(deploy)
    with service_session(deploy, "uplink", stop=stop) as (session, keys):
        uplink.run(session, keys, stop)


class Base:
    """The base station (see the module's docstring): its store, and the queryables ``on_uplink`` and
    ``on_events``; ``run`` serves until ``stop``.  A bad event is answered with one line, counted in the
    store's ``refused``, and not stored."""

    def __init__(self, deploy: DeployConfig) -> None:
        self.folder = deploy.fleet.store_dir or tempfile.mkdtemp(prefix="ivm-base-")
        self.store = FleetStore(self.folder)
        self.lock = threading.Lock()
        self.pubs: dict[str, zenoh.Publisher] = {}

    def on_uplink(self, query: zenoh.Query, session: zenoh.Session, keys: Keys) -> None:
        """One robot's event: the robot from the key and from the event, the same; stored once; acknowledged."""
        try:
            robot = keys.robot_of(str(query.key_expr))  # a name checked (``check_name``) before it names a folder
            if query.payload is None:
                raise WireError(f"uplink of robot {robot}: no event")
            msg, body = decode(payload_bytes(query.payload, MAX_EVENT, f"uplink event of robot {robot}"),
                               UplinkEvent)
            if msg.robot != robot:
                raise WireError(f"uplink event of robot {msg.robot!r} on robot {robot!r}'s key")
        except ValueError:  # a WireError, or a robot's name that is none
            self.store.refused += 1
            raise
        with self.lock:
            ack = self.store.take(msg, b"" if body is None else body.tobytes())
            ev = None if ack.duplicate else self.store.recent[robot][-1]
        reply_json(query, str(query.key_expr), ack)
        if ev is not None:
            with self.lock:  # a publisher is undeclared under the lock (``_publisher``)
                self._publisher(session, keys, robot).put(to_json(ev))

    def _publisher(self, session: zenoh.Session, keys: Keys, robot: str) -> zenoh.Publisher:
        """The robot's event publisher; those of the robots heard from least recently undeclared beyond the
        store's ``held``."""
        pub = self.pubs.pop(robot, None) or session.declare_publisher(keys.fleet(robot, "event"), encoding=JSON)
        self.pubs[robot] = pub  # the most recent last
        while len(self.pubs) > self.store.held:
            self.pubs.pop(next(iter(self.pubs))).undeclare()
        return pub

    def on_events(self, query: zenoh.Query, keys: Keys) -> None:
        robot = str(query.key_expr).split("/")[-2]
        if query_payload(query):  # one event's picture (the events key: who may list them may see them)
            seq = from_json(query_payload(query), FleetPictureRequest).seq
            query.reply(str(query.key_expr), self.store.jpeg(robot, seq), encoding="image/jpeg")
            return
        with self.lock:
            events = self.store.events(None if robot == "*" else robot)
        reply_json(query, keys.fleet(robot, "events"), FleetEvents(events=events))

    def run(self, session: zenoh.Session, keys: Keys, stop: StopFlag) -> None:
        store = self.store
        qbls = [session.declare_queryable(keys.uplink_any(), guarded("base", lambda q: self.on_uplink(
                    q, session, keys))),
                session.declare_queryable(keys.fleet("*", "events"), guarded("base", lambda q: self.on_events(
                    q, keys)))]
        if store.unreadable:
            log("base", f"{store.unreadable} stored line(s) in {self.folder} are no event (torn, or not finite): "
                        "skipped")
        log("base", f"storing the fleet's events ({keys.uplink_any()}) in {self.folder}: "
                    + (", ".join(f"{r} up to {n}" for r, n in sorted(store.last.items())) or "none yet")
                    + f"; publishing {keys.fleet('*', 'event')}")
        while not stop.wait(0.5):
            pass
        for q in qbls:
            q.undeclare()
        log("base", f"stopping: {sum(len(v) for v in store.recent.values())} events held, {store.duplicates} "
                    f"duplicates acknowledged again, {store.gaps} gaps, {store.refused} refused")


def base_main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Store the fleet's events until SIGTERM (see the module's docstring)."""
    stop = StopFlag.given(stop)
    base = Base(deploy)
    with service_session(deploy, "base", stop=stop) as (session, keys):
        base.run(session, keys, stop)
