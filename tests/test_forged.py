"""Forged and bad messages against the real services on real Zenoh sessions over loopback (one router, the
services in this process, the test a client that plays the encoder, the memory or the scorer).

Each service is shown taking a stream first (the positive control), then refusing and counting a
forged sequence number far ahead (``shared/seqs.py``) or a bad message, and then still taking the
real messages after it, its state checked: the memory's frames and positions, the scorer's scores
and its reclaimed slots, the uplink's and the base's stored events.
"""

from __future__ import annotations

import contextlib
import json
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from ivm.netutil import free_port
from shared.config import DeployConfig
from shared.keys import Keys
from shared.transport import RemoteError, StopFlag, deploy_config, get, open_session, service_session
from shared.wire import (
    Features,
    FleetEvent,
    FleetEvents,
    MemoryState,
    RawScore,
    Score,
    StreamPositions,
    UplinkEvent,
    encode,
    from_json,
    to_json,
)
from tests.conftest import wait_for

FORGED = 10**15  # the red team's number


class Net:
    """A router on a free loopback port, a client session for the test, and services run on threads."""

    def __init__(self) -> None:
        self.here = f"tcp/127.0.0.1:{free_port()}"
        self.router = open_session(deploy_config(self.deploy("r"), "router", listen=[self.here]), "router")
        self.client = open_session(deploy_config(self.deploy("r"), "client"), "test")
        self.threads: list[tuple[threading.Thread, StopFlag]] = []

    def deploy(self, robot: str, **extra) -> DeployConfig:
        return DeployConfig.model_validate({"robot": robot, "hub": None, "router": [self.here],
                                            "zenoh": {"mode": "client", "connect": [self.here], "listen": []},
                                            **extra})

    def start(self, target: Callable[[StopFlag], None]) -> threading.Thread:
        stop = StopFlag()
        t = threading.Thread(target=target, args=(stop,), daemon=True)
        t.start()
        self.threads.append((t, stop))
        return t

    def alive(self, robot: str, service: str) -> bool:
        return any(r.ok is not None for r in self.client.liveliness().get(Keys(robot).alive(service, "**"), timeout=2))

    def close(self) -> None:
        for t, stop in self.threads:
            stop.set()
            t.join(60)
        self.client.close()
        self.router.close()


@pytest.fixture
def net() -> Iterator[Net]:
    n = Net()
    try:
        yield n
    finally:
        n.close()


def run_in_session(deploy: DeployConfig, service: str, run: Callable,
                   ident: str | list[str] = "") -> Callable[[StopFlag], None]:
    """A service object's ``run(session, keys, stop)`` in its own session, as its ``main`` runs it (``ident``: as
    ``service_session``'s; [] where ``run`` declares its own token)."""
    def target(stop: StopFlag) -> None:
        with service_session(deploy, service, ident, stop=stop) as (session, keys):
            run(session, keys, stop)
    return target


# ---------------------------------------------------------------------------- the memory
def test_the_memory_refuses_a_forged_frame_number_and_goes_on_taking_the_cameras_real_frames(net, tmp_path):
    from services.memory.service import main as memory_main
    d = net.deploy("rover1", settings={"preset": "paper", "memory_size": 10, "input_size": 64},
                   memories=[{"name": "main", "file": str(tmp_path / "m.npz"), "save_every": 1e6}])
    keys, x = Keys("rover1"), np.random.default_rng(0).random((320, 2, 2), dtype=np.float32)
    t = net.start(lambda stop: memory_main(d, stop=stop))
    wait_for(lambda: net.alive("rover1", "memory"), 60, "the memory service")

    def state() -> MemoryState:
        return from_json(get(net.client, keys.memory("main", "state"))[0][1], MemoryState)

    def frame(seq: int) -> None:
        net.client.put(keys.features("front"), encode(Features(camera="front", seq=seq, capture_time=time.time(),
                                                               backbone="efficientnet-lite0"), x))
    for seq in range(3):  # the positive control: the camera's frames are taken
        frame(seq)
    wait_for(lambda: state().frames == 3, 60, "frames 0-2 stepped")
    assert state().refused == 0
    frame(FORGED)
    wait_for(lambda: state().refused == 1, 30, "the forged frame refused")
    st = state()
    assert (st.frames, st.duplicates, st.writes) == (3, 0, 3)  # not written, not adopted
    last = from_json(get(net.client, keys.memory("main", "last"))[0][1], StreamPositions).last
    assert last == {"front": 2}
    for seq in range(3, 6):  # the camera's real frames after it
        frame(seq)
    wait_for(lambda: state().frames == 6, 60, "frames 3-5 stepped after the forged one")
    st = state()
    assert (st.refused, st.duplicates, st.writes) == (1, 0, 6)
    assert from_json(get(net.client, keys.last("main", "front"))[0][1], StreamPositions).last == {"front": 5}
    net.threads[-1][1].set()
    t.join(120)
    # what an encoder that (re)connects reads after a restart: the real position, never the forged one
    assert json.loads((tmp_path / "m.npz.positions.json").read_text()) == {"front": 5}


# ---------------------------------------------------------------------------- the scorer
def test_the_scorer_refuses_a_forged_frame_number_and_reclaims_the_slots_of_cameras_not_configured(net):
    from services.scorer.node import ScorerNode
    from services.scorer.service import Scorer
    d = net.deploy("rover1", cameras=[{"name": "front", "source": "0"}])
    keys = Keys("rover1")
    node = ScorerNode(d.settings, cameras=["front"])
    scored: list[tuple[str, int]] = []
    sub = net.client.declare_subscriber(keys.score("*"), lambda s: scored.append(
        ((m := from_json(s.payload.to_bytes(), Score)).camera, m.seq)))
    pub = net.client.declare_publisher(keys.raw("front"))
    net.start(run_in_session(d, "scorer", lambda session, k, stop: Scorer(node, session, k, stop).run(), []))

    def raw(camera: str, seq: int) -> bytes:
        return to_json(RawScore(camera=camera, seq=seq, capture_time=time.time(), memory="main", raw=0.5,
                                cubes=[0.5], writes=seq + 1))

    def of(camera: str) -> list[int]:
        return [s for c, s in list(scored) if c == camera]
    try:
        # alive only once it answers: asked as soon as its token is seen, it replies (nothing scored yet)
        wait_for(lambda: net.alive("rover1", "scorer"), 60, "the scorer's token")
        replies = list(net.client.get(keys.scorer("front", "window"), timeout=5))
        assert replies and replies[0].err is not None, replies
        assert "no frames scored yet" in replies[0].err.payload.to_string()
        wait_for(lambda: pub.matching_status.matching, 60, "the scorer subscribed")
        for seq in range(3):
            pub.put(raw("front", seq))
        wait_for(lambda: of("front") == [0, 1, 2], 60, "frames 0-2 scored")
        pub.put(raw("front", FORGED))
        wait_for(lambda: node.refused == 1, 30, "the forged frame refused")
        for seq in (3, 4):
            pub.put(raw("front", seq))
        wait_for(lambda: of("front") == [0, 1, 2, 3, 4], 30, "frames 3, 4 scored after the forged one")
        assert node.cameras["front"].last_seq == 4 and node.refused == 1

        # cameras not configured: 32 slots, filled, then reclaimed for a new one (the least recently heard goes)
        for k in range(node.max_other):
            net.client.put(keys.raw(f"made-up-{k}"), raw(f"made-up-{k}", 0))
        wait_for(lambda: all(of(f"made-up-{k}") == [0] for k in range(node.max_other)), 60, "32 made-up cameras")
        assert not node.evicted and len(node.cameras) == 1 + node.max_other
        net.client.put(keys.raw("new-camera"), raw("new-camera", 7))
        wait_for(lambda: of("new-camera") == [7], 30, "a new camera scored with every slot taken")
        assert "made-up-0" not in node.cameras and "new-camera" in node.cameras
        assert len(node.cameras) == 1 + node.max_other and not node.evicted  # the service took the name
        pub.put(raw("front", 5))  # a configured camera is never reclaimed
        wait_for(lambda: of("front")[-1:] == [5], 30, "front's frame 5")
        assert node.cameras["front"].ranker.frames == 6
    finally:
        sub.undeclare()
        pub.undeclare()


# ---------------------------------------------------------------------------- the uplink and the base
def nan_score_bytes() -> bytes:
    """An interesting score whose ``score`` is NaN (the JSON that Python writes; no schema would make it)."""
    body = Score(camera="front", seq=50, capture_time=time.time(), raw=1.0, score=1.0, rank=1, window=10,
                 interesting=True).model_dump()
    return json.dumps({**body, "score": math.nan}).encode()


def framed_with(event: UplinkEvent, **fields) -> bytes:
    """An uplink event framed with header fields that the schema would refuse to build (NaN, a bad name)."""
    header = json.dumps({**event.model_dump(), **fields}).encode()
    return struct.pack("<3sBI", b"IVM", 1, len(header)) + header


def stored(store: Path, robot: str) -> list[FleetEvent]:
    path = store / robot / "events.jsonl"
    return [FleetEvent.model_validate_json(x) for x in path.read_text().splitlines()] if path.exists() else []


@contextlib.contextmanager
def fleet(net: Net, tmp_path: Path):
    """A base station and rover1's uplink on the router; the base's store holds a line that is no event."""
    from services.fleet.service import Base, Uplink
    old = tmp_path / "store" / "rover0"
    old.mkdir(parents=True)
    good = FleetEvent(robot="rover0", seq=0, camera="front", frame=3, capture_time=0, score=0.5, rank=1,
                      received_time=time.time(), jpeg_bytes=0)
    bad = good.model_dump_json().replace('"score":0.5', '"score":NaN').replace('"seq":0', '"seq":1')
    (old / "events.jsonl").write_text(good.model_dump_json() + "\n" + bad + "\n")
    base = Base(net.deploy("base", fleet={"store_dir": str(tmp_path / "store")}))
    uplink = Uplink(net.deploy("rover1", fleet={"queue_dir": str(tmp_path / "outbox")}))
    net.start(run_in_session(net.deploy("base"), "base", base.run))
    net.start(run_in_session(net.deploy("rover1"), "uplink", uplink.run))
    wait_for(lambda: net.alive("base", "base") and net.alive("rover1", "uplink"), 60, "the base and the uplink")
    yield base, uplink


def test_the_uplink_drops_bad_and_forged_scores_counted_and_goes_on_sending_the_real_ones(net, tmp_path):
    keys, store = Keys("rover1"), tmp_path / "store"
    with fleet(net, tmp_path) as (base, uplink):
        pub = net.client.declare_publisher(keys.score("front"))
        wait_for(lambda: pub.matching_status.matching, 60, "the uplink subscribed")

        def score(seq: int, interesting: bool = True) -> None:
            pub.put(to_json(Score(camera="front", seq=seq, capture_time=time.time(), raw=1.0, score=1.0 + seq / 100,
                                  rank=1, window=10, interesting=interesting)))
        score(9, interesting=False)
        score(10)  # the positive control: an interesting frame reaches the base
        wait_for(lambda: [e.frame for e in stored(store, "rover1")] == [10], 60, "frame 10 at the base")
        assert uplink.refused == 0
        for k, bad in enumerate((nan_score_bytes(), b"\x00 not a score", b'{"kind": "score"}'), 1):
            pub.put(bad)
            wait_for(lambda k=k: uplink.refused == k, 30, f"bad score {k} refused")
        score(FORGED)
        wait_for(lambda: uplink.refused == 4, 30, "the forged frame number refused")
        assert uplink.queued["front"] == 10 and uplink.heard["front"][0] == 10  # not adopted
        for seq in (11, 12):
            score(seq)
        wait_for(lambda: [e.frame for e in stored(store, "rover1")] == [10, 11, 12], 60,
                 "frames 11, 12 at the base after the bad ones")
        assert all(t.is_alive() for t, _ in net.threads) and uplink.refused == 4
        assert [e.seq for e in stored(store, "rover1")] == [0, 1, 2]
        assert json.loads((tmp_path / "outbox" / "queued.json").read_text()) == {"front": 12}  # kept for a restart
        pub.undeclare()


def test_the_base_refuses_forged_numbers_non_finite_values_and_bad_names_and_stores_the_real_events(net, tmp_path):
    keys, store = Keys("rover1"), tmp_path / "store"
    with fleet(net, tmp_path) as (base, uplink):
        assert base.store.unreadable == 1 and [e.frame for e in base.store.events("rover0")] == [3]
        events = from_json(get(net.client, Keys("base").fleet("*", "events"))[0][1], FleetEvents).events
        assert [(e.robot, e.seq) for e in events] == [("rover0", 0)]  # read despite the bad stored line
        pub = net.client.declare_publisher(keys.score("front"))
        wait_for(lambda: pub.matching_status.matching, 60, "the uplink subscribed")

        def score(seq: int) -> None:
            pub.put(to_json(Score(camera="front", seq=seq, capture_time=time.time(), raw=1.0, score=1.0, rank=1,
                                  window=10, interesting=True)))
        score(20)  # the positive control: the robot's event 0 is stored
        wait_for(lambda: [e.seq for e in stored(store, "rover1")] == [0], 60, "rover1's event 0 at the base")
        ev = UplinkEvent(robot="rover1", seq=FORGED, camera="front", frame=21, capture_time=time.time(),
                         queued_time=time.time(), score=1.0, rank=1)
        forged = [("a forged number", encode(ev), "number 1000000000000000 is"),
                  ("a NaN score", framed_with(ev.model_copy(update={"seq": 1}), score=math.nan),
                   "field 'score': Input should be a finite number"),
                  ("a robot named '..'", framed_with(ev.model_copy(update={"seq": 1}), robot=".."), "robot '..'")]
        for k, (what, data, error) in enumerate(forged, 1):
            with pytest.raises(RemoteError, match=error):
                get(net.client, keys.uplink(), data, timeout=10)
            assert base.store.refused == k, what
        with pytest.raises(RemoteError, match="robot '..'"):  # the robot from the key is checked too
            get(net.client, "ivm/../uplink/event", encode(ev.model_copy(update={"robot": "rover1", "seq": 1})))
        assert base.store.refused == 4 and not (tmp_path / "events.jsonl").exists()
        assert sorted(p.name for p in store.iterdir()) == ["rover0", "rover1"]
        for seq in (21, 22):  # the robot's real events after the forged ones: stored, none taken as a duplicate
            score(seq)
        wait_for(lambda: [e.seq for e in stored(store, "rover1")] == [0, 1, 2], 60, "rover1's events 1, 2")
        assert [e.frame for e in stored(store, "rover1")] == [20, 21, 22] and base.store.duplicates == 0
        events = from_json(get(net.client, Keys("base").fleet("*", "events"))[0][1], FleetEvents).events
        assert [(e.robot, e.seq) for e in events] == [("rover0", 0), ("rover1", 0), ("rover1", 1), ("rover1", 2)]
        pub.undeclare()
