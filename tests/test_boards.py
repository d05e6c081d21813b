"""Across boards for real: a main board and two camera boards as network namespaces (ivm/boards.py).

The main board runs the router, the memory and the scorer; camera board 1 an encoder with a
live camera (the bundled clip played in real time) and a file read frame by frame; camera
board 2 an encoder with another file.  All are configured from deploy/robot/.  With the stream
running: board 2's encoder is killed and restarted, the main board's router is killed and
restarted, board 1's link goes down for 10 s.  Then every frame count must add up.

Needs root (``ip netns``); skipped, saying why, where namespaces cannot be made.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from ivm.boards import ROOT, Boards, board_configs, tool
from services.encoder.cameras import CameraReader, LatestSlot
from services.memory.node import DuplicateFrame, MemoryNode
from shared.config import IvmConfig, MemorySettings
from shared.wire import Features, MemoryState
from tests.conftest import clean_env, wait_for

CUT = 10.0  # seconds the camera board's link is down
# the live camera: 5 fps of the 25 fps clip for 45 s of real time from its encoder's start: it must outlive the faults
# before its link is cut and restored (with 32 s, the one failure seen under the suite's load was front not scoring
# after the link came back: a camera already at its end has nothing left to score; the link comes back ~28 s into the
# run beside one other process)
LIVE_STRIDE, LIVE_LIMIT = 5, 225
ARM_LIMIT, REAR_LIMIT = 330, 420  # the files read frame by frame (looping the 250-frame clip)


# ---------------------------------------------------------------------------- pure parts, no namespaces
def test_a_file_reader_seeks_and_resumes_by_frame_number_across_loops(tmp_path):
    import cv2
    for i in range(7):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), np.full((8, 8, 3), i * 30, np.uint8))
    from services.encoder.cameras import file_source
    opener, _, period = file_source(str(tmp_path), 8)
    assert period == 7
    slot, stop = LatestSlot(), threading.Event()
    r = CameraReader("c", opener, slot, live=False, realtime=False, loop=True, stop=stop, period=period, limit=12,
                     start=5)  # a restarted encoder: the memory has up to frame 4
    r.start()
    seqs, pixels = [], []
    while not r.finished.is_set() or slot.frame is not None:
        f = slot.take(0.5)
        if f is None or f.generation != r.generation:  # read before the seek: the encoder drops it too
            continue
        seqs.append(f.seq)
        pixels.append(int(f.image[0, 0, 0]))
        if f.seq == 8 and f.generation == 0:
            r.seek(6)  # frames 6..8 were lost in a cut: read them again
    r.join(5)
    gen0 = seqs[:seqs.index(8) + 1]
    assert gen0 == [5, 6, 7, 8] and seqs[len(gen0):] == [6, 7, 8, 9, 10, 11]  # stops at frame 12 (the limit)
    assert pixels[seqs.index(7)] == 0 and pixels[-1] == 4 * 30  # frame 7 is the clip's first image again


def test_the_memory_never_writes_a_frame_twice_and_says_where_each_stream_stands(tmp_path):
    settings = MemorySettings(name="m", file=str(tmp_path / "m.npz"), save_every=1e9)
    cfg = IvmConfig(preset="paper", memory_size=10)
    node = MemoryNode(settings, cfg, 8, (2, 2), backbone="b")
    x = torch.rand(1, 8, 2, 2)
    for seq in (0, 1, 2):
        msg = Features(camera="c", seq=seq, capture_time=0, backbone="b")
        node.take(msg)
        node.online([(msg, x)])
    with pytest.raises(DuplicateFrame, match="has up to frame 2"):
        node.take(Features(camera="c", seq=1, capture_time=0, backbone="b"))
    assert node.positions().last == {"c": 2} and node.duplicates == 1 and node.memory.writes == 3
    node.save_if_due(force=True)
    msg = Features(camera="c", seq=3, capture_time=0, backbone="b")
    node.take(msg)
    node.online([(msg, x)])  # logged, not saved
    again = MemoryNode(settings, cfg, 8, (2, 2), backbone="b")  # kill -9, restart: snapshot + log
    assert again.positions().last == {"c": 3} and again.memory.writes == 4


def test_a_flood_of_camera_names_never_silences_a_camera_the_one_heard_least_recently_is_forgotten(tmp_path):
    from services.memory.node import CAMERAS_FOLLOWED
    node = MemoryNode(MemorySettings(name="m"), IvmConfig(preset="paper", memory_size=10), 8, (2, 2), backbone="b")
    x, clock = torch.rand(1, 8, 2, 2), iter(range(10**6))

    def step(camera: str, seq: int) -> None:
        msg = Features(camera=camera, seq=seq, capture_time=0, backbone="b")
        node.take(msg, now=float(next(clock)))
        node.online([(msg, x)])
    step("front", 0)
    flood = 2 * CAMERAS_FOLLOWED
    for i in range(flood):  # names nobody configured, one frame each, while the real camera goes on
        step(f"forged{i}", 0)
        if i % 16 == 15:
            step("front", i // 16 + 1)
    last = node.positions().last
    assert len(last) == CAMERAS_FOLLOWED and last["front"] == flood // 16 and "forged0" not in last
    assert node.reclaimed == 1 + flood - CAMERAS_FOLLOWED and node.state().reclaimed == node.reclaimed
    assert len(node.state().cameras) == CAMERAS_FOLLOWED
    with pytest.raises(DuplicateFrame):  # a camera heard from is never written twice
        node.take(Features(camera="front", seq=3, capture_time=0, backbone="b"))
    step("rear", 0)  # a new real camera after the flood is taken, not refused
    assert node.positions().last["rear"] == 0 and node.frames == 2 + flood + flood // 16


def test_float16_features_on_the_wire_are_computed_on_in_float32_and_halve_the_bytes():
    from ivm.bench.wire import payload_bytes
    from shared.wire import decode, encode
    node = MemoryNode(MemorySettings(name="m"), IvmConfig(preset="paper", memory_size=10), 8, (2, 2), backbone="b")
    x = np.random.default_rng(0).random((8, 2, 2)).astype(np.float32) * 6
    msg, arr = decode(encode(Features(camera="c", seq=0, capture_time=0, backbone="b"), x.astype(np.float16)),
                      Features)
    assert msg.tensor.dtype == "float16"
    t = node.frames_tensor(arr, "f16")
    assert t.dtype == torch.float32 and float((t[0] - torch.from_numpy(x)).abs().max()) < 6 / 1024
    full, half = payload_bytes("paper", "float32"), payload_bytes("paper", "float16")
    assert full > 320 * 10 * 10 * 4 and full - half == 320 * 10 * 10 * 2


# ---------------------------------------------------------------------------- the boards
class Observer:
    """What a client of the main board's router sees (``python -m ivm.boards observe``), with times."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc = proc
        self.alive: list[tuple[float, str, bool]] = []
        self.status: dict[str, dict] = {}
        self.scores: dict[str, list[tuple[float, int]]] = {}
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            m = json.loads(line)
            with self.lock:
                if m["kind"] == "alive":
                    self.alive.append((m["t"], m["key"].split("/")[3] + "/" + m["key"].split("/")[4], m["put"]))
                elif m["kind"] == "status":
                    self.status[m["camera"]] = m
                elif m["kind"] == "score":
                    self.scores.setdefault(m["camera"], []).append((m["t"], m["seq"]))

    def up(self, service: str) -> set[str]:
        """Tokens of a service present now (service/id)."""
        with self.lock:
            now: dict[str, bool] = {}
            for _, key, put in self.alive:
                if key.startswith(service + "/"):
                    now[key] = put
        return {k for k, v in now.items() if v}

    def back_at(self, service: str, after: float, count: int = 1) -> float | None:
        """When ``count`` tokens of the service had (re)appeared after time ``after``."""
        with self.lock:
            times = sorted({k: t for t, k, put in self.alive if put and t > after and k.startswith(service + "/")}
                           .values())
        return times[count - 1] if len(times) >= count else None

    def n_scores(self, cam: str) -> int:
        with self.lock:
            return len(self.scores.get(cam, []))

    def last_score_after(self, cam: str, after: float) -> float | None:
        with self.lock:
            return next((t for t, _ in self.scores.get(cam, []) if t > after), None)


@pytest.fixture(scope="module")
def robot(tmp_path_factory, bikes, netns):
    tmp = tmp_path_factory.mktemp("boards")
    boards = Boards(2)
    try:
        clip = str(bikes)
        cameras = {1: [{"name": "front", "source": clip, "realtime": True, "loop": True, "stride": LIVE_STRIDE,
                        "limit": LIVE_LIMIT},
                       {"name": "arm", "source": clip, "loop": True, "limit": ARM_LIMIT}],
                   2: [{"name": "rear", "source": clip, "loop": True, "limit": REAR_LIMIT}]}
        main, cams = board_configs(boards, tmp, cameras, settings={"preset": "paper", "memory_size": 50})
        obs = Observer(boards.run_in(boards.main, [sys.executable, "-m", "ivm.boards", "observe", str(main)],
                                     stdout=subprocess.PIPE, stderr=(tmp / "observe.log").open("wb"), text=True))
        h = {"boards": boards, "tmp": tmp, "main": main, "cams": cams, "obs": obs, "t0": time.time()}
        h["router"] = boards.ivm(boards.main, ["router", "-c", str(main)], tmp / "router.log")
        wait_for(lambda: obs.up("router"), 60, "the router")
        h["memory"] = boards.ivm(boards.main, ["memory", "-c", str(main)], tmp / "memory.log")
        h["scorer"] = boards.ivm(boards.main, ["scorer", "-c", str(main)], tmp / "scorer.log")
        h["enc"] = [boards.ivm(ns, ["encoder", "-c", str(c)], tmp / f"encoder-{i}.log")
                    for i, (ns, c) in enumerate(zip(boards.cams, cams, strict=True), 1)]
        wait_for(lambda: all(obs.n_scores(c) for c in ("front", "arm", "rear")), 120, "scores of every camera")
        yield h
    finally:
        boards.close()
    assert not boards._made


def _memory_state(h) -> MemoryState:
    out = subprocess.run([tool("ip") or "ip", "netns", "exec", h["boards"].main, sys.executable, "-m", "ivm", "memory",
                          "state", "-c", str(h["main"]), "--name", "main"], capture_output=True, text=True, timeout=60,
                         cwd=ROOT, env=clean_env())
    assert out.returncode == 0, out.stderr
    return MemoryState.model_validate_json(out.stdout.strip().splitlines()[-1])


def _results(h, cam: str) -> list[int]:
    path = h["tmp"] / "results" / f"{cam}.txt"
    return [int(line.split()[0]) for line in path.read_text().splitlines()] if path.exists() else []


def test_faults_with_the_stream_running(robot):
    h, obs, boards = robot, robot["obs"], robot["boards"]
    log: list[str] = []

    # 1. camera board 2's encoder killed (kill -9) and restarted: its file resumes at the next frame
    wait_for(lambda: obs.n_scores("rear") >= 20, 60, "20 frames of the rear camera")
    enc2 = h["enc"][1]
    enc2.kill()
    enc2.wait(10)
    t_kill = time.time()
    before = max(_results(h, "rear"))
    h["enc"][1] = boards.ivm(boards.cams[1], ["encoder", "-c", str(h["cams"][1])], h["tmp"] / "encoder-2.log")
    wait_for(lambda: obs.last_score_after("rear", t_kill + 0.5), 90, "rear frames after the encoder's restart")
    with obs.lock:
        after = [s for t, s in obs.scores["rear"] if t > t_kill]
    log.append(f"encoder 2 restarted: rear frame {before} scored before, {after[0]} first after")
    # it resumes where it was, not at frame 0 again; a score on its way at the kill may arrive just after it (the
    # frames in between: checked at the end)
    assert min(after) >= before - 2, (before, after[:5])
    assert "resuming at frame" in (h["tmp"] / "encoder-2.log").read_text()

    # 2. the main board's router killed and restarted
    router_log = h["tmp"] / "router.log"
    h["router"].kill()
    h["router"].wait(10)
    t_kill = time.time()
    time.sleep(2.0)  # the fault itself: the router stays down 2 s (nothing waits on it)
    h["router"] = boards.ivm(boards.main, ["router", "-c", str(h["main"])], router_log)
    wait_for(lambda: router_log.read_text().count("routing on") == 2, 60, "the router listening again")
    t_back = time.time()  # within 0.1 s of its line: the router listens (an upper bound on when it did)
    for svc, n in (("memory", 1), ("scorer", 1), ("encoder", 2)):
        wait_for(lambda s=svc, n=n: obs.back_at(s, t_kill, n), 30, f"{svc} back after the router")
        delay = obs.back_at(svc, t_kill, n) - t_back  # as seen by the observer, itself a client that reconnects
        log.append(f"router restart: {svc} seen back {delay:+.2f}s after the router listened")  # measured, not bound
    for cam in ("front", "arm", "rear"):
        wait_for(lambda c=cam: obs.last_score_after(c, t_back), 30, f"{cam} scored again after the router")

    # 3. camera board 1's link down for 10 s, then up
    missed0 = sum(obs.status.get("front", {}).get(k, 0) for k in ("dropped_frames", "lost_frames"))
    boards.link(1, up=False)
    t_down = time.time()
    tx0 = boards.counters(1)[0]  # once its end is down (a frame being sent the moment before is not a leak)
    wait_for(lambda: len(obs.up("encoder")) == 1, 60,
             "the main board to see board 1 gone (lease)")
    log.append(f"link down: board 1 seen gone after {time.time() - t_down:.1f}s")
    time.sleep(max(0.0, CUT - (time.time() - t_down)))
    assert boards.counters(1)[0] - tx0 < 10_000  # nothing crossed the cable meanwhile
    boards.link(1, up=True)
    t_up = time.time()
    wait_for(lambda: len(obs.up("encoder")) == 2, 60, "board 1's encoder back")
    log.append(f"link up {t_up - h['t0']:.0f}s into the run: board 1's encoder back after "
               f"{obs.back_at('encoder', t_up) - t_up:.2f}s")  # measured
    def resumed(cam: str) -> bool:  # a file that had reached its end before the cut has nothing left to score
        return bool(obs.last_score_after(cam, t_up)) or (cam != "front" and _results(h, cam) == list(range(ARM_LIMIT)))
    for cam in ("front", "arm"):
        wait_for(lambda c=cam: resumed(c), 30, f"{cam} scored again after the link came back")
    wait_for(lambda: obs.status.get("front", {}).get("lost_frames", 0) > 0, 60, "the live frames lost, counted")

    # every stream to its end; nothing crashed
    def finished() -> bool:
        return all(obs.status.get(c, {}).get("state") == "finished" for c in ("front", "arm", "rear"))
    wait_for(finished, 150, "every camera to finish")
    expect = {"arm": list(range(ARM_LIMIT)), "rear": list(range(REAR_LIMIT))}
    wait_for(lambda: all(_results(h, c) == v for c, v in expect.items()), 60, "every file frame scored")
    for p in [h["router"], h["memory"], h["scorer"], *h["enc"]]:
        assert p.poll() is None, f"{p.args[4:]} exited with {p.returncode}"
    def settled(cam: str = "front") -> bool:  # the encoder's last status (published every second while it changes)
        st = obs.status.get(cam, {})
        return bool(st) and st["frames"] == len(_results(h, cam)) + st["dropped_frames"] + st["lost_frames"]
    wait_for(settled, 60, "the live camera's last counters")
    state = _memory_state(h)
    scored = {c: _results(h, c) for c in ("front", "arm", "rear")}
    front = obs.status["front"]
    log.append(f"memory {state.writes} writes, {state.frames} frames, {state.duplicates} duplicates refused; "
               f"front {front}")
    print("\n".join(log))
    # the files: every frame once, in order, through every fault (resumed where they were)
    for cam, seqs in expect.items():
        assert scored[cam] == seqs, cam
    # the live camera: each frame read was scored, overwritten (encoder behind) or lost in a cut
    assert scored["front"] == sorted(set(scored["front"]))
    assert front["frames"] == len(scored["front"]) + front["dropped_frames"] + front["lost_frames"], front
    # most of the 10 s, at 5 fps: lost, or dropped while the encoder's put blocked on the dead link until Zenoh
    # closed it (its slot overwrites frames meanwhile; ~8 s of them in one run: 16 lost and 48 dropped, against
    # 56 and 8 in another, the same 64)
    assert front["lost_frames"] > 0 and front["dropped_frames"] + front["lost_frames"] - missed0 >= CUT * 25 / \
        LIVE_STRIDE / 2, (missed0, front)
    # the features crossed board 2's link (no shared memory between boards): at least one payload per frame
    from ivm.bench.wire import payload_bytes
    assert boards.counters(2)[0] >= REAR_LIMIT * payload_bytes("paper", "float32")
    # the memory: as many writes as frames scored, none twice, none made up
    assert state.writes == state.frames == sum(len(v) for v in scored.values())
    assert state.dropped == 0 and state.refused == 0
