"""Local novelty: patch memories (paper eqs. 1-5 with c x 1 x 1 cubes), delayed writes, motion, events."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from services.encoder import FrameSource
from services.encoder.motion import MotionCue
from services.memory import MemoryInputError
from services.memory.local import LocalNovelty
from services.memory.patches import WRITE_FLOOR, PatchMemory
from services.memory.search import cosines_with, row_max, top_rows
from services.scorer import StreamRanker
from shared.config import IvmConfig
from tests.conftest import clean_env


def test_patch_memory_starts_empty_and_learns_each_new_key_in_its_own_cube():
    mem = PatchMemory(32, 3, match=0.9)
    x = torch.eye(3)  # three keys unlike each other
    assert torch.equal(mem.read(x).novelty, torch.ones(3))
    mem.write(x)
    assert mem.used == 3 and float(mem.read(x).novelty.max()) < 1e-5


def _paper_weights(k: torch.Tensor, cubes: torch.Tensor, rate: float) -> np.ndarray:
    """Eq. (2) from the paper, not from the code under test: w = softmax(gamma * tan(pi / 2 * D)), D the cosines of
    the key k (1, c) with the cubes (n, c); in float64."""
    kk, cubes = k.double().numpy()[0], cubes.double().numpy()
    d = cubes @ kk / (np.linalg.norm(cubes, axis=1) * np.linalg.norm(kk))
    logits = rate * np.tan(np.pi / 2 * d)
    return np.exp(logits - logits.max()) / np.exp(logits - logits.max()).sum()


def test_patch_memory_writes_a_matched_key_by_eq_1_as_a_running_mean():
    mem = PatchMemory(32, 3, match=0.9)
    mem.write(torch.eye(3))
    before, hits = mem.state[:3].clone(), mem.hits[:3].clone()
    k = torch.tensor([[1.0, 0.2, 0.0]])  # near cube 0 (cosine 0.98), far from the others
    w = _paper_weights(k, before, mem.write_rate)
    mem.write(k)
    for i, wi in enumerate(w):
        rate = float(wi / (float(hits[i]) + wi))  # eq. (1) with w = a / (hits + a)
        assert torch.allclose(mem.state[i], (1 - rate) * before[i] + rate * k[0], atol=1e-6), i
    assert mem.used == 3  # matched: no new cube


def test_a_write_leaves_a_cube_whose_weight_is_negligible_as_it_was():
    """Eq. (2)'s weights under ``WRITE_FLOOR`` are not written: a cube the key reaches with a weight of ~3e-6 keeps its
    values and its count to the bit (eq. (1) would have moved it, in float32 too); the cube it matches moves by
    eq. (1)."""
    mem = PatchMemory(32, 3, match=0.9)
    mem.write(torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))  # unlike each other: three cubes
    before, hits = mem.state[:3].clone(), mem.hits[:3].clone()
    k = torch.tensor([[1.0, 0.38, 0.0]])  # cosine 0.935 to cube 0, 0.912 to cube 1
    w = _paper_weights(k, before, mem.write_rate)
    rate = w / (hits.double().numpy() + w)
    moved = ((1 - rate[1]) * before[1].double() + rate[1] * k[0].double()).float()
    assert WRITE_FLOOR > w[1] > 1e-7 and not torch.equal(moved, before[1])  # eq. (1) would move cube 1
    mem.write(k)
    assert torch.equal(mem.state[1], before[1]) and mem.hits[1] == hits[1]
    assert torch.allclose(mem.state[0], ((1 - rate[0]) * before[0].double() + rate[0] * k[0].double()).float(),
                          atol=1e-6)


def test_what_a_reading_returns_may_be_changed_in_place():
    """The memory reads in torch's inference mode; what it returns is an ordinary tensor its caller may change."""
    mem = PatchMemory(32, 3)
    mem.write(torch.eye(3))
    r = mem.read(torch.eye(3))
    assert not any(t.is_inference() for t in (r.reading, r.novelty, r.best, r.familiar, *r.near))
    r.novelty += 1.0
    r.near[0].mul_(2.0)
    r.reading.zero_()
    assert float(r.novelty.min()) >= 1.0


def test_alike_new_keys_of_one_frame_share_one_cube():
    mem = PatchMemory(32, 3, match=0.9)
    keys = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.0, 0.0, 1.0]])
    mem.write(keys)
    assert mem.used == 2
    assert torch.allclose(mem.state[0], keys[:2].mean(0)) and torch.allclose(mem.state[1], keys[2])


def test_a_full_memory_merges_its_most_alike_cubes_and_keeps_what_was_seen_once_long_ago():
    mem = PatchMemory(6, 3, match=0.99)
    rare = torch.tensor([[0.0, 0.0, 1.0]])
    mem.write(rare)  # seen once, before everything else

    def arc(angle: float) -> torch.Tensor:  # keys in another plane, 0.2 rad apart: cosine 0.98 < match
        return torch.tensor([[float(np.cos(angle)), float(np.sin(angle)), 0.0]])
    for t in range(30):
        mem.write(arc(0.2 * t))  # far more new keys than cubes
    assert mem.merges > 0 and mem.used == 6
    assert float(mem.read(rare).novelty[0]) < 1e-6  # nothing was near it: never merged away
    hits = mem.hits[:mem.used]
    assert float(hits.sum()) == 31.0  # merging keeps every frame's weight


def test_a_new_key_fades_over_familiar_after_frames():
    mem = PatchMemory(32, 3, match=0.9, familiar_after=3)
    mem.write(torch.eye(3)[:2])
    for _ in range(5):
        mem.write(torch.eye(3)[:2])  # an old, familiar scene
    new = torch.eye(3)[2:]
    seen = []
    for _ in range(5):
        seen.append(float(mem.read(new).novelty[0]))
        mem.write(new)
    assert seen[0] > seen[1] > seen[2] > seen[3] and seen[3] < 1e-4, seen  # new for 3 frames, then familiar
    assert seen[1] > 0.5 * seen[0]


def test_a_key_with_a_lead_fades_that_many_frames_sooner():
    # a motion code is the flow from the frame before: it was under way one frame before it is written
    faded = {}
    for lead in (0.0, 1.0):
        mem = PatchMemory(32, 3, match=0.9, familiar_after=3, lead=lead)
        for _ in range(5):
            mem.write(torch.eye(3)[:2])  # an old, familiar scene
        new, seen = torch.eye(3)[2:], []
        for _ in range(5):
            seen.append(float(mem.read(new).novelty[0]))
            mem.write(new)
        faded[lead] = next(i for i, v in enumerate(seen) if v < 1e-4)
    assert faded == {0.0: 3, 1.0: 2}, faded
    with pytest.raises(MemoryInputError, match="lead must be in"):
        PatchMemory(8, 3, lead=-1.0)


def test_pinned_cubes_are_never_merged():
    mem = PatchMemory(3, 2, match=0.999)
    a = torch.tensor([[1.0, 0.0]])
    mem.write(a)
    mem.write(torch.tensor([[1.0, 0.05]]))  # nearly a (below match): the obvious merge
    mem.write(torch.tensor([[0.0, 1.0]]))
    assert mem.pin(a) == 1
    for t in range(5):
        mem.write(torch.tensor([[float(np.cos(0.5 + 0.2 * t)), float(np.sin(0.5 + 0.2 * t))]]))
    assert mem.merges > 0 and torch.equal(mem.state[0], a[0])


def test_patch_memory_refuses_bad_keys_and_round_trips():
    mem = PatchMemory(8, 4)
    with pytest.raises(MemoryInputError, match="shape"):
        mem.read(torch.zeros(2, 5))
    with pytest.raises(MemoryInputError, match="NaN"):
        mem.write(torch.full((1, 4), float("nan")))
    mem.write(torch.rand(5, 4))
    back = PatchMemory.from_bytes(mem.to_bytes())
    x = torch.rand(3, 4)
    assert torch.equal(back.read(x).novelty, mem.read(x).novelty)
    with pytest.raises(MemoryInputError, match="not a valid"):
        PatchMemory.from_bytes(b"garbage")


def test_interest_fades_after_the_write_delay():
    x = torch.rand(8, 4, 4, generator=torch.Generator().manual_seed(1))
    for delay in (0, 3):
        nov = LocalNovelty(8, 0, memory_size=64, write_delay=delay)
        s = [nov.step(x).score for _ in range(6)]
        # new while unwritten (delay + 1 frames), familiar from then on
        assert all(v > 0.99 for v in s[:delay + 1]) and all(v < 1e-3 for v in s[delay + 1:]), (delay, s)


def test_delayed_writes_are_held_for_a_bounded_number_of_streams_the_least_recent_written_out():
    from services.memory.local import RECENT_STREAMS
    g = torch.Generator().manual_seed(2)
    nov = LocalNovelty(8, 0, memory_size=4096, write_delay=3)
    nov.step(torch.rand(8, 4, 4, generator=g), stream="front")
    assert nov.writes == 0  # the positive control: front's frame waits its delay
    for i in range(RECENT_STREAMS):  # a flood of other streams' first frames
        nov.step(torch.rand(8, 4, 4, generator=g), stream=f"s{i}")
    assert len(nov._pending) == RECENT_STREAMS and "front" not in nov._pending
    assert nov.writes == 1  # front's frame written, not lost; the others still wait
    nov.step(torch.rand(8, 4, 4, generator=g), stream="s0")  # stepped again: s1 is now the least recent
    nov.step(torch.rand(8, 4, 4, generator=g), stream="front")
    assert "s0" in nov._pending and "s1" not in nov._pending and nov.writes == 2


def test_the_map_keeps_what_is_new_for_its_horizon_while_the_score_moves_on():
    g = torch.Generator().manual_seed(4)
    scene, obj = torch.rand(8, 4, 4, generator=g), torch.rand(8, 4, 4, generator=g)
    with_obj = scene.clone()
    with_obj[:, 1, 2] = obj[:, 1, 2]  # one cell changes
    nov = LocalNovelty(8, 0, memory_size=64, map_horizon=3, match=0.999)
    for _ in range(5):
        nov.step(scene)  # the scene is known, and older than the horizon
    steps = [nov.step(with_obj) for _ in range(6)]
    peaks = [divmod(int(s.map.argmax()), 4) for s in steps]
    assert peaks[:4] == [(1, 2)] * 4  # written at once, yet on the map for 3 more frames
    assert float(steps[5].map.max()) < 0.5 * float(steps[0].map.max())  # then known
    assert max(s.score for s in steps[1:4]) < 0.1 * steps[0].score  # the score lost interest at once


def test_local_novelty_saves_and_refuses_wrong_features(tmp_path):
    nov = LocalNovelty(8, 8, memory_size=64, motion_memory_size=32)
    g = torch.Generator().manual_seed(2)
    for _ in range(4):
        nov.step(torch.rand(16, 5, 5, generator=g))
    nov.save(tmp_path / "m.ivm")
    back = LocalNovelty.from_bytes((tmp_path / "m.ivm").read_bytes())
    x = torch.rand(16, 5, 5, generator=g)
    assert back.writes == nov.writes == 4
    assert torch.equal(back.read(x).map, nov.read(x).map)
    with pytest.raises(MemoryInputError, match=r"expected \(16, gh, gw\)"):
        nov.step(torch.rand(15, 5, 5))


def test_event_decision_flags_rises_not_plateaus():
    r = StreamRanker(window=50, k=3, separation=5, decision="event")
    seq = [1.0] + [0.1] * 20 + [0.8] * 15 + [0.1] * 10 + [0.9] + [0.1] * 5
    flags = [i for i, s in enumerate(seq) if r.push(s).interesting]
    assert flags == [0, 21, 46]


def test_an_extreme_start_does_not_hide_the_next_rises_above_the_floor():
    # a stream's first frames against an empty memory score tens of floors; a cut 30 frames later (6 floors
    # over its neighbours at 1.5) must still be flagged
    seq = [90.0, 87.0, 60.0] + [1.5, 1.7] * 13 + [1.6, 6.2, 4.1]
    flags = {}
    for floor in (None, 1.5):
        r = StreamRanker(window=100, k=5, separation=10, decision="event", floor=floor)
        flags[floor] = [i for i, s in enumerate(seq) if r.push(s).interesting]
    assert flags[1.5] == [0, 30], flags
    assert flags[None] == [0], flags  # without a floor the spread is the window's own (no absolute scale)


@pytest.fixture(scope="module")
def bikes_frames(bikes):
    return {i: f for i, f in FrameSource(bikes, 320)}


def test_a_still_real_scene_stays_quiet_and_a_pasted_object_is_found(bikes_frames):
    from ivm.bench.paste import evaluate_case, pasted_case
    scene = [bikes_frames[100]] * 60  # a camera standing still on a real scene
    crop = bikes_frames[215][130:190, 140:200]  # a real patch of another shot
    case = pasted_case(scene, crop, start=30, moving=20, still=10)
    res = evaluate_case(case, IvmConfig(map_horizon=40), learn=[bikes_frames[100]] * 5)
    s = np.array(res["scores"])
    # the learned scene is not interesting, not even on the stream's first frame; the entry is flagged at once
    assert res["flagged"][0] == 30, res["flagged"]
    assert all(30 <= f <= 60 for f in res["flagged"])
    assert s[1:30].max() < s[30] / 5
    # the map keeps pointing at the object, moving and still (cells on it: 16 of 400)
    assert res["peak_on_object_moving"] >= 0.8 and res["peak_on_object_still"] >= 0.8, res
    without = evaluate_case(case, IvmConfig(map_horizon=0), learn=[bikes_frames[100]] * 5)
    assert without["peak_on_object_still"] < 0.5  # the score's own map has lost interest in it


def test_motion_of_a_panning_camera_is_compensated(bikes_frames):
    f = bikes_frames[100]
    cue = MotionCue((10, 10), size=240)
    cue(f)
    pan = np.roll(f, 6, axis=1)  # the whole view moves 6 px: the camera's motion
    still = MotionCue.speed_of(cue(pan))
    assert float(still[2:-2, 2:-2].median()) < 0.5  # most of the view: no motion left (px per frame)
    obj = pan.copy()
    obj[100:160, 100:160] = np.roll(pan[100:160, 100:160], 12, axis=1)  # something moves on its own
    moving = MotionCue.speed_of(cue(obj))
    assert float(moving[3:5, 3:5].mean()) > 3 * float(still[3:5, 3:5].mean()) + 1.0
    uncompensated = MotionCue((10, 10), size=240, compensate=False)
    uncompensated(f)
    assert float(MotionCue.speed_of(uncompensated(pan))[2:-2, 2:-2].median()) > 2.0  # 6 px at 320 = 4.5 at 240


def test_run_writes_maps_and_flags_every_cut_of_bikes(tmp_path, bikes):
    import json
    import subprocess
    import sys
    out = tmp_path / "run"
    res = subprocess.run([sys.executable, "-m", "ivm.cli", "run", str(bikes), "--out", str(out), "--maps"],
                         capture_output=True, text=True, timeout=600, env=clean_env())
    assert res.returncode == 0, res.stderr
    maps = np.load(out / "maps.npy")
    assert maps.dtype == np.float32 and maps.shape == (250, 20, 20)
    flagged = json.loads((out / "summary.json").read_text())["interesting"]
    for cut in (30, 187, 242):
        assert any(cut <= f <= cut + 3 for f in flagged), (cut, flagged)
    assert len(flagged) < 0.2 * 250


def test_memory_node_steps_local_features_and_returns_their_maps(tmp_path):
    from services.memory.node import MemoryNode
    from shared.config import MemorySettings
    from shared.wire import Features
    cfg = IvmConfig(patch_memory_size=64, motion_memory_size=32)
    node = MemoryNode(MemorySettings(name="m", file=str(tmp_path / "m.ivm")), cfg, 16, (3, 4))
    assert node.memory.channels == {"appearance": 4, "motion": 12}
    x = torch.rand(1, 16, 3, 4, generator=torch.Generator().manual_seed(3))
    msg = Features(camera="c", seq=0, capture_time=0.0, backbone="")
    first, again = node.online([(msg, x)])[0], node.online([(msg, x)])[0]
    assert len(first.map) == 3 and len(first.map[0]) == 4 and again.raw < first.raw
    state = node.state()
    assert (state.c, state.h, state.w, state.writes, state.frames) == (16, 1, 1, 2, 2)  # 4 appearance + 12 motion
    assert node.save_if_due(force=True)
    back = MemoryNode(MemorySettings(name="m", file=str(tmp_path / "m.ivm")), cfg, 16, (3, 4))
    assert back.state().writes == 2 and back.state().cubes_in_use == state.cubes_in_use


@pytest.fixture(scope="module")
def lite0_local():
    from services.encoder.extract import build_extractor
    return build_extractor(IvmConfig())


def test_a_route_driven_again_flags_almost_nothing_but_what_is_new_on_it_and_not_what_came_back(lite0_local):
    from ivm.bench.recall import route_case
    r = route_case(IvmConfig(), lite0_local, log=lambda m: None)
    assert r["new_object_pass2_flagged"] and r["new_object_pass3_flagged"], r
    assert r["flags_per_pass"][1] <= 2 and r["flags_per_pass"][2] <= 2, r  # 1% of a pass: the new objects' entries
    assert not r["returning_object_pass3_flagged"], r  # the pass-2 object, seen again on pass 3
    for cut, scores in r["cut_scores_per_pass"].items():
        assert max(scores[1:]) < 0.5 * scores[0], (cut, scores)  # a cut seen on pass 1 has lost its interest


def test_the_second_and_third_frames_of_a_new_scene_outrank_the_familiar_frames_before_it(lite0_local):
    from ivm.bench.recall import onset_case
    o = onset_case(IvmConfig(), lite0_local, log=lambda m: None)
    # a new scene stays interesting beyond its first frame: among the familiar (unlabelled) frames of the 60
    # before, its 1st and 2nd frames rank first or second, its 3rd (fading) still in the top third
    for t in (187, 250, 382):
        first, second, third = o["ranks_among_60_before"][t]
        assert first <= 2 and second <= 2 and third <= 20, o["ranks_among_60_before"]
    # and every new scene above the familiar frames of long windows too (delta 1), a weak cut above a van that passes
    # the still camera for 35 frames
    assert o["auc_op"][0] >= 0.85 and o["auc_op"][1] >= 0.9, o["auc_op"]


def test_while_the_camera_pans_a_new_objects_first_three_frames_outrank_the_sweep_before_it(lite0_local):
    """A window sweeping over a real scene, real objects appearing in the world under it (``ivm bench recall``'s
    panning case): each object's 1st frame tops the unlabelled frames of the 60 before it, its 2nd and 3rd stay
    in their top 3 and top 7 while the camera's own sweep goes on, and the sweep itself is rarely flagged."""
    from ivm.bench.recall import pan_case
    p = pan_case(IvmConfig(), lite0_local, log=lambda m: None)
    assert len(p["ranks_among_60_before"]) == 3, p["ranks_among_60_before"]
    for first, second, third in p["ranks_among_60_before"].values():
        assert first == 1 and second <= 3 and third <= 7, p["ranks_among_60_before"]
    assert p["auc_op"][0] >= 0.85 and p["auc_op"][1] >= 0.9, p["auc_op"]  # above the sweep in long windows too
    assert p["others_flagged_share"] < 0.05, p["flagged"]


def test_a_scene_shown_again_after_1000_frames_of_other_content_scores_under_a_quarter_of_its_first(lite0_local):
    from ivm.bench.recall import return_case
    (r,) = return_case(IvmConfig(), lite0_local, [1000], None, log=lambda m: None)
    assert r["first_showing"] > IvmConfig().interest_floor, r  # new the first time
    assert r["ratio"] is not None and r["ratio"] < 0.25, r  # still familiar 1000 frames later


def test_a_shifted_return_takes_all_its_other_content_that_many_frames_later():
    from ivm.bench.recall import return_sequence
    other, scene = torch.arange(1400.0)[:, None], torch.full((30, 1), -1.0)  # frame t of the other content holds t
    seq = return_sequence(other[:1250], scene, 1000, 0, 1000)  # no shift: the layout the figures were measured on
    assert torch.equal(seq, torch.cat([other[1000:1250], scene, other[:1000], scene]))
    short = return_sequence(other, scene, 250, 70, 1000)  # a shorter gap of the same run, shifted by 70
    assert torch.equal(short[:250, 0], torch.arange(1070.0, 1320.0)) and torch.equal(short[250:280], scene)
    assert torch.equal(short[280:530, 0], torch.arange(70.0, 320.0)) and torch.equal(short[530:], scene)


def test_the_two_pass_row_maximum_is_torchs_max_with_the_first_column():
    g = torch.Generator().manual_seed(1)
    for m in (16384, 5000, 4097, 300, 100, 33):
        s = torch.randn(40, m, generator=g)
        s[0] = 0.5  # a row of ties: the first column
        s[1, -1] = 9.0  # the maximum in the last, shorter group
        s[2, 5] = s[2, 4000 % m] = 9.0  # two maxima in different groups
        s[3] = float("-inf")
        s[3, m // 2] = 1.0
        for layout in (s, s.T.contiguous().T):  # row-major, and column-major as ``cosines_with`` gives
            v, i = row_max(layout)
            assert torch.equal(v, s.amax(1)) and torch.equal(i, s.argmax(1)), (m, layout.stride())


def test_the_two_pass_top_k_is_torchs_top_k():
    """Group maxima, then the best groups' columns: the same k values, best first, at their columns, for widths that
    are and are not a multiple of the group, with ties and with -inf."""
    g = torch.Generator().manual_seed(0)
    for m in (16384, 5000, 4097, 300):
        s = torch.randn(50, m, generator=g)
        s[:, :40] = 0.5  # ties
        s[3, 100:] = float("-inf")
        for k, layout in itertools.product((1, 16, 32), (s, s.T.contiguous().T)):
            v, i = top_rows(layout, k)
            want = s.topk(k, dim=1).values
            assert torch.equal(v, want) and torch.equal(s.gather(1, i), v), (m, k, layout.stride())
            assert bool((i < m).all()) and all(len(set(r.tolist())) == k for r in i)


def test_cosines_come_column_major_with_the_same_values():
    """The memory's product (B keys x m cubes), laid out cubes-first for speed, holds the same values as ``x @ M.T``
    and reads the same through the two-pass top-k."""
    g = torch.Generator().manual_seed(2)
    x = torch.nn.functional.normalize(torch.randn(400, 232, generator=g), dim=1)
    cubes = torch.nn.functional.normalize(torch.randn(5000, 232, generator=g), dim=1)
    s = cosines_with(x, cubes)
    assert s.shape == (400, 5000) and s.stride() == (1, 400)
    assert torch.allclose(s, x @ cubes.T, atol=1e-5)
    v, i = top_rows(s, 16)
    assert torch.equal(v, s.topk(16, dim=1).values) and torch.equal(s.gather(1, i), v)


def _hostile(data: bytes, **changes) -> bytes:
    """A saved local memory with its metadata changed as a hostile peer would (its arrays as they are)."""
    import io
    import json
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: np.array(z[k]) for k in z.files}
    meta = json.loads(bytes(arrays.pop("meta")).decode())
    for path, value in changes.items():
        *where, last = path.split(".")
        node = meta
        for k in where:
            node = node[k]
        node[last] = value
    buf = io.BytesIO()
    np.savez(buf, meta=np.frombuffer(json.dumps(meta).encode(), np.uint8), **arrays)
    return buf.getvalue()


def test_a_restore_or_merge_checks_sizes_and_values_before_it_allocates_or_changes_anything():
    """What a peer's snapshot claims is checked first: a size no setting allows, NaN or unbounded scales and
    familiar scores, and a deflate bomb are refused with one line; a merge reads a peer's cubes in use only."""
    import io
    import zipfile
    mem = LocalNovelty(8, 0, memory_size=64, familiar_after=1)
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        mem.step(torch.randn(8, 4, 4, generator=g), "cam")
    data = mem.to_bytes()
    assert LocalNovelty.from_bytes(data).mems["appearance"].used == mem.mems["appearance"].used  # the control
    peer = LocalNovelty.from_bytes(_hostile(data, **{"memories.appearance.n": 10**8}), fit=True)
    assert peer.mems["appearance"].n == max(2, mem.mems["appearance"].used)  # no 10**8 cubes allocated
    for changes, why in (({"memories.appearance.n": 10**8}, "at most"), ({"memories.appearance.used": 10**7}, "at"),
                         ({"scales": {"appearance": [float("nan"), 1.0]}}, "scale of appearance"),
                         ({"scales": {"appearance": [0.1, 1e12]}}, "scale of appearance"),
                         ({"familiar": {"appearance": [1e12]}}, "familiar scores")):
        with pytest.raises(MemoryInputError, match=why):
            LocalNovelty.from_bytes(_hostile(data, **changes))
    bomb = io.BytesIO()
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("meta.npy", data[:0] + b"\0" * 50_000_000)  # 50 MB of zeros in ~50 kB
    assert len(bomb.getvalue()) < 1_000_000
    with pytest.raises(MemoryInputError, match="unpack to 50000000 bytes"):
        LocalNovelty.from_bytes(bomb.getvalue())
