"""The visual memory against the paper's equations, written out by brute force."""

from __future__ import annotations

import math

import pytest
import torch

from services.memory import MemoryInputError, VisualMemory, interest_score, sharpen
from services.memory.cubes import merge_cubes, split_cubes
from services.memory.reference import PlainMemory


def brute_force_similarity(x: torch.Tensor, m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Max cosine over every circular shift, and the roll (dy, dx) that lines M_i up with x."""
    n, _, h, w = m.shape
    best = torch.full((n,), -math.inf, dtype=torch.float64)
    shift = torch.zeros(n, 2, dtype=torch.long)
    for i in range(n):
        for dy in range(h):
            for dx in range(w):
                rolled = torch.roll(m[i], (dy, dx), (-2, -1))
                cos = float((rolled * x).sum() / (rolled.norm() * x.norm()))
                if cos > best[i]:
                    best[i], shift[i] = cos, torch.tensor([dy, dx])
    return best, shift


@pytest.mark.parametrize("hw", [(6, 6), (5, 7), (4, 1), (1, 1), (3, 8)])
def test_fft_similarity_and_shift_equal_brute_force(hw):
    h, w = hw
    torch.manual_seed(1)
    mem = VisualMemory(7, 3, h, w, seed=2, dtype=torch.float64)
    mem.state = torch.randn(7, 3, h, w, dtype=torch.float64)
    x = torch.randn(3, h, w, dtype=torch.float64)
    res = mem.read(x)
    best, shift = brute_force_similarity(x, mem.state)
    assert torch.allclose(res.similarity, best, atol=1e-10)
    assert torch.equal(res.shifts, shift)


def test_translated_copy_is_recalled_with_its_shift():
    torch.manual_seed(0)
    mem = VisualMemory(50, 16, 10, 10, seed=0)
    stored = torch.rand(50, 16, 10, 10) ** 3
    mem.state = stored
    x = torch.roll(stored[17], (3, 6), (-2, -1))
    res = mem.read(x)
    assert res.similarity[17] == pytest.approx(1.0, abs=1e-5)
    assert int(res.similarity.argmax()) == 17
    assert res.shifts[17].tolist() == [3, 6]
    assert res.weights[17] > 0.999
    assert float(interest_score(x, res.features)) == pytest.approx(0.0, abs=1e-4)
    # without translation invariance the same copy is not recalled
    mem.translation = False
    assert float(interest_score(x, mem.read(x).features)) > 0.05


def test_write_weights_stay_finite_when_similarity_reaches_one():
    mem = VisualMemory(20, 4, 5, 5, seed=0)
    x = torch.rand(4, 5, 5)
    for _ in range(6):
        w = mem.write(x)
        assert torch.isfinite(w).all() and torch.isfinite(mem.state).all()
        assert float(w.sum()) == pytest.approx(1.0, abs=1e-5)
    assert float(w.max()) == pytest.approx(1.0, abs=1e-6)  # D = 1: all weight on one cube
    assert torch.isfinite(sharpen(torch.tensor([1.0, 1.0 + 1e-6, -1.0]), 5.0)).all()


def assert_steps_agree(fast: VisualMemory, plain: PlainMemory, keys, atol_f: float, atol_s: float) -> None:
    """Step both memories through ``keys``: readings, similarities, scores and the final state agree."""
    for t, x in enumerate(keys):
        a, b = fast.read(x), plain.read(x)
        scale = float(b.features.abs().max())
        assert float((a.features - b.features).abs().max()) <= atol_f * scale, f"step {t}: reading differs"
        assert float((a.similarity - b.similarity).abs().max()) <= atol_s, f"step {t}: similarity differs"
        sf, sp = fast.online_step(x), plain.online_step(x)
        assert abs(sf - sp) <= atol_s, f"step {t}: score {sf} vs {sp}"
    assert float((fast.state - plain.state).abs().max()) <= atol_f * float(plain.state.abs().max())


def _keys(plain_state: torch.Tensor, steps: int, seed: int, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    n, c, h, w = plain_state.shape
    out = []
    for t in range(steps):
        x = torch.rand(c, h, w, generator=g, dtype=dtype) ** 2
        if t % 4 == 0:  # a shifted, noisy copy of something stored: sparse weights
            x = torch.roll(plain_state[t % n], (t % h, (2 * t) % w), (-2, -1)) + 0.01 * x
        out.append(x)
    return out


@pytest.mark.parametrize("pending", [1, 3, 16])
def test_fast_memory_equals_plain_equations_exactly_in_float64(pending):
    mem = VisualMemory(24, 5, 6, 4, seed=3, dtype=torch.float64, read_eps=0.0, write_eps=0.0,
                       pending_capacity=pending)
    plain = PlainMemory(mem.state)
    assert_steps_agree(mem, plain, _keys(mem.state, 40, seed=pending), atol_f=1e-9, atol_s=1e-9)


def test_fast_memory_with_sparsity_stays_within_bounds():
    mem = VisualMemory(64, 8, 10, 10, seed=5)
    plain = PlainMemory(mem.state.double())
    keys = _keys(mem.state, 60, seed=9, dtype=torch.float32)
    assert_steps_agree(mem, plain, [k.float() for k in keys], atol_f=1e-4, atol_s=1e-5)


def test_sparse_reading_and_sparse_folding_equal_the_plain_equations():
    """Keys that are shifted copies of stored cubes: few cubes matter, so the reading and the
    folding of pending keys take their sparse paths (with their stated bounds)."""
    mem = VisualMemory(300, 6, 8, 8, seed=2, dtype=torch.float64, pending_capacity=4)
    plain = PlainMemory(mem.state)
    g = torch.Generator().manual_seed(3)
    keys = [torch.roll(mem.state[(7 * t) % 300], (t % 8, (3 * t) % 8), (-2, -1))
            + 0.001 * torch.rand(6, 8, 8, generator=g, dtype=torch.float64) for t in range(24)]
    assert_steps_agree(mem, plain, keys, atol_f=1e-6, atol_s=1e-6)
    res = mem.read(keys[0])
    assert int((res.weights > mem.read_eps / mem.n).sum()) < mem.n // 16  # the sparse reading ran


def test_copies_of_recently_read_cubes_are_used_replaced_and_forgotten_on_folding():
    """A camera that dwells on scenes reads the same cubes again (from their copies); more scenes
    than copies evict the least recent; folding forgets them all.  Every reading stays exact."""
    g = torch.Generator().manual_seed(8)
    scenes = torch.rand(6, 4, 6, 6, generator=g, dtype=torch.float64) ** 3
    state = torch.rand(160, 4, 6, 6, generator=g, dtype=torch.float64) ** 3
    spread = torch.tensor([s + 53 * k for s in range(6) for k in range(3)])  # apart: not read in place
    state[spread] = scenes.repeat_interleave(3, 0) + 1e-4 * state[spread]  # three near-copies of each scene
    mem = VisualMemory(160, 4, 6, 6, seed=4, dtype=torch.float64, pending_capacity=16)
    mem.state = state
    plain = PlainMemory(mem.state)
    cap = mem.store.owner.numel()
    assert cap == 160 // 16
    held = []
    for t in range(30):
        x = torch.roll(scenes[(t // 3) % 6], (t % 6, 1), (-2, -1)) + 0.001 * torch.rand(4, 6, 6, generator=g,
                                                                                    dtype=torch.float64)
        a, b = mem.read(x), plain.read(x)
        assert float((a.features - b.features).abs().max()) <= 1e-9 * float(b.features.abs().max()), t
        held.append(int((mem.store.owner >= 0).sum()))
        assert abs(mem.online_step(x) - plain.online_step(x)) < 1e-9
    assert max(held) == cap  # all copies used, then the least recent replaced
    live = (mem.store.owner >= 0).nonzero().squeeze(1)  # the slots and their cubes agree
    assert live.numel() and torch.equal(mem.store.slot_of[mem.store.owner[live]], live)
    assert int((mem.store.slot_of >= 0).sum()) == live.numel()
    assert torch.allclose(mem.state, plain.state, atol=1e-9)  # folds the pending keys...
    assert int((mem.store.owner >= 0).sum()) == 0  # ...and forgets the copies
    x = scenes[0]
    assert torch.allclose(mem.read(x).features, plain.read(x).features, atol=1e-9)


def test_relaying_the_cubes_changes_no_result():
    """Cubes moved to other columns (any order, several times): every reading, score, weight,
    shift and the state are still the plain equations', per cube, and files are in cube order."""
    g = torch.Generator().manual_seed(3)
    n, c, h, w = 64, 4, 5, 5
    mem = VisualMemory(n, c, h, w, seed=1, dtype=torch.float64, pending_capacity=8)
    plain = PlainMemory(mem.state)
    for t in range(40):
        if t in (5, 17, 30):
            mem._reorder(torch.randperm(n, generator=g))
        x = torch.rand(c, h, w, generator=g, dtype=torch.float64) ** 2
        if t % 2 == 0:  # a shifted copy of a stored cube: sparse weights
            x = torch.roll(plain.state[(7 * t) % n], (t % h, 1), (-2, -1)) + 0.01 * x
        a, b = mem.read(x), plain.read(x)
        assert float((a.features - b.features).abs().max()) <= 1e-9 * float(b.features.abs().max()), t
        assert float((a.similarity - b.similarity).abs().max()) <= 1e-9, t
        assert float((a.weights - b.weights).abs().max()) <= 1e-9, t
        assert torch.equal(a.shifts, b.shifts), t
        step = mem.online_step_batch(x)
        assert abs(float(step.scores[0]) - plain.online_step(x)) <= 1e-9, t
    assert mem.store.col is not None and not torch.equal(mem.store.col, torch.arange(n))
    assert float((mem.state - plain.state).abs().max()) <= 1e-9
    again = VisualMemory.from_bytes(mem.to_bytes(), dtype=torch.float64)
    assert again.store.col is None and torch.equal(again.state, mem.state)
    x = plain.state[3]
    assert torch.allclose(again.read(x).weights, mem.read(x).weights, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16, torch.float16])
def test_relaying_moves_the_cubes_bit_for_bit(dtype):
    mem = VisualMemory(40, 3, 4, 4, seed=2, dtype=dtype)
    mem.write(torch.rand(3, 4, 4))  # a pending key: folded first
    before, snap = mem.state, mem.to_bytes()
    mem._reorder(torch.randperm(40, generator=torch.Generator().manual_seed(1)))
    assert torch.equal(mem.state, before) and mem.to_bytes() == snap
    assert torch.equal(VisualMemory.from_bytes(snap, dtype=dtype).state, before)  # (bfloat16 saved as float32)


def test_cubes_read_together_are_laid_side_by_side_and_then_read_in_place():
    """Each scene's ten copies lie scattered: the first readings copy them, the folds put the
    cubes that one key matched best next to each other, later readings need no copies.  Exact."""
    g = torch.Generator().manual_seed(5)
    n, c, h, w, k = 240, 4, 5, 5, 24
    scenes = torch.rand(k, c, h, w, generator=g, dtype=torch.float64) ** 3
    state = scenes[torch.arange(n) % k] + 1e-6 * torch.rand(n, c, h, w, generator=g, dtype=torch.float64)
    mem = VisualMemory(n, c, h, w, seed=0, dtype=torch.float64, pending_capacity=16)
    mem.state = state
    plain = PlainMemory(state)
    copied, laid = [], None
    for t in range(48):
        x = torch.roll(scenes[t % k], (t % h, 1), (-2, -1)) + 0.01 * torch.rand(c, h, w, generator=g,
                                                                                dtype=torch.float64)
        assert abs(mem.online_step(x) - plain.online_step(x)) <= 1e-9, t
        copied.append(mem.store.copied)  # cubes copied since the last fold (every 16 writes)
        if laid is None and mem.store.col is not None:
            laid = t
    assert copied[14] == 150 and laid == 16  # scattered: 10 copies per reading, re-laid at the first fold
    assert max(copied[33:]) == 0  # every scene seen since: read in place
    cols = mem.store.col[torch.arange(n) % k == 3].sort().values  # one scene's cubes: side by side
    assert torch.equal(cols, torch.arange(int(cols[0]), int(cols[0]) + n // k))
    assert float((mem.state - plain.state).abs().max()) <= 1e-9 * float(plain.state.abs().max())


def test_a_memory_only_read_is_relaid_too():
    """No writes, so no folds: the reading itself re-lays the cubes once scattered readings have
    copied more than n/8 cubes (then twice as many); scenes read again end up read in place."""
    g = torch.Generator().manual_seed(7)
    n, c, h, w, k = 240, 4, 5, 5, 24
    scenes = torch.rand(k, c, h, w, generator=g, dtype=torch.float64) ** 3
    state = scenes[torch.arange(n) % k] + 1e-6 * torch.rand(n, c, h, w, generator=g, dtype=torch.float64)
    mem = VisualMemory(n, c, h, w, seed=0, dtype=torch.float64)
    mem.state = state
    plain = PlainMemory(state)
    copied = []
    for t in range(2 * k):
        x = torch.roll(scenes[t % k], (t % h, 1), (-2, -1)) + 0.01 * torch.rand(c, h, w, generator=g,
                                                                                dtype=torch.float64)
        a, b = mem.read(x), plain.read(x)
        assert float((a.features - b.features).abs().max()) <= 1e-9 * float(b.features.abs().max()), t
        assert float((a.weights - b.weights).abs().max()) <= 1e-6, t  # (ten copies 1e-6 apart: ill-conditioned)
        copied.append(mem.store.copied)
    assert mem.store.col is not None and mem.writes == 0
    batch = torch.stack([torch.roll(scenes[t], (1, 2), (-2, -1)) + 0.01 * torch.rand(c, h, w, generator=g,
                                                                                  dtype=torch.float64)
                         for t in (2, 9, 17)])
    got = mem.read(batch)  # three scenes at once: their ranges read in place for the three keys
    for b in range(3):
        want = plain.read(batch[b])
        assert float((got.features[b] - want.features).abs().max()) <= 1e-9 * float(want.features.abs().max())
    assert max(copied) > 0 and copied[-k // 2:] == [0] * (k // 2)  # scenes read again: in place


def test_relaying_backs_off_when_readings_stay_scattered():
    """Each key reads a new handful of scattered cubes: re-laying cannot put them side by side,
    so each re-laying makes the next one wait for twice as many copies (not one per fold)."""
    g = torch.Generator().manual_seed(6)
    n, c, h, w = 256, 4, 5, 5
    state = torch.rand(n, c, h, w, generator=g) ** 3
    mem = VisualMemory(n, c, h, w, seed=0, pending_capacity=64, read_rate=50.0)
    mem.state = state
    layouts = []
    for _ in range(448):  # 7 folds
        pick = torch.randperm(n, generator=g)[:3]  # a mixture of three cubes: a new set every step
        mem.online_step(state[pick].mean(0) + 0.01 * torch.rand(c, h, w, generator=g))
        if mem.store.cube is not None and (not layouts or layouts[-1] is not mem.store.cube):
            layouts.append(mem.store.cube)
    assert 1 <= len(layouts) <= 3  # (one per fold without the back-off)
    assert mem.store.reorder_at >= 4 * (n // 8)


def test_ablation_switches_match_the_plain_equations():
    for translation, tangent in [(False, True), (True, False), (False, False)]:
        mem = VisualMemory(16, 4, 5, 5, seed=1, dtype=torch.float64, translation=translation, tangent=tangent)
        plain = PlainMemory(mem.state, translation=translation, tangent=tangent)
        assert_steps_agree(mem, plain, _keys(mem.state, 20, seed=2), atol_f=1e-6, atol_s=1e-7)


def test_batched_writes_equal_sequential_writes_and_reads_see_the_state_before():
    torch.manual_seed(0)
    a = VisualMemory(30, 6, 5, 5, seed=4, dtype=torch.float64)
    b = VisualMemory(30, 6, 5, 5, seed=4, dtype=torch.float64)
    xs = torch.rand(4, 6, 5, 5, dtype=torch.float64)
    reads_before = [b.read(x) for x in xs]
    res = a.online_step_batch(xs)
    seq_w = torch.stack([b.write(x) for x in xs])
    assert torch.allclose(res.write_weights.double(), seq_w, atol=1e-10)
    assert torch.allclose(a.state, b.state, atol=1e-10)
    for k in range(4):
        assert torch.allclose(res.reading.features[k], reads_before[k].features, atol=1e-10)


@pytest.mark.parametrize("batch", [1, 4])
def test_learn_step_equals_plain_write_then_read_in_float64(batch):
    """One stream of the state serves both the write's D and the read after it; a batch of 4
    takes the complex product path, a single key the real one."""
    mem = VisualMemory(24, 5, 6, 4, seed=7, dtype=torch.float64, read_eps=0.0, write_eps=0.0, pending_capacity=5)
    plain = PlainMemory(mem.state)
    keys = _keys(mem.state, 24, seed=11)
    for t in range(0, len(keys), batch):
        xs = torch.stack(keys[t:t + batch])
        res = mem.learn_step_batch(xs)
        for x in xs:
            plain.write(x)
        for b, x in enumerate(xs):  # the batch's reads come after all of its writes
            assert torch.allclose(res.reading.features[b], plain.read(x).features, atol=1e-9)
    assert torch.allclose(mem.state, plain.state, atol=1e-9)


def test_learn_step_writes_then_reads():
    mem = VisualMemory(40, 4, 6, 6, seed=0)
    x = torch.rand(4, 6, 6)
    before = float(interest_score(x, mem.read(x).features))
    after = float(interest_score(x, mem.learn_step(x).features))
    assert after < before
    assert mem.writes == 1


def test_writing_vector_experiment_tangent_keeps_key_one():
    from ivm.experiments import write_two_keys
    tan = write_two_keys(tangent=True)
    plain = write_two_keys(tangent=False)
    # both learn f1 in its five writes
    assert tan["f1"][5] > 0.99 and plain["f1"][5] > tan["f1"][0]
    # while f2 is written: the tangent keeps f1, plain softmax(gamma D) lets it fade
    assert min(tan["f1"][6:]) > 0.99
    assert plain["f1"][-1] < plain["f1"][5] - 0.01
    assert tan["f2"][-1] > 0.99


def test_capacity_experiment_small_memory_forgets_first_key():
    from ivm.experiments import write_two_keys
    small, large = write_two_keys(n=1), write_two_keys(n=100)
    assert small["f1"][5] > 0.99 and large["f1"][5] > 0.99
    assert small["f1"][-1] < 0.9 < 0.99 < large["f1"][-1]


def test_rates_are_settable_and_validated():
    mem = VisualMemory(10, 2, 3, 3)
    mem.read_rate, mem.write_rate = 1.5, 0.2
    assert (mem.read_rate, mem.write_rate) == (1.5, 0.2)
    for bad in (0, -1, float("nan"), "x"):
        with pytest.raises(MemoryInputError, match="write_rate"):
            mem.write_rate = bad
    assert (mem.read_rate, mem.write_rate) == (1.5, 0.2)  # unchanged by the refused values


def test_seeded_initial_state():
    a, b, c = VisualMemory(5, 2, 3, 3, seed=1), VisualMemory(5, 2, 3, 3, seed=1), VisualMemory(5, 2, 3, 3, seed=2)
    assert torch.allclose(a.state, b.state) and not torch.allclose(a.state, c.state)
    # clamped at 0, up to the float32 rounding of the stored spectrum
    assert float(a.state.min()) >= -1e-6 and abs(float(a.state.mean()) - 0.05) < 0.01


@pytest.mark.parametrize("bad,msg", [(torch.rand(3, 4, 4), "shape"), (torch.rand(2, 5, 5, 5), "shape"),
                                     (torch.full((2, 4, 4), float("nan")), "NaN"),
                                     (torch.ones(2, 4, 4, dtype=torch.long), "floating"), ([1, 2], "Tensor")])
def test_bad_features_are_refused_and_change_nothing(bad, msg):
    mem = VisualMemory(5, 2, 4, 4)
    good = torch.rand(2, 4, 4)
    for op in (mem.read, mem.write, mem.online_step, mem.learn_step):  # the positive control: the same path
        op(good)
    assert mem.writes == 3  # write, online step, learn step
    before = mem.state.clone()
    for op in (mem.read, mem.write, mem.online_step, mem.learn_step):
        with pytest.raises(MemoryInputError, match=msg):
            op(bad)
    assert torch.equal(mem.state, before) and mem.writes == 3


def test_save_load_roundtrip_and_corrupt_file(tmp_path):
    mem = VisualMemory(12, 3, 4, 4, read_rate=2.0, write_rate=3.0, seed=7, backbone="efficientnet-lite0")
    for _ in range(5):
        mem.online_step(torch.rand(3, 4, 4))
    path = mem.save(tmp_path / "m.ivm")
    back = VisualMemory.load(path)
    assert torch.allclose(back.state, mem.state, atol=1e-6)
    meta = back.metadata()
    assert (meta["n"], meta["c"], meta["h"], meta["w"], meta["writes"]) == (12, 3, 4, 4, 5)
    assert (meta["read_rate"], meta["write_rate"], meta["backbone"]) == (2.0, 3.0, "efficientnet-lite0")
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind
    bad = tmp_path / "bad.ivm"
    bad.write_bytes(b"garbage" * 10)
    with pytest.raises(MemoryInputError, match="not a valid ivm memory file"):
        VisualMemory.load(bad)
    with pytest.raises(MemoryInputError, match="cannot read"):
        VisualMemory.load(tmp_path / "missing.ivm")
    truncated = tmp_path / "t.ivm"
    truncated.write_bytes(path.read_bytes()[:200])
    with pytest.raises(MemoryInputError):
        VisualMemory.load(truncated)


def test_cubes_split_and_merge():
    x = torch.arange(2 * 10 * 10, dtype=torch.float32).reshape(2, 10, 10)
    tiles = split_cubes(x, (5, 5))
    assert tiles.shape == (4, 2, 5, 5)
    assert torch.equal(tiles[1], x[:, :5, 5:])
    assert torch.equal(merge_cubes(tiles, (2, 2)), x)
    with pytest.raises(MemoryInputError, match="does not tile"):
        split_cubes(x, (3, 3))


def test_memory_cubes_in_use_follow_the_write_weights_and_nbytes_the_dtype():
    """cubes_in_use counts the cubes whose total write weight (the sum of their w) reached 0.5; nbytes is
    the state's size (float32: 4 bytes a value, half precision about half) plus small extras."""
    mem = VisualMemory(10, 2, 3, 3, seed=0)
    assert mem.cubes_in_use() == 0
    g = torch.Generator().manual_seed(2)
    total = torch.zeros(10, dtype=torch.float64)
    for _ in range(6):
        total += mem.write(torch.rand(2, 3, 3, generator=g)).double()
    want = int((total >= 0.5).sum())
    assert 1 <= want < 10 and mem.cubes_in_use() == want
    assert torch.allclose(mem.usage, total, atol=1e-6)
    values = 1000 * 32 * 8 * 8
    full = VisualMemory(1000, 32, 8, 8, pending_capacity=4).nbytes()
    half = VisualMemory(1000, 32, 8, 8, pending_capacity=4, dtype=torch.float16).nbytes()
    assert 4 * values <= full <= 1.2 * 4 * values  # the spectrum, then 1/16 copies, norms, 4 pending keys
    assert 2 * values <= half <= 0.65 * full


def test_initial_state_is_normal_0_05_0_027_clamped_at_zero():
    """The authors' initial memory: N(0.05, 0.027) clamped at 0, reproducible from its seed."""
    x = VisualMemory(2000, 8, 4, 4, seed=3).state.double().flatten()
    mu, sd = 0.05, 0.027
    a = mu / sd
    cdf, pdf = 0.5 * (1 + math.erf(a / math.sqrt(2))), math.exp(-a * a / 2) / math.sqrt(2 * math.pi)
    mean = mu * cdf + sd * pdf  # of max(0, N(mu, sd^2))
    second = (mu * mu + sd * sd) * cdf + mu * sd * pdf
    zero = x.abs() < 1e-6  # (the state comes back through the packed spectrum: zeros within float32 rounding)
    assert float(x.min()) > -1e-6 and abs(float(zero.double().mean()) - (1 - cdf)) < 0.003
    assert abs(float(x.mean()) - mean) < 3e-4
    assert abs(float(x.std()) - math.sqrt(second - mean * mean)) < 3e-4
    assert torch.equal(VisualMemory(2000, 8, 4, 4, seed=3).state, VisualMemory(2000, 8, 4, 4, seed=3).state)
    assert not torch.equal(VisualMemory(20, 8, 4, 4, seed=3).state, VisualMemory(20, 8, 4, 4, seed=4).state)


@pytest.mark.parametrize("dtype,tol", [(torch.float16, 0.01), (torch.bfloat16, 0.02)])
def test_half_precision_state_follows_float64_on_features_of_real_magnitude(dtype, tol):
    """320 channels of ReLU-like features (the zero-frequency product over them exceeds float16's
    65504): the products are accumulated in float32, so scores stay finite and close to float64's,
    cosines never pass 1, and the tracked norms are those of what is stored."""
    g = torch.Generator().manual_seed(11)
    scenes = torch.relu(torch.randn(4, 320, 10, 10, generator=g) * 3 + 1)
    half = VisualMemory(60, 320, 10, 10, seed=0, dtype=dtype, pending_capacity=8)
    ref = VisualMemory(60, 320, 10, 10, seed=0, dtype=torch.float64, pending_capacity=8)
    assert float(scenes.flatten(1).pow(2).sum(1).min()) > 65504  # <x, M> for M like x: past float16's range
    for t in range(40):
        x = torch.roll(scenes[t // 10], (t % 3, 0), (-2, -1)) + 0.1 * torch.rand(320, 10, 10, generator=g)
        a, b = half.online_step_batch(x), ref.online_step_batch(x.double())
        assert bool(torch.isfinite(a.scores).all()) and bool(torch.isfinite(a.reading.features).all()), t
        assert abs(float(a.scores[0]) - float(b.scores[0])) <= tol, t
        assert float(a.reading.similarity.max()) <= 1.0 + 1e-6, t
    stored = half.state.double().flatten(1).pow(2).sum(1)  # folds the pending keys
    assert torch.allclose(half.store.sqnorm, stored, rtol=1e-5)
    assert half.nbytes() < 0.6 * VisualMemory(60, 320, 10, 10, dtype=torch.float32).nbytes()


def test_a_saved_memory_goes_on_bit_for_bit_like_the_one_that_was_saved():
    """Files keep the pending writes (saving folds nothing in): a memory saved and loaded at any
    write goes on exactly as the uninterrupted one, folds included (the durability promise)."""
    g = torch.Generator().manual_seed(4)
    frames = [torch.rand(16, 6, 6, generator=g) for _ in range(40)]
    a = VisualMemory(200, 16, 6, 6, pending_capacity=16)
    b = VisualMemory(200, 16, 6, 6, pending_capacity=16)
    for i, x in enumerate(frames):
        assert a.online_step(x) == b.online_step(x), i
        if i in (5, 21, 30):  # pending keys waiting (16 per fold)
            assert b.pending.k > 0
            b = VisualMemory.from_bytes(b.to_bytes())
            assert b.pending.capacity == 16
    assert torch.equal(a.state, b.state) and a.writes == b.writes == 40
    legacy = VisualMemory(200, 16, 6, 6)  # a file without pending writes (format 2) still loads
    legacy.online_step(frames[0])
    legacy.flush()
    assert torch.equal(VisualMemory.from_bytes(legacy.to_bytes()).state, legacy.state)
