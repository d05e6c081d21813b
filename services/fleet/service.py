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

import json
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from shared.config import DeployConfig
from shared.files import atomic_write_bytes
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


def uplink_main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Send the robot's interesting events to the base until SIGTERM (see the module's docstring)."""
    stop = StopFlag.given(stop)
    fl = deploy.fleet
    folder = fl.queue_dir or tempfile.mkdtemp(prefix="ivm-uplink-")
    box = Outbox(folder, fl.uplink_kbps, fl.horizon_s, fl.queue_events, int(fl.queue_mb * 1e6))
    pics = Pictures()
    queued_file = Path(folder) / "queued.json"
    queued = read_queued(queued_file)
    for cam, frame in box.found_frames.items():  # queued, then killed before queued.json said so
        queued[cam] = max(queued.get(cam, -1), frame)
    lock, wake = threading.Lock(), threading.Event()
    recovering = True  # live scores wait in ``held`` until the missed ones are queued before them
    with service_session(deploy, "uplink", stop=stop) as (session, keys):
        def on_preview(sample: zenoh.Sample) -> None:
            try:
                msg, body = decode(payload_bytes(sample.payload, MAX_PREVIEW, "preview"), Preview)
                if body is not None:
                    with lock:
                        pics.add(msg.camera, msg.seq, body.tobytes(), msg.width, msg.height)
            except WireError as e:
                log("uplink", f"refused a preview on {sample.key_expr}: {e}")

        held: list[tuple[float, Score]] = []  # interesting scores waiting (briefly) for a picture, in order

        def queue(score: Score, pictures: Pictures) -> None:
            """Queue one interesting score, once: a frame at or before its camera's last queued one is not (under
            lock)."""
            if score.seq <= queued.get(score.camera, -1):
                return
            ev, jpeg = event_of(score, deploy.robot, pictures, fl.jpeg_bytes)
            if box.add(ev, jpeg):
                log("uplink", f"outbox full ({fl.queue_events} events, {fl.queue_mb:g} MB): shed the "
                              f"lowest-scored event, {box.shed} in all")
            queued[score.camera] = score.seq
            atomic_write_bytes(queued_file, json.dumps(queued).encode())

        def queue_held(now: float) -> None:
            """Queue the held scores, in order, once each has its own frame's picture (the encoder sends it once the
            score rose) or waited ``PICTURE_WAIT`` (then the nearest preview goes) (under lock)."""
            while not recovering and held and (pics.exact(held[0][1].camera, held[0][1].seq) or now >= held[0][0]):
                queue(held.pop(0)[1], pics)

        def on_score(sample: zenoh.Sample) -> None:
            try:
                s = from_json(payload_bytes(sample.payload, 1 << 20, "score"), Score)
                if not s.interesting:
                    return
                with lock:  # previews come on another subscriber's thread: the frame's may be a moment behind
                    held.append((time.monotonic() + PICTURE_WAIT, s))
                    queue_held(time.monotonic())
                wake.set()
            except (WireError, ValueError, OSError) as e:
                log("uplink", f"refused a score on {sample.key_expr}: {e}")

        subs = [session.declare_subscriber(keys.preview("*"), on_preview),
                session.declare_subscriber(keys.score("*"), on_score)]
        missed = missed_scores(session, keys, queued, stop)
        with lock:
            for s in missed:
                queue(s, Pictures())  # no picture: the encoder's previews of those frames are gone
            recovering = False
            queue_held(time.monotonic())
        if missed:
            log("uplink", f"{len(missed)} interesting frame(s) scored while the uplink was down, from the scorer: "
                          "queued first, without pictures")
        log("uplink", f"events of {keys.score()} to {keys.uplink()} at most {fl.uplink_kbps:g} kbit/s; outbox "
                      f"{folder} ({box.waiting} waiting, next number {box.next_seq})")
        down, backoff = False, 0.25
        while not stop:
            with lock:
                queue_held(time.monotonic())
                item = box.next()
                wait = box.wait_time() if item is None else 0.0
                if held:
                    wait = min(wait, 0.1)
            if item is None:
                wake.wait(min(wait, 0.5))
                wake.clear()
                continue
            seq, data = item
            try:
                ack = from_json(get(session, keys.uplink(), data, timeout=fl.ack_timeout)[0][1], UplinkAck)
                if ack.robot != deploy.robot or ack.seq != seq:
                    raise RemoteError(f"the base acknowledged {ack.robot} {ack.seq}, not {deploy.robot} {seq}")
                with lock:
                    box.acked(seq)
                if down:
                    log("uplink", f"base reached again: event {seq} acknowledged, {box.waiting} waiting")
                down, backoff = False, 0.25
            except (RemoteError, WireError) as e:
                if not down:
                    log("uplink", f"base not reached ({str(e).splitlines()[0]}): events wait on disk, {box.waiting} "
                                  "now")
                down = True
                stop.wait(backoff)
                backoff = min(2.0, backoff * 2)
        for s in subs:
            s.undeclare()
        log("uplink", f"stopping: {box.waiting} event(s) wait in {folder} (sent when it runs again)")


def base_main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Store the fleet's events until SIGTERM (see the module's docstring)."""
    stop = StopFlag.given(stop)
    folder = deploy.fleet.store_dir or tempfile.mkdtemp(prefix="ivm-base-")
    store = FleetStore(folder)
    lock = threading.Lock()
    with service_session(deploy, "base", stop=stop) as (session, keys):
        pubs: dict[str, zenoh.Publisher] = {}

        def on_uplink(query: zenoh.Query) -> None:
            robot = keys.robot_of(str(query.key_expr))
            if query.payload is None:
                raise WireError(f"uplink of robot {robot}: no event")
            msg, body = decode(payload_bytes(query.payload, MAX_EVENT, f"uplink event of robot {robot}"), UplinkEvent)
            if msg.robot != robot:
                raise WireError(f"uplink event of robot {msg.robot!r} on robot {robot!r}'s key")
            with lock:
                ack = store.take(msg, b"" if body is None else body.tobytes())
                ev = None if ack.duplicate else store.recent[robot][-1]
            reply_json(query, str(query.key_expr), ack)
            if ev is not None:
                if robot not in pubs:
                    pubs[robot] = session.declare_publisher(keys.fleet(robot, "event"), encoding=JSON)
                pubs[robot].put(to_json(ev))

        def on_events(query: zenoh.Query) -> None:
            robot = str(query.key_expr).split("/")[-2]
            if query_payload(query):  # one event's picture (the events key: who may list them may see them)
                seq = from_json(query_payload(query), FleetPictureRequest).seq
                query.reply(str(query.key_expr), store.jpeg(robot, seq), encoding="image/jpeg")
                return
            with lock:
                events = store.events(None if robot == "*" else robot)
            reply_json(query, keys.fleet(robot, "events"), FleetEvents(events=events))

        qbls = [session.declare_queryable(keys.uplink_any(), guarded("base", on_uplink)),
                session.declare_queryable(keys.fleet("*", "events"), guarded("base", on_events))]
        log("base", f"storing the fleet's events ({keys.uplink_any()}) in {folder}: "
                    + (", ".join(f"{r} up to {n}" for r, n in sorted(store.last.items())) or "none yet")
                    + f"; publishing {keys.fleet('*', 'event')}")
        while not stop.wait(0.5):
            pass
        for q in qbls:
            q.undeclare()
        log("base", f"stopping: {sum(len(v) for v in store.recent.values())} events held, {store.duplicates} "
                    f"duplicates acknowledged again, {store.gaps} gaps")
