"""Wire protocol, keys, deploy config, and the service cores (memory node, scorer node, camera slot)."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest
import torch

from services.encoder.cameras import CameraReader, Frame, LatestSlot
from services.memory import VisualMemory
from services.memory.node import MemoryNode
from services.scorer.node import ScorerNode
from shared.config import ConfigError, IvmConfig, MemorySettings, load_deploy
from shared.keys import Keys, check_name
from shared.wire import (
    Features,
    MemoryReply,
    MemoryRequest,
    RatesRequest,
    RawScore,
    Snapshot,
    WireError,
    decode,
    encode,
    from_json,
    to_json,
)
from tests.conftest import same_to_rounding


def features_msg(arr: np.ndarray, **kw) -> bytes:
    return encode(Features(camera=kw.pop("camera", "front"), seq=kw.pop("seq", 0), capture_time=1.0,
                           backbone=kw.pop("backbone", "efficientnet-lite0"), **kw), arr)


def test_framed_round_trip_is_exact_and_little_endian():
    x = np.random.default_rng(0).standard_normal((3, 4, 5)).astype(np.float32)
    data = features_msg(x, seq=42)
    msg, y = decode(data, Features)
    assert msg.seq == 42 and msg.tensor.shape == (3, 4, 5) and msg.tensor.dtype == "float32"
    assert np.array_equal(x, y)
    assert data.endswith(x.astype("<f4").tobytes())  # raw little-endian bytes, no pickle
    big = x.astype(">f4")  # a big-endian array is sent as little-endian values
    assert np.array_equal(decode(features_msg(big), Features)[1], x)


@pytest.mark.parametrize("mutate, what", [
    (lambda d: b"garbage bytes on a topic", "not an ivm message"),
    (lambda d: d[:5], "too short"),
    (lambda d: d[:3] + bytes([9]) + d[4:], "protocol version 9"),
    (lambda d: d[:-4], "body is"),
    (lambda d: d + b"1234", "body is"),
    (lambda d: d[:8] + b"x" + d[9:], "header"),
])
def test_bad_framed_messages_are_refused_with_a_reason(mutate, what):
    data = features_msg(np.ones((2, 2, 2), np.float32))
    with pytest.raises(WireError, match=what):
        decode(mutate(data), Features)


def test_wrong_version_kind_and_non_finite_values_are_refused():
    x = np.ones((2, 2, 2), np.float32)
    x[0, 0, 0] = np.nan
    with pytest.raises(WireError, match="NaN"):
        decode(features_msg(x), Features)
    with pytest.raises(WireError, match="protocol version 2"):
        from_json(json.dumps({"v": 2, "kind": "rates"}).encode(), RatesRequest)
    with pytest.raises(WireError, match="kind"):
        decode(encode(Snapshot(memory="m"), b"abc"), Features)
    with pytest.raises(WireError, match="not JSON"):
        from_json(b"\xff\x00", RatesRequest)
    with pytest.raises(WireError, match="read_rate"):
        from_json(b'{"kind": "rates", "read_rate": -1}', RatesRequest)


def test_keys_and_names():
    k = Keys("r1", "ivm")
    assert k.features("cam") == "ivm/r1/camera/cam/features"
    assert k.memory_op_of("ivm/r1/memory/main/snapshot") == ("main", "snapshot")
    assert k.alive_of("ivm/r1/alive/memory/main-host-12") == ("memory", "main-host-12")
    for bad in ("a/b", "*", "", "has space", "x$", ".", "..", '<img src=x onerror="alert(1)">'):
        with pytest.raises(ValueError):
            check_name(bad)
    assert check_name("front.left") == "front.left"


def test_names_on_the_wire_are_key_chunks_never_markup():
    """A camera or robot name in a message is checked where it enters (the schema): markup, a path, a wildcard."""
    hostile = '<img src=x onerror="alert(1)">'
    for bad in (hostile, "..", "a/b", "*"):  # sent as another program would (model_construct: no checks)
        sent = Features.model_construct(kind="features", camera=bad, seq=1, capture_time=0.0, backbone="b")
        with pytest.raises(WireError, match="camera"):
            decode(encode(sent, np.zeros((3, 2, 2), np.float32)), Features)
        raw = RawScore(camera="front", seq=1, capture_time=0.0, memory="main", raw=0.5, cubes=[0.5], writes=1)
        with pytest.raises(WireError, match="camera"):
            from_json(to_json(raw.model_copy(update={"camera": bad})), RawScore)


def test_nan_and_infinities_are_refused_at_the_schema():
    raw = json.loads(to_json(RawScore(camera="front", seq=1, capture_time=0.0, memory="main", raw=0.5, cubes=[0.5],
                                      writes=1)))
    assert from_json(json.dumps(raw).encode(), RawScore).raw == 0.5
    for field, value in (("raw", float("nan")), ("capture_time", float("inf")), ("cubes", [float("-inf")])):
        with pytest.raises(WireError, match=field):
            from_json(json.dumps({**raw, field: value}).encode(), RawScore)


def test_deploy_config_layers_and_errors(tmp_path):
    f = tmp_path / "d.yaml"
    f.write_text("robot: r2\nsettings: {memory_size: 50}\nmemories: [{name: a, cameras: [front]}, {name: b}]\n")
    d = load_deploy(f, {"settings.read_rate": 3.0}, environ={"IVM_CONNECT": "tcp/127.0.0.1:1,tcp/127.0.0.1:2",
                                                             "IVM_WINDOW": "7"})
    assert (d.robot, d.settings.memory_size, d.settings.read_rate, d.settings.window) == ("r2", 50, 3.0, 7)
    assert d.zenoh.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"]
    assert d.memory_for("front").name == "a" and d.memory_for("rear").name == "b"
    with pytest.raises(ConfigError, match="memory_size"):
        load_deploy(f, {"settings.memory_size": 0})
    with pytest.raises(ConfigError, match="endpoint"):
        load_deploy(None, {"zenoh.connect": ["nonsense"]})
    with pytest.raises(ConfigError, match="unique"):
        load_deploy(None, {"memories": [{"name": "a"}, {"name": "a"}]})


@pytest.fixture()
def node(tmp_path) -> MemoryNode:
    cfg = IvmConfig(preset="paper", memory_size=20, cube_size=(2, 2), seed=3)
    return MemoryNode(MemorySettings(name="m", file=str(tmp_path / "m.npz")), cfg, channels=6, feature_hw=(4, 4),
                      backbone="efficientnet-lite0")


def test_memory_node_request_equals_the_memory_itself(node):
    x = torch.rand(2, 6, 4, 4)
    twin = VisualMemory(20, 6, 2, 2, seed=3)
    tiles = torch.cat([f.reshape(6, 2, 2, 2, 2).permute(1, 3, 0, 2, 4).reshape(4, 6, 2, 2) for f in x])
    expected = twin.online_step_batch(tiles).scores.reshape(2, 4).max(1).values
    msg, reading = decode(node.request(encode(MemoryRequest(op="step"), x.numpy())), MemoryReply)
    assert reading.shape == (2, 6, 4, 4)
    assert np.allclose(msg.scores, expected.numpy(), atol=1e-6)
    assert msg.writes == twin.writes == 8
    assert torch.allclose(node.memory.state, twin.state, atol=1e-6)


def test_memory_node_refuses_bad_input_and_changes_nothing(node):
    before = node.memory.state.clone()
    for bad in (np.ones((5, 4, 4), np.float32), np.ones((6, 4, 4), np.uint8)):
        with pytest.raises(WireError):
            node.request(encode(MemoryRequest(op="step"), bad))
    with pytest.raises(WireError):
        node.restore(b"garbage")
    with pytest.raises(ValueError, match="not a valid ivm memory"):
        node.restore(encode(Snapshot(memory="m"), b"PK\x03\x04 not a zip"))
    assert torch.equal(node.memory.state, before) and node.memory.writes == 0


def test_hostile_rates_seeds_and_feature_values_are_refused_and_change_nothing(node, tmp_path):
    node.request(encode(MemoryRequest(op="step"), np.random.default_rng(2).random((1, 6, 4, 4), np.float32)))
    before, writes, seed = node.memory.state.clone(), node.memory.writes, node.memory.seed
    for bad in ({"read_rate": 1e308}, {"write_rate": 0}, {"read_rate": float("nan")}):
        with pytest.raises(WireError, match="rate"):
            node.rates(json.dumps({"v": 1, "kind": "rates", **bad}).encode())
    with pytest.raises(WireError, match="seed"):
        node.reset(json.dumps({"v": 1, "kind": "reset", "seed": 2**64}).encode())
    with pytest.raises(WireError, match="beyond the features' range"):
        node.request(encode(MemoryRequest(op="step"), np.full((1, 6, 4, 4), 1e20, np.float32)))
    assert torch.equal(node.memory.state, before) and node.memory.writes == writes and node.memory.seed == seed
    assert (node.memory.read_rate, node.memory.write_rate) == (5.0, 5.0)
    node.save_if_due(force=True)  # what is saved still loads
    assert VisualMemory.load(tmp_path / "m.npz").writes == writes


def test_restore_refuses_other_sizes_kinds_and_bad_metadata_and_keeps_the_memory(node):
    import io
    node.request(encode(MemoryRequest(op="step"), np.random.default_rng(3).random((1, 6, 4, 4), np.float32)))
    before, writes = node.memory.state.clone(), node.memory.writes
    small = VisualMemory(2, 6, 2, 2, backbone="efficientnet-lite0")
    with pytest.raises(ValueError, match="the settings give"):
        node.restore(encode(Snapshot(memory="m"), small.to_bytes()))
    unnamed = VisualMemory(20, 6, 2, 2)
    with pytest.raises(ValueError, match="backbone"):
        node.restore(encode(Snapshot(memory="m"), unnamed.to_bytes()))

    def forged(**meta) -> bytes:
        good = VisualMemory(20, 6, 2, 2, backbone="efficientnet-lite0")
        with np.load(io.BytesIO(good.to_bytes()), allow_pickle=False) as z:
            arrays = {k: np.array(z[k]) for k in z.files}
        m = {**json.loads(bytes(arrays.pop("meta")).decode()), **meta}
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(m).encode(), np.uint8), **arrays)
        return encode(Snapshot(memory="m"), buf.getvalue())

    for bad, match in (({"writes": -5}, "writes"), ({"last_write_time": "soon"}, "last_write_time"),
                       ({"n": 4000}, "does not hold")):  # a header claiming 4000 cubes allocates nothing
        with pytest.raises(ValueError, match=match):
            node.restore(forged(**bad))
    assert torch.equal(node.memory.state, before) and node.memory.writes == writes


def test_deep_or_huge_json_is_one_clear_error():
    with pytest.raises(WireError, match="nested too deeply"):
        from_json(b"[" * 200_000 + b"]" * 200_000, RatesRequest)
    with pytest.raises(WireError, match="more than a JSON message may have"):
        from_json(b'{"v": 1, "kind": "rates", "x": "' + b"a" * (9 << 20) + b'"}', RatesRequest)


def test_snapshot_restore_reset_rates_and_atomic_save(node, tmp_path):
    node.request(encode(MemoryRequest(op="step"), np.random.default_rng(1).random((3, 6, 4, 4), np.float32)))
    snap = node.snapshot()
    other = MemoryNode(MemorySettings(name="m2"), IvmConfig(preset="paper", memory_size=20, cube_size=(2, 2), seed=9),
                       6, (4, 4))
    state = other.restore(snap)
    assert state.writes == node.memory.writes == 12
    assert torch.equal(other.memory.state, node.memory.state)
    assert node.rates(to_json(RatesRequest(read_rate=2.5))).read_rate == 2.5
    assert node.save_if_due(force=True) and (tmp_path / "m.npz").exists()
    assert not list(tmp_path.glob(".m.npz*"))  # no temporary left behind
    assert node.reset(b"").writes == 0
    reloaded = MemoryNode(MemorySettings(name="m", file=str(tmp_path / "m.npz")),
                          IvmConfig(preset="paper", memory_size=20, cube_size=(2, 2)), 6, (4, 4))
    assert reloaded.memory.writes == 0  # a reset that was answered is on disk (the write log compacts at once)


def test_scorer_node_ranks_in_order_and_writes_subt_results(tmp_path):
    s = ScorerNode(IvmConfig(preset="paper", window=3, top_k=1, top_separation=0), tmp_path)
    raws = [0.1, 0.9, 0.2, 0.3, 0.05]
    out = [s.push(RawScore(camera="c", seq=10 + i, capture_time=0, memory="m", raw=r, cubes=[r], writes=i))
           for i, r in enumerate(raws)]
    assert [sc.interesting for sc, _ in out] == [True, True, False, False, False]
    assert [e is not None for _, e in out] == [True, True, False, False, False]
    assert [t.seq for t in s.cameras["c"].top().top][:2] == [11, 13]
    with pytest.raises(ValueError, match="out of order"):
        s.push(RawScore(camera="c", seq=12, capture_time=0, memory="m", raw=1.0, cubes=[1.0], writes=9))
    s.close()
    lines = (tmp_path / "c.txt").read_text().split("\n")
    assert lines[0] == "10 0.100000" and len([ln for ln in lines if ln]) == 5


def test_scorer_refuses_forged_sequence_numbers_and_unbounded_camera_names():
    s = ScorerNode(IvmConfig(), cameras=["front"], max_other=3)

    def raw(cam: str, seq: int) -> RawScore:
        return RawScore(camera=cam, seq=seq, capture_time=0, memory="m", raw=0.5, cubes=[0.5], writes=1)
    s.push(raw("front", 0))
    with pytest.raises(ValueError, match="not a frame of this stream"):
        s.push(raw("front", 2**62))
    assert s.push(raw("front", 1))[0].seq == 1  # the real stream goes on
    for k in range(3):
        s.push(raw(f"made-up-{k}", 0))
    s.push(raw("made-up-1", 1))  # heard of again: made-up-0 is now the one heard of least recently
    assert s.push(raw("made-up-3", 0))[0].seq == 0  # a fourth: made-up-0 forgotten to make room
    assert s.evicted == ["made-up-0"] and set(s.cameras) == {"front", "made-up-1", "made-up-2", "made-up-3"}
    assert s.push(raw("made-up-0", 0))[0].window == 1  # it may come back (its window starts again): made-up-2 goes
    assert s.evicted == ["made-up-0", "made-up-2"] and len(s.cameras) == 4
    assert s.push(raw("front", 2))[0].seq == 2  # a configured camera is never forgotten
    assert s.refused == 1


def test_a_restarted_scorer_refills_its_window_and_publishes_only_what_it_missed(tmp_path):
    def raw(seq: int) -> RawScore:
        return RawScore(camera="c", seq=seq, capture_time=0, memory="m", raw=seq % 7 / 7, cubes=[0.0], writes=seq)
    first = ScorerNode(IvmConfig(window=10), tmp_path)
    for seq in range(10):
        first.push(raw(seq))
    first.close()  # killed here, in the middle of a line; frames 10..14 are scored while no scorer runs
    with (tmp_path / "c.txt").open("a") as fh:
        fh.write("10 0.1")
    again = ScorerNode(IvmConfig(window=10), tmp_path)
    out, refused = again.recover([raw(s) for s in range(3, 15)])  # the memory's recent scores
    assert [score.seq for score, _ in out] == [10, 11, 12, 13, 14] and not refused  # only the missed ones go out
    assert again.cameras["c"].window().seqs == list(range(5, 15))  # a full window, as if it never stopped
    # a cut (router restart): frames 15, 16 scored unheard; 17, 18 came live while the recent scores were asked
    held = [raw(17), raw(18), raw(10**9)]  # and a score no stream could give
    out, refused = again.recover([raw(s) for s in range(8, 18)] + held)
    assert [score.seq for score, _ in out] == [15, 16, 17, 18]  # each once, in order
    assert len(refused) == 1 and "is 999999982 after the last taken (18" in refused[0]
    again.close()
    assert [int(v) for v in (tmp_path / "c.txt").read_text().split()[0::2]] == list(range(19))


def test_latest_slot_drops_old_frames_for_live_cameras_and_waits_for_files():
    slot = LatestSlot()
    for i in range(5):
        slot.put(Frame(i, 0.0, None))
    assert slot.take().seq == 4 and slot.dropped == 4 and slot.take() is None
    slot.put(Frame(0, 0.0, None))
    t = threading.Thread(target=slot.put, args=(Frame(1, 0.0, None), True))
    t.start()
    t.join(0.3)
    assert t.is_alive()  # a file's next frame waits for the encoder
    assert slot.take().seq == 0
    t.join(2)
    assert slot.take().seq == 1 and slot.dropped == 4  # nothing more dropped
    # pulled (a file read frame by frame): even an empty slot waits until the encoder asks, then stamps
    slot = LatestSlot(pull=True)
    t = threading.Thread(target=slot.put, args=(Frame(2, 0.0, None), True), daemon=True)
    t.start()
    t.join(0.3)
    assert t.is_alive() and slot.frame is None
    asked = time.time()
    slot.ask()
    t.join(2)
    f = slot.take()
    assert f.seq == 2 and f.capture_time >= asked and not slot.asked  # one frame per ask


def test_camera_reader_reopens_a_dropped_camera_with_back_off():
    opens, states = [], []

    def flaky():
        opens.append(1)
        if len(opens) < 3:
            raise OSError("camera unplugged")
        yield from ((i, np.zeros((2, 2, 3), np.uint8)) for i in range(3))

    slot, stop = LatestSlot(), threading.Event()
    r = CameraReader("cam", flaky, slot, live=False, realtime=True, stop=stop,
                     on_status=lambda s, m: states.append(s))
    r.start()
    r.join(5)
    assert len(opens) == 3 and states == ["dropped", "dropped", "open", "finished"] and r.last_seq == 2


@pytest.mark.parametrize("name", ["local.yaml", "robot/main-board.yaml", "robot/camera-board.yaml"])
def test_shipped_deploy_files_are_valid(name):
    from pathlib import Path
    d = load_deploy(Path(__file__).parents[1] / "deploy" / name, environ={})
    assert d.services and d.zenoh.mode in ("peer", "client")
    if name.startswith("robot/"):
        assert d.robot == "rover1" and d.hub is None


def test_a_paper_memorys_log_replayed_in_batches_of_writes_is_the_memory_that_stepped_in_turn(tmp_path):
    """Replaying logged frames as one batch of writes is exact: in float64 the restarted state equals the
    uninterrupted one to 1e-10 (float32 rounds differently, see ``same_to_rounding``), over a rates change."""
    cfg = IvmConfig(preset="paper", memory_size=20, cube_size=(2, 2), seed=3, state_dtype="float64")
    settings = MemorySettings(name="m", file=str(tmp_path / "m.npz"), save_every=1e9)
    crashed, twin = MemoryNode(settings, cfg, 6, (4, 4)), MemoryNode(MemorySettings(name="t"), cfg, 6, (4, 4))
    rng = np.random.default_rng(5)
    for seq in range(40):
        f = (Features(camera="c", seq=seq, capture_time=0.0, backbone="efficientnet-lite0"),
             torch.from_numpy(rng.random((1, 6, 4, 4), np.float32)))
        crashed.online([f])
        twin.online([f])
        if seq == 20:
            for node in (crashed, twin):
                node.rates(to_json(RatesRequest(write_rate=2.0)))
    back = MemoryNode(settings, cfg, 6, (4, 4))
    assert back.replayed == 41 and back.last_seq == {"c": 39} and back.memory.writes == twin.memory.writes
    assert float((back.memory.state - twin.memory.state).abs().max()) < 1e-10


def test_the_log_is_compacted_before_replaying_it_would_take_longer_than_the_budget(tmp_path):
    """A memory saves sooner than save_every once replaying its log at a restart would exceed replay_budget."""
    cfg = IvmConfig(preset="paper", memory_size=20, cube_size=(2, 2))
    rng = np.random.default_rng(1)
    for budget, saves in ((1e-9, 3), (3600.0, 0)):
        node = MemoryNode(MemorySettings(name="m", file=str(tmp_path / f"m{saves}.npz"), save_every=1e9,
                                         replay_budget=budget), cfg, 6, (4, 4))
        done = 0
        for seq in range(3):
            node.online([(Features(camera="c", seq=seq, capture_time=0.0, backbone="efficientnet-lite0"),
                          torch.from_numpy(rng.random((1, 6, 4, 4), np.float32)))])
            assert node.replay_estimate() > 0
            done += node.save_if_due()
        assert done == saves and node.log.records == (0 if saves else 3)


def test_every_step_survives_a_crash_and_a_restart_equals_the_uninterrupted_memory(tmp_path):
    """kill -9 at any point: a node opened on the same file is the snapshot plus the log replayed."""
    from services.memory.wal import WriteLog
    cfg = IvmConfig(preset="paper", memory_size=20, cube_size=(2, 2), seed=3)
    MemoryNode(MemorySettings(name="new", file=str(tmp_path / "not" / "yet" / "m.npz")), IvmConfig(preset="paper",
               memory_size=20, cube_size=(2, 2)), 6, (4, 4))  # its folder is made, as a save would
    settings = MemorySettings(name="m", file=str(tmp_path / "m.npz"), save_every=1e9)  # never saved on its own
    crashed = MemoryNode(settings, cfg, 6, (4, 4), backbone="efficientnet-lite0")
    twin = MemoryNode(MemorySettings(name="t"), cfg, 6, (4, 4), backbone="efficientnet-lite0")  # never stops
    rng = np.random.default_rng(5)

    def frame(seq: int) -> tuple[Features, torch.Tensor]:
        return (Features(camera="c", seq=seq, capture_time=0.0, backbone="efficientnet-lite0"),
                torch.from_numpy(rng.random((1, 6, 4, 4), np.float32)))
    for seq in range(7):
        f = frame(seq)
        reported = crashed.online([f])[0].writes
        twin.online([f])
    crashed.rates(to_json(RatesRequest(read_rate=3.0)))
    twin.rates(to_json(RatesRequest(read_rate=3.0)))
    f = frame(7)
    reported = crashed.online([f])[0].writes
    twin.online([f])
    # the process dies here: nothing saved since start, only the log; its last record torn in half
    log = tmp_path / "m.npz.wal"
    with open(log, "ab") as fh:
        fh.write(b"F\x10\x00\x00")
    back = MemoryNode(settings, cfg, 6, (4, 4), backbone="efficientnet-lite0")
    assert back.replayed == 9 and back.memory.writes == reported == twin.memory.writes
    assert same_to_rounding(back.memory.state, twin.memory.state) and back.memory.read_rate == 3.0
    f = frame(8)
    assert abs(back.online([f])[0].raw - twin.online([f])[0].raw) < 1e-5  # the next score too
    # a crash between saving the snapshot and switching to the new log: the old log is not replayed twice
    back.log.prepare("gen-never-switched")
    back.memory.wal = "gen-never-switched"
    back.memory.save(back.file)
    again = MemoryNode(settings, cfg, 6, (4, 4), backbone="efficientnet-lite0")
    assert again.replayed == 0 and torch.equal(again.memory.state, back.memory.state)
    assert not list(tmp_path.glob(".m.npz*"))  # the crash's temporaries are gone
    assert WriteLog(log).path.exists()
