"""Scorer service: per camera, smoothing and sliding-window ranking of the memory's raw scores.

Inputs: ``camera/*/raw`` (JSON RawScore, from the memory service).
Outputs: ``camera/<cam>/score`` (JSON Score, every frame), ``camera/<cam>/event`` (JSON Event,
each interesting frame), queryables ``scorer/<cam>/top``, ``scorer/<cam>/window`` and
``scorer/<cam>/interesting`` (JSON; ``*`` for every camera; the last interesting frames, with their
maps, for a fleet uplink that was down), and optionally ``<results_dir>/<cam>.txt`` in the SubT
results format.

Frames scored while the scorer could not hear the memory (a restart of the scorer, of the
router, or a link between them down) are taken from the memory's recent scores
(``memory/*/recent``): at start, and each time a memory's liveliness token (re)appears.

Run it with ``ivm scorer --config FILE`` (the entry point lives in the CLI, ``ivm/services_cli.py``).
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable

import zenoh

from shared.config import DeployConfig
from shared.transport import (
    JSON,
    StopFlag,
    ask_at_start,
    guarded,
    instance_id,
    log,
    payload_bytes,
    reply_json,
    service_session,
)
from shared.wire import (
    MAX_JSON,
    Event,
    InterestingAfter,
    RawScore,
    RecentScores,
    Score,
    WireError,
    from_json,
    to_json,
)

from .node import ScorerNode

SERVICE = "scorer"
MAX_HELD = 10_000  # live raw scores held while a recovery asks the memory (beyond: not ranked, said in the log)


def fetch_recent(session: zenoh.Session, keys, stop: StopFlag) -> list[RawScore]:
    """Every memory's recent raw scores ([] when no memory answers)."""
    try:  # no memory (yet): nothing to recover
        return [r for _, data in ask_at_start(session, keys.memory("*", "recent"), None, stop)
                for r in from_json(data, RecentScores).scores]
    except WireError:
        return []


class Phase(enum.Enum):
    """Whether the scorer ranks the live raw scores as they come."""

    LIVE = "live"  # ranked and published as they come
    HOLDING = "holding"  # a recovery is due (at start, a memory (re)appeared): live scores wait for it


class Arrivals:
    """The order in which raw scores are ranked (no Zenoh): live ones as they come, except while a recovery
    is due, when they are held until the memory's recent scores (the frames scored while unheard) have
    been ranked before them; each frame once, in order.

    ``publish(camera, score, event)`` publishes what ``node`` ranked (called under the lock, in the order
    ranked); ``max_held``: the most live scores held.  A scorer starts holding: its first recovery comes
    before any live frame."""

    def __init__(self, node: ScorerNode, publish: Callable[[str, Score, Event | None], None],
                 max_held: int = MAX_HELD) -> None:
        self.node, self.publish, self.max_held = node, publish, max_held
        self.lock = threading.Lock()  # ranked and published in the order pushed (recovered frames come first)
        self.phase = Phase.HOLDING
        self.held: list[RawScore] = []  # live scores that came while holding, oldest first

    def live(self, raw: RawScore) -> None:
        """A live raw score: ranked and published now, or held until the recovery."""
        with self.lock:
            if self.phase is Phase.HOLDING:
                if len(self.held) < self.max_held:  # beyond: not ranked (said in the log after the recovery)
                    self.held.append(raw)
                return
            score, event = self.node.push(raw)
            self.publish(raw.camera, score, event)

    def hold(self) -> None:
        """From now on live scores wait until the next recovery (a memory (re)appeared: the frames it scored
        while unheard come first; a live one heard before them would make the scorer skip them)."""
        with self.lock:
            self.phase = Phase.HOLDING

    def recover(self, recent: list[RawScore]) -> tuple[int, list[str], bool]:
        """Rank the memory's recent scores not heard here, then the live ones held meanwhile, and go live.
        Returns (frames published, the reasons of the recent scores refused, whether as many live scores came
        as are held at most: the later ones were not ranked)."""
        with self.lock:
            pending, self.held, self.phase = self.held, [], Phase.LIVE
            out, refused = self.node.recover(recent + pending)
            for score, event in out:
                self.publish(score.camera, score, event)
        return len(out), refused, len(pending) >= self.max_held


class Scorer:
    """The scorer's Zenoh side: the raw scores, the memories' liveliness and the queries, around ``Arrivals``."""

    def __init__(self, node: ScorerNode, session: zenoh.Session, keys, stop: StopFlag) -> None:
        self.node, self.session, self.keys, self.stop = node, session, keys, stop
        self.arrivals = Arrivals(self.node, self.publish)
        self.pubs: dict[str, tuple[zenoh.Publisher, zenoh.Publisher]] = {}
        self.memory_back = threading.Event()

    def publish(self, camera: str, score: Score, event: Event | None) -> None:
        """A ranked frame's score (and event) on its camera's keys; called under the arrivals' lock."""
        for old in self.node.evicted:  # a camera not configured, forgotten to make room for another
            for pub in self.pubs.pop(old, ()):
                pub.undeclare()
            log(SERVICE, f"camera {old}: not configured and heard of least recently of {self.node.max_other} such "
                         f"cameras; forgotten for {camera} (its window starts again if it comes back)")
        self.node.evicted.clear()
        if camera not in self.pubs:
            self.pubs[camera] = tuple(self.session.declare_publisher(  # type: ignore[assignment]
                k, encoding=JSON, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (self.keys.score(camera), self.keys.event(camera)))
        self.pubs[camera][0].put(to_json(score))
        if event is not None:
            self.pubs[camera][1].put(to_json(event))

    def on_raw(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            raw = from_json(payload_bytes(sample.payload, MAX_JSON, "RawScore message"), RawScore)
            if raw.camera != self.keys.camera_of(key):
                raise WireError(f"camera {raw.camera!r} does not match the key")
        except WireError as e:
            self.node.refused += 1
            log(SERVICE, f"refused a publication on {key}: {e}")
            return
        try:
            self.arrivals.live(raw)
        except ValueError as e:  # out of order, too far ahead: counted by the node
            log(SERVICE, f"refused a publication on {key}: {e}")
        except Exception as e:  # noqa: BLE001 - keep ranking the other frames and cameras
            log(SERVICE, f"error on {key}: {type(e).__name__}: {e}")

    def on_memory_token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:  # after a router restart or a cut: raw scores may have gone
            self.arrivals.hold()  # unheard; held here, not in the loop, so that no later live frame is ranked
            self.memory_back.set()  # before them

    def on_query(self, query: zenoh.Query) -> None:
        parts = str(query.key_expr).split("/")
        cam_pat, what = parts[-2], parts[-1]
        if what not in ("top", "window", "interesting", "*"):
            raise ValueError(f"scorer query {what!r}: top, window or interesting")
        after = {}
        if what == "interesting" and query.payload is not None:
            after = from_json(payload_bytes(query.payload, MAX_JSON, "interesting query"), InterestingAfter).after
        with self.arrivals.lock:
            cams = [c for name, c in self.node.cameras.items() if cam_pat in ("*", name)]
            for cam in cams:
                for w in (("top", "window") if what == "*" else (what,)):
                    if w == "top":
                        reply = cam.top()
                    elif w == "window":
                        reply = cam.window()
                    else:
                        reply = cam.interesting_after(after.get(cam.camera, -1))
                    reply_json(query, self.keys.scorer(cam.camera, w), reply)
        if not cams:
            raise ValueError(f"scorer: no frames scored yet for camera {cam_pat!r}")

    def recover(self) -> tuple[int, int]:
        """The memory's recent scores not heard here, then the live ones held meanwhile: each frame once, in
        order, published before any later live frame.  Returns (recent scores, frames published)."""
        recent = fetch_recent(self.session, self.keys, self.stop)
        n_out, refused, overflowed = self.arrivals.recover(recent)
        if overflowed:
            log(SERVICE, f"held {self.arrivals.max_held} live scores while asking the memory, the most it holds: "
                         "the later ones were not ranked")
        for reason in refused[:3]:
            log(SERVICE, f"refused a recovered score: {reason}")
        return len(recent), n_out

    def run(self) -> None:
        """Rank until ``stop``: the memories' liveliness and raw scores, a first recovery, the queries; then a
        recovery each time a memory (re)appears."""
        keys, session = self.keys, self.session
        # the token before the raw scores: after a router restart the memory's token tends to come first
        alive = session.liveliness().declare_subscriber(keys.alive("memory", "**"), self.on_memory_token)
        sub = session.declare_subscriber(keys.raw("*"), self.on_raw)
        self.memory_back.clear()  # a token heard so far is covered by this first recovery
        n_recent, n_out = self.recover()  # a scorer (re)started while the memory runs: its windows, the frames
        if n_recent:  # it missed
            log(SERVICE, f"recovered {n_recent} recent scores from the memory ({n_out} frames published that came "
                         "while no scorer ran)")
        qbl = session.declare_queryable(f"{keys.root}/scorer/**", guarded(SERVICE, self.on_query))
        # alive once it answers (as the memory service): a client that sees the token may query it at once
        token = session.liveliness().declare_token(keys.alive(SERVICE, instance_id(SERVICE)))
        cfg = self.node.cfg
        log(SERVICE, f"ranking {keys.raw()} (window {cfg.window}, top {cfg.top_k}), publishing {keys.score()} and "
                     f"{keys.event()}")
        try:
            while not self.stop.wait(0.2):
                if self.memory_back.is_set():
                    self.memory_back.clear()
                    _, n_out = self.recover()
                    if n_out:
                        log(SERVICE, f"caught up {n_out} frames after the memory came back (scored while it was "
                                     "unheard, then the live ones held meanwhile)")
        finally:
            token.undeclare()
            alive.undeclare()
            sub.undeclare()
            qbl.undeclare()
            self.close()
            log(SERVICE, f"stopped: {self.node.refused} frames refused; " + ", ".join(
                f"{c.camera} {c.ranker.frames} frames" for c in self.node.cameras.values()))

    def close(self) -> None:
        with self.arrivals.lock:
            self.node.close()


def main(deploy: DeployConfig, stop: StopFlag | None = None) -> None:
    """Rank every camera's frames until SIGTERM/SIGINT (or ``stop`` is set)."""
    stop = StopFlag.given(stop)
    node = ScorerNode(deploy.settings, deploy.scorer.results_dir, cameras=[c.name for c in deploy.cameras])
    with service_session(deploy, SERVICE, [], stop) as (session, keys):  # its token declared by ``run``
        Scorer(node, session, keys, stop).run()
