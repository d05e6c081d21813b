"""The memory's candidate search (services/memory/search.py): the graph finds what brute force finds, on real
features, and a memory restored from disk answers as before.  The exact search is the reference throughout."""

import copy

import numpy as np
import torch

from services.memory import search as search_mod
from services.memory.local import LocalNovelty
from services.memory.patches import PatchMemory
from services.memory.search import ExactSearch, GraphSearch, make_search, recall_against_exact

RECALL = 0.99  # the stated recall of the default search against exact on real features (bench/README.md)
IN_STREAM = 0.98  # and of a stream's frames read in turn, the keys its last read serves re-using its lists


def _keys(x: torch.Tensor) -> torch.Tensor:
    """(gh * gw, C) a frame's keys from its features (C, gh, gw)."""
    return x.flatten(1).T.contiguous()


class Guess(ExactSearch):
    """The positive control: any cubes, re-scored exactly."""

    def top(self, unit, used, u, k, recent=None, grid=None, remember=True, groups=None):
        idx = torch.randint(0, used, (len(u), k), generator=torch.Generator().manual_seed(0))
        return (unit[idx] * u[:, None]).sum(2).sort(1, descending=True).values, idx


def _filled(bikes_features: torch.Tensor, search: str, n: int = 4096) -> PatchMemory:
    """A memory of n cubes written online (read, then write) with bikes.mp4's frames, then flipped, until full."""
    mem = PatchMemory(n, bikes_features.shape[1], search=search)
    for x in torch.cat([bikes_features, bikes_features.flip(3), bikes_features.flip(2)]):
        mem.write(_keys(x))
    return mem


def test_the_graph_finds_the_exact_top_k_on_real_features(bikes_features, monkeypatch):
    """Frames the memory has not seen (a turned view of bikes.mp4) read through the graph, as a frame's keys
    (re-scored by tiles of the grid) and as keys without a grid (against the whole pool): their 32 most similar
    cubes, as exact as brute force to RECALL, and a search that only guessed would not come near.  The features'
    grid is 10 x 10, the default tile's size: tiles of 5 here, so that the grid has four."""
    monkeypatch.setattr(search_mod, "TILE", 5)
    mem = _filled(bikes_features, "graph")
    assert isinstance(mem.search, GraphSearch) and mem.used > 2000 and mem.merges > 0
    recalls, tiled, guessed = [], [], []
    for x in bikes_features.transpose(2, 3)[::10]:
        u, grid = torch.nn.functional.normalize(_keys(x), dim=1), tuple(x.shape[1:])
        assert grid[0] * grid[1] > 2 * search_mod.TILE ** 2  # more than one tile
        got, idx = mem.search.top(mem._unit, mem.used, u, 32, "turned", grid)
        assert torch.allclose(got, (mem._unit[idx] * u[:, None]).sum(2), atol=1e-5)  # re-scored exactly
        recalls.append(recall_against_exact(mem.search, mem._unit, mem.used, u, 32))
        tiled.append(recall_against_exact(mem.search, mem._unit, mem.used, u, 32, grid))
        guessed.append(recall_against_exact(Guess(), mem._unit, mem.used, u, 32))
    assert np.mean(recalls) >= RECALL, recalls
    assert np.mean(tiled) >= RECALL, tiled
    assert np.mean(guessed) < 0.5, guessed  # the measure can fail


def test_a_streams_keys_its_last_read_cannot_serve_ask_the_graph_every_other_read(bikes_features, monkeypatch):
    """A stream of frames the memory has not seen (a turned view of bikes.mp4, its camera moving, its cuts) read in
    turn: the keys its last read cannot serve ask the graph on every other read of their cell, each read's recall
    against exact (measured as the stream's next read, before it) stays at IN_STREAM, as when they ask at every read,
    which asks the graph for far more keys (on this view: ~1.9x)."""
    frames = bikes_features.transpose(2, 3)[:60]
    base = _filled(bikes_features, "graph")
    out = {}
    for every_other in (True, False):
        monkeypatch.setattr(search_mod, "ASK_EVERY_OTHER", every_other)
        mem = copy.deepcopy(base)
        s, asked, recalls = mem.search, [], []
        for x in frames:
            u, grid = torch.nn.functional.normalize(_keys(x), dim=1), tuple(x.shape[1:])
            recalls.append(recall_against_exact(s, mem._unit, mem.used, u, 32, grid, "turned"))
            before = s.asked
            s.top(mem._unit, mem.used, u, 32, "turned", grid)
            asked.append(s.asked - before)
        out[every_other] = (np.array(asked), np.mean(recalls))
    (half, half_recall), (every, every_recall) = out[True], out[False]
    assert half_recall >= IN_STREAM and every_recall >= IN_STREAM, (half_recall, every_recall)
    assert half[1:].sum() < 0.75 * every[1:].sum(), (half.sum(), every.sum())  # the first read asks for every key
    assert half[0] == every[0] == 100


def test_online_scores_with_the_graph_follow_the_exact_ones(bikes_features):
    """The same real stream (bikes.mp4 three times: its cuts, then familiar) scored by two memories of 4096 cubes,
    one searched by the graph, one exactly.  The memory fills within the first pass and merges ~1800 times: a
    cube the graph misses changes a write, and the two memories drift apart a little (bench/README.md: 2% of the
    mean score), but the same frames stand out."""
    runs = {}
    for search in ("graph", "exact"):
        mem = LocalNovelty(bikes_features.shape[1], 0, memory_size=4096, search=search, familiar_after=3)
        runs[search] = np.array([mem.step(x, "cam").score for x in torch.cat([bikes_features] * 3)])
    g, e = runs["graph"], runs["exact"]
    assert np.abs(g - e).mean() < 0.05 * np.abs(e).mean(), np.abs(g - e).mean()
    assert np.corrcoef(g, e)[0, 1] > 0.998
    assert len(set(np.argsort(-e)[:10]) & set(np.argsort(-g)[:10])) >= 8  # the same frames stand out


def test_a_memory_restored_from_disk_answers_as_before(bikes_features, tmp_path):
    """A graph-searched memory saved and loaded (its graph rebuilt from the cubes) reads the next frames as the
    one that stayed up, and goes on learning alike: the same scores on nine frames in ten (a rebuilt graph is not
    the grown one: a few keys find a cube more or fewer), and close on the rest."""
    mem = LocalNovelty(bikes_features.shape[1], 0, memory_size=4096, search="graph")
    for x in bikes_features[:150]:
        mem.step(x, "cam")
    back = LocalNovelty.from_bytes(mem.to_bytes())
    assert isinstance(back.mems["appearance"].search, GraphSearch)
    assert back.mems["appearance"].search.stats()["indexed"] == mem.mems["appearance"].used
    a = [mem.step(x, "cam").score for x in bikes_features[150:]]
    b = [back.step(x, "cam").score for x in bikes_features[150:]]
    d = np.abs(np.array(a) - b)
    assert (d < 1e-3).mean() >= 0.9 and d.mean() < 0.01 * np.abs(a).mean(), d
    exact = LocalNovelty.from_bytes(mem.to_bytes(), search="exact")
    assert isinstance(exact.mems["appearance"].search, ExactSearch)


def test_auto_searches_small_memories_exactly_and_large_ones_by_the_graph():
    assert isinstance(make_search("auto", 2048, 8), ExactSearch)
    assert isinstance(make_search("auto", 16384, 8), GraphSearch)
    try:
        make_search("faiss", 16384, 8)
    except ValueError as e:
        assert "faiss" in str(e)
    else:
        raise AssertionError("an unknown search was accepted")


def _churn(s, unit: torch.Tensor, g: torch.Generator, until, each: int = 256) -> int:
    """Writes that move ``each`` random cubes (re-indexed as online writes do) until ``until(s)``; how many."""
    n, c = unit.shape
    rounds = 0
    while not until(s):
        rows = torch.randperm(n, generator=g)[:each]
        unit[rows] = torch.nn.functional.normalize(torch.randn(each, c, generator=g), dim=1)
        s.moved(unit, rows)
        s.maintain(unit, n)
        rounds += 1
    return rounds


def test_a_graph_churned_by_moves_is_built_anew_on_its_own_thread_and_finds_the_exact_neighbours_again():
    from services.memory.search import REBUILD_AFTER, REBUILD_SWAP, GraphSearch, recall_against_exact
    n, c = 2048, 32
    runs = []
    for run in range(3):  # the swap comes at a fixed write, so the first two runs end with the same graph
        g = torch.Generator().manual_seed(0)
        unit = torch.nn.functional.normalize(torch.randn(n, c, generator=g), dim=1)
        s = GraphSearch(n, c)
        s.moved(unit, torch.arange(n))
        s.maintain(unit, n, everything=True)
        assert s.rebuilds == 0 and int(s.in_graph.sum()) == n
        rounds = _churn(s, unit, g, lambda s: s.next is not None)
        assert rounds * 256 >= REBUILD_AFTER * n  # not before the churn it waits for
        started = s.epoch
        assert s.rebuilds == 0 and s.stats()["rebuilding"]  # the old graph serves while the new one is built
        if run == 2:  # a copy taken meanwhile goes on with its own new graph, re-indexed on the caller's thread
            s, first = copy.deepcopy(s), s
            first.clear()  # and the first one's thread ends
            assert first.next is None and not first.stats()["rebuilding"]
        _churn(s, unit, g, lambda s: s.rebuilds == 1, each=4)  # a write moves ~30 of 16384 cubes online
        assert s.epoch == started + REBUILD_SWAP and s.next is None and s.removed <= s.reindex
        s.maintain(unit, n, everything=True)
        assert int(s.in_graph.sum()) == n and not bool(s.fresh.any())
        assert torch.equal(s.indexed, unit)  # every cube indexed as it is now
        keys = torch.nn.functional.normalize(torch.randn(64, c, generator=g), dim=1)
        runs.append(s.top(unit, n, keys, 16))
        new = GraphSearch(n, c)  # a graph built once over the same cubes: what the rebuilt one must match
        new.moved(unit, torch.arange(n))
        new.maintain(unit, n, everything=True)
        got, want = recall_against_exact(s, unit, n, keys, 16), recall_against_exact(new, unit, n, keys, 16)
        assert got >= want - 0.01 and want >= 0.95, (got, want)  # as good, less what moved while it was built
    assert all(torch.equal(a, b) for a, b in zip(runs[0], runs[1], strict=True))


def test_an_exact_match_the_graph_misses_is_found_among_the_cubes_written_with_those_it_found(bikes_features,
                                                                                              monkeypatch):
    """A frame read again after the memory wrote it has an exact match (cosine 1) for its new cells.  Six of them,
    each made by the same write as one of its key's next 4 most similar cubes, taken out of the graph (as a graph
    churned by removes and adds loses a node's links: bench/README.md): the read's keys least like what the graph
    still finds get most of them back from the write that made them with the cubes found; without that second
    chance all are lost."""
    mem = _filled(bikes_features, "graph")
    x = bikes_features.transpose(2, 3)[40]
    mem.write(_keys(x))
    while bool(mem.search.fresh[:mem.used].any()):
        mem.search.maintain(mem._unit, mem.used)
    u, grid = torch.nn.functional.normalize(_keys(x), dim=1), tuple(x.shape[1:])
    best, idx = ExactSearch().top(mem._unit, mem.used, u, 5)
    born = mem.born[:mem.used]
    # keys written as new cubes (cosine 1), unmatched but for them (the next under ``match``: a miss makes them look
    # novel), whose write also made one of their next 4 most similar cubes
    hidden = [k for k in range(len(u)) if best[k, 0] > 0.9999 and best[k, 1] < mem.match
              and bool((born[idx[k, 1:]] == born[idx[k, 0]]).any())][:6]
    assert len(hidden) == 6
    mem.search.graph.remove(np.asarray([int(idx[k, 0]) for k in hidden], dtype=np.uint64))  # in_graph stays True
    found, default = {}, search_mod.SECOND_KEYS
    for keys in (default, 0):
        monkeypatch.setattr(search_mod, "SECOND_KEYS", keys)
        got, _ = mem.search.top(mem._unit, mem.used, u, 16, None, grid, groups=born)
        found[keys] = int((got[hidden, 0] > 0.9999).sum())
    assert found[0] == 0, found  # the graph alone misses them: the test can fail
    assert found[default] >= 2 * len(hidden) // 3, found
