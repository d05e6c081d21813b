"""The services as users deploy them: real processes, a real router, real Zenoh on loopback.

One router process and one ``ivm up`` (encoder, memory, scorer as separate processes) stream
the bundled clip through two cameras; the test watches from its own Zenoh session.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
import zenoh

from ivm import COMMAND
from ivm.netutil import free_port
from ivm.services_cli import stop_processes
from services.memory import VisualMemory
from shared.config import ZenohSettings
from shared.keys import Keys
from shared.transport import RemoteError, get, zenoh_config
from shared.wire import CameraStatus, Event, Features, MemoryState, Score, Snapshot, decode, encode, from_json
from tests.conftest import IVM, clean_env, ivm, same_to_rounding, wait_for

CUTS = (30, 187, 242)  # scene cuts of bikes.mp4
FRAMES = 250


class Collector:
    """Scores, events and camera status as seen by an outside subscriber."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.scores: dict[str, list[Score]] = {}
        self.events: list[Event] = []
        self.status: dict[str, CameraStatus] = {}
        self.alive: dict[str, str] = {}  # token key -> "PUT" | "DELETE"
        self.lock = threading.Lock()

        def on(model, sink):
            def cb(sample: zenoh.Sample) -> None:
                with self.lock:
                    sink(from_json(sample.payload.to_bytes(), model))
            return cb

        self.subs = [
            session.declare_subscriber(keys.score("*"), on(Score, lambda m: self.scores.setdefault(m.camera, [])
                                                           .append(m))),
            session.declare_subscriber(keys.event("*"), on(Event, self.events.append)),
            session.declare_subscriber(keys.status("*"), on(CameraStatus, lambda m: self.status.__setitem__(
                m.camera, m))),
            session.liveliness().declare_subscriber(f"{keys.root}/alive/**", self._alive, history=True),
        ]

    def _alive(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.alive[str(sample.key_expr)] = str(sample.kind).rsplit(".", 1)[-1]

    def tokens(self, service: str) -> list[str]:
        with self.lock:
            return [k for k, v in self.alive.items() if f"/alive/{service}/" in k and v == "PUT"]


@pytest.fixture(scope="module")
def deployment(tmp_path_factory, bikes):
    """A router, then ``ivm up`` of the three services on two cameras; yields the handles."""
    tmp = tmp_path_factory.mktemp("deploy")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = f"test{os.getpid()}"
    cfg = {
        "robot": robot, "hub": None,
        "zenoh": {"mode": "peer", "connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
        "cameras": [{"name": "front", "source": str(bikes)}, {"name": "rear", "source": str(bikes)}],
        "memories": [{"name": "front", "cameras": ["front"], "file": str(tmp / "front.npz"), "save_every": 1},
                     {"name": "rear", "cameras": ["rear"], "file": str(tmp / "rear.npz"), "save_every": 1}],
        "scorer": {"results_dir": str(tmp / "results")},
        "settings": {"memory_size": 100, "preset": "paper"},
    }
    cfg_file = tmp / "deploy.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg))
    env = clean_env()
    router = subprocess.Popen([*IVM, "router", "-l", endpoint, "--robot", robot], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    keys = Keys(robot)
    session = zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint])))
    seen = Collector(session, keys)
    wait_for(lambda: seen.tokens("router"), 30, "the router's liveliness token", [router])
    watch = subprocess.Popen([*IVM, "watch", "rear", "--count", "20", "--json", "-e", endpoint, "--robot", robot],
                             env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the watcher's subscription at the router before the first frame: a publisher for others only matches it
    probe = session.declare_publisher(keys.score("rear"), allowed_destination=zenoh.Locality.REMOTE)
    wait_for(lambda: probe.matching_status.matching, 60, "the watcher's subscription", [watch])
    probe.undeclare()
    up = subprocess.Popen([*IVM, "up", "-c", str(cfg_file), "--run-dir", str(tmp / "run")], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        yield {"tmp": tmp, "cfg": cfg_file, "endpoint": endpoint, "robot": robot, "keys": keys, "session": session,
               "seen": seen, "up": up, "router": router, "watch": watch}
    finally:
        stop_processes([("watch", watch), ("ivm up", up), ("router", router)], 60, signal.SIGINT, "test")
        session.close()


@pytest.fixture(scope="module")
def streamed(deployment):
    """Waits until both cameras finished and every frame was scored."""
    seen, up = deployment["seen"], deployment["up"]

    def done() -> bool:
        with seen.lock:
            return all(seen.status.get(c) is not None and seen.status[c].state == "finished"
                       and len(seen.scores.get(c, [])) >= FRAMES for c in ("front", "rear"))
    wait_for(done, 400, "both cameras to be streamed and scored", [up])
    return deployment


def test_every_frame_of_both_cameras_is_scored_in_order(streamed):
    seen = streamed["seen"]
    for cam in ("front", "rear"):
        seqs = [s.seq for s in seen.scores[cam]]
        assert seqs == list(range(FRAMES)), f"{cam}: frames missing or out of order"
        assert seen.status[cam].last_seq == FRAMES - 1
        assert all(np.isfinite(s.score) and 1 <= s.rank <= s.window for s in seen.scores[cam])


def test_watch_prints_the_live_scores_of_one_camera(streamed):
    out, err = streamed["watch"].communicate(timeout=60)
    assert streamed["watch"].returncode == 0, err
    lines = [Score.model_validate_json(line) for line in out.strip().splitlines()]
    assert len(lines) == 20 and {s.camera for s in lines} == {"rear"}
    assert [s.seq for s in lines] == list(range(20))


def test_frames_after_the_scene_cuts_are_interesting(streamed):
    seen = streamed["seen"]
    for cam in ("front", "rear"):
        interesting = {s.seq for s in seen.scores[cam] if s.interesting}
        for cut in CUTS:
            assert interesting & set(range(cut, cut + 3)), f"{cam}: no interesting frame just after cut {cut}"
        assert len(interesting) < FRAMES // 4  # ... and not everything is
        assert {e.seq for e in seen.events if e.camera == cam} == interesting


def test_memory_writes_equal_frames_and_results_files(streamed):
    for name in ("front", "rear"):
        out = ivm("memory", "state", "--name", name, "-e", streamed["endpoint"], "--robot", streamed["robot"])
        assert out.returncode == 0, out.stderr
        state = MemoryState.model_validate_json(out.stdout.strip().splitlines()[-1])
        assert state.writes == state.frames == FRAMES and state.cameras == [name]
        assert (state.n, state.c, state.h, state.w) == (100, 320, 10, 10)
    # saved every second while it changes, long before any SIGTERM
    wait_for(lambda: (streamed["tmp"] / "front.npz").exists(), 20, "the periodic save")
    wait_for(lambda: VisualMemory.load(streamed["tmp"] / "front.npz").writes == FRAMES, 20, "a save of every write")
    lines = (streamed["tmp"] / "results" / "front.txt").read_text().split()
    assert [int(v) for v in lines[0::2]] == list(range(FRAMES))  # SubT results: "frame score" per line


def test_scorer_top_and_window_queries(streamed):
    session, keys = streamed["session"], streamed["keys"]
    [(key, data)] = get(session, keys.scorer("front", "top"))
    top = json.loads(data)
    assert key.endswith("/scorer/front/top") and top["frames"] == FRAMES
    assert {t["seq"] for t in top["top"][:8]} & set(range(30, 33))
    window = json.loads(get(session, keys.scorer("rear", "window"))[0][1])
    assert window["seqs"] == list(range(FRAMES - 100, FRAMES)) and len(window["scores"]) == 100
    both = get(session, keys.scorer("*", "top"), all_replies=True)
    assert sorted(k.split("/")[-2] for k, _ in both) == ["front", "rear"]


def test_garbage_and_bad_tensors_on_the_features_key_are_refused(streamed):
    session, keys = streamed["session"], streamed["keys"]

    def state() -> MemoryState:
        return from_json(get(session, keys.memory("front", "state"))[0][1], MemoryState)

    before = state()
    snap_before = get(session, keys.memory("front", "snapshot"), timeout=30)[0][1]
    nan = np.zeros((320, 10, 10), np.float32)
    nan[0, 0, 0] = np.nan
    good = encode(Features(camera="front", seq=999, capture_time=0, backbone="efficientnet-lite0"),
                  np.zeros((320, 10, 10), np.float32))
    bad = [b"garbage bytes", b"IVM\x01" + b"\xff" * 40, good[:3] + bytes([2]) + good[4:],  # protocol version 2
           encode(Features(camera="front", seq=999, capture_time=0, backbone="efficientnet-lite0"),
                  np.zeros((320, 10, 10), np.uint8)),
           encode(Features(camera="front", seq=999, capture_time=0, backbone="efficientnet-lite0"), nan),
           encode(Features(camera="front", seq=999, capture_time=0, backbone="efficientnet-lite0"),
                  np.zeros((320, 5, 10), np.float32)),
           encode(Features(camera="front", seq=999, capture_time=0, backbone="vgg16"),
                  np.zeros((320, 10, 10), np.float32)),
           encode(Features(camera="front", seq=999, capture_time=0, backbone="efficientnet-lite0"),
                  np.zeros((8, 320, 10, 10), np.float32)),  # a batch of 8 in one publication: refused as one
           encode(Features(camera="front", seq=999, capture_time=0, backbone="efficientnet-lite0"),
                  np.full((320, 10, 10), 1e20, np.float32))]  # finite, but no feature is that large
    for payload in bad:  # BLOCK: the default (DROP) may lose the fragmented 1 MB batch on a busy machine
        session.put(keys.features("front"), payload, congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: state().refused >= before.refused + len(bad), 30,
             f"the memory to refuse the {len(bad)} messages (refused before: {before.refused})")
    after = state()
    assert after.writes == before.writes and after.frames == before.frames
    snap_after = get(session, keys.memory("front", "snapshot"), timeout=30)[0][1]
    a, b = (VisualMemory.from_bytes(decode(x, Snapshot)[1].tobytes()) for x in (snap_before, snap_after))
    # the same state; only the generation of its write log may differ, had a periodic save come between
    assert a.writes == b.writes and torch.equal(a.state, b.state)
    assert {**a.metadata(), "wal": None} == {**b.metadata(), "wal": None}
    # an unknown operation and a bad query payload get an error reply, not silence
    with pytest.raises(RemoteError, match="memory"):
        get(session, keys.memory("front", "state") + "/extra")
    with pytest.raises(RemoteError, match="MemoryRequest"):
        get(session, keys.memory("front", "step"), payload=b"not a tensor")


def test_snapshot_restored_into_a_fresh_memory_service_is_identical(streamed):
    tmp, endpoint = streamed["tmp"], streamed["endpoint"]
    snap = tmp / "front.snap"
    out = ivm("memory", "snapshot", str(snap), "--name", "front", "-e", endpoint, "--robot", streamed["robot"])
    assert out.returncode == 0, out.stderr
    fresh_robot = streamed["robot"] + "b"
    cfg = yaml.safe_load(streamed["cfg"].read_text())
    cfg.update(robot=fresh_robot, memories=[{"name": "front", "file": str(tmp / "fresh" / "front.npz")}])
    (tmp / "fresh.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    fresh = subprocess.Popen([*IVM, "memory", "-c", str(tmp / "fresh.yaml")], env={**env, "IVM_SEED": "7"},
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        out = ivm("memory", "restore", str(snap), "--name", "front", "-e", endpoint, "--robot", fresh_robot)
        assert out.returncode == 0, out.stderr + (fresh.stderr.read() if fresh.poll() is not None else "")
        restored = json.loads(out.stdout)
        assert restored["writes"] == FRAMES
        keys = Keys(fresh_robot)
        again = get(streamed["session"], keys.memory("front", "snapshot"), timeout=30)[0][1]
        a = VisualMemory.from_bytes(decode(snap.read_bytes(), Snapshot)[1].tobytes())
        b = VisualMemory.from_bytes(decode(again, Snapshot)[1].tobytes())
        assert a.writes == b.writes and np.array_equal(a.state.numpy(), b.state.numpy())
    finally:
        fresh.send_signal(signal.SIGTERM)
        fresh.wait(60)


def test_read_write_step_and_learn_queries(streamed):
    from shared.wire import MemoryReply, MemoryRequest
    session, keys = streamed["session"], streamed["keys"]
    x = np.random.default_rng(0).random((2, 320, 10, 10), np.float32)

    def ask(op: str):
        data = get(session, keys.memory("rear", op), payload=encode(MemoryRequest(op=op), x), timeout=30)[0][1]
        return decode(data, MemoryReply)

    read, reading = ask("read")
    assert read.writes == FRAMES and reading.shape == (2, 320, 10, 10) and len(read.scores) == 2
    write, nothing = ask("write")
    assert write.writes == FRAMES + 2 and nothing is None
    step, _ = ask("step")
    assert step.writes == FRAMES + 4 and step.scores[0] < read.scores[0]  # seen now: less interesting
    learn, _ = ask("learn")
    assert learn.writes == FRAMES + 6
    with pytest.raises(RemoteError, match="no memory named 'nosuch'"):  # an answer, not silence
        get(session, keys.memory("nosuch", "state"), timeout=10)


def test_rates_and_reset_from_the_command_line(streamed):
    args = ["-e", streamed["endpoint"], "--robot", streamed["robot"]]
    out = ivm("memory", "rates", "--name", "rear", "--set-read-rate", "2.5", *args)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["read_rate"] == 2.5
    out = ivm("memory", "reset", "--name", "rear", *args)
    assert out.returncode == 0 and json.loads(out.stdout)["writes"] == 0
    out = ivm("memory", "rates", "--name", "rear", "--set-read-rate", "-1", *args)
    assert out.returncode != 0 and "read_rate" in out.stderr  # refused, one line
    out = ivm("memory", "state", *args)  # every memory
    names = sorted(json.loads(line)["name"] for line in out.stdout.strip().splitlines())
    assert names == ["front", "rear"]


def test_a_bounded_fuzz_run_changes_nothing_and_every_service_keeps_answering(streamed):
    """A few thousand malformed publications and queries on every key the services serve: the
    memory's snapshot is byte-identical afterwards, and the memory and the scorer still answer."""
    import random
    session, keys = streamed["session"], streamed["keys"]
    rnd = random.Random(11)

    def snapshot() -> bytes:
        return get(session, keys.memory("front", "snapshot"), timeout=30)[0][1]

    def state() -> MemoryState:  # answered by the memory's worker after every query queued there before it
        return from_json(get(session, keys.memory("front", "state"), timeout=30)[0][1], MemoryState)
    # a save still due after the earlier tests' changes starts a new write-log generation: let it come first
    wait_for(lambda: not state().unsaved, 30, "the memory's earlier changes saved", [streamed["up"]])
    before = snapshot()
    good = encode(Features(camera="front", seq=10**6, capture_time=0, backbone="efficientnet-lite0"),
                  np.zeros((320, 10, 10), np.float32))

    def junk() -> bytes:
        kind = rnd.randrange(6)
        if kind == 0:
            return rnd.randbytes(rnd.randrange(1, 300))  # never empty: an empty reset is a real reset
        if kind == 1:
            return good[:rnd.randrange(1, len(good) - 1)]  # a valid message cut short
        if kind == 2:
            return b"IVM\x01" + rnd.randbytes(rnd.randrange(0, 64))
        if kind == 3:
            return json.dumps([rnd.random() for _ in range(rnd.randrange(5))]).encode()  # JSON, not an object
        if kind == 4:
            return b"[" * rnd.randrange(1000, 100_000)
        return b'{"v": 1, "kind": ' + rnd.randbytes(rnd.randrange(1, 40))
    puts = [keys.features("front"), keys.features("rear"), keys.raw("front"), keys.image("front")]
    ops = ["read", "write", "step", "learn", "state", "snapshot", "restore", "reset", "rates", "recent", "nosuch"]
    for i in range(2400):
        if i % 3:
            session.put(rnd.choice(puts), junk())
        else:
            key = rnd.choice([f"{keys.root}/memory/front/{rnd.choice(ops)}", f"{keys.root}/memory/*/{rnd.choice(ops)}",
                              f"{keys.root}/scorer/front/{rnd.choice(['top', 'window', 'x'])}"])
            for _ in session.get(key, payload=junk(), timeout=2):
                pass  # any answer, or an error reply
    # a change would be in the snapshot, or waiting for the save that starts a new generation: neither
    assert not state().unsaved, "the fuzz left a change for the memory to save"
    after = snapshot()
    if after != before:  # say what differs
        import io
        ma = np.load(io.BytesIO(decode(before, Snapshot)[1].tobytes()))
        mb = np.load(io.BytesIO(decode(after, Snapshot)[1].tobytes()))
        diff = {k: (bytes(ma[k]).decode(), bytes(mb[k]).decode()) if k == "meta" else "differs"
                for k in ma.files if not np.array_equal(ma[k], mb[k])}
        raise AssertionError(f"the fuzz changed the memory: {diff}")
    assert json.loads(get(session, keys.scorer("front", "top"))[0][1])["frames"] == FRAMES
    assert from_json(get(session, keys.memory("rear", "state"))[0][1], MemoryState).refused > 0  # it answers


def test_large_refused_payloads_leave_no_memory_behind(streamed):
    """40 MB publications on the memory's and the scorer's keys are refused (the memory before copying
    them, the scorer's transport before allocating them); neither service's RSS stays up."""
    from ivm.bench.pipeline import _rss_mb, _service_pids
    session, keys = streamed["session"], streamed["keys"]
    pids = _service_pids(streamed["tmp"] / "run")
    before = {svc: _rss_mb(pids[svc]) for svc in ("memory", "scorer")}
    refused = from_json(get(session, keys.memory("front", "state"))[0][1], MemoryState).refused
    big = b"IVM\x01" + b"\x00" * (40 << 20)
    for key in (keys.features("front"), keys.raw("front")):
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for _ in range(4):
            pub.put(big)
        pub.undeclare()
    wait_for(lambda: from_json(get(session, keys.memory("front", "state"))[0][1], MemoryState).refused
             >= refused + 4, 60, "the memory to refuse the large publications", [streamed["up"]])
    # the scorer's transport drops them unseen: a small bad publication after them, refused in its log, shows the
    # scorer has come past them
    session.put(keys.raw("probe"), b"not a raw score", congestion_control=zenoh.CongestionControl.BLOCK)
    scorer_log = streamed["tmp"] / "run" / "scorer.log"
    wait_for(lambda: f"refused a publication on {keys.raw('probe')}" in scorer_log.read_text(), 60,
             "the scorer to refuse the small publication after the large ones", [streamed["up"]])
    for svc, mb in before.items():  # what they took for the refused payloads given back
        wait_for(lambda svc=svc, mb=mb: _rss_mb(pids[svc]) < mb + 25, 30,
                 f"{svc}'s RSS back under {mb + 25:.0f} MB ({mb:.0f} MB before the large publications)")
    assert json.loads(get(session, keys.scorer("front", "top"))[0][1])["frames"] == FRAMES  # still answering


def test_a_killed_service_is_restarted_until_the_limit_then_up_stops_the_rest(streamed):
    seen, up = streamed["seen"], streamed["up"]
    others = (seen.tokens("encoder"), seen.tokens("memory"))
    pids = []
    for k in range(6):  # ivm up restarts it 5 times (back-off 0.5 s .. 8 s), then gives up
        wait_for(lambda: len(seen.tokens("scorer")) == 1, 60, f"scorer number {k + 1}", [up])
        [token] = seen.tokens("scorer")
        pids.append(int(token.rsplit("-", 1)[-1]))
        os.kill(pids[-1], signal.SIGKILL)
        wait_for(lambda t=token: t not in seen.tokens("scorer"), 10, "the killed scorer's token to disappear")
        if k == 0:
            assert up.poll() is None and (seen.tokens("encoder"), seen.tokens("memory")) == others  # the rest runs on
    assert len(set(pids)) == 6  # a new process each time
    assert up.wait(90) == 1  # past the limit: ivm up stopped the others and failed
    wait_for(lambda: not seen.tokens("encoder") and not seen.tokens("memory"), 30, "the other tokens to go")
    assert seen.tokens("router")  # the router was not ivm up's
    out = up.stdout.read()
    assert "scorer exited" in out and out.count("scorer restarted") == 5 and "restarts in 60s already" in out
    first = next(line for line in out.splitlines() if "scorer restarted" in line)
    assert first.endswith("(in the standby process)"), first  # the imports done ahead; the next ones afresh
    assert Path(streamed["tmp"] / "front.npz").exists()  # saved on SIGTERM
    saved = VisualMemory.load(streamed["tmp"] / "front.npz")
    assert saved.writes == FRAMES


def test_the_standby_becomes_the_service_it_is_given_at_normal_priority_and_logs_to_its_log(tmp_path, monkeypatch):
    """``ivm up``'s standby: it imports at idle priority, then runs the command it is handed as that process (its
    output in the service's log, its exit code the service's); the next one comes only after the delay."""
    from ivm.standby import Standby, idle_allowed
    for k in [k for k in os.environ if k.startswith("IVM_")]:  # the standby passes ivm up's environment on
        monkeypatch.delenv(k)
    sb = Standby(tmp_path, delay=5.0)
    sb.ready_at = 0.0
    sb.tick(1.0)
    first = sb.proc
    assert first is not None
    if idle_allowed():  # root here and in CI: the imports run at idle priority
        wait_for(lambda: os.sched_getscheduler(first.pid) == os.SCHED_IDLE, 30, "the standby at idle priority")
    assert sb.take(["/bin/true"], tmp_path / "x.log", 1.5) is None and sb.proc is first  # not an ivm command
    proc = sb.take([*COMMAND, "settings", "--markdown"], tmp_path / "svc.log", 2.0)
    assert proc is first and sb.proc is None and sb.taken == 1
    tids = os.listdir(f"/proc/{proc.pid}/task")
    assert all(os.sched_getscheduler(int(t)) == os.SCHED_OTHER for t in tids)  # a service now: normal priority
    assert proc.wait(120) == 0
    assert "| `patch_memory_size` |" in (tmp_path / "svc.log").read_text()
    sb.tick(6.0)
    assert sb.proc is None  # the next standby only after the delay (the restart has the cores first)
    sb.tick(7.0)
    assert sb.proc is not None and sb.proc.pid != first.pid
    bad = sb.take([*COMMAND, "memory", "-c", str(tmp_path / "missing.yaml")],
                  tmp_path / "mem.log", 8.0)
    assert bad is not None and bad.wait(120) == 2  # the service's own exit code and one-line error
    assert "missing.yaml: cannot read" in (tmp_path / "mem.log").read_text()
    sb.tick(20.0)
    dead = sb.proc
    dead.kill()
    dead.wait()
    assert sb.take([*COMMAND, "settings"], tmp_path / "y.log", 21.0) is None  # died: not used
    sb.ready_at = 0.0
    sb.tick(22.0)
    sb.stop()
    assert sb.proc is None and (tmp_path / "standby.log").exists()


def test_encoder_reads_a_zenoh_image_topic_and_reopens_a_camera_that_appears_late(tmp_path, bikes):
    """`ivm encoder` alone: a camera on a Zenoh key (framed RGB and JPEG), and a folder that is
    missing at start (dropped, retried with back-off, then streamed); garbage images are refused."""
    import cv2
    port = free_port()
    robot = f"enc{os.getpid()}"
    keys = Keys(robot)
    late = tmp_path / "late"
    cfg = {"robot": robot, "hub": None, "zenoh": {"connect": [f"tcp/127.0.0.1:{port}"]},
           "cameras": [{"name": "topic", "source": f"zenoh/{keys.image('topic')}"},
                       {"name": "late", "source": str(late)}],
           "settings": {"input_size": 64}}  # the local default: patch descriptors and motion codes
    (tmp_path / "enc.yaml").write_text(yaml.safe_dump(cfg))
    got: dict[str, list[tuple[int, tuple]]] = {"topic": [], "late": []}
    conf = zenoh_config(ZenohSettings(connect=[], listen=[f"tcp/127.0.0.1:{port}"]))
    env = clean_env()
    with zenoh.open(conf) as session:
        def on_features(sample: zenoh.Sample) -> None:
            msg, arr = decode(sample.payload.to_bytes(), Features)
            got[msg.camera].append((msg.seq, arr.shape))
        sub = session.declare_subscriber(keys.features("*"), on_features)
        statuses: list[tuple[str, str, str]] = []  # (camera, state, message): a drop's message says the retry's delay
        st = session.declare_subscriber(keys.status("*"), lambda s: statuses.append(
            (lambda m: (m.camera, m.state, m.message))(from_json(s.payload.to_bytes(), CameraStatus))))

        def retries() -> list[str]:  # each drop's delay once (a status is published again while its counters change)
            said = [m.split("retrying in ")[1] for c, _, m in list(statuses) if c == "late" and "retrying in " in m]
            return [d for i, d in enumerate(said) if i == 0 or d != said[i - 1]]
        enc = subprocess.Popen([*IVM, "encoder", "-c", str(tmp_path / "enc.yaml")], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: len(retries()) >= 3, 60, "three retries of the missing camera", [enc])
            assert retries()[:3] == ["0.5s", "1.0s", "2.0s"], retries()  # the back-off doubles from 0.5 s
            cap = cv2.VideoCapture(str(bikes))
            frames = [cap.read()[1] for _ in range(3)]
            cap.release()
            from shared.wire import Image

            def publish(payload: bytes, expect: bool = True) -> None:
                n = len(got["topic"])
                # BLOCK: a whole frame, which the default DROP may lose on a busy machine
                session.put(keys.image("topic"), payload, congestion_control=zenoh.CongestionControl.BLOCK)
                if expect:
                    wait_for(lambda: len(got["topic"]) > n, 30, "a topic image's features", [enc])

            # the topic camera is served while the other one is down
            publish(encode(Image(seq=5), cv2.cvtColor(frames[0], cv2.COLOR_BGR2RGB)))
            publish(b"garbage", expect=False)
            assert not got["late"]
            staging = tmp_path / "staging"  # the folder appears whole (a retry must not open it half-written)
            staging.mkdir()
            for i, f in enumerate(frames):
                cv2.imwrite(str(staging / f"{i:03d}.png"), f)
            staging.rename(late)
            wait_for(lambda: len(got["late"]) == 3, 60, "the late camera's frames", [enc])
            publish(cv2.imencode(".jpg", frames[1])[1].tobytes())
        finally:
            enc.send_signal(signal.SIGTERM)
            err = enc.communicate(timeout=60)[1]
        sub.undeclare()
        st.undeclare()
    assert [s for s, _ in got["late"]] == [0, 1, 2] and got["late"][0][1] == (232 + 12, 4, 4)
    assert [s for s, _ in got["topic"]][0] == 5 and len(got["topic"]) == 2
    assert ("late", "finished") in [(c, s) for c, s, _ in statuses] and "not a decodable image" in err


def raw_score(seq: int):
    """The memory's raw score of frame ``seq`` of camera "cam", as the test playing the memory sends it."""
    from shared.wire import RawScore
    return RawScore(camera="cam", seq=seq, capture_time=time.time(), memory="test", raw=0.5, cubes=[0.5],
                    writes=seq + 1)


class FakeMemory:
    """The test as the memory of one encoder process: it takes the features of camera ``cam`` (a
    folder of ``frames`` real frames), says where the stream stands, and publishes raw scores
    when told to (``score``).  ``got``: (seq, arrival); ``status``: the camera's statuses; ``lines``: the
    encoder's log lines as they come (``said``); ``err``: its whole stderr once stopped."""

    def __init__(self, tmp_path: Path, bikes: Path, frames: int, **camera) -> None:
        import cv2
        self.tmp, self.port, self.robot = tmp_path, free_port(), f"flow{os.getpid()}"
        self.keys = Keys(self.robot)
        folder = tmp_path / "frames"
        folder.mkdir()
        cap = cv2.VideoCapture(str(bikes))
        for i in range(frames):
            cv2.imwrite(str(folder / f"{i:03d}.png"), cap.read()[1])
        cap.release()
        self.camera = {"name": "cam", "source": str(folder), **camera}
        self.got: list[tuple[int, float]] = []
        self.status: list[CameraStatus] = []
        self.lines: list[str] = []
        self.err = ""

    def said(self, text: str) -> bool:
        """Whether a line of the encoder's log so far says ``text``."""
        return any(text in line for line in list(self.lines))

    def since(self, t: float) -> int:
        return sum(1 for _, at in self.got if at > t)

    def score(self, seq: int) -> None:
        from shared.wire import to_json
        self.raw.put(to_json(raw_score(seq)))

    @contextlib.contextmanager
    def running(self, encoder: dict):
        from shared.wire import StreamPositions, to_json
        keys = self.keys
        cfg = {"robot": self.robot, "hub": None, "zenoh": {"connect": [f"tcp/127.0.0.1:{self.port}"]},
               "cameras": [self.camera], "settings": {"input_size": 64}, "encoder": encoder}
        (self.tmp / "enc.yaml").write_text(yaml.safe_dump(cfg))
        env = clean_env()
        with zenoh.open(zenoh_config(ZenohSettings(connect=[], listen=[f"tcp/127.0.0.1:{self.port}"]))) as session:
            decls = [
                session.declare_subscriber(keys.features("cam"), lambda s: self.got.append(
                    (decode(s.payload.to_bytes(), Features)[0].seq, time.monotonic()))),
                session.declare_queryable(keys.last("test", "cam"), lambda q: q.reply(
                    keys.last("test", "cam"), to_json(StreamPositions(memory="test")))),
                session.declare_subscriber(keys.status("cam"), lambda s: self.status.append(
                    from_json(s.payload.to_bytes(), CameraStatus)))]
            self.raw = session.declare_publisher(keys.raw("cam"))
            self.enc = subprocess.Popen([*IVM, "encoder", "-c", str(self.tmp / "enc.yaml")], env=env,
                                        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            reader = threading.Thread(target=lambda: self.lines.extend(self.enc.stderr), daemon=True)
            reader.start()
            try:
                yield self
            finally:
                self.enc.send_signal(signal.SIGTERM)
                self.enc.wait(60)
                reader.join(30)
                self.err = "".join(self.lines)
                for x in (*decls, self.raw):
                    x.undeclare()

    def wait(self, n: int, timeout: float, what: str) -> None:
        wait_for(lambda: len(self.got) >= n, timeout, what, [self.enc])


def test_encoder_keeps_at_most_in_flight_frames_unscored(tmp_path, bikes):
    """Flow control, with the test as the memory: a file camera sends 2 frames, then one more per raw
    score seen; a forged score of a frame never sent releases nothing.  (The ack timeout, on a clock the test
    moves: test_encoder_core.py.)"""
    m = FakeMemory(tmp_path, bikes, 8)
    with m.running({"in_flight": 2, "ack_timeout": 60.0}):
        m.wait(2, 60, "the first two frames")
        m.score(10**6)  # a score for a frame never sent: it releases nothing ...
        m.score(0)  # ... and this one, behind it on the same publisher, releases one frame
        m.wait(3, 60, "one more frame per score")
        m.score(2)  # scores 1 and 2 at once: frames 3 and 4
        m.wait(5, 60, "two more frames")
    final = m.status[-1]  # the final counters, published as the encoder stopped
    # sent: the 2 in flight and one per frame scored (0, 1, 2), plus one per frame the ack timeout gave up on (none
    # unless this machine took a minute); had the forged score counted, every frame would have gone
    assert [s for s, _ in m.got] == list(range(len(m.got))), m.got
    assert 5 <= len(m.got) <= 5 + final.unscored_frames, (len(m.got), final)
    assert not m.said("flow control off")  # scores did come back: the flow control stayed on


def test_flow_control_is_off_while_no_score_comes_back_and_on_again_when_one_does(tmp_path, bikes):
    """A subscriber of the features that is not a memory (no raw scores): after ack_timeout the encoder sends
    freely; the first raw score turns the limit back on, and a memory that goes quiet then slows the stream but
    never stops it (its frames stop counting after ack_timeout).  (How many frames pass in each phase, on a clock
    the test moves: test_encoder_core.py.)"""
    m = FakeMemory(tmp_path, bikes, 20, loop=True)
    with m.running({"in_flight": 2, "ack_timeout": 1.0}):
        m.wait(12, 120, "frames sent freely once no score came back")  # 2 in flight at most, had the limit held
        assert m.said("no raw score came back on") and m.said("flow control off until one does"), m.lines
        m.score(m.got[-1][0])
        wait_for(lambda: m.said("raw scores come back; flow control on"), 60, "the limit on again", [m.enc])
        n = len(m.got)
        m.wait(n + 4, 120, "frames after the ack timeout while the memory is quiet")
    assert m.err.count("flow control off") == 1, m.err[-2000:]  # on again for good: a quiet memory only slows it
    assert m.status[-1].unscored_frames >= 2, m.status[-1]  # the quiet memory's frames, counted


def test_ip_camera_keeps_the_newest_frame_and_is_reopened_after_it_drops(tmp_path, bikes):
    """An MJPEG-over-HTTP camera faster than the encoder: frames are dropped, not queued (seq
    gaps, counted); the camera server dies and comes back: the encoder reopens it by itself."""
    port, zport = free_port(), free_port()
    robot = f"ip{os.getpid()}"
    keys = Keys(robot)
    server_cmd = [sys.executable, str(Path(__file__).parent / "tools" / "mjpeg_server.py"), str(port), str(bikes)]
    cfg = {"robot": robot, "hub": None, "zenoh": {"connect": [f"tcp/127.0.0.1:{zport}"]},
           "cameras": [{"name": "ipcam", "source": f"http://127.0.0.1:{port}/video.mjpg"}],
           "settings": {"preset": "paper"}}
    (tmp_path / "ip.yaml").write_text(yaml.safe_dump(cfg))
    seqs: list[int] = []
    statuses: list[CameraStatus] = []
    env = clean_env()
    with zenoh.open(zenoh_config(ZenohSettings(connect=[], listen=[f"tcp/127.0.0.1:{zport}"]))) as session:
        sub = session.declare_subscriber(keys.features("ipcam"), lambda s: seqs.append(
            decode(s.payload.to_bytes(), Features)[0].seq))
        st = session.declare_subscriber(keys.status("ipcam"), lambda s: statuses.append(
            from_json(s.payload.to_bytes(), CameraStatus)))
        server = subprocess.Popen(server_cmd, env=env)
        enc = subprocess.Popen([*IVM, "encoder", "-c", str(tmp_path / "ip.yaml")], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_for(lambda: len(seqs) >= 30, 90, "30 frames from the IP camera", [enc])
            server.kill()
            server.wait()
            wait_for(lambda: any(s.state == "dropped" and s.frames for s in statuses), 30, "the drop", [enc])
            before = len(seqs)
            server = subprocess.Popen(server_cmd, env=env)
            wait_for(lambda: len(seqs) >= before + 10, 60, "frames after the camera came back", [enc])
        finally:
            for p in (enc, server):
                p.terminate()
                p.wait(30)
        sub.undeclare()
        st.undeclare()
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False)), "frames out of order"
    assert max(b - a for a, b in zip(seqs, seqs[1:], strict=False)) > 1, "no frame was dropped: frames queued"
    assert [s.state for s in statuses].count("open") >= 2  # opened, dropped, opened again


def test_up_starts_a_router_when_asked_and_stops_everything_on_ctrl_c(tmp_path):
    port = free_port()
    robot = f"stop{os.getpid()}"
    cfg = {"robot": robot, "hub": None, "router": [f"tcp/127.0.0.1:{port}"],
           "zenoh": {"connect": [f"tcp/127.0.0.1:{port}"]}, "services": ["scorer"]}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    up = subprocess.Popen([*IVM, "up", "-c", str(tmp_path / "s.yaml"), "--run-dir", str(tmp_path / "run")], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    for line in up.stdout:
        lines.append(line)
        if "all running" in line:
            break
    assert any("all running" in line for line in lines), "".join(lines)
    log = (tmp_path / "run" / "scorer.log")
    up.send_signal(signal.SIGINT)
    out = up.communicate(timeout=60)[0]
    assert up.returncode == 0, out
    assert "stopping scorer, router" in out  # the router it started goes last
    assert "stopped" in log.read_text()  # the scorer ended through SIGTERM
    assert "routing on" in (tmp_path / "run" / "router.log").read_text()


def test_a_port_in_use_is_one_clear_line(tmp_path):
    port = free_port()
    env = clean_env()
    first = subprocess.Popen([*IVM, "router", "-l", f"tcp/127.0.0.1:{port}"], env=env, stderr=subprocess.PIPE,
                             text=True)
    try:
        assert "routing on" in first.stderr.readline()
        out = ivm("router", "-l", f"tcp/127.0.0.1:{port}")
        assert out.returncode == 1
        [line] = out.stderr.strip().splitlines()
        assert "cannot open the Zenoh session" in line and "in use" in line
    finally:
        first.terminate()
        first.wait(30)


def test_a_service_waiting_for_its_router_stops_at_once_on_sigterm(tmp_path):
    """A service waits up to 30 s for its router at start (inside zenoh.open); SIGTERM meanwhile stops it at once,
    with one line and exit code 0, as ``ivm up`` and systemd expect.  Its "router" here accepts the connection and
    never answers: once it is accepted, the service is inside zenoh.open, waiting for the handshake."""
    import socket
    listener = socket.create_server(("127.0.0.1", 0))
    listener.setblocking(False)
    port, accepted = listener.getsockname()[1], []

    def connected() -> bool:
        with contextlib.suppress(BlockingIOError):
            accepted.append(listener.accept()[0])
        return bool(accepted)
    cfg = {"robot": f"wait{os.getpid()}", "hub": None, "router": [f"tcp/127.0.0.1:{port}"],
           "zenoh": {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], "listen": []},
           "settings": {"preset": "paper", "memory_size": 10}}
    (tmp_path / "w.yaml").write_text(yaml.safe_dump(cfg))
    mem = subprocess.Popen([*IVM, "memory", "-c", str(tmp_path / "w.yaml")], env=clean_env(), stderr=subprocess.PIPE,
                           text=True)
    try:
        assert "memory main:" in mem.stderr.readline()  # its memory is built: next, the session
        wait_for(connected, 60, "the memory's connection to its router", [mem])
        assert mem.poll() is None
        mem.send_signal(signal.SIGTERM)
        err = mem.communicate(timeout=10)[1]  # not the 30 s of the connect timeout
        assert mem.returncode == 0 and err.strip() == "ivm memory: memory: stopped while waiting for the router", err
    finally:
        if mem.poll() is None:
            mem.kill()
        for c in (*accepted, listener):
            c.close()


def test_up_with_the_local_default_publishes_scores_with_their_maps(tmp_path, bikes):
    """The default preset through the three processes: every frame scored with its novelty map,
    the cut in the first 80 frames of bikes.mp4 flagged by event, the memory's writes counted."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = f"local{os.getpid()}"
    cfg = {"robot": robot, "hub": None, "zenoh": {"mode": "peer", "connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
           "cameras": [{"name": "cam", "source": str(bikes), "limit": 80}],
           "scorer": {"results_dir": str(tmp_path / "results")}}
    (tmp_path / "l.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    router = subprocess.Popen([*IVM, "router", "-l", endpoint, "--robot", robot], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        conf = zenoh_config(ZenohSettings(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))
        with zenoh.open(conf) as session:
            keys = Keys(robot)
            seen = Collector(session, keys)
            # the router's token, answered after the subscriptions declared before it: the router has them
            wait_for(lambda: seen.tokens("router"), 30, "the router's liveliness token", [router])
            up = subprocess.run([*IVM, "up", "-c", str(tmp_path / "l.yaml"), "--exit-when-done",
                                 "--run-dir", str(tmp_path / "run")], env=env, capture_output=True, text=True,
                                timeout=400)
            assert up.returncode == 0, up.stdout + up.stderr
            wait_for(lambda: len(seen.scores.get("cam", [])) == 80, 30, "every score")
    finally:
        router.terminate()
        router.wait(30)
    scores = seen.scores["cam"]
    assert [s.seq for s in scores] == list(range(80))
    assert all(s.map is not None and len(s.map) == 20 and len(s.map[0]) == 20 for s in scores)
    flagged = [s.seq for s in scores if s.interesting]
    assert any(30 <= f <= 33 for f in flagged), flagged  # the scene cut near frame 30
    assert len(flagged) < 80 // 5
    assert len((tmp_path / "results" / "cam.txt").read_text().splitlines()) == 80


def test_kill_9_of_the_memory_loses_no_reported_write(tmp_path):
    """The memory service killed at random moments while frames stream in: after each restart
    it holds every write it had reported (a published raw score), and its state is that of an
    uninterrupted memory over the same frames."""
    import random

    from services.memory.node import MemoryNode
    from shared.config import IvmConfig, MemorySettings
    from shared.wire import RawScore
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = f"wal{os.getpid()}"
    # float64: the replay is exact, so the states agree to float64 rounding; in float32, 30 chained writes round
    # differently on different CPUs (1.07e-4 of the state's maximum on an AMD Zen 3, against the 1e-4 allowed)
    settings = {"preset": "paper", "memory_size": 50, "state_dtype": "float64"}
    cfg = {"robot": robot, "hub": None, "zenoh": {"connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
           "services": ["memory"], "memories": [{"name": "m", "file": str(tmp_path / "m.npz"), "save_every": 2}],
           "settings": settings}
    (tmp_path / "m.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    router = subprocess.Popen([*IVM, "router", "-l", endpoint, "--robot", robot], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    keys = Keys(robot)
    rng = np.random.default_rng(7)
    frames = [rng.random((320, 10, 10), np.float32) for _ in range(60)]
    reported: list[int] = []
    lock = threading.Lock()

    def on_raw(sample: zenoh.Sample) -> None:
        with lock:
            reported.append(from_json(sample.payload.to_bytes(), RawScore).writes)

    def start() -> subprocess.Popen:
        return subprocess.Popen([*IVM, "memory", "-c", str(tmp_path / "m.yaml")], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def writes(session) -> int:
        return from_json(get(session, keys.memory("m", "state"), timeout=20)[0][1], MemoryState).writes

    random.seed(1)
    mem = None
    try:
        with zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))) as session:
            sub = session.declare_subscriber(keys.raw("*"), on_raw)
            mem, sent = start(), 0
            for _ in range(3):  # three kills, at random moments of the stream
                wait_for(lambda m=mem: _alive(session, keys, m.pid), 60, "the memory service", [mem])
                for _ in range(random.randint(5, 15)):
                    session.put(keys.features("c"), encode(Features(camera="c", seq=sent, capture_time=0.0,
                                                                    backbone="efficientnet-lite0"), frames[sent]))
                    sent += 1
                    time.sleep(random.uniform(0.0, 0.08))  # the fault itself: frames at a random pace ...
                time.sleep(random.uniform(0.0, 0.5))  # ... and the kill at a random moment; nothing waits on them
                mem.kill()  # SIGKILL
                mem.wait(30)
                with lock:
                    last = max(reported, default=0)
                mem = start()
                wait_for(lambda m=mem: _alive(session, keys, m.pid), 60, "the restarted memory service", [mem])
                got = writes(session)
                assert got >= last, f"reported {last} writes before kill -9, {got} after the restart"
                # frames sent in the moment of the kill, not yet taken (nor reported), may be gone with the process:
                # the stream goes on from what the memory holds, so that the twin below steps the same frames
                sent = got
            # the same frames through a memory that never stopped
            twin = MemoryNode(MemorySettings(name="t"), IvmConfig(**settings), 320, (10, 10),
                              backbone="efficientnet-lite0")
            for seq in range(writes(session)):
                twin.online([(Features(camera="c", seq=seq, capture_time=0.0, backbone="efficientnet-lite0"),
                              torch.from_numpy(frames[seq][None]))])
            snap = get(session, keys.memory("m", "snapshot"), timeout=30)[0][1]
            _, body = decode(snap, Snapshot)
            restored = VisualMemory.from_bytes(body.tobytes(), dtype=torch.float64)
            assert same_to_rounding(restored.state, twin.memory.state, 1e-9) and restored.writes == twin.memory.writes
            sub.undeclare()
            mem.terminate()
            mem.wait(60)
    finally:
        if mem is not None and mem.poll() is None:  # a failed assertion leaves no memory process behind
            mem.kill()
            mem.wait(30)
        router.terminate()
        router.wait(30)


def _alive(session, keys, pid: int) -> bool:
    """The memory process ``pid`` is up (its own token: a killed one's may linger until its lease ends)."""
    replies = list(session.liveliness().get(f"{keys.root}/alive/memory/**", timeout=2))
    return any(r.ok is not None and str(r.ok.key_expr).endswith(f"-{pid}") for r in replies)


def _lines(path: Path) -> list[str]:
    return path.read_text().splitlines() if path.exists() else []


def test_a_restarted_scorer_recovers_its_window_and_misses_no_frame(tmp_path, bikes):
    """kill -9 of the scorer in the middle of a stream under ivm up: it is restarted, takes its
    windows and the frames scored while it was down from the memory, and its results file has
    every frame exactly once, in order."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot = f"rec{os.getpid()}"
    results = tmp_path / "results"
    cfg = {"robot": robot, "hub": None, "zenoh": {"mode": "peer", "connect": [endpoint], "listen": ["tcp/127.0.0.1:0"]},
           "cameras": [{"name": "cam", "source": str(bikes), "limit": 120}],
           "scorer": {"results_dir": str(results)}, "settings": {"preset": "paper", "memory_size": 100}}
    (tmp_path / "r.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    router = subprocess.Popen([*IVM, "router", "-l", endpoint, "--robot", robot], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint], listen=["tcp/127.0.0.1:0"]))) as session:
            seen = Collector(session, Keys(robot))
            up = subprocess.Popen([*IVM, "up", "-c", str(tmp_path / "r.yaml"), "--exit-when-done",
                                   "--run-dir", str(tmp_path / "run")], env=env, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True)
            wait_for(lambda: len(_lines(results / "cam.txt")) >= 40, 300, "40 frames scored", [up])
            [token] = seen.tokens("scorer")
            os.kill(int(token.rsplit("-", 1)[-1]), signal.SIGKILL)
            out = up.communicate(timeout=400)[0]
            assert up.returncode == 0, out
    finally:
        router.terminate()
        router.wait(30)
    assert "scorer restarted" in out
    assert [int(line.split()[0]) for line in _lines(results / "cam.txt")] == list(range(120))  # none missed or twice
    assert "recovered" in (tmp_path / "run" / "scorer.log").read_text()


def test_after_a_cut_the_scorer_ranks_the_unheard_frames_before_a_live_one_that_came_first(tmp_path):
    """A memory reappears (a router restart): frames 5, 6 were scored while the scorer could not
    hear them, and frame 7 comes live before the memory has answered for its recent scores.  The
    scorer (a real process; the test is the memory) holds 7 until 5 and 6 are ranked: its results
    have every frame once, in order."""
    from shared.wire import RawScore, RecentScores, to_json
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    robot, keys, results = f"cut{os.getpid()}", Keys(f"cut{os.getpid()}"), tmp_path / "results"
    scored: list[RawScore] = []  # what the memory scored: its recent scores
    slow, asked, release = threading.Event(), threading.Event(), threading.Event()

    def raw(seq: int) -> RawScore:
        scored.append(raw_score(seq))
        return scored[-1]

    def recent(q: zenoh.Query) -> None:
        if slow.is_set():  # the memory busy, or the query slow across the new route: the answer held until the
            asked.set()  # test has published a live frame (on the same link, so the scorer has it first)
            release.wait(60)
        q.reply(keys.memory("test", "recent"), to_json(RecentScores(memory="test", scores=list(scored))))

    cfg = {"robot": robot, "hub": None, "zenoh": {"connect": [endpoint]}, "cameras": [{"name": "cam", "source": "0"}],
           "scorer": {"results_dir": str(results)}}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    with zenoh.open(zenoh_config(ZenohSettings(connect=[], listen=[endpoint]))) as session:
        qbl = session.declare_queryable(keys.memory("test", "recent"), recent)
        pub = session.declare_publisher(keys.raw("cam"))
        token = session.liveliness().declare_token(keys.alive("memory", "test"))
        scorer = subprocess.Popen([*IVM, "scorer", "-c", str(tmp_path / "s.yaml")], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            wait_for(lambda: pub.matching_status.matching, 60, "the scorer subscribed", [scorer])
            for seq in range(5):
                pub.put(to_json(raw(seq)))
            wait_for(lambda: len(_lines(results / "cam.txt")) == 5, 30, "frames 0-4 ranked", [scorer])
            token.undeclare()  # the cut: the memory unheard
            raw(5), raw(6)
            slow.set()
            token = session.liveliness().declare_token(keys.alive("memory", "test"))  # back
            wait_for(asked.is_set, 30, "the scorer's query for the recent scores, the memory back", [scorer])
            pub.put(to_json(raw(7)))  # a live frame, while the scorer's query for the recent scores waits
            release.set()
            wait_for(lambda: len(_lines(results / "cam.txt")) >= 8, 30, "frames 5-7 ranked", [scorer])
        finally:
            release.set()
            scorer.send_signal(signal.SIGTERM)
            err = scorer.communicate(timeout=60)[1]
            token.undeclare()
            qbl.undeclare()
            pub.undeclare()
    assert [int(line.split()[0]) for line in _lines(results / "cam.txt")] == list(range(8)), err
    assert "caught up 3 frames" in err  # 5, 6, then 7


def test_bench_pipeline_measures_two_cameras_through_the_services():
    out = ivm("bench", "pipeline", "--cameras", "2", "--seconds", "6", "--warmup", "3", "--json", "--preset", "paper",
              "--memory-size", "50", timeout=400)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert sorted(res["per_camera"]) == ["cam0", "cam1"]
    for cam in res["per_camera"].values():  # both cameras scored all along, latencies measured and ordered
        assert cam["frames"] > 3 and 0 < cam["latency_ms"]["p50"] <= cam["latency_ms"]["p99"]
    assert sorted(res["rss"]) == ["encoder", "memory", "scorer"] and res["total_fps"] > 0


def test_bench_restart_kills_the_memory_under_ivm_up_each_way_and_no_write_is_lost():
    out = ivm("bench", "restart", "--kills", "1", "--interval", "3", "--json", "--preset", "paper", "--memory-size",
              "50", timeout=400)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res["settings"] == {"preset": "paper", "memory_size": 50}
    for way in ("standby", "no_standby"):  # each way: killed once, back with every write (how fast: the bench's)
        [kill] = res[way]["kills"]
        assert kill["writes_before"] > 0 and kill["writes_after"] == kill["writes_before"], res
        assert kill["backoff_s"] == 0.5, res  # the first restart's back-off, as ivm up said it
        assert res[way]["lost_writes"] == 0
    assert "standby:" in out.stderr and "no standby:" in out.stderr


def _lines_until(proc: subprocess.Popen, needle: str, what: str, into: list[str]) -> str:
    """Read ``proc``'s output into ``into`` up to the line holding ``needle`` (AssertionError if it ends first)."""
    for line in proc.stdout:
        into.append(line)
        if needle in line:
            return line
    raise AssertionError(f"{what} ended before '{needle}': {''.join(into)[-3000:]}")


def test_ivm_up_and_ivm_watch_say_a_camera_it_cannot_open_at_once_and_when_it_streams_again(tmp_path, bikes):
    """A camera whose file is not there: ``ivm up`` says so on its terminal in one line as soon as the encoder
    tried (not 90 s later in encoder.log), ``ivm watch`` says it too, and once the file appears both say the
    camera streams again; the run then ends as usual."""
    import shutil
    hub = free_port()
    clip = tmp_path / "later.mp4"  # not there yet
    cfg = {"robot": f"late{os.getpid()}", "hub": [f"tcp/127.0.0.1:{hub}"],
           "zenoh": {"connect": [f"tcp/127.0.0.1:{hub}"], "listen": ["tcp/127.0.0.1:0"], "multicast_scouting": False},
           "cameras": [{"name": "front", "source": str(clip), "limit": 12}], "settings": {"input_size": 64}}
    (tmp_path / "late.yaml").write_text(yaml.safe_dump(cfg))
    env = clean_env()
    up = subprocess.Popen([*IVM, "up", "-c", str(tmp_path / "late.yaml"), "--exit-when-done", "--run-dir",
                           str(tmp_path / "run")], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    watch = None
    try:
        out: list[str] = []
        said = _lines_until(up, "camera front: not streaming", "ivm up", out)
        assert said.startswith("ivm up: camera front: not streaming: source ") and "no such file" in said, said
        assert said.rstrip().endswith("(retrying)") and "Traceback" not in "".join(out)
        watch = subprocess.Popen([*IVM, "watch", "-e", f"tcp/127.0.0.1:{hub}", "--robot", cfg["robot"]], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        seen: list[str] = []
        for line in watch.stderr:  # at once: the encoder answers where the camera stands
            seen.append(line)
            if "camera front:" in line:
                break
        assert "ivm watch: camera front: not streaming: source " in seen[-1] and "no such file" in seen[-1], seen
        shutil.copy(bikes, tmp_path / "part.mp4")
        (tmp_path / "part.mp4").rename(clip)  # whole, at once
        again = _lines_until(up, "camera front: streaming again", "ivm up", out)
        assert "after " in again and "failed tries" in again, again
        for line in watch.stderr:
            seen.append(line)
            if "streaming again" in line:
                break
        assert "ivm watch: camera front: streaming again" in seen[-1], seen
        _lines_until(up, "camera front: ended", "ivm up", out)
        assert up.wait(300) == 0, "".join(out) + up.stdout.read()
    finally:
        for p in (watch, up):
            if p is not None and p.poll() is None:
                p.terminate()
                p.wait(60)


def test_a_service_that_cannot_start_is_said_in_one_line(tmp_path):
    """A memory file that is no memory: ``ivm up`` stops, and its last line says which service and why in one
    line (the service's own error), with no traceback on the terminal."""
    hub = free_port()
    (tmp_path / "junk.npz").write_bytes(b"not a memory at all")
    cfg = {"robot": f"junk{os.getpid()}", "hub": [f"tcp/127.0.0.1:{hub}"],
           "zenoh": {"connect": [f"tcp/127.0.0.1:{hub}"], "listen": ["tcp/127.0.0.1:0"], "multicast_scouting": False},
           "memories": [{"name": "main", "file": str(tmp_path / "junk.npz")}], "settings": {"input_size": 64}}
    (tmp_path / "junk.yaml").write_text(yaml.safe_dump(cfg))
    up = subprocess.run([*IVM, "up", "-c", str(tmp_path / "junk.yaml"), "--run-dir", str(tmp_path / "run")],
                        env=clean_env(), capture_output=True, text=True, timeout=300)
    assert up.returncode != 0
    last = up.stderr.strip().splitlines()
    why = next(x for x in last if "exited with code" in x)
    assert why.startswith("ivm up: error: memory exited with code ") and "while starting: ivm memory: error: " in why
    assert "junk.npz" in why and "Traceback" not in up.stderr + up.stdout, up.stderr
