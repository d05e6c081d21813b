"""Finding a key's most similar cubes (eq. (3)'s top k) in a patch memory: exactly, or through a graph index.

A patch memory reads each key against the few cubes most similar to it (``PatchMemory.top``).  Finding
them is the memory's cost: brute force multiplies every key with every cube, so a frame's step grows
with the memory.  Two searches, one interface:

* ``ExactSearch``: the product with every cube in use and its top k (the paper preset's memories, the
  tests' reference, and small memories, where it is the fastest).
* ``GraphSearch``: candidates from an HNSW graph (usearch, 8-bit) over the cubes as they were when
  indexed, plus every cube not indexed as it is now (``fresh``: new, or moved since).  The candidates
  of a frame's keys are pooled, and every key is re-scored exactly against the pool as the cubes are
  now: a key finds what its neighbours in the frame found too (a frame's keys overlap, as in PatchMatch's
  propagation), so a cube the graph misses for one key is rarely missed for all.  A frame's keys are
  re-scored by tiles of its grid, each against the candidates of its own keys and of the keys around it
  (``TILE``, ``TILE_REACH``); keys without a grid against the whole pool.  The read's keys least like what
  they found (the frame's most novel cells, which its score pools) are also re-scored against the cubes made
  by the same write as the ones they found (``SECOND_KEYS``): a graph's misses cluster there.  The similarities,
  the readings and the writes are computed as before, on the cubes found.  Its cost grows with the logarithm of the
  memory and with the pool (a few hundred to a few thousand cubes).

Keeping the graph cheap under writes: a cube written by eq. (1) moves a little; it is re-indexed
only once its direction has moved past ``drift`` (cosine to its indexed copy), and until then the
graph finds it where it was, which its exact re-score corrects.  A new cube, or one a merge rewrote,
is ``fresh`` until re-indexed: at most ``reindex`` cubes a write, more only when the fresh ones pass
``fresh_max`` (their brute force stays bounded).  Measured in ``bench/README.md``.

Example::

    >>> import torch
    >>> unit = torch.nn.functional.normalize(torch.randn(64, 8), dim=1)
    >>> exact = ExactSearch()
    >>> graph = GraphSearch(64, 8)
    >>> graph.moved(unit, torch.arange(64))       # every cube is new to the graph
    >>> q = unit[:3]
    >>> bool((exact.top(unit, 64, q, 1)[1] == graph.top(unit, 64, q, 1)[1]).all())
    True
"""

from __future__ import annotations

import copy
import functools
import queue
import threading

import numpy as np
import torch

TOP_GROUP = 32  # columns per group of ``top_rows``
FEW_ROWS = 64  # below, ``best_of_few`` leaves the rows to ``topk``
REUSE = 0.97  # a key this like one of its stream's last read reuses that key's best cubes (bench/README.md)
REUSE_AGE = 8  # reads a list is handed on before the graph is asked again
# A frame's keys that the last read cannot serve (REUSE) ask the graph on every other read of the stream, by the parity
# of their cell (a checkerboard, flipped each read); in between each takes the list of the last read's key most like
# it, and its tile pools its neighbours' (PatchMatch's random search, with propagation in time and in space).  On
# bikes' frames (a full 16384-cube memory) the graph is asked for 132 keys a frame, not 213: the step 0.95x, the
# in-stream recall of the top 16 0.998 (0.999 asking every read), of the widest 32 0.988 (0.994); the recall cases'
# figures as before (bench/README.md)
ASK_EVERY_OTHER = True
RECENT_STREAMS = 32  # streams whose last read is kept
REBUILD_AFTER = 4.0  # the graph built anew once the cubes removed from it (to be re-added) reach 4x its size
# writes after a rebuild starts (on its own thread) at which its graph is swapped in, waited for if unfinished: a
# fixed point, so that the same writes give the same graphs and the same readings on every run; 128 writes take
# longer than building 16384 cubes (2.5 s on this VM, one thread) at 30 frames a second
REBUILD_SWAP = 128
NARROW_EF, NARROW_KEYS = 16, 128  # a consolidation's search for a few cubes' nearest others
GRAPH_MIN = 4096  # memories of fewer cubes search exactly: there brute force is as fast (bench/README.md)
# A frame's keys on their grid are re-scored by tiles of TILE x TILE keys, each against the candidates of its own keys
# and of those TILE_REACH cells around it (and the fresh cubes): on bikes' frames (16384 cubes) that keeps 99.94% of
# what re-scoring every key against the whole frame's pool finds, for under half its products; smaller tiles save
# more products but cost more than they save in small products and selections (bench/README.md)
TILE, TILE_REACH = 10, 1
# A read's SECOND_KEYS keys least like their best cube are re-scored against every cube made by the same write as one
# of their SIBLINGS_OF best (writes of SIBLINGS_MAX new cubes or fewer): a graph's miss makes a key look novel, and a
# frame's most novel cells are what its score pools (``pool_top``), so misses are sought where they would change the
# score.  A scene shown again after 250 frames had its exact match (cosine 1.0) missed at ef 48 (found from ef 96),
# while the graph led the key to cubes written with it (the same frame's patches); a wider second search (ef 256)
# found it too, at 10% of the step against 1.3% (bench/README.md).  The writes are the memory's own record (a cube's
# ``born``), kept on disk: a memory restored gets the same second chance
SECOND_KEYS, SIBLINGS_OF, SIBLINGS_MAX = 8, 4, 512


def cosines_with(x: torch.Tensor, cubes: torch.Tensor) -> torch.Tensor:
    """(B, m) the products of rows x (B, c) and cubes (m, c), computed as ``cubes @ x.T`` and returned as its
    transposed view (column-major).

    Measured on a 2-core AMD EPYC (AVX2; ``bench/README.md``): for a frame's 400 keys against 8k-20k cubes the
    product runs 5-25% faster in this layout, and the read of a full 16384-cube memory (the product and its
    top 32) ~12% faster.  Each value is the same dot product there (the demo's scores are equal to the bit).
    ``top_rows`` and ``row_max`` read either layout."""
    return (cubes @ x.T).T


def _group_maxima(s: torch.Tensor, group: int) -> torch.Tensor:
    """(B, ceil(m / group)) the maximum of each group of ``group`` columns of s (B, m); the last may be shorter.
    A column-major s (``cosines_with``) is reduced along its contiguous rows of cubes."""
    b, m = s.shape
    full = m // group
    if b > 1 and s.stride(0) == 1 and s.stride(1) == b:  # column-major: reduce (m, B) over groups of rows
        t = s.T
        gm = t[:full * group].view(full, group, b).amax(1)
        if m > full * group:
            gm = torch.cat([gm, t[full * group:].amax(0, keepdim=True)], 0)
        return gm.T
    gm = s[:, :full * group].unflatten(1, (full, group)).amax(2)
    if m > full * group:
        gm = torch.cat([gm, s[:, full * group:].amax(1, keepdim=True)], 1)
    return gm


def top_rows(s: torch.Tensor, k: int, group: int = TOP_GROUP) -> tuple[torch.Tensor, torch.Tensor]:
    """The k highest values of each row of s (B, m), best first, and their columns: ``s.topk(k, dim=1)``.

    In two passes over far fewer values: each group of ``group`` columns is represented by its
    maximum, the k best groups per row are taken, and the k best values among their columns.  The
    same values (the k highest of a row lie in at most k groups: those with the k highest maxima),
    ~2x faster than one ``topk`` over 16384 columns on a 2-core Xeon."""
    b, m = s.shape
    full = m // group
    if full < 4 * k:
        return s.topk(k, dim=1)
    gm = _group_maxima(s, group)  # (B, groups)
    best = gm.topk(k, dim=1).indices  # (B, k)
    cols = (best[:, :, None] * group + torch.arange(group, device=s.device)).reshape(b, -1)
    past = cols >= m  # the last, shorter group's columns beyond the end
    vals = s.gather(1, cols.clamp_(max=m - 1))
    if bool(past.any()):
        vals.masked_fill_(past, float("-inf"))
    v, j = vals.topk(k, dim=1)
    return v, cols.gather(1, j)


def row_max(s: torch.Tensor, group: int = TOP_GROUP) -> tuple[torch.Tensor, torch.Tensor]:
    """Each row's highest value of s (B, m) and its first column: ``s.max(1)``, ~2x faster over 16384 columns.

    torch's ``max`` with indices (and ``argmax``) over a row is not vectorised on this CPU, ``amax`` is: the
    group maxima are taken with ``amax``, then the first group holding the row's maximum, then the first
    column of that group holding it."""
    b, m = s.shape
    full = m // group
    if full < 4:
        return s.max(1)
    gm = _group_maxima(s, group)  # (B, groups)
    v = gm.amax(1)
    g = (gm == v[:, None]).to(torch.uint8).argmax(1)  # the first group with the maximum
    cols = (g[:, None] * group + torch.arange(group, device=s.device)).clamp_(max=m - 1)
    block = s.gather(1, cols)
    j = (block == v[:, None]).to(torch.uint8).argmax(1)  # its first column with it
    return v, cols.gather(1, j[:, None])[:, 0]


def best_of(s: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k (at most the columns) highest values of each row of s (B, m), best first, and their columns."""
    k = min(k, s.shape[1])
    return top_rows(s, k) if k < s.shape[1] else s.sort(dim=1, descending=True)


def best_of_few(s: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """As ``best_of`` for a few thousand columns on the CPU, by a partial partition (numpy's ``argpartition``):
    ~2.5x faster than ``topk`` there (400 x 1500, k 32: 2.7 against 7 ms on this VM's Xeon, one thread).  Fewer
    than ``FEW_ROWS`` rows go to ``topk``: the partition's ~0.2 ms of conversions and sorting cost more there
    (20 x 170, k 8: 0.24 against 0.03 ms; 25 x 450, k 40: 0.28 against 0.07 ms, this VM's EPYC, one thread)."""
    b, m = s.shape
    if s.device.type != "cpu" or m < 2 * k or m >= 4096 or b < FEW_ROWS:
        return best_of(s, k)
    a = s.detach().contiguous().numpy()
    idx = np.argpartition(a, m - k, axis=1)[:, m - k:]
    v = np.take_along_axis(a, idx, 1)
    order = np.argsort(-v, axis=1, kind="stable")
    return (torch.from_numpy(np.take_along_axis(v, order, 1)),
            torch.from_numpy(np.take_along_axis(idx, order, 1)))


class ExactSearch:
    """Every cube in use, brute force: eq. (3) with each, then the top k."""

    name = "exact"

    def top(self, unit: torch.Tensor, used: int, u: torch.Tensor, k: int, recent: str | None = None,
            grid: tuple[int, int] | None = None, remember: bool = True, groups: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` highest cosines (B, k) of unit keys u (B, c) with the unit cubes ``unit[:used]``, best
        first, and the cubes' indices (B, k).  ``recent``: the stream the keys come from; ``grid``: (gh, gw)
        with gh x gw = B, the keys' cells in row-major order; ``remember``: whether the stream's read is kept;
        ``groups``: (used,) the write each cube was made by (all four unused here)."""
        return best_of_few(cosines_with(u, unit[:used]), k)

    def moved(self, unit: torch.Tensor, rows: torch.Tensor) -> None:
        """Cubes ``rows`` have new contents (nothing to keep up to date)."""

    def maintain(self, unit: torch.Tensor, used: int, everything: bool = False) -> None:
        """After a write (nothing to do)."""

    def clear(self) -> None:
        """The memory was emptied."""

    def nbytes(self) -> int:
        return 0

    def stats(self) -> dict:
        return {"search": self.name}


class GraphSearch:
    """Candidates from an HNSW graph over the indexed cubes and the fresh cubes, re-scored exactly (module
    docstring).  ``n`` cubes of ``c`` values; ``ef``: the graph search's breadth (recall against time);
    ``slack``: candidates taken beyond the k asked for."""

    name = "graph"

    def __init__(self, n: int, c: int, ef: int = 48, connectivity: int = 16, expansion_add: int = 32,
                 drift: float = 0.99, reindex: int = 48, fresh_max: int = 512, slack: int = 8) -> None:
        self.n, self.c, self.ef, self.slack = int(n), int(c), int(ef), int(slack)
        self.connectivity, self.expansion_add = int(connectivity), int(expansion_add)
        self.drift, self.reindex, self.fresh_max = float(drift), int(reindex), int(fresh_max)
        self.clear()

    def _new_graph(self):
        from usearch.index import Index  # imported here: the exact search and the paper preset need no index
        return Index(ndim=self.c, metric="ip", dtype="i8", connectivity=self.connectivity,
                     expansion_add=self.expansion_add, expansion_search=self.ef)

    def clear(self) -> None:
        if getattr(self, "next", None) is not None:
            self.next.stop()
        self.graph = self._new_graph()
        self.indexed = torch.zeros(self.n, self.c)  # each cube's unit vector as the graph holds it
        self.in_graph = torch.zeros(self.n, dtype=torch.bool)
        self.fresh = torch.zeros(self.n, dtype=torch.bool)  # not in the graph as it is now: searched brute force
        self.reindexed = 0  # cubes (re-)added to the graph since it was built
        self.removed = 0  # cubes removed from the graph (to be re-added) since it was last built whole
        self.rebuilds = 0
        self.next: _Rebuild | None = None  # a graph being built anew (``_start_rebuild``)
        self.changed = torch.zeros(self.n, dtype=torch.long)  # the write at which each cube was last indexed
        self.epoch = 0  # writes seen
        self.recent: dict[str, dict] = {}  # per stream, its last read's keys and their best cubes
        self.asked = self.pooled = 0  # keys the graph was asked for; candidates re-scored (summed over searches)

    def __deepcopy__(self, memo: dict) -> GraphSearch:
        other = copy.copy(self)
        other.indexed, other.in_graph, other.fresh = self.indexed.clone(), self.in_graph.clone(), self.fresh.clone()
        other.changed, other.recent = self.changed.clone(), copy.deepcopy(self.recent)
        other.graph = self._copied(self.graph)
        if self.next is not None:  # the copy's new graph takes its re-indexing at once, on the caller's thread
            other.next = _Rebuild(self._copied(self.next.drained()), self.next.epoch)
        return other

    def _copied(self, graph):
        if not len(graph):
            return self._new_graph()
        out = type(graph).restore(graph.save())
        out.expansion_search = self.ef
        return out

    # ------------------------------------------------------------------ keeping up with the cubes
    def moved(self, unit: torch.Tensor, rows: torch.Tensor) -> None:
        """Cubes ``rows`` have new contents ``unit[rows]``: those not indexed, or moved past ``drift`` from
        their indexed copy, are fresh until re-indexed."""
        if not len(rows):
            return
        rows = rows.cpu()
        u = unit.index_select(0, rows.to(unit.device)).cpu()
        far = ~self.in_graph[rows] | ((u * self.indexed.index_select(0, rows)).sum(1) < self.drift)
        self.fresh[rows[far]] = True

    def maintain(self, unit: torch.Tensor, used: int, everything: bool = False) -> None:
        """Re-index up to ``reindex`` fresh cubes, more while over ``fresh_max`` (called after each write);
        ``everything``: all of them, on every core (a memory restored or searched anew)."""
        self.epoch += 1
        if self.next is not None and (everything or self.epoch >= self.next.epoch + REBUILD_SWAP):
            self._swap()
        fresh = self.fresh[:used].nonzero().squeeze(1)
        if not len(fresh):
            return
        take = fresh if everything else fresh[:max(self.reindex, len(fresh) - self.fresh_max)]
        old = take[self.in_graph[take]]
        if (len(old) and self.next is None
                and self.removed + len(old) > REBUILD_AFTER * max(int(self.in_graph[:used].sum()), 1)):
            self._start_rebuild(used)
        u = unit[take].cpu()
        op = (old.numpy().astype(np.uint64), take.numpy().astype(np.uint64), np.ascontiguousarray(u.numpy()))
        _reindex(self.graph, *op)
        self.removed += len(old)
        if self.next is not None:  # the graph being built anew takes the same re-indexing, in the same order
            self.next.take(op)
        self.indexed[take], self.in_graph[take], self.fresh[take] = u, True, False
        self.changed[take] = self.epoch
        self.reindexed += len(take)

    def _start_rebuild(self, used: int) -> None:
        """Build a graph anew on its own thread while this one goes on serving: a graph churned by removes and adds
        finds less of the true nearest (bench/README.md: recall 0.94 against exact after 6000 frames without this),
        and building 16384 cubes takes ~2.5 s, which a frame's step must not wait for (usearch releases the GIL
        while it adds).  It holds what the serving graph holds (the indexed copies), then takes the re-indexing
        the serving graph takes in the meantime, in order: at the swap both hold the same cubes, nothing is left
        to catch up on the serving thread, and the same writes give the same graph whatever the threads' pace."""
        rows = self.in_graph[:used].nonzero().squeeze(1)
        self.next = _Rebuild(self._new_graph(), self.epoch, rows.numpy().astype(np.uint64),
                             np.ascontiguousarray(self.indexed[rows].numpy()))

    def _swap(self) -> None:
        """The graph built anew serves from now on (it holds what the old one held: the indexed copies stand)."""
        self.graph = self.next.drained()
        self.next.stop()
        self.next = None
        self.removed = 0
        self.rebuilds += 1

    # ------------------------------------------------------------------ the search
    def top(self, unit: torch.Tensor, used: int, u: torch.Tensor, k: int, recent: str | None = None,
            grid: tuple[int, int] | None = None, remember: bool = True, groups: torch.Tensor | None = None
            ) -> tuple[torch.Tensor, torch.Tensor]:
        """As ``ExactSearch.top``: every key re-scored exactly against the pool of all keys' candidates and the
        fresh cubes; with ``grid`` (the keys a frame's cells) on the CPU, each tile of keys against its part of
        the pool (``_by_tiles``; measured on the CPU only: on an accelerator one product is likely the faster).
        Up to ``NARROW_KEYS`` keys asking for at most ``slack`` cubes (a cube's nearest others) search the graph
        narrower.

        A key's candidates come from the graph, or, with ``recent`` (a stream's frames, read in turn), from
        the key of that stream's last read most like it (cosine >= ``REUSE``): its best cubes then, and every
        cube re-indexed or made fresh since (the frames of a video move little between reads; a list is
        reused ``REUSE_AGE`` times at most before the graph is asked again); of the keys it cannot serve, those of
        every other cell wait a read (``ASK_EVERY_OTHER``).  ``remember``: False reads as the stream's next frame
        would, leaving its last read as it was (a measure's read).  With ``groups`` (used,), the write each cube
        was made by, a read's least familiar keys get a second chance (``_second_chance``)."""
        narrow = k <= self.slack and len(u) <= NARROW_KEYS
        b, want = len(u), min(k + (0 if narrow else self.slack), used)
        cand = torch.zeros(b, want, dtype=torch.long)
        age = torch.zeros(b, dtype=torch.long)
        ask = torch.ones(b, dtype=torch.bool)  # keys the graph is asked for
        since, turn = None, 0
        last = self.recent.get(recent) if recent is not None else None
        if (last is not None and last["ids"].shape[1] == want and last["used"] <= used
                and int((self.changed[:used] >= last["epoch"]).sum()) <= self.fresh_max):
            best, j = row_max(u @ last["keys"].T)
            ask = (best < REUSE) | (last["age"][j] >= REUSE_AGE)
            turn = last["turn"] + 1
            if ASK_EVERY_OTHER:
                ask &= ~_waiting(ask, grid, turn)
            cand[~ask], age[~ask] = last["ids"][j[~ask]], last["age"][j[~ask]] + 1  # a waiting key's list: handed on
            since = last["epoch"]
        indexed = int(self.in_graph[:used].sum())
        found = torch.zeros(b, want, dtype=torch.bool)  # the candidates listed
        found[~ask] = True
        if bool(ask.any()) and indexed:
            ids, n_found = self._graph_search(u[ask], min(want, indexed), NARROW_EF if narrow else self.ef)
            cand[ask, :ids.shape[1]] = ids
            found[ask] = torch.arange(want)[None] < n_found[:, None]
        extra = self.fresh[:used] | ~self.in_graph[:used]
        if since is not None:
            extra |= self.changed[:used] >= since  # new to the graph since the reused lists were made
        self.asked += int(ask.sum())
        if grid is not None and grid[0] * grid[1] == b and b > TILE * TILE and unit.device.type == "cpu":
            v, i = self._by_tiles(unit, used, u, want, cand, found, extra, grid)
        else:
            pool = _pool(cand, found, extra, used, want)  # the frame's candidates: every key's, and the fresh cubes
            self.pooled += len(pool)
            pool = pool.to(unit.device)
            v, j = best_of_few(u @ unit.index_select(0, pool).T, want)  # each key: its best of all the frame's
            i = pool[j]
        if not narrow and indexed and SECOND_KEYS and groups is not None:
            v, i = self._second_chance(unit, u, v, i, groups)
        if recent is not None and remember:
            self._remember(recent, u, i.cpu(), age, used, turn)
        return v[:, :k], i[:, :k]

    def _by_tiles(self, unit: torch.Tensor, used: int, u: torch.Tensor, want: int, cand: torch.Tensor,
                  found: torch.Tensor, extra: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Each tile of ``TILE`` x ``TILE`` keys of the grid re-scored exactly against the candidates (cand (B, want),
        those ``found``) of its keys and of the keys ``TILE_REACH`` cells around it, and the ``extra`` cubes: the
        ``want`` best cosines (B, want) and cubes (B, want).  Candidates are shared with the keys nearby, where a
        frame's patches look alike (PatchMatch's propagation), not over the whole frame.  The extra cubes, every
        tile's, are scored once for all keys (one product, not a copy of them per tile)."""
        dev = unit.device
        ext = extra.nonzero().squeeze(1)  # (E,) every key's
        listed_only = torch.zeros_like(extra)
        listed_only[cand[found]] = True
        pool = (listed_only & ~extra).nonzero().squeeze(1)  # (P,) the frame's listed cubes not extra, 0..P-1 here
        self.pooled += len(pool) + len(ext)
        if len(pool) + len(ext) < want:  # too few: every cube in use, as one pool
            pool = torch.arange(used)[~extra]
        at = torch.full((used + 1,), len(pool), dtype=torch.long)  # a cube's place in the pool; P: not in it
        at[pool] = torch.arange(len(pool))
        listed = at[torch.where(found, cand, used)]  # (B, want) each key's candidates' places (P: extra or none)
        pool_d, ext_d = pool.to(dev), ext.to(dev)
        ext_s = u @ unit.index_select(0, ext_d).T  # (B, E)
        v = torch.empty(len(u), want, dtype=unit.dtype, device=dev)
        i = torch.empty(len(u), want, dtype=torch.long, device=dev)
        for keys, near in _tiles(grid, TILE, TILE_REACH):
            mask = torch.zeros(len(pool) + 1, dtype=torch.bool)
            mask[listed[near].reshape(-1)] = True
            mine = mask[:-1].nonzero().squeeze(1)
            if len(mine) + len(ext) < want:
                mine = torch.arange(len(pool))
            ids, keys_d = pool_d[mine.to(dev)], keys.to(dev)
            near_s = u.index_select(0, keys_d) @ unit.index_select(0, ids).T
            tv, tj = best_of_few(torch.cat([near_s, ext_s.index_select(0, keys_d)], 1), want)
            v[keys_d], i[keys_d] = tv, torch.cat([ids, ext_d])[tj]
        return v, i

    def _second_chance(self, unit: torch.Tensor, u: torch.Tensor, v: torch.Tensor, i: torch.Tensor,
                       groups: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``SECOND_KEYS`` keys of u (B, c) whose best cosine in v (B, w) is lowest re-scored against the cubes
        made by the same write (``groups`` (used,)) as one of their ``SIBLINGS_OF`` best: a write's new cubes are
        one frame's patches, so where the graph led a key to some of them, the others are its likeliest misses.
        Each keeps the w best (v, i (B, w) updated); writes of more than ``SIBLINGS_MAX`` cubes are left out."""
        worst = v[:, 0].topk(min(SECOND_KEYS, len(u)), largest=False).indices
        old_v, old_i = v[worst], i[worst]
        groups = groups.cpu()
        writes = groups[old_i[:, :SIBLINGS_OF].cpu()].unique()
        lo, hi = int(writes[0]), int(writes[-1])
        hit = torch.zeros(hi - lo + 2, dtype=torch.bool)  # the writes' flags from lo; the last: outside lo..hi
        hit[writes - lo] = True
        write = groups - lo  # each cube's write from lo; hi - lo + 1: outside lo..hi
        write = torch.where((write >= 0) & (write <= hi - lo), write, hi - lo + 1)
        sib = hit[write].nonzero().squeeze(1)  # (S,) ascending: the cubes of those writes
        size = torch.bincount(write[sib], minlength=hi - lo + 2)
        sib = sib[size[write[sib]] <= SIBLINGS_MAX]
        if not len(sib):
            return v, i
        listed = old_i.cpu()
        place = torch.searchsorted(sib, listed).clamp_(max=len(sib) - 1)
        place[sib[place] != listed] = len(sib)  # a listed cube's place among the siblings; S: not one of them
        sib = sib.to(i.device)
        sims = u[worst] @ unit.index_select(0, sib).T
        sims = torch.cat([sims, sims.new_zeros(len(worst), 1)], 1)  # (m, S + 1)
        sims.scatter_(1, place.to(i.device), -2.0)  # listed already
        tv, tj = torch.cat([old_v, sims[:, :-1]], 1).topk(v.shape[1], dim=1)
        v, i = v.clone(), i.clone()
        v[worst], i[worst] = tv, torch.cat([old_i, sib[None].expand(len(worst), -1)], 1).gather(1, tj)
        return v, i

    def _graph_search(self, u: torch.Tensor, want: int, ef: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The graph's ``want`` best cubes for unit keys u (B, c) (B, want), and how many it found (B,)."""
        b = len(u)
        self.graph.expansion_search = max(ef, want)
        found = self.graph.search(np.ascontiguousarray(u.detach().cpu().numpy()), want, threads=1)
        # one key gives one Matches (its keys those found), more a BatchMatches (keys padded, with counts)
        keys = np.asarray(found.keys, dtype=np.int64).reshape(b, -1)
        counts = np.asarray(found.counts if b > 1 else [keys.shape[1]], dtype=np.int64)
        if keys.shape[1] < want:  # (np.pad costs 0.1 ms even when there is nothing to pad)
            keys = np.pad(keys, ((0, 0), (0, want - keys.shape[1])))
        return torch.from_numpy(keys), torch.from_numpy(counts)

    def _remember(self, recent: str, u: torch.Tensor, ids: torch.Tensor, age: torch.Tensor, used: int,
                  turn: int) -> None:
        self.recent.pop(recent, None)
        self.recent[recent] = {"keys": u.detach().clone(), "ids": ids, "age": age, "epoch": self.epoch,
                               "used": used, "turn": turn}
        while len(self.recent) > RECENT_STREAMS:
            self.recent.pop(next(iter(self.recent)))

    def nbytes(self) -> int:
        """The graph (as usearch reports it) and the indexed copies and flags beside it."""
        return int(self.graph.memory_usage) + self.indexed.numel() * 4 + self.n * (1 + 1 + 8)

    def stats(self) -> dict:
        return {"search": self.name, "indexed": int(self.in_graph.sum()), "fresh": int(self.fresh.sum()),
                "reindexed": self.reindexed, "rebuilds": self.rebuilds, "rebuilding": self.next is not None,
                "ef": self.ef, "asked": self.asked,
                "pooled": self.pooled}


class _Rebuild:
    """A graph being built anew (``GraphSearch._start_rebuild``), begun at write ``epoch``: with ``ids`` and
    ``vectors``, built from them on a thread of its own, which then takes the re-indexing sent to it (``take``) in
    order; without, a graph already built (a copy's), which takes it at once on the caller's thread."""

    def __init__(self, graph, epoch: int, ids: np.ndarray | None = None, vectors: np.ndarray | None = None) -> None:
        self.graph, self.epoch, self.error = graph, int(epoch), None
        self.ops: queue.Queue = queue.Queue()
        self.built = threading.Event()
        self.thread = None
        if ids is None:
            self.built.set()
        else:
            self.thread = threading.Thread(target=self._run, args=(ids, vectors), name="ivm-graph-rebuild",
                                           daemon=True)
            self.thread.start()

    def _run(self, ids: np.ndarray, vectors: np.ndarray) -> None:
        try:
            self.graph.add(ids, vectors, threads=1)  # one thread: the same graph on every run
        except Exception as e:  # noqa: BLE001 -- raised on the serving thread when the graph is asked for
            self.error = e
        self.built.set()
        while True:
            op = self.ops.get()
            try:
                if op is None:
                    return
                if self.error is None:
                    _reindex(self.graph, *op)
            except Exception as e:  # noqa: BLE001 -- as above
                self.error = e
            finally:
                self.ops.task_done()

    def take(self, op: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """The re-indexing (``_reindex``'s arguments) the serving graph took."""
        if self.thread is None:
            _reindex(self.graph, *op)
        else:
            self.ops.put(op)

    def drained(self):
        """The graph, once built and holding every re-indexing sent to it (waited for)."""
        if self.thread is not None:
            self.built.wait()
            self.ops.join()
        if self.error is not None:
            raise self.error
        return self.graph

    def stop(self) -> None:
        """End its thread (after what it was sent)."""
        if self.thread is not None:
            self.ops.put(None)
            self.thread.join()
            self.thread = None


@functools.lru_cache(maxsize=16)
def _tiles(grid: tuple[int, int], tile: int, reach: int) -> tuple[tuple[torch.Tensor, torch.Tensor], ...]:
    """The tiles of a (gh, gw) grid of keys (row-major): each tile's keys (``tile`` x ``tile`` at most), and the keys
    of it and ``reach`` cells around it."""
    gh, gw = grid
    cells = torch.arange(gh * gw).view(gh, gw)
    return tuple((cells[r:r + tile, c:c + tile].reshape(-1),
                  cells[max(r - reach, 0):r + tile + reach, max(c - reach, 0):c + tile + reach].reshape(-1))
                 for r in range(0, gh, tile) for c in range(0, gw, tile))


@functools.lru_cache(maxsize=16)
def _checkerboard(grid: tuple[int, int]) -> torch.Tensor:
    """(gh * gw,) the cells of a (gh, gw) grid (row-major) whose row and column sum to an even number."""
    gh, gw = grid
    return ((torch.arange(gh)[:, None] + torch.arange(gw)[None]) % 2 == 0).reshape(-1)


def _waiting(ask: torch.Tensor, grid: tuple[int, int] | None, turn: int) -> torch.Tensor:
    """(B,) the keys of ``ask`` whose graph search waits a read: those on the cells of one colour of a checkerboard
    over the (gh, gw) grid, the colour flipped at each ``turn`` (a stream's read); none without a grid."""
    if grid is None or grid[0] * grid[1] != len(ask):
        return torch.zeros_like(ask)
    board = _checkerboard(grid)
    return ask & (board if turn % 2 == 0 else ~board)


def _pool(cand: torch.Tensor, found: torch.Tensor, extra: torch.Tensor, used: int, want: int) -> torch.Tensor:
    """The cubes (P,) among the candidates cand (B, want) that were ``found``, and the ``extra`` ones (mask (used,));
    every cube in use when fewer than ``want``."""
    pool = extra.clone()
    pool[cand[found]] = True
    pool = pool.nonzero().squeeze(1)
    return pool if len(pool) >= want else torch.arange(used)


def _reindex(graph, remove: np.ndarray, ids: np.ndarray, vectors: np.ndarray) -> None:
    """Cubes ``remove`` out of an HNSW graph, then cubes ``ids`` (re-)added as ``vectors`` (one thread: the same
    graph on every run)."""
    if len(remove):
        graph.remove(remove)
    graph.add(ids, vectors, threads=1)


def recall_against_exact(search: ExactSearch | GraphSearch, unit: torch.Tensor, used: int, u: torch.Tensor,
                         k: int, grid: tuple[int, int] | None = None, recent: str | None = None,
                         groups: torch.Tensor | None = None) -> float:
    """The share of the exact ``k`` highest cosines of unit keys u (B, c) with ``unit[:used]`` that ``search``
    finds (compared by value: tied cubes are as good as each other; ``grid``: the keys are its cells, as a frame's
    are read; ``recent``: they are that stream's next frame, served by its last read as the step would be).  Reads
    only: the stream's last read stays as it was; ``groups``: (used,) the write each cube was made by, as a memory's
    read passes them."""
    want = ExactSearch().top(unit, used, u, k)[0]
    got = search.top(unit, used, u, k, recent, grid, remember=False, groups=groups)[0]
    return float((got[:, :, None] - want[:, None, :]).abs().lt(1e-5).any(1).float().mean())


def make_search(kind: str, n: int, c: int) -> ExactSearch | GraphSearch:
    """The search ``kind`` ("exact", "graph", or "auto": the graph for memories of ``GRAPH_MIN`` cubes or
    more) for a memory of n cubes of c values."""
    if kind not in ("exact", "graph", "auto"):
        raise ValueError(f"search must be exact, graph or auto, got {kind!r}")
    if kind == "graph" or (kind == "auto" and n >= GRAPH_MIN):
        return GraphSearch(n, c)
    return ExactSearch()
