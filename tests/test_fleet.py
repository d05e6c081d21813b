"""A fleet: robots with their own routers joined to a base station's, sending it only what is interesting.

Pure parts first (the outbox's order, budget, bound and restarts; the base's store; bounded
pictures; a memory merge, logged and refused).  Then, over real Zenoh on loopback, one robot's
memory merged into another's through their routers.  Then the fleet as network namespaces
(``ivm/boards.py``): a base and three robots, each robot's link limited by tc's tbf, one link cut
and restored, the base's router killed and restarted; every event must reach the base exactly
once, in order.  The robots' drives are one real scoring run of bikes.mp4 replayed on each robot
(``tests/tools/fleet_player.py``), so three robots fit on two loaded cores.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from ivm.boards import FLEET_NET, FLEET_PREFIX, ROOT, Boards
from services.fleet.events import Pictures, bounded_jpeg, event_of
from services.fleet.outbox import Outbox
from services.fleet.store import FleetStore
from services.memory.errors import MemoryInputError
from services.memory.local import LocalNovelty
from shared.wire import FleetEvent, Score, UplinkEvent, decode
from tests.conftest import THREADS, clean_env, wait_for

LIMIT = 60  # frames of bikes.mp4 in the drive (its scene cut at frame 30 included)
SIZE = 160


def ev(score: float, frame: int = 0, robot: str = "r1") -> UplinkEvent:
    return UplinkEvent(robot=robot, seq=0, camera="c", frame=frame, capture_time=0, queued_time=0, score=score,
                       rank=1)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


# ---------------------------------------------------------------------------- the outbox and the store
def test_the_outbox_numbers_what_it_sends_in_time_order_under_the_budget(tmp_path):
    clock = Clock()
    box = Outbox(tmp_path, kbps=8, horizon_s=3600, clock=clock)  # 1000 B/s, a burst of 2000 B
    jpeg = b"x" * 700
    for f in range(4):
        box.add(ev(score=f % 2, frame=f), jpeg)
    sent = []
    while box.waiting:
        item = box.next()
        if item is None:
            assert box.wait_time() > 0
            clock.t += box.wait_time()
            continue
        seq, data = item
        msg, body = decode(data, UplinkEvent)
        assert msg.seq == seq and bytes(body) == jpeg
        sent.append((seq, msg.frame, clock.t))
        assert box.next() is None or box.inflight  # nothing new goes before the acknowledgement
        box.acked(seq)
    assert [(s, f) for s, f, _ in sent] == [(0, 0), (1, 1), (2, 2), (3, 3)]  # oldest first, numbered 0, 1, 2 ...
    size = len(decode(data, UplinkEvent)[0].model_dump_json()) + 700
    assert sent[-1][2] >= (4 * size - 2000) / 1000 - 0.01  # the budget spaced them: the burst, then 1000 B/s


def test_over_budget_the_highest_scores_go_first_and_the_bound_sheds_the_lowest(tmp_path):
    box = Outbox(tmp_path, kbps=8, horizon_s=1.0, max_events=5)  # a backlog over 1000 bytes is over budget
    for f, s in enumerate([0.5, 3.0, 0.1, 2.0, 1.0, 0.7]):
        box.add(ev(score=s, frame=f), b"y" * 400)
    assert box.shed == 1 and box.waiting == 5  # frame 2 (score 0.1) shed
    order = []
    while box.waiting:
        box.tokens = 1e9  # the budget is checked above; here, only the choice
        seq, data = box.next(now=box._t)
        order.append((seq, decode(data, UplinkEvent)[0].frame))
        box.acked(seq)
    assert order == [(0, 1), (1, 3), (2, 4), (3, 5), (4, 0)]  # by score, still numbered in the order sent


def test_the_outbox_survives_a_restart_and_sends_the_event_in_flight_again_with_its_number(tmp_path):
    box = Outbox(tmp_path)
    for f in range(3):
        box.add(ev(score=1, frame=f), b"")
    seq, _ = box.next()
    box.acked(seq)
    seq, _ = box.next()  # event 1 in flight: sent, no acknowledgement yet, then kill -9
    assert seq == 1
    (tmp_path / ".e-000000000009.evt.tmp").write_bytes(b"half")  # a crash while adding
    again = Outbox(tmp_path)
    assert again.waiting == 2 and not list(tmp_path.glob(".e-*"))
    seq, data = again.next()
    assert seq == 1 and decode(data, UplinkEvent)[0].frame == 1  # the same number: the base keeps one copy
    again.acked(seq)
    seq, _ = again.next()
    (tmp_path / "e-000000000002.evt").unlink()  # acknowledged and removed, then a crash before the state
    third = Outbox(tmp_path)
    assert third.inflight is None and third.next_seq == 3 and third.waiting == 0


def test_the_base_keeps_one_copy_of_each_number_across_restarts(tmp_path):
    store = FleetStore(tmp_path)
    assert not store.take(ev(1, frame=10).model_copy(update={"seq": 0}), b"jpeg").duplicate
    assert store.take(ev(1, frame=10).model_copy(update={"seq": 0}), b"jpeg").duplicate
    store.take(ev(2, frame=20).model_copy(update={"seq": 1}), b"")
    store.take(ev(2, frame=5, robot="r2").model_copy(update={"seq": 0}), b"")
    with open(tmp_path / "r1" / "events.jsonl", "ab") as fh:
        fh.write(b'{"kind": "fleet-ev')  # a torn last line: never acknowledged
    again = FleetStore(tmp_path)
    assert [(e.seq, e.frame) for e in again.events("r1")] == [(0, 10), (1, 20)]
    assert again.last == {"r1": 1, "r2": 0} and again.jpeg("r1", 0) == b"jpeg"
    assert again.take(ev(1).model_copy(update={"seq": 1}), b"").duplicate
    assert not again.take(ev(1).model_copy(update={"seq": 5}), b"").duplicate and again.gaps == 1
    assert [e.robot for e in again.events()] == ["r1", "r1", "r2", "r1"]


def test_the_base_holds_a_bounded_number_of_robots_and_reads_one_let_go_back_when_it_is_heard_again(tmp_path):
    store = FleetStore(tmp_path, held=4)
    for seq in range(3):
        store.take(ev(seq, frame=seq).model_copy(update={"seq": seq}), b"")
    for i in range(10):  # a flood of robot names
        store.take(ev(0, robot=f"x{i}").model_copy(update={"seq": 0}), b"")
    assert len(store.recent) == len(store.last) == 4 and "r1" not in store.last and store.reclaimed == 7
    assert store.take(ev(2).model_copy(update={"seq": 2}), b"").duplicate  # read back: still a duplicate
    assert not store.take(ev(3).model_copy(update={"seq": 3}), b"").duplicate and store.gaps == 0
    assert [e.seq for e in store.events("r1")] == [0, 1, 2, 3] and len(store.recent) == 4
    assert store.events("nobody") == [] and len(store.recent) == 4


def test_an_event_carries_a_bounded_picture_of_its_frame(bikes):
    cap = cv2.VideoCapture(str(bikes))
    ok, bgr = cap.read()
    cap.release()
    assert ok
    _, big = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    small, w, h = bounded_jpeg(big.tobytes(), 6000)
    assert len(big) > 6000 >= len(small) and cv2.imdecode(np.frombuffer(small, np.uint8), 1).shape[:2] == (h, w)
    pics = Pictures()
    for f in (0, 5, 10):
        pics.add("c", f, big.tobytes(), bgr.shape[1], bgr.shape[0])
    s = Score(camera="c", seq=7, capture_time=1, raw=1, score=2, rank=1, window=100, interesting=True,
              map=[[0.5]])
    e, jpeg = event_of(s, "r1", pics, 6000)
    assert (e.frame, e.image_frame, e.map, e.score) == (7, 5, [[0.5]], 2) and len(jpeg) <= 6000
    with pytest.raises(ValueError, match="not a JPEG"):
        bounded_jpeg(b"garbage", 6000)


# ---------------------------------------------------------------------------- a peer's memory
@pytest.fixture(scope="session")
def drive(bikes):
    """One real drive: bikes.mp4's first frames at 160 px, robot A, B alone and B with A's memory merged."""
    from ivm.bench.merge import merge_figures
    torch.set_num_threads(THREADS)
    return merge_figures(bikes, SIZE, limit=LIMIT)


def test_a_merged_peer_memory_makes_what_the_peer_saw_less_novel(drive):
    a = LocalNovelty.from_bytes(drive["memory_a"])
    print(json.dumps({k: v for k, v in drive.items() if k not in ("drive_a", "raw_a", "memory_a")}))
    assert drive["flags_a"] == drive["flags_b_alone"]  # the same drive, the same online result
    # what A saw is far less novel to B: measured 0.3376 merged vs 3.1151 alone (0.11x; 60 frames at 160 px);
    # a merge that did nothing leaves B as novel as alone (1x)
    assert drive["raw_mean_b_merged"] <= 0.25 * drive["raw_mean_b_alone"], drive
    assert drive["cubes_merged"]["appearance"] == a.mems["appearance"].used


def test_after_a_merge_b_flags_only_what_a_did_not_see(bikes):
    """The whole clip at 160 px. B driving A's whole route with A's memory merged flags at most a quarter as
    many frames as alone; B driving it with the memory of A's first half flags none of A's events, and the
    scene cuts of the second half, which A never saw."""
    from ivm.bench.merge import drive
    from ivm.pipeline import encode_source, memory_for
    from services.encoder import FrameSource
    from services.encoder.extract import build_extractor
    from shared.config import IvmConfig
    cfg = IvmConfig(input_size=SIZE)
    ex = build_extractor(cfg)
    feats = [x for _, _, x in encode_source(ex, FrameSource(bikes, SIZE), cfg.batch_size)]

    def b_after(a_frames: int) -> tuple[list[int], list[int]]:
        a = memory_for(cfg, ex)
        flags_a, _, _ = drive(a, cfg, feats[:a_frames], "A")
        b = memory_for(cfg, ex)
        b.merge(LocalNovelty.from_bytes(a.to_bytes()))
        return flags_a, drive(b, cfg, feats, "B")[0]
    flags_alone, merged = b_after(len(feats))
    assert len(merged) * 4 <= len(flags_alone), (flags_alone, merged)
    flags_a, flags_b = b_after(125)
    assert not set(flags_a) & set(flags_b) and {137, 187, 242} <= set(flags_b), (flags_a, flags_b)


def test_a_peer_memory_merges_through_the_write_path_and_refuses_another_encoder(drive, tmp_path):
    from ivm.pipeline import configured_fingerprint
    from services.memory.node import MemoryNode
    from shared.config import IvmConfig, MemorySettings
    from shared.wire import Snapshot, encode
    a = LocalNovelty.from_bytes(drive["memory_a"])
    cfg = IvmConfig(input_size=SIZE)
    settings = MemorySettings(name="main", file=str(tmp_path / "b.npz"), save_every=1e9)
    node = MemoryNode(settings, cfg, a.c, (10, 10), backbone=cfg.backbone,
                      encoder_fingerprint=lambda: configured_fingerprint(cfg))
    snap = encode(Snapshot(memory="main", writes=a.writes), drive["memory_a"])
    reply = node.merge(snap, "rover1")
    assert reply.snapshot_bytes == len(snap) and reply.state.cubes_in_use > 0
    assert node.memory.encoder == a.encoder
    used = reply.state.cubes_in_use
    again = MemoryNode(settings, cfg, a.c, (10, 10), backbone=cfg.backbone)  # kill -9: the log is replayed
    assert again.memory.cubes_in_use() == used and again.replayed == 1
    other = LocalNovelty.from_bytes(drive["memory_a"])
    other.encoder = "0123456789abcdef"
    with pytest.raises(MemoryInputError, match="fingerprints must match") as e:
        again.merge(encode(Snapshot(), other.to_bytes()), "rover3")
    assert "\n" not in str(e.value) and again.memory.cubes_in_use() == used


def test_a_fresh_memory_knows_its_own_encoder_and_a_reset_drops_what_a_merge_brought(drive, tmp_path):
    """A memory that took no frame yet checks a peer against the encoder its settings name (never adopts the
    peer's fingerprint), and a reset returns its scales and fingerprint to its own: a poisoned merge does not
    outlive a reset."""
    from ivm.pipeline import configured_fingerprint
    from services.memory.local import Scale
    from services.memory.node import MemoryNode
    from shared.config import IvmConfig, MemorySettings
    from shared.wire import Snapshot, encode
    cfg = IvmConfig(input_size=SIZE)
    node = MemoryNode(MemorySettings(name="main"), cfg, LocalNovelty.from_bytes(drive["memory_a"]).c, (10, 10),
                      backbone=cfg.backbone, encoder_fingerprint=lambda: configured_fingerprint(cfg))
    untold = MemoryNode(MemorySettings(name="main"), cfg, node.memory.c, (10, 10), backbone=cfg.backbone)
    with pytest.raises(MemoryInputError, match="taken no frame yet and was not told"):  # no one told it its encoder
        untold.merge(encode(Snapshot(), drive["memory_a"]), "rover1")
    assert untold.memory.cubes_in_use() == 0
    peer = LocalNovelty.from_bytes(drive["memory_a"])
    peer.scales = {cue: Scale(0.25, 0.125) for cue in peer.mems}
    foreign = LocalNovelty.from_bytes(peer.to_bytes())
    foreign.encoder = "0123456789abcdef"
    for _ in range(2):  # fresh, then reset
        assert node.memory.cubes_in_use() == 0 and node.memory.scales is None
        with pytest.raises(MemoryInputError, match="fingerprints must match"):
            node.merge(encode(Snapshot(), foreign.to_bytes()), "rover3")
        assert node.memory.cubes_in_use() == 0 and node.memory.scales is None
        reply = node.merge(encode(Snapshot(), peer.to_bytes()), "rover1")  # the same path, the right encoder
        assert reply.state.cubes_in_use > 0 and node.memory.encoder == peer.encoder
        assert node.memory.scales == peer.scales  # a memory with no scales of its own takes the peer's
        kept = LocalNovelty.from_bytes(node.memory.to_bytes())  # saved and restored, the peer's stay apart
        assert kept.scales == peer.scales and kept.own_scales is None
        node.reset(b"")
        assert node.memory.encoder == "" and node.memory.scales is None and node.memory.cubes_in_use() == 0


def test_ivm_memory_merge_fetches_a_peer_memory_over_the_fleet_routers(drive, tmp_path):
    from ivm.netutil import free_port
    from ivm.pipeline import configured_fingerprint
    from services.memory.service import main as memory_main
    from shared.config import DeployConfig
    from shared.transport import StopFlag, deploy_config, open_session
    (tmp_path / "a.npz").write_bytes(drive["memory_a"])
    pb, p1, p2 = free_port(), free_port(), free_port()

    def deploy(robot: str, port: int, base: int | None, file: Path) -> DeployConfig:
        return DeployConfig.model_validate({
            "robot": robot, "hub": None, "router": [f"tcp/127.0.0.1:{port}"],
            "zenoh": {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], "listen": []},
            "fleet": {"connect": [f"tcp/127.0.0.1:{base}"] if base else []},
            "memories": [{"name": "main", "file": str(file), "save_every": 1e9}],
            "settings": {"input_size": SIZE}, "torch_threads": 1})

    ds = [deploy("base", pb, None, tmp_path / "x.npz"), deploy("rover1", p1, pb, tmp_path / "a.npz"),
          deploy("rover2", p2, pb, tmp_path / "b.npz")]
    routers = [open_session(deploy_config(d, "router", listen=d.router), "router") for d in ds]
    stop = StopFlag()
    told = {"stop": stop, "encoder_fingerprint": lambda: configured_fingerprint(ds[0].settings)}  # as ivm memory is
    threads = [threading.Thread(target=memory_main, args=(d,), kwargs=told, daemon=True) for d in ds[1:]]
    for t in threads:
        t.start()
    out = None
    try:
        cmd = [sys.executable, "-m", "ivm", "memory", "merge", "--from", "rover1", "-e", f"tcp/127.0.0.1:{pb}",
               "--robot", "rover2", "--timeout", "120"]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, cwd=ROOT,
                             env=clean_env())  # from the base's router
        assert out.returncode == 0, out.stderr
        reply = json.loads(out.stdout.strip().splitlines()[-1])
        assert reply["peer"] == "rover1" and reply["state"]["cubes_in_use"] > 0
        assert reply["snapshot_bytes"] > len(drive["memory_a"])
        bad = subprocess.run(cmd[:6] + ["rover9", *cmd[7:]], capture_output=True, text=True, timeout=120, cwd=ROOT,
                             env=clean_env())
        assert bad.returncode == 1 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    finally:
        stop.set()
        for t in threads:
            t.join(60)
        for r in routers:
            r.close()
    assert (tmp_path / "b.npz.wal").exists()


def test_an_uplink_that_was_down_sends_what_the_scorer_flagged_meanwhile(drive, tmp_path, capfd):
    """The real scorer ranks a real drive's raw scores on one router; the uplink is stopped for frames 20-39
    (the scene cut at 30 among them) and started again: the base gets every flagged frame once, in order."""
    from ivm.netutil import free_port
    from services.fleet.service import base_main, read_queued, uplink_main
    from services.scorer.service import main as scorer_main
    from shared.config import DeployConfig
    from shared.keys import Keys
    from shared.transport import JSON, StopFlag, deploy_config, open_session
    from shared.wire import RawScore, from_json, to_json
    here = f"tcp/127.0.0.1:{free_port()}"

    def deploy(robot: str, **fleet) -> DeployConfig:
        return DeployConfig.model_validate({"robot": robot, "hub": None, "router": [here],
                                            "zenoh": {"mode": "client", "connect": [here], "listen": []},
                                            "settings": {"input_size": SIZE}, "fleet": fleet})
    robot = deploy("rover1", queue_dir=str(tmp_path / "outbox"))
    base = deploy("base", store_dir=str(tmp_path / "store"))
    keys = Keys("rover1")
    router = open_session(deploy_config(base, "router", listen=[here]), "router")
    client = open_session(deploy_config(robot, "client"), "test")
    stops = {name: StopFlag() for name in ("scorer", "base", "uplink", "uplink again")}
    threads = {name: threading.Thread(target=main, args=(d,), kwargs={"stop": stops[name]}, daemon=True)
               for name, main, d in (("scorer", scorer_main, robot), ("base", base_main, base),
                                     ("uplink", uplink_main, robot), ("uplink again", uplink_main, robot))}
    flagged: list[int] = []
    scored: list[int] = []

    def on_score(s) -> None:
        m = from_json(s.payload.to_bytes(), Score)
        flagged.extend([m.seq] if m.interesting else [])
        scored.append(m.seq)
    sub = client.declare_subscriber(keys.score("front"), on_score)
    pub = client.declare_publisher(keys.raw("front"), encoding=JSON)
    outbox = tmp_path / "outbox"

    def alive(service: str, robot: str = "rover1") -> bool:
        return any(r.ok is not None for r in client.liveliness().get(Keys(robot).alive(service, "**"), timeout=2))

    def play(frames: range) -> None:
        """Each frame's raw score, the next once the scorer published this one's score."""
        for i in frames:
            raw = drive["raw_a"][i]
            pub.put(to_json(RawScore(camera="front", seq=i, capture_time=time.time(), memory="main", raw=raw,
                                     cubes=[raw], writes=i + 1, map=[[raw]])))
            wait_for(lambda i=i: i in scored, 30, f"the score of frame {i}")

    def sent() -> bool:
        """The uplink queued every frame flagged so far, and the base acknowledged each: nothing left to send."""
        return read_queued(outbox / "queued.json").get("front") == flagged[-1] and not list(outbox.glob("e-*.evt"))
    try:
        for name in ("scorer", "base", "uplink"):
            threads[name].start()
        wait_for(lambda: alive("scorer") and alive("base", "base") and alive("uplink"), 60, "scorer, base and uplink")
        play(range(0, 20))
        assert flagged and flagged[-1] < 20, flagged
        wait_for(sent, 30, "the flagged frames queued (after the uplink's picture wait) and sent")
        stops["uplink"].set()
        threads["uplink"].join(30)
        play(range(20, 40))  # scored and flagged while no uplink listens
        missed = [f for f in flagged if 20 <= f < 40]
        assert 30 in missed, flagged  # the scene cut
        threads["uplink again"].start()
        wait_for(lambda: alive("uplink"), 60, "the uplink again")
        play(range(40, LIMIT))
        wait_for(lambda: len(_stored(tmp_path / "store", "rover1")) >= len(flagged), 60, "every flagged frame")
        wait_for(sent, 30, "the uplink with nothing left to send")  # so nothing more comes
        got = _stored(tmp_path / "store", "rover1")
        assert [e.frame for e in got] == flagged and [e.seq for e in got] == list(range(len(flagged)))
        assert all(e.map for e in got)
        assert f"{len(missed)} interesting frame(s) scored while the uplink was down" in capfd.readouterr().err
    finally:
        sub.undeclare()
        for name, stop in stops.items():
            stop.set()
            if threads[name].is_alive():
                threads[name].join(30)
        client.close()
        router.close()


# ---------------------------------------------------------------------------- the fleet as network namespaces
ROBOTS, KBIT = 3, 1000
PLAY, CUT = 55.0, 30.0  # seconds each robot drives (the faults below take ~40); seconds robot 1's link is cut


def _drive_folder(drive, bikes, out: Path) -> Path:
    """The drive as the player reads it: each frame's score and map, and its preview JPEG."""
    from services.encoder.sources import jpeg_preview
    out.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(bikes))
    frames = []
    for i, (score, rank, interesting, nmap) in enumerate(drive["drive_a"]):
        ok, bgr = cap.read()
        assert ok
        jpeg, w, h = jpeg_preview(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), 320)
        (out / f"{i}.jpg").write_bytes(jpeg)
        frames.append({"score": score, "raw": drive["raw_a"][i], "rank": rank, "interesting": interesting,
                       "map": [[round(float(v), 4) for v in row] for row in nmap], "width": w, "height": h})
    cap.release()
    (out / "scores.json").write_text(json.dumps(frames))
    return out


def _every_frame_bytes(folder: Path, frames: int) -> int:
    """What the link would carry if every frame played went out as an event (JPEG, map, header)."""
    from shared.wire import encode
    scores = json.loads((folder / "scores.json").read_text())
    per = [len(encode(UplinkEvent(robot="rover1", seq=10**6, camera="front", frame=10**6, image_frame=10**6,
                                  capture_time=time.time(), queued_time=time.time(), score=f["score"], rank=f["rank"],
                                  width=f["width"], height=f["height"], map=f["map"]),
                      (folder / f"{i}.jpg").read_bytes())) for i, f in enumerate(scores)]
    return sum(per[i % len(per)] for i in range(frames))


def _stored(store: Path, robot: str) -> list[FleetEvent]:
    path = store / robot / "events.jsonl"
    return [FleetEvent.model_validate_json(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_a_fleet_over_thin_links_that_drop_delivers_every_event_once_in_order(drive, bikes, tmp_path, netns):
    from ivm.services_cli import fleet_files
    folder = _drive_folder(drive, bikes, tmp_path / "drive")
    net = Boards(ROBOTS, FLEET_PREFIX, FLEET_NET, ("base", "robot"))
    log: list[str] = []
    try:
        files = fleet_files(ROBOTS, tmp_path, "tcp/0.0.0.0:7447", lambda i: f"tcp/{net.main_addr(i)}:7447",
                            lambda i: "tcp/127.0.0.1:7447", fleet={"uplink_kbps": 256, "ack_timeout": 5})
        base_file, robot_files = files[0], files[1:]
        store = tmp_path / "base" / "fleet"
        for i in range(1, ROBOTS + 1):
            net.limit(i, KBIT)
        router_log = tmp_path / "base-router.log"
        router = net.ivm(net.main, ["router", "-c", str(base_file)], router_log)
        net.ivm(net.main, ["base", "-c", str(base_file)], tmp_path / "base.log")
        for i, f in enumerate(robot_files, 1):
            net.ivm(net.cams[i - 1], ["router", "-c", str(f)], tmp_path / f"router-{i}.log")
            net.ivm(net.cams[i - 1], ["uplink", "-c", str(f)], tmp_path / f"uplink-{i}.log")
        wait_for(lambda: all("events of" in (tmp_path / f"uplink-{i}.log").read_text()
                             for i in range(1, ROBOTS + 1)) and "storing" in (tmp_path / "base.log").read_text(),
                 90, "the uplinks and the base")
        tx0 = [net.counters(i)[0] for i in range(1, ROBOTS + 1)]
        t0 = time.monotonic()
        players = [net.run_in(net.cams[i - 1], [sys.executable, str(ROOT / "tests/tools/fleet_player.py"),
                                                str(f), str(folder), str(PLAY)],
                              stdout=subprocess.PIPE, stderr=(tmp_path / f"player-{i}.log").open("wb"), text=True)
                   for i, f in enumerate(robot_files, 1)]
        wait_for(lambda: all(len(_stored(store, f"rover{i}")) >= 2 for i in range(1, ROBOTS + 1)), 60,
                 "events of every robot at the base")

        # robot 1's link cut, then restored: it goes on alone and its events wait on disk
        net.link(1, up=False)
        n_cut = len(_stored(store, "rover1"))
        others = [len(_stored(store, f"rover{i}")) for i in range(2, ROBOTS + 1)]
        time.sleep(CUT)
        outbox = tmp_path / "rover1" / "uplink"
        waiting = len(list(outbox.glob("e-*.evt")))
        log.append(f"link 1 cut {CUT:.0f}s: {waiting} events waited on robot 1's disk, "
                   f"{len(_stored(store, 'rover1')) - n_cut} reached the base meanwhile")
        assert waiting >= 3 and len(_stored(store, "rover1")) <= n_cut + 1  # one may have been on the wire
        assert all(len(_stored(store, f"rover{i}")) > n for i, n in enumerate(others, 2))  # the others go on
        net.link(1, up=True)
        t_up = time.monotonic()
        wait_for(lambda: not list(outbox.glob("e-*.evt")), 60, "robot 1's backlog at the base")
        log.append(f"link 1 back: its backlog at the base {time.monotonic() - t_up:.1f}s later")

        # the base's router killed and restarted
        router.kill()
        router.wait(10)
        dead = time.time()  # the base stamps each event it stores (received_time) by this machine's clock
        router = net.ivm(net.main, ["router", "-c", str(base_file)], router_log)
        t_back = time.monotonic()
        wait_for(lambda: all(any(e.received_time > dead for e in _stored(store, f"rover{i}"))
                             for i in range(1, ROBOTS + 1)), 60,
                 "every robot's events stored after the base's router came back")
        log.append(f"base router restarted: every robot's events arriving again within "
                   f"{time.monotonic() - t_back:.1f}s")

        played = [json.loads(p.communicate(timeout=PLAY + 60)[0].strip().splitlines()[-1]) for p in players]
        seconds = time.monotonic() - t0
        wait_for(lambda: all(not list((tmp_path / f"rover{i}" / "uplink").glob("e-*.evt"))
                             for i in range(1, ROBOTS + 1)), 60, "every outbox empty")
        every = _every_frame_bytes(folder, played[0]["frames"])
        for i in range(1, ROBOTS + 1):
            got = _stored(store, f"rover{i}")
            flagged = played[i - 1]["interesting"]
            assert [e.seq for e in got] == list(range(len(got))), f"rover{i}: numbers not 0..n-1 once each"
            assert [e.frame for e in got] == flagged, f"rover{i}: the base's events are not the flagged frames"
            assert all(e.jpeg_bytes > 0 and e.map for e in got)
            tx = net.counters(i)[0] - tx0[i - 1]
            log.append(f"rover{i}: {len(got)} events of {played[i - 1]['frames']} frames, {tx / seconds * 60 / 1e3:.0f}"
                       f" kB/min on its link (all traffic) vs {every / seconds * 60 / 1e3:.0f} kB/min to send every "
                       f"frame as an event ({tx / every:.1%})")
        dups = (tmp_path / "base.log").read_text()
        log.append(f"{seconds:.0f}s of driving; base log: {dups.strip().splitlines()[-1] if dups.strip() else ''}")
    finally:
        print("\n".join(log))
        net.close()


# ---------------------------------------------------------------------------- a secure fleet
def test_in_a_secure_fleet_a_robot_sends_only_under_its_own_key_and_the_base_operator_controls_all(tmp_path):
    """Three TLS routers (the base's, rover1's, rover2's) with the fleet's access control: rover1's
    identity may send its own events but not publish or reset under rover2's key; the base's operator
    resets rover2's memory through the routers; rover1's own operator may not.  Each refusal after a control
    through the base's router that succeeded (the base's operator's reset, rover2's router's identity's
    publication), and rover2's memory and scorer heard nothing more of it."""
    from ivm.netutil import free_port
    from shared.certs import make_certs
    from shared.config import DeployConfig
    from shared.transport import NoReply, deploy_config, get, open_session
    certs = tmp_path / "certs"
    make_certs(certs, robots=["rover1", "rover2"], bases=["base"])  # each robot's and the base's own identities
    pb, p1, p2 = free_port(), free_port(), free_port()

    def deploy(robot: str, port: int, security: dict, connect: int | None = None) -> DeployConfig:
        return DeployConfig.model_validate({
            "robot": robot, "hub": None, "router": [f"tls/127.0.0.1:{port}"],
            "zenoh": {"mode": "client", "connect": [f"tls/127.0.0.1:{port}"], "listen": []},
            "fleet": {"connect": [f"tls/127.0.0.1:{connect}"] if connect else []},
            "security": {"certs": str(certs), "boards": {}, **security}})

    base = deploy("base", pb, {"robot": "base", "fleet_robots": ["rover1", "rover2"]})
    r1 = deploy("rover1", p1, {"robot": "rover1", "fleet_base": "base.router"}, pb)
    r2 = deploy("rover2", p2, {"robot": "rover2", "fleet_base": "base.router"}, pb)
    routers = [open_session(deploy_config(d, "router", listen=d.router), "router") for d in (base, r1, r2)]
    clients = []

    def client(d: DeployConfig, identity: str):
        clients.append(open_session(deploy_config(d, "client", identity=identity), identity))
        return clients[-1]

    try:
        asked: list[str] = []
        mem2 = client(r2, "rover2.memory")  # rover2's memory: answers its own control queries

        def answer(q):
            asked.append(str(q.key_expr))
            q.reply(q.key_expr, b"done")
            q.drop()
        qbl = mem2.declare_queryable("ivm/rover2/memory/**", answer)
        got: list[str] = []
        base_svc = client(base, "base.base")

        def ack(q):
            got.append(str(q.key_expr))
            q.reply(q.key_expr, b"ack")
            q.drop()
        qbl2 = base_svc.declare_queryable("ivm/*/uplink/event", ack)
        heard: list[bytes] = []
        scorer2 = client(r2, "rover2.scorer")
        sub = scorer2.declare_subscriber("ivm/rover2/camera/*/raw", lambda s: heard.append(s.payload.to_bytes()))
        uplink1 = client(r1, "rover1.uplink")
        wait_for(lambda: _answered(get, uplink1, "ivm/rover1/uplink/event"), 20, "rover1's uplink reaching the base")
        assert got[-1] == "ivm/rover1/uplink/event"
        at_base = DeployConfig.model_validate({**base.model_dump(), "robot": "base"})
        as_rover1, as_rover2 = client(at_base, "rover1.router"), client(at_base, "rover2.router")
        assert _answered(get, as_rover1, "ivm/rover1/uplink/event")  # rover1's identity at the base: its own key
        # the controls, through the base's router too: the base's operator resets rover2's memory, and rover2's
        # router's identity publishes under rover2's key, heard at rover2's scorer
        operator = client(base, "base.operator")
        wait_for(lambda: _answered(get, operator, "ivm/rover2/memory/main/reset"), 20,
                 "the base's operator's reset at rover2's memory")
        resets = len(asked)
        assert asked == ["ivm/rover2/memory/main/reset"] * resets

        def publish_until_heard(payload: bytes) -> None:
            """rover2's identity's publication, sent again until heard (a subscription reaches the base a moment
            after rover2's router has it)."""
            def heard_it() -> bool:
                if payload in heard:
                    return True
                as_rover2.put("ivm/rover2/camera/front/raw", payload)
                return False
            wait_for(heard_it, 20, f"rover2's {payload!r} through the base's router at rover2's scorer")
        publish_until_heard(b"own-1")
        for who, key in ((as_rover1, "ivm/rover2/uplink/event"), (as_rover1, "ivm/rover2/memory/main/reset"),
                         (uplink1, "ivm/rover2/memory/main/reset"), (client(r1, "rover1.operator"),
                                                                     "ivm/rover2/memory/main/reset")):
            with pytest.raises(NoReply):  # ended by a router: no reply, not even a timeout's
                get(who, key, timeout=30.0)
        assert asked == ["ivm/rover2/memory/main/reset"] * resets  # no reset of rover1's reached rover2's memory
        as_rover1.put("ivm/rover2/camera/front/raw", b"hostile")  # publishing under another robot's key: dropped
        # a round trip on the same session: the base's router handled the put before this query; what it let
        # through would reach rover2's scorer before rover2's own publication after it
        assert _answered(get, as_rover1, "ivm/rover1/uplink/event")
        as_rover2.put("ivm/rover2/camera/front/raw", b"own-2")
        wait_for(lambda: b"own-2" in heard, 20, "rover2's publication after rover1's")
        assert set(heard) == {b"own-1", b"own-2"}, heard
        assert get(operator, "ivm/rover2/memory/main/reset", timeout=10.0)[0][1] == b"done"  # the base's operator
        assert asked == ["ivm/rover2/memory/main/reset"] * (resets + 1)
        for d in (qbl, qbl2, sub):
            d.undeclare()
    finally:
        for s in clients + routers:
            s.close()


def _answered(get, session, key: str) -> bool:
    from shared.transport import RemoteError
    try:
        return bool(get(session, key, timeout=2.0))
    except RemoteError:
        return False


def test_the_fleet_files_say_who_each_member_is_and_ivm_up_fleet_refuses_a_bad_count_in_one_line(tmp_path):
    """deploy/fleet/ (plain and secure): the robot file is rover1, its services and uplink on its own router,
    which joins the base's at base.local; the base file is the base service on the base's router; the secure
    pair's identities are each member's own, and each names the other's router as the other names itself.
    ``fleet_files`` (``ivm up --fleet``) writes the same shape for N robots on this machine."""
    from ivm.services_cli import fleet_files
    from shared.config import load_deploy
    folder = ROOT / "deploy" / "fleet"
    found = {f.relative_to(folder).as_posix(): load_deploy(f, environ={}) for f in sorted(folder.rglob("*.yaml"))}
    assert sorted(found) == ["base.yaml", "robot.yaml", "secure/base.yaml", "secure/robot.yaml"]
    for name, d in found.items():
        scheme = "tls" if name.startswith("secure/") else "tcp"
        assert (d.security is not None) == (scheme == "tls") and d.fleet.base == "base", name
        # the router listens for the robot's (or base's) boards; the services are clients of it
        assert d.router == [f"{scheme}/0.0.0.0:7447"] and d.zenoh.connect == [f"{scheme}/127.0.0.1:7447"], name
        if name.endswith("robot.yaml"):
            assert d.robot == "rover1" and d.services == ["encoder", "memory", "scorer", "uplink"], name
            assert d.fleet.connect == [f"{scheme}/base.local:7447"] and d.fleet.queue_dir, name
        else:
            assert d.robot == "base" and d.services == ["base"] and d.fleet.connect == [] and d.fleet.store_dir, name
    robot, base = found["secure/robot.yaml"].security, found["secure/base.yaml"].security
    roles = ("router", "memory", "scorer", "encoder", "uplink", "client")
    assert {r: robot.identity(r) for r in roles} == {r: f"rover1.{'viewer' if r == 'client' else r}" for r in roles}
    assert robot.robot == "rover1" and robot.boards == {"rover1.encoder": ["*"]} and not robot.fleet_robots
    assert robot.operators == ["rover1.operator"] and robot.viewers == ["rover1.viewer"]
    assert base.robot == "base" and base.identity("base") == "base.base" and base.fleet_base is None
    assert base.operators == ["base.operator"] and base.viewers == ["base.viewer"] and base.boards == {}
    assert robot.fleet_base == base.identity("router") == "base.router"  # the robot lets in the base's router
    assert base.fleet_robots == ["rover1", "rover2"] and base.robot_router("rover1") == robot.identity("router")
    files = fleet_files(2, tmp_path, "tcp/127.0.0.1:7470", lambda i: "tcp/127.0.0.1:7470",
                        lambda i: f"tcp/127.0.0.1:{7470 + i}")
    made = [load_deploy(f, environ={}) for f in files]
    assert made[0].robot == "base" and made[0].router == ["tcp/127.0.0.1:7470"] and made[0].services == ["base"]
    robots = made[1:]
    assert [r.robot for r in robots] == ["rover1", "rover2"] and robots[1].router == ["tcp/127.0.0.1:7472"]
    for r in robots:
        assert r.fleet.connect == ["tcp/127.0.0.1:7470"] and r.zenoh.connect == r.router and "uplink" in r.services
    assert robots[0].fleet.queue_dir != robots[1].fleet.queue_dir  # each robot's outbox its own
    out = subprocess.run([sys.executable, "-m", "ivm", "up", "--fleet", "0"], capture_output=True, text=True,
                         timeout=60, cwd=ROOT, env=clean_env())
    assert out.returncode != 0 and out.stderr.strip().splitlines() == ["ivm up: error: --fleet 0: at least 1 robot"]


def test_the_base_shows_the_whole_fleet_in_ivm_watch_and_ivm_web(tmp_path, browser):
    """The base service stores what robots send; ``ivm watch --fleet`` prints it with a robot column,
    ``GET /api/events?robot=R`` of ``ivm web`` lists a robot's events, and the base's page shows them in a
    table with a robot column and filter."""
    import urllib.error
    import urllib.request

    from ivm.netutil import free_port
    from services.fleet.service import base_main
    from shared.config import DeployConfig
    from shared.transport import RemoteError, StopFlag, deploy_config, get, open_session
    from shared.wire import UplinkAck, encode, from_json
    port, web_port = free_port(), free_port()
    here = f"tcp/127.0.0.1:{port}"
    d = DeployConfig.model_validate({"robot": "base", "hub": None, "router": [here],
                                     "zenoh": {"mode": "client", "connect": [here], "listen": []},
                                     "fleet": {"store_dir": str(tmp_path / "store")}})
    router = open_session(deploy_config(d, "router", listen=[here]), "router")
    stop = StopFlag()
    base = threading.Thread(target=base_main, args=(d,), kwargs={"stop": stop}, daemon=True)
    base.start()
    watch = subprocess.Popen([sys.executable, "-m", "ivm", "watch", "--fleet", "--count", "2", "-e", here],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=clean_env())
    web = subprocess.Popen([sys.executable, "-m", "ivm", "web", "-e", here, "--robot", "base", "--port",
                            str(web_port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
                           env=clean_env())
    client = open_session(deploy_config(d, "client"), "robot")
    try:
        _, jpeg = cv2.imencode(".jpg", np.full((48, 64, 3), 110, np.uint8))
        assert watch.stderr.readline().startswith("ivm watch: ivm/base/fleet/*/event")
        # only ivm watch subscribes to the fleet's events: a publisher matches once its subscription is at the router
        probe = client.declare_publisher("ivm/base/fleet/rover1/event")
        wait_for(lambda: probe.matching_status.matching, 30, "ivm watch's subscription at the router", [watch])
        probe.undeclare()
        acks = []
        wait_for(lambda: _answered(get, client, "ivm/base/fleet/*/events"), 30, "the base")
        for robot, t, nmap in (("rover1", 100.0, None), ("rover2", 200.0, [[6.0, 6.0], [0.0, 0.0]])):
            e = ev(2.5, frame=30, robot=robot).model_copy(update={"capture_time": t, "map": nmap})
            data = get(client, f"ivm/{robot}/uplink/event", encode(e, jpeg.tobytes()), timeout=10)[0][1]
            acks.append(from_json(data, UplinkAck))
        assert [(a.robot, a.seq) for a in acks] == [("rover1", 0), ("rover2", 0)]
        with pytest.raises(RemoteError, match="on robot 'rover2'"):
            get(client, "ivm/rover2/uplink/event", encode(ev(1, robot="rover1")), timeout=10)
        out, _ = watch.communicate(timeout=30)
        lines = out.strip().splitlines()
        assert [line.split()[:4] for line in lines] == [["rover1", "c", "frame", "30"], ["rover2", "c", "frame", "30"]]

        def fetch(query: str) -> tuple[int, dict]:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/api/events?{query}", timeout=10) as r:
                    return r.status, json.loads(r.read())
            except urllib.error.HTTPError as e:
                return e.code, json.loads(e.read())
        wait_for(lambda: _up(web_port), 60, "ivm web")
        status, body = fetch("robot=rover2")
        assert status == 200 and [(e["robot"], e["frame"], e["jpeg_bytes"]) for e in body["events"]] == [
            ("rover2", 30, len(jpeg))]
        assert len(fetch("robot=*")[1]["events"]) == 2
        status, body = fetch("robot=a/b")
        assert status == 400 and "robot" in body["error"]
        # each event's picture as the base stored it, with its novelty map over it (rover2's top half is new)
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/api/fleet/rover2/0.jpg", timeout=10) as r:
            pic = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
        assert pic.shape == (48, 64, 3)
        (tb, _, tr), (bb, _, br) = pic[5, 32].astype(int), pic[43, 32].astype(int)
        assert tr - tb > 60 and abs(br - bb) < 12, (pic[5, 32], pic[43, 32])  # red where new, grey where familiar
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{web_port}/api/fleet/rover2/7.jpg", timeout=10)
            raise AssertionError("an event never stored has a picture")
        except urllib.error.HTTPError as e:
            assert e.code == 404 and "not listed" in json.loads(e.read())["error"]
        page = browser.new_page(bypass_csp=True, viewport={"width": 1280, "height": 800})  # (its CSP: no eval)
        page.goto(f"http://127.0.0.1:{web_port}/")
        tiles = "document.querySelectorAll('#fleet .fleet-item')"
        page.wait_for_function(f"{tiles}.length === 2 && [...{tiles}].every(t => t.querySelector('img')"
                               "?.naturalWidth === 64)", timeout=30_000)
        shown = page.eval_on_selector_all("#fleet .fleet-item", "ts => ts.map(t => t.querySelector('figcaption')"
                                          ".textContent)")
        assert [c.split(" · ")[:3] for c in shown] == [["rover2", "c", "frame 30"], ["rover1", "c", "frame 30"]]
        assert all("score 2.500" in c for c in shown)  # newest first, with robot, camera, frame, time and score
        # a base has no camera, memory or gallery of its own: those panels are not shown empty
        assert [page.is_hidden(p) for p in ("#cameras", "#memory-panel", "#gallery-panel")] == [True] * 3
        assert page.is_visible("#legend img")  # the one colour scale of every picture
        page.screenshot(path=str(Path(__file__).parent / "out" / "fleet.png"))
        page.select_option("#fleet-robot", "rover2")
        page.wait_for_function(f"{tiles}.length === 1", timeout=30_000)
        assert page.get_attribute("#fleet .fleet-item", "data-robot") == "rover2"
        page.close()
    finally:
        web.terminate()
        watch.kill()
        web.wait(30)
        stop.set()
        base.join(30)
        client.close()
        router.close()


def _up(port: int) -> bool:
    import socket
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def test_ivm_up_fleet_stands_up_a_base_and_a_robot_whose_events_reach_the_base(tmp_path, bikes):
    """``ivm up --fleet 1 --exit-when-done``: a robot's whole pipeline (encoder, memory, scorer, uplink, its
    router) and a base (router, base service) on this machine; the scene cut's event reaches the base."""
    cap = cv2.VideoCapture(str(bikes))
    clip = tmp_path / "clip"
    clip.mkdir()
    for i in range(40):  # frames 0..39: the scene cut at frame 30 included
        ok, bgr = cap.read()
        assert ok
        cv2.imwrite(str(clip / f"{i:03d}.png"), bgr)
    cap.release()
    from ivm.netutil import free_port
    port = free_port()
    out = subprocess.run([sys.executable, "-m", "ivm", "up", "--fleet", "1", "--exit-when-done", "--input-size", "160",
                          "--camera", f"front={clip}", "--fleet-port", str(port), "--run-dir", str(tmp_path / "run")],
                         capture_output=True, text=True, timeout=300, cwd=ROOT, env=clean_env())
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(x for x in out.stdout.splitlines() if x.strip().startswith("rover1:"))
    assert "events at the base (frames 0, 30" in line, out.stdout
    got = _stored(tmp_path / "run" / "base" / "fleet", "rover1")
    assert [e.seq for e in got] == list(range(len(got))) and got[1].frame == 30 and got[1].jpeg_bytes > 0


def test_an_events_own_picture_sent_after_newer_previews_takes_its_place_and_is_picked():
    from services.fleet.events import Pictures, event_of
    from shared.wire import Score
    pics = Pictures(keep=4)
    jpegs = {f: cv2.imencode(".jpg", np.full((6, 8, 3), f, np.uint8))[1].tobytes() for f in (10, 20, 30, 40, 41, 12)}
    for f in (10, 20, 30, 40):
        pics.add("c", f, jpegs[f], 8, 6)
    assert not pics.exact("c", 12) and pics.of("c", 12)[0] == 10  # before it: the newest preview at or before
    pics.add("c", 12, jpegs[12], 8, 6)  # the picture of frame 12, once its score rose: in order, the oldest out
    assert [f for f, *_ in pics.by_camera["c"]] == [12, 20, 30, 40] and pics.exact("c", 12)
    s = Score(camera="c", seq=12, capture_time=0, raw=5, score=5, rank=1, window=9, interesting=True)
    ev, jpeg = event_of(s, "r1", pics, max_bytes=10_000)
    assert (ev.frame, ev.image_frame) == (12, 12) and jpeg == jpegs[12]
    pics.add("c", 1, jpegs[10], 8, 6)  # older than all: the stream started again
    assert [f for f, *_ in pics.by_camera["c"]] == [1]


# ---------------------------------------------------------------------------- a secure fleet as network namespaces
PROBE = ROOT / "tests" / "tools" / "fleet_probe.py"
HOSTILE = "hostile"  # every payload robot A's certificates send carries it


class Live:
    """A long-lived ``fleet_probe.py serve|sub``: its JSON lines, ``sync`` (a round trip through its router)."""

    def __init__(self, proc: subprocess.Popen, what: str) -> None:
        self.proc, self.what, self.lines = proc, what, []
        threading.Thread(target=self._read, daemon=True).start()
        wait_for(lambda: any("ready" in x for x in self.lines) or proc.poll() is not None, 60, f"{what} ready")
        assert proc.poll() is None, f"{what}: exited {proc.returncode}"

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(json.loads(line))

    def heard(self, field: str) -> list[dict]:
        return [x for x in self.lines if field in x]

    def sync(self) -> None:
        n = len(self.heard("synced"))
        self.proc.stdin.write("sync\n")
        self.proc.stdin.flush()
        wait_for(lambda: len(self.heard("synced")) > n, 60, f"{self.what}: a round trip through its router")

    def stop(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(30)


class Probes:
    """``fleet_probe.py`` at a router (``A``, ``B`` or ``base``: a namespace and the deploy file whose router it
    dials), under one identity: a one-shot query or publication, or a live queryable or subscriber."""

    def __init__(self, net: Boards, certs: Path, at: dict[str, tuple[str, Path]]) -> None:
        self.net, self.certs, self.at = net, certs, at

    def _cmd(self, where: str, identity: str, *args: str) -> tuple[str, list[str]]:
        ns, config = self.at[where]
        return ns, [sys.executable, str(PROBE), str(config), str(self.certs), identity, *args]

    def once(self, where: str, identity: str, *args: str) -> dict:
        ns, cmd = self._cmd(where, identity, *args)
        p = self.net.run_in(ns, cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0 and out.strip(), f"{identity} at {where}: {args}: {err[-1500:]}"
        return json.loads(out.strip().splitlines()[-1])

    def live(self, where: str, identity: str, *args: str) -> Live:
        ns, cmd = self._cmd(where, identity, *args)
        return Live(self.net.run_in(ns, cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                                    text=True), f"{identity} at {where}: {args[0]} {args[1]}")

    def each(self, asked: dict[str, list[str]], *args: str) -> list[tuple[str, str, dict]]:
        """``once`` for every identity at every router of ``asked``: one process a router, its probes at once."""
        out = []
        for where, who in asked.items():
            got = self.once(where, "-", "batch", json.dumps([[identity, *args] for identity in who]))["results"]
            out += [(where, identity, r) for identity, r in zip(who, got, strict=True)]
        return out

    def all_refused(self, asked: dict[str, list[str]], *args: str) -> None:
        for where, identity, got in self.each(asked, *args):
            assert got.get("refused"), f"{identity} at {where}: {args} was not refused: {got}"


def _secure_fleet_files(net: Boards, out: Path, clip: Path) -> tuple[Path, list[Path]]:
    """deploy/fleet/secure/ for this star of namespaces; only what differs is set (addresses, folders, the clip)."""
    from shared.config import load_deploy, read_config_file
    base = read_config_file(SECURE_FLEET / "base.yaml")
    base["fleet"]["store_dir"] = str(out / "base" / "fleet")
    base["security"]["fleet_robots"] = ["rover1", "rover2"]
    files = [out / "base.json"]
    files[0].write_text(json.dumps(base, indent=1))
    for i in (1, 2):
        robot = read_config_file(SECURE_FLEET / "robot.yaml")
        robot["robot"] = robot["security"]["robot"] = f"rover{i}"
        robot["fleet"].update(connect=[f"tls/{net.main_addr(i)}:7447"], queue_dir=str(out / f"rover{i}" / "uplink"))
        robot["memories"][0]["file"] = str(out / f"rover{i}" / "main.npz")
        robot["scorer"]["results_dir"] = str(out / f"rover{i}" / "results")
        robot["cameras"] = [{"name": "front", "source": str(clip)}]
        robot["settings"].update(input_size=SIZE)
        robot["torch_threads"] = 1
        files.append(out / f"rover{i}.json")
        files[-1].write_text(json.dumps(robot, indent=1))
    for f in files:
        load_deploy(f, environ={"IVM_CERTS": str(out / "certs")})
    return files[0], files[1:]


SECURE_FLEET = ROOT / "deploy" / "fleet" / "secure"


def test_a_secure_fleet_stood_up_as_documented_grants_robot_a_nothing_of_robot_b(tmp_path, bikes, netns):
    """A base and two robots as network namespaces, set up as deploy/README.md (g) says: ``ivm certs --base
    --robot --robot``, then ``IVM_CERTS=DIR ivm up -c`` the secure fleet files.  With robot A's (rover1's)
    certificates at robot B's (rover2's) router, at the base's and at A's own, every attack of issue 36 is
    refused: B's events (at seq 10**15), answering B's snapshot queries, reading and publishing B's features
    and scores, resetting B's memory.  Each after B's own certificate took the same path; B's events at
    the base, B's memory state and the probe memory's queries unchanged after."""
    clip = tmp_path / "clip"
    clip.mkdir()
    cap = cv2.VideoCapture(str(bikes))
    for i in range(40):  # frames 0..39: the scene cut at frame 30 included (events at frames 0 and 30)
        ok, bgr = cap.read()
        assert ok
        cv2.imwrite(str(clip / f"{i:03d}.png"), bgr)
    cap.release()
    net = Boards(2, FLEET_PREFIX, FLEET_NET, ("base", "robot"))
    try:
        certs = tmp_path / "certs"
        subprocess.run([sys.executable, "-m", "ivm", "certs", str(certs), "--base",
                        f"base={net.main_addr(1)},{net.main_addr(2)}", "--robot", "rover1", "--robot", "rover2"],
                       check=True, capture_output=True, timeout=120, cwd=ROOT, env=clean_env())
        base_file, (a_file, b_file) = _secure_fleet_files(net, tmp_path, clip)
        for ns, f in ((net.main, base_file), (net.cams[0], a_file), (net.cams[1], b_file)):
            net.run_in(ns, ["env", f"IVM_CERTS={certs}", sys.executable, "-m", "ivm", "up", "-c", str(f)],
                       tmp_path / f"{f.stem}-up.log")
        store, results = tmp_path / "base" / "fleet", tmp_path / "rover2" / "results" / "front.txt"
        # the whole fleet works with each robot's own certificates: both robots' events at the base
        wait_for(lambda: all(30 in [e.frame for e in _stored(store, r)] for r in ("rover1", "rover2"))
                 and results.exists() and len(results.read_text().splitlines()) >= 40, 600,
                 "both robots' clips scored and their events at the base")
        probes = Probes(net, certs, {"A": (net.cams[0], a_file), "B": (net.cams[1], b_file),
                                     "base": (net.main, base_file)})
        _refuses_b_events(probes, store)
        _refuses_answering_b_snapshots(probes)
        _refuses_b_features_and_scores(probes)
        _refuses_resetting_b(probes, store)
    finally:
        net.close()


A_AT = {"B": ["rover1.uplink", "rover1.memory", "rover1.scorer", "rover1.encoder", "rover1.operator", "rover1.router"],
        "base": ["rover1.router", "rover1.uplink", "rover1.memory", "rover1.operator"],
        "A": ["rover1.uplink", "rover1.operator", "rover1.memory"]}  # A's own router: B's keys through it


def _refuses_b_events(probes: Probes, store: Path) -> None:
    """B's events: the positive control is B's uplink's own, stored above; A's certificates may send none."""
    before = (store / "rover2" / "events.jsonl").read_bytes()
    assert before.count(b"\n") >= 2
    probes.all_refused(A_AT, "uplink", "ivm/rover2/uplink/event", "rover2", str(10**15))
    assert (store / "rover2" / "events.jsonl").read_bytes() == before  # nothing stored, nothing numbered


def _refuses_answering_b_snapshots(probes: Probes) -> None:
    """A peer's merge asks B's snapshot; only B's memory answers it (a probe memory of B's own certificate first)."""
    own = probes.live("B", "rover2.memory", "serve", "ivm/rover2/memory/probe/**", "b-own")
    got = probes.once("A", "rover1.memory", "get", "ivm/rover2/memory/probe/snapshot")  # a merge's query, from A
    assert [v for _, v in got["replies"]] == ["b-own"] and len(own.heard("query")) == 1
    real = probes.once("A", "rover1.memory", "get", "ivm/rover2/memory/main/snapshot")
    assert len(real["replies"]) == 1 and real["sizes"][0] > 1000  # B's real memory
    hostile = [probes.live(where, identity, "serve", "ivm/rover2/memory/*/snapshot", HOSTILE)
               for where, who in A_AT.items() for identity in who if where != "A"]
    for q in ("ivm/rover2/memory/main/snapshot", "ivm/rover2/memory/probe/snapshot"):
        got = probes.once("A", "rover1.memory", "get", q)
        assert len(got["replies"]) == 1 and HOSTILE not in got["replies"][0][1], got
    assert len(own.heard("query")) == 2
    for h in hostile:
        h.sync()
        assert not h.heard("query"), f"{h.what} was asked"
        h.stop()
    own.stop()


def _refuses_b_features_and_scores(probes: Probes) -> None:
    """B's features and scores: B's own certificates read them at B's router and at the base; A's read nothing and
    publish nothing that reaches them."""
    keys = {"features": "ivm/rover2/camera/probe/features", "score": "ivm/rover2/camera/probe/score"}
    own = [probes.live("B", "rover2.memory", "sub", "ivm/rover2/camera/*/features"),
           probes.live("B", "rover2.uplink", "sub", "ivm/rover2/camera/*/score"),
           probes.live("base", "rover2.router", "sub", "ivm/rover2/camera/**")]
    theirs = [probes.live(where, identity, "sub", "ivm/rover2/camera/**")
              for where, who in A_AT.items() for identity in who]
    _publish_until_heard(probes, own, keys, "b-own-1")
    for s in theirs:
        s.sync()
        assert not s.heard("sample"), f"{s.what} heard {s.heard('sample')}"
    for key in keys.values():  # A's certificates publishing under B's keys
        assert all(got.get("done") for _, _, got in probes.each(A_AT, "put", key, HOSTILE))
    _publish_until_heard(probes, own, keys, "b-own-2")  # after every hostile put, on each link
    for s in own:
        assert set(_probed(s)) == {"b-own-1", "b-own-2"}, s.heard("sample")
    for s in [*own, *theirs]:
        s.sync()
        assert HOSTILE not in json.dumps(s.lines) and (s in own or not s.heard("sample"))
        s.stop()


def _publish_until_heard(probes: Probes, subs: list[Live], keys: dict[str, str], payload: str) -> None:
    """B's own features and score, sent again until each of B's subscribers heard them: a subscription made at
    the base reaches B's router a moment after the base's router has it."""
    def heard() -> bool:
        if all(payload in _probed(s) for s in subs):
            return True
        probes.once("B", "rover2.encoder", "put", keys["features"], payload)
        probes.once("B", "rover2.scorer", "put", keys["score"], payload)
        return False
    wait_for(heard, 180, f"B's subscribers hearing B's own {payload}")


def _probed(s: Live) -> list[str]:
    """The payloads a subscriber heard on the probe camera's keys (B's real encoder also sends status, previews)."""
    return [x["payload"] for x in s.heard("sample") if "/camera/probe/" in x["sample"]]


STATE = ("writes", "frames", "cubes_in_use", "nbytes", "refused", "cameras")  # what a reset or a write changes


def _state(probes: Probes) -> dict:
    """B's real memory's state, as B's own viewer reads it at B's router."""
    (key, text), = probes.once("B", "rover2.viewer", "get", "ivm/rover2/memory/main/state")["replies"]
    got = json.loads(text)
    return {k: got[k] for k in STATE}


def _refuses_resetting_b(probes: Probes, store: Path) -> None:
    """B's memory: B's own operator (at B's router) and the base's (at the base's) reset B's probe memory; A's
    certificates reset neither it nor B's real memory, whose state stays as it was."""
    own = probes.live("B", "rover2.memory", "serve", "ivm/rover2/memory/probe/**", "reset-done")
    assert probes.once("B", "rover2.operator", "get", "ivm/rover2/memory/probe/reset")["replies"]
    assert probes.once("base", "base.operator", "get", "ivm/rover2/memory/probe/reset")["replies"]
    assert [x["query"] for x in own.heard("query")] == ["ivm/rover2/memory/probe/reset"] * 2
    state = _state(probes)
    assert state["writes"] > 0 and state["frames"] >= 40
    events = (store / "rover2" / "events.jsonl").read_bytes()
    for memory in ("main", "probe"):
        probes.all_refused(A_AT, "get", f"ivm/rover2/memory/{memory}/reset")
    own.sync()
    assert len(own.heard("query")) == 2
    assert _state(probes) == state
    assert (store / "rover2" / "events.jsonl").read_bytes() == events
    own.stop()
