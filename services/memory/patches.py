"""A memory of patches: the paper's memory (Sec. 3) with cubes of ``c x 1 x 1``, matched at any position.

Each cell of a frame's feature grid is a key ``x`` of ``c`` values (its channels).  A cube
holds one patch descriptor, so a key is compared with every stored patch wherever that
patch was seen: the reading is invariant to any translation of the scene, not only to the
circular shifts of one cube (for 1x1 cubes the cross-correlation of eq. (6) is the plain
cosine of eq. (3), and the shift of eq. (7) is always 0).

* eq. (3)  ``D_i`` = cosine of the key and cube i (over channels)          -> ``_similarities``
* eq. (5)  reading weights ``r = softmax(gamma_r tan(pi/2 S))``             -> ``sharpen``
* eq. (4)  reading ``f = sum_i r_i M_i``                                    -> ``read``
* eq. (2)  writing weights ``w = softmax(gamma_w tan(pi/2 D))``             -> ``sharpen``
* eq. (1)  ``M_i <- (1 - w_i) M_i + w_i x``                                  -> ``write``
* Sec. 4.3 novelty of a patch: ``1 - cos(x, f)`` over its channels           -> ``read``

Differences from the whole-frame memory, each stated where it is made:

* Sums over the ``top`` most similar cubes (default 16).  With the tangent the weights decay
  so fast that the rest carry almost nothing once a key matches well (similarity 0.9 against
  0.8: a ratio of e^-16 at rate 5); for a key that matches nothing its reading is poor either
  way, and its novelty high.  A write leaves out the weights under ``WRITE_FLOOR`` (1e-4): the
  cubes they reach would move by less than that share of the way.
* Free cubes.  The memory starts empty (no random state: random cubes would absorb the first
  writes evenly and all converge to the mean patch).  A key whose best similarity is below
  ``match`` is unlike everything stored: with ``group``, the new keys of one batch that are alike
  (cosine >= ``match``) are grouped, and each group is written with weight 1 into a free cube as
  the mean of its keys; else each new key takes its own.  The other keys are written by eqs. (1)-(2).
* Consolidation, not recency.  Once all ``n`` cubes are in use, room for new groups is made by
  merging the two most similar cubes (their mean, weighted by how often each was seen) rather
  than by dropping the least recently used: what was seen once long ago keeps a cube as long as
  nothing else is near it, so the memory covers everything seen, at a fixed size and cost.  Each
  cube keeps its nearest other cube (updated as cubes are added and merged, checked exactly
  before a merge).  Cubes that are ``pinned`` are never merged away.
* A cube is the running mean of its keys.  Each cube counts the weight it was written with
  (``hits``, at most 1 per batch), as the authors' later code keeps a usage count per cube, and
  eq. (1) writes it with ``w = a / (hits + a)`` for a batch weight ``a`` (hits counted up to
  ``MEAN_OVER``).  With the tangent-sharpened weights alone (``w`` ~ 1 for the best cube) a cube
  becomes the latest key like it, and a chain of keys each near the last (a camera moving
  slowly) drags it away from what it held: the memory would track, not remember.
* Interest fades over a time scale.  A new cube becomes familiar over ``familiar_after``
  batches (``F_i = (age / familiar_after)^FADE_POWER``: 1/9, 4/9, then 1 in the batches after it
  was taken, for 3: a new thing keeps most of its interest for its first frames, then fades).  A key's
  novelty is ``F nu + (1 - F) nu_old``: ``nu`` against every cube, ``nu_old`` against the
  familiar cubes only, ``F = sum_i r_i F_i`` the familiar share of its reading (eq. 5's
  weights).  A new scene or object so stays new for its first frames, then fades.  A key that
  describes an interval rather than an instant (motion: the flow from frame t - 1 to t) was
  already under way ``lead`` batches before it is written, and its cube's clock counts from then:
  what moves stays new for the same frames as what it looks like, not one frame longer.
* A batch of keys (the cells of one frame) is written at once: each key's eq. (1) update is
  taken against the state before the batch and the updates are summed; a cube whose total
  weight exceeds 1 becomes the weighted mean of its keys (its weight is capped at 1).  One key
  alone is exactly eq. (1).

Example::

    >>> import torch
    >>> mem = PatchMemory(64, 8, seed=0)
    >>> x = torch.eye(8)[:5]                       # five keys unlike each other
    >>> bool((mem.read(x).novelty == 1).all())     # empty: everything is new
    True
    >>> mem.write(x)
    >>> bool((mem.read(x).novelty < 1e-4).all())
    True
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import zipfile
from dataclasses import dataclass

import numpy as np
import torch

from .errors import MemoryInputError
from .memory import sharpen
from .search import ExactSearch, GraphSearch, cosines_with, make_search, row_max

FORMAT = "ivm-patch-memory-2"
PER_CUBE = ("born", "hits", "since", "nn_sim", "nn_idx", "pinned")  # saved beside the cubes
MAX_CUBES = 1_000_000  # as the settings allow: a saved memory claiming more is refused before it is allocated
NEAR_K = 8  # cubes a graph search returns for a cube's nearest other cube (itself and kept cubes left out)
# familiarity grows with the square of a cube's age over familiar_after: the 3rd frame of a new thing keeps 5/9 of the
# novelty weight a linear fade leaves it 1/3 of (bench/README.md: with the human labels' first 3 frames of each new
# scene or object, AUC-OP at delta 2 0.932 -> 0.964 on the onsets, 0.837 -> 0.965 panning; delta 1 0.868 -> 0.796 on
# the onsets; the route driven again and UCSD Ped2 as before; a power of 3, or a step, flags a cut's 2nd frame too)
FADE_POWER = 2.0
# eq. (2)'s weights below this are not written: the tangent makes them so sparse that of a full memory's ~700 cubes a
# frame's weights reach, ~190 take over 1e-4 and the rest would move by less (the step ~8% faster, bench/README.md)
WRITE_FLOOR = 1e-4
MEAN_OVER = 100.0  # a cube is the mean of at most its last ~100 frames' keys: it still follows slow changes


def check_unpacked(data: bytes, what: str) -> None:
    """MemoryInputError unless the .npz's entries unpack to no more than its own size (ivm stores them, it does not
    deflate them): a deflate bomb is refused before anything is unpacked."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            unpacked = sum(i.file_size for i in zf.infolist())
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise MemoryInputError(f"{what}: not a valid ivm memory file ({type(e).__name__})") from None
    if unpacked > len(data):
        raise MemoryInputError(f"{what}: its entries unpack to {unpacked} bytes, more than the {len(data)} of the "
                               "file (a memory is stored, not deflated)")


def read_archive(data: bytes, what: str) -> tuple[dict, dict[str, np.ndarray]]:
    """The metadata and arrays of a memory's .npz (no pickle, ``check_unpacked``); MemoryInputError naming what is
    wrong."""
    check_unpacked(data, what)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            arrays = {k: np.array(z[k]) for k in z.files if k != "meta"}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as e:
        raise MemoryInputError(f"{what}: not a valid ivm memory file ({type(e).__name__})") from None
    if not isinstance(meta, dict):
        raise MemoryInputError(f"{what}: bad metadata (not an object)")
    return meta, arrays


def _untracked(method):
    """Run a memory's read or write in torch's inference mode: no autograd bookkeeping on its few hundred small
    operations (a full 16384-cube memory's step ~3% faster, bench/README.md).  What it returns is cloned out of the
    mode, so the caller may change it in place as any tensor."""
    @functools.wraps(method)
    def run(*args, **kwargs):
        with torch.inference_mode():
            out = method(*args, **kwargs)
        if dataclasses.is_dataclass(out):
            return dataclasses.replace(out, **{f.name: _cloned(getattr(out, f.name)) for f in dataclasses.fields(out)})
        return out
    return run


def _cloned(v):
    if isinstance(v, torch.Tensor):
        return v.clone()
    return tuple(_cloned(t) for t in v) if isinstance(v, tuple) else v


@dataclass
class PatchRead:
    """What a reading gave for B keys."""

    reading: torch.Tensor  # (B, c) eq. (4)
    novelty: torch.Tensor  # (B,) 1 - cos(x, f)
    best: torch.Tensor  # (B,) highest similarity to a stored cube (0 for an empty memory)
    older: torch.Tensor | None = None  # (B,) novelty against the cubes written before the horizon only
    near: tuple[torch.Tensor, torch.Tensor] | None = None  # the top similarities and cubes, for a write
    familiar: torch.Tensor | None = None  # (B,) share F of the reading that comes from familiar cubes


class PatchMemory:
    """``n`` cubes of ``c`` values; reads and writes batches of keys (B, c)."""

    def __init__(self, n: int, c: int, read_rate: float = 5.0, write_rate: float = 5.0, match: float = 0.9,
                 top: int = 16, tangent: bool = True, seed: int = 0, device: str | torch.device = "cpu",
                 familiar_after: float = 1.0, group: bool = True, lead: float = 0.0, search: str = "exact") -> None:
        if n < 2 or c < 1:
            raise MemoryInputError(f"patch memory: n must be >= 2 and c >= 1, got n={n}, c={c}")
        if not -1.0 <= match <= 1.0:
            raise MemoryInputError(f"patch memory: match must be a cosine in [-1, 1], got {match}")
        if not 1.0 <= familiar_after <= 1e4:
            raise MemoryInputError(f"patch memory: familiar_after must be in [1, 10000] frames, got {familiar_after}")
        if not 0.0 <= lead <= 1e4:
            raise MemoryInputError(f"patch memory: lead must be in [0, 10000] batches, got {lead}")
        self.n, self.c, self.top, self.match, self.tangent = int(n), int(c), max(1, int(top)), float(match), tangent
        self.familiar_after, self.group, self.lead = float(familiar_after), bool(group), float(lead)
        self.read_rate, self.write_rate = float(read_rate), float(write_rate)
        self.seed, self.device = seed, torch.device(device)
        self.search_kind = search
        self.search: ExactSearch | GraphSearch = make_search(search, self.n, self.c)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Empty the memory (the seed only orders ties; kept for the common interface)."""
        self.seed = self.seed if seed is None else seed
        self.state = torch.zeros(self.n, self.c, device=self.device)
        self._unit = torch.zeros_like(self.state)  # the cubes scaled to unit norm
        self.born = torch.zeros(self.n, dtype=torch.long, device=self.device)  # batch written into a free cube
        self.hits = torch.zeros(self.n, device=self.device)  # frames seen: the weight taken per batch, at most 1
        self.since = torch.zeros(self.n, device=self.device)  # the batch its familiarity counts from
        self.nn_sim = torch.full((self.n,), -2.0, device=self.device)  # cosine to the nearest other cube
        self.nn_idx = torch.zeros(self.n, dtype=torch.long, device=self.device)
        self.pinned = torch.zeros(self.n, dtype=torch.bool, device=self.device)  # never merged away
        self.search.clear()
        self.merges = 0  # cubes merged to make room
        self.used = 0
        self.batches = 0  # batches written
        self.writes = 0  # keys written

    # ------------------------------------------------------------------ eqs. (3)-(5)
    def _check(self, x: torch.Tensor, what: str) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.shape[1] != self.c:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise MemoryInputError(f"{what}: expected keys of shape (B, {self.c}), got {shape}")
        if not bool(torch.isfinite(x).all()):
            raise MemoryInputError(f"{what}: contains NaN or infinite values")
        return x.to(self.device, torch.float32)

    def _cosines(self, x: torch.Tensor) -> torch.Tensor:
        """eq. (3) against every cube in use: (B, used)."""
        return cosines_with(torch.nn.functional.normalize(x, dim=1, eps=1e-8), self._unit[:self.used])

    def _find(self, x: torch.Tensor, k: int | None = None, stream: str | None = None,
              grid: tuple[int, int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """eq. (3) through the memory's search: the ``k`` (default ``top``) highest similarities (B, k) of keys
        x (B, c) with the cubes in use, best first, and their cube indices (``stream``: the keys are a frame of
        that stream, whose last frame's search may serve them; ``grid``: (gh, gw), the keys are its cells)."""
        u = torch.nn.functional.normalize(x, dim=1, eps=1e-8)
        return self.search.top(self._unit, self.used, u, min(k or self.top, self.used), stream, grid,
                               groups=self.born[:self.used])

    def use_search(self, kind: str) -> None:
        """Search the cubes with ``kind`` ("exact", "graph", "auto"; ``search.make_search``) from now on."""
        self.search_kind, self.search = kind, make_search(kind, self.n, self.c)
        self.search.moved(self._unit, torch.arange(self.used, device=self.device))
        self.search.maintain(self._unit, self.used, everything=True)

    def _recall(self, x: torch.Tensor, weights: list[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
        """eq. (4) for each (similarities (B, k), cube indices (B, k)) pair: the first reading f (B, c), its
        weights r (B, k), then the novelty 1 - cos(x, f) (B,) of each reading.

        The weights of eq. (5) are taken over each row's k cubes.  All readings are one weighted sum of each row's k
        cubes (torch's ``embedding_bag``): no (B, k, c) copy of them, ~2x faster than the same sum as a sparse CSR
        product (3 x 400 rows of 16 of 16384 cubes, one thread; bench/README.md)."""
        r = sharpen(torch.stack([sims for sims, _ in weights]), self.read_rate, True)  # eq. (5), (R, B, k)
        n, b, k = r.shape
        idx = torch.stack([idx for _, idx in weights]).reshape(n * b, k)
        f = torch.nn.functional.embedding_bag(idx, self.state[:self.used], mode="sum",
                                              per_sample_weights=r.reshape(n * b, k)).view(n, b, self.c)  # eq. (4)
        # 1 - cos(x, f), as torch's cosine_similarity gives it to ~1e-7, ~3x faster (400 x 232, one thread)
        cos = (f * x[None]).sum(2) / (torch.linalg.vector_norm(x, dim=1)[None]
                                      * torch.linalg.vector_norm(f, dim=2)).clamp_(min=1e-8)
        nov = 1.0 - cos
        return [f[0], r[0]] + list(nov.clamp_(0.0, 2.0))

    def familiarity(self, span: float = 1.0) -> torch.Tensor:
        """(used,) each cube's familiarity in [0, 1]: the batches written since it was taken (and its ``lead``),
        over ``familiar_after`` x ``span`` (``span``: the streams that take turns writing, so that the time
        scale counts frames of each camera)."""
        age = self.batches - self.since[:self.used] + 1 + self.lead
        return (age / (self.familiar_after * span)).clamp_(0.0, 1.0).pow_(FADE_POWER)

    @_untracked
    def read(self, x: torch.Tensor, horizon: int = 0, checked: bool = False, span: float = 1.0,
             stream: str | None = None, grid: tuple[int, int] | None = None) -> PatchRead:
        """eqs. (4)-(5) for each key, and its novelty ``F nu + (1 - F) nu_old`` (module docstring).

        With ``horizon`` > 0, also the novelty against the cubes taken more than ``horizon``
        written batches ago (``older``): what the memory knew then; when it knew nothing then,
        against every cube (what it knows now).  Readings against a subset of the cubes (the
        familiar ones, the older ones) are taken from the 2 x ``top`` most similar cubes: a key
        with none of the subset among them gets 1 - the last of their similarities (its best cube
        of the subset is no more similar than that).  ``checked``: x is known to be (B, c),
        float32 and finite (the caller checked it); ``stream``: x is a frame of that stream, ``grid`` (gh, gw) its
        cells in row-major order (``_find``).
        """
        x = x if checked else self._check(x, "patch read")
        if self.used == 0:
            z = torch.zeros(len(x), device=self.device)
            return PatchRead(torch.zeros_like(x), z + 1.0, z, z + 1.0 if horizon else None, None, z)
        phi = self.familiarity(span)
        subsets = {}  # name -> mask of the cubes left out
        if horizon:
            young = self.born[:self.used] > self.batches - horizon
            if bool(young.any()) and not bool(young.all()):
                subsets["older"] = young
        unfamiliar = phi < 1.0
        if bool(unfamiliar.any()) and not bool(unfamiliar.all()):
            subsets["familiar"] = unfamiliar
        wide, wide_idx = self._find(x, 2 * self.top if subsets else self.top, stream, grid)
        sims, idx = wide[:, :self.top], wide_idx[:, :self.top]
        sets, names = [(sims, idx)], []
        for name, out in subsets.items():
            masked = out[wide_idx]
            o_sims, o = wide.masked_fill(masked, -1.0).topk(min(self.top, wide.shape[1]), dim=1)
            sets.append((o_sims, wide_idx.gather(1, o)))
            names.append((name, masked.all(1)))
        f, r, nov, *rest = self._recall(x, sets)
        part = dict(zip([n for n, _ in names], rest, strict=True))
        for name, none in names:  # no cube of the subset among the widest: no closer than the last one
            part[name][none] = torch.maximum(nov[none], 1.0 - wide[none, -1])
        fam = (r * phi[idx]).sum(1)  # F: the reading's share of familiar cubes
        if "familiar" in part:
            score = fam * nov + (1.0 - fam) * part["familiar"]
        elif bool(unfamiliar.all()):
            score = fam * nov + (1.0 - fam)  # nothing familiar yet: against nothing, novelty 1
        else:
            score = nov
        older = part.get("older", score) if horizon else None
        if older is not None and "familiar" in part:
            older = torch.maximum(older, score)
        return PatchRead(f, score, sims[:, 0], older, (sims, idx), fam)

    # ------------------------------------------------------------------ eqs. (1)-(2)
    @_untracked
    def write(self, x: torch.Tensor, near: tuple[torch.Tensor, torch.Tensor] | None = None,
              checked: bool = False, familiar: bool = False, group: bool | None = None) -> None:
        """Write a batch of keys (B, c): new groups into free cubes, eqs. (1)-(2) for the rest.

        ``near``: the keys' top similarities and cubes from a reading of the same state (it saves
        computing them again); ``checked`` as for ``read``; ``familiar``: what is written counts as
        familiar at once (short-term learning, an operator's "not interesting"); ``group``: whether alike new
        keys share a cube (default: the memory's ``group``; a peer's cubes, already distinct, do not)."""
        x = x if checked else self._check(x, "patch write")
        if len(x) == 0:
            return
        self.batches += 1
        known = self.used > 0  # sims and idx describe the state before this batch
        if known:
            sims, idx = near if near is not None else self._find(x)
            matched = sims[:, 0] >= self.match
        else:
            matched = torch.zeros(len(x), dtype=torch.bool, device=self.device)
        changed = []
        if bool(matched.any()):
            w = sharpen(sims[matched], self.write_rate, self.tangent)  # eq. (2), over the top cubes
            # the weights grouped by the cube they move: a bag of (key, weight) per cube hit, sorted by cube
            kept = w > WRITE_FLOOR  # (keys, top): the weights that move a cube at all (at least the best's)
            cube = idx[matched][kept]
            order = cube.argsort(stable=True)
            hit, counts = torch.unique_consecutive(cube[order], return_counts=True)
            wv = w[kept][order]
            key = kept.nonzero()[:, 0][order]
            starts = counts.cumsum(0) - counts  # each cube's first weight
            total = torch.zeros(len(hit), device=self.device).index_add_(
                0, torch.arange(len(hit), device=self.device).repeat_interleave(counts), wv)
            pulled = torch.nn.functional.embedding_bag(key, x[matched], starts, mode="sum", per_sample_weights=wv)
            a = total.clamp(max=1.0)  # the weight a cube takes from one batch is capped at 1
            # eq. (1) with the weight a / (hits + a): a cube is the running mean of what it was written with,
            # so a chain of keys, each near the last, cannot drag it away from what it first held
            rate = (a / (self.hits[hit].clamp(max=MEAN_OVER) + a).clamp(min=1e-12))[:, None]
            mean = pulled / total.clamp(min=1e-12)[:, None]  # the keys' mean, by their weights
            self.state[hit] = (1.0 - rate) * self.state[hit] + rate * mean  # eq. (1)
            self.hits[hit] += a
            changed.append(hit)
        if not bool(matched.all()):
            new = x[~matched]
            groups, leaders = self._group(new, self.group if group is None else group)
            slots = self._free(len(leaders))
            if len(slots) < len(leaders):  # more groups than cubes that can be freed: the last ones win
                groups, leaders = groups[-len(slots):] if len(slots) else [], leaders[-len(slots):]
            if len(slots):
                means = torch.stack([new[g].mean(0) for g in groups])
                self.state[slots] = means  # eq. (1) with w = 1 on a free cube (a group: its mean)
                self.born[slots] = self.batches
                self.since[slots] = self.batches - (self.familiar_after if familiar else 0.0)
                self.hits[slots] = 1.0
                self.pinned[slots] = False
                self._unit[slots] = torch.nn.functional.normalize(means, dim=1, eps=1e-8)
                changed.append(slots)
                if known:  # the nearest cube before this batch (checked exactly before any merge)
                    rows = (~matched).nonzero().squeeze(1)[leaders]
                    self.nn_sim[slots], self.nn_idx[slots] = sims[rows, 0], idx[rows, 0]
                    self._link(slots)
                else:
                    self.nn_sim[slots] = -2.0
        for rows in changed[:1] if bool(matched.any()) else []:
            self._unit[rows] = torch.nn.functional.normalize(self.state[rows], dim=1, eps=1e-8)
        for rows in changed:
            self.search.moved(self._unit, rows)
        self.search.maintain(self._unit, self.used)
        self.writes += len(x)

    def _group(self, new: torch.Tensor, group: bool) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Greedy groups of alike new keys (cosine >= ``match`` to the group's first key): (member rows of
        each group, each group's first row), in the order of the keys; one key a group without ``group``."""
        if not group:
            n = len(new)
            return list(torch.arange(n, device=self.device)[:, None]), torch.arange(n, device=self.device)
        u = torch.nn.functional.normalize(new, dim=1, eps=1e-8)
        alike = (u @ u.T >= self.match).cpu().numpy()
        free = np.ones(len(new), dtype=bool)
        groups, leaders = [], []
        for i in range(len(new)):
            if free[i]:
                members = np.flatnonzero(alike[i] & free)
                free[members] = False
                groups.append(torch.from_numpy(members).to(self.device))
                leaders.append(i)
        return groups, torch.tensor(leaders, dtype=torch.long, device=self.device)

    def _link(self, rows: torch.Tensor) -> None:
        """Cubes whose nearest cube is one of ``rows`` now (when it is nearer than their own)."""
        better = self.nn_sim[rows] > self.nn_sim[self.nn_idx[rows]]
        if bool(better.any()):
            a, b = rows[better], self.nn_idx[rows][better]
            self.nn_sim[b], self.nn_idx[b] = self.nn_sim[a], a

    def _nearest(self, rows: torch.Tensor, keep: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Cosine and index of each row's nearest other cube in use, not one of ``keep`` (a mask over the cubes
        in use); -2 where there is none.  Exact, or the best of the search's ``NEAR_K`` nearest cubes."""
        if isinstance(self.search, ExactSearch):
            s = self._unit[rows] @ self._unit[:self.used].T
            s[torch.arange(len(rows), device=self.device), rows] = -2.0
            if keep is not None:
                s.index_fill_(1, keep.nonzero().squeeze(1), -2.0)
            return row_max(s)
        sims, idx = self.search.top(self._unit, self.used, self._unit[rows], min(NEAR_K, self.used))
        out = idx == rows[:, None]
        if keep is not None:
            out |= keep[idx]
        sims = sims.masked_fill(out, -2.0)
        best, j = sims.max(1)
        return best, idx.gather(1, j[:, None])[:, 0]

    def _free(self, k: int) -> torch.Tensor:
        """Up to k cubes to write new keys into: free ones first, then cubes made free by consolidation."""
        take = min(k, self.n - self.used)
        slots = torch.arange(self.used, self.used + take, device=self.device)
        self.used += take
        if k > take:
            slots = torch.cat([slots, self._consolidate(k - take, protect=slots)])
        return slots

    def _consolidate(self, need: int, protect: torch.Tensor) -> torch.Tensor:
        """Merge ``need`` pairs of the most similar cubes; returns the cubes freed.

        Each merge keeps ``b``, the mean of ``a`` and ``b`` weighted by their hits (eq. (1) with
        ``w = hits_a / (hits_a + hits_b)``), and frees ``a``.  Candidates are the cubes with the
        highest recorded nearest-cube cosine; their nearest cubes are recomputed exactly first (the
        recorded ones go stale as cubes change).  Pinned cubes, and cubes written in this batch,
        are neither merged nor merged into."""
        used = self.used
        keep = self.pinned[:used].clone()
        keep[protect] = True
        score = self.nn_sim[:used].masked_fill(keep, -3.0)
        m = min(int((~keep).sum()), need + 8)
        if m < 2:
            return torch.empty(0, dtype=torch.long, device=self.device)
        cands = score.topk(m).indices
        best, into = self._nearest(cands, keep)
        self.nn_sim[cands], self.nn_idx[cands] = best, into
        taken = torch.zeros(used, dtype=torch.bool)
        pairs: list[tuple[int, int]] = []
        for j in best.argsort(descending=True).tolist():
            a, b = int(cands[j]), int(into[j])
            if taken[a] or taken[b] or best[j] < -1.0:
                continue
            taken[a] = taken[b] = True
            pairs.append((a, b))
            if len(pairs) == need:
                break
        if not pairs:
            return torch.empty(0, dtype=torch.long, device=self.device)
        a, b = (torch.tensor(v, dtype=torch.long, device=self.device) for v in zip(*pairs, strict=True))
        ha, hb = self.hits[a].clamp(min=1e-6), self.hits[b].clamp(min=1e-6)
        wa = (ha / (ha + hb))[:, None]
        self.state[b] = (1.0 - wa) * self.state[b] + wa * self.state[a]  # eq. (1), w = hits_a / (hits_a + hits_b)
        self.hits[b] = ha + hb
        self.born[b] = torch.minimum(self.born[a], self.born[b])
        self.since[b] = torch.minimum(self.since[a], self.since[b])
        self._unit[b] = torch.nn.functional.normalize(self.state[b], dim=1, eps=1e-8)
        self.search.moved(self._unit, b)
        self.nn_sim[a] = -2.0
        self.nn_sim[b], self.nn_idx[b] = self._nearest(b)
        self.merges += len(pairs)
        return a

    def pin(self, x: torch.Tensor) -> int:
        """Keep the cube nearest each key (B, c) for good (an operator's "interesting": consolidation never merges
        it away); how many were newly pinned."""
        x = self._check(x, "patch pin")
        if not self.used or not len(x):
            return 0
        near = self._cosines(x).argmax(dim=1).unique()
        new = int((~self.pinned[near]).sum())
        self.pinned[near] = True
        return new

    def cubes_in_use(self) -> int:
        return self.used

    def nbytes(self) -> int:
        return 2 * self.state.numel() * 4 + self.n * (8 + 4 + 4 + 8 + 1) + self.search.nbytes()

    # ------------------------------------------------------------------ persistence
    def metadata(self) -> dict:
        return {"format": FORMAT, "n": self.n, "c": self.c, "read_rate": self.read_rate,
                "write_rate": self.write_rate, "match": self.match, "top": self.top, "tangent": self.tangent,
                "seed": self.seed, "used": self.used, "writes": self.writes,
                "batches": self.batches, "familiar_after": self.familiar_after, "merges": self.merges,
                "group": self.group, "lead": self.lead, "search": self.search_kind}

    def arrays(self) -> dict[str, np.ndarray]:
        u = self.used
        per_cube = {k: getattr(self, k)[:u].cpu().numpy() for k in PER_CUBE}
        return {"state": self.state[:u].cpu().numpy(), **per_cube}

    def to_bytes(self) -> bytes:
        """An .npz archive (no pickle): metadata and the cubes in use."""
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(self.metadata()).encode(), np.uint8), **self.arrays())
        return buf.getvalue()

    @classmethod
    def from_parts(cls, meta: dict, arrays: dict[str, np.ndarray], device: str | torch.device = "cpu",
                   what: str = "patch memory", search: str | None = None, fit: bool = False) -> PatchMemory:
        """A memory from its metadata and arrays (``arrays()``), searched as ``search`` says (default: as saved);
        ``fit``: room for its cubes in use only (``LocalNovelty.from_bytes``).  MemoryInputError naming what is
        wrong; the cubes' shape is checked before the memory is allocated."""
        try:
            if meta.get("format") != FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
            n, c, used = int(meta["n"]), int(meta["c"]), int(meta["used"])
            if not (fit or 2 <= n <= MAX_CUBES) or not 0 <= used <= (MAX_CUBES if fit else n):
                raise ValueError(f"{used} cubes in use of n = {n} (at most {MAX_CUBES})")
            if arrays["state"].shape != (used, c):
                raise ValueError(f"cubes of shape {arrays['state'].shape} for {used} cubes of {c}")
            mem = cls(max(used, 2) if fit else n, c, float(meta["read_rate"]), float(meta["write_rate"]),
                      float(meta["match"]), int(meta["top"]), bool(meta["tangent"]), int(meta["seed"]), device,
                      float(meta.get("familiar_after", 1.0)), bool(meta.get("group", True)),
                      float(meta.get("lead", 0.0)))
            search = search or str(meta.get("search", "exact"))
            make_search(search, 2, 1)  # ValueError naming it when it is no search
            used = int(meta["used"])
            state = arrays["state"]  # KeyError if missing
            if not 0 <= used <= mem.n or state.shape != (used, mem.c):
                raise ValueError(f"cubes of shape {state.shape} for {used} cubes of {mem.c}")
            if not np.isfinite(state).all():
                raise ValueError("the cubes contain NaN or infinite values")
            per_cube = {k: arrays[k] for k in PER_CUBE}
            for k, v in per_cube.items():
                if v.shape != (used,):
                    raise ValueError(f"{k} of shape {v.shape} for {used} cubes")
            if used and not (0 <= per_cube["nn_idx"].min() and per_cube["nn_idx"].max() < used):
                raise ValueError("nearest-cube indices out of range")
            if not all(np.isfinite(per_cube[k]).all() for k in ("hits", "since", "nn_sim")):
                raise ValueError("hits or nearest-cube cosines contain NaN or infinite values")
        except (KeyError, TypeError, ValueError) as e:
            raise MemoryInputError(f"{what}: bad contents ({e})") from None
        mem.used, mem.writes = used, int(meta.get("writes", 0))
        mem.batches, mem.merges = int(meta.get("batches", 0)), int(meta.get("merges", 0))
        mem.state[:used] = torch.from_numpy(state.astype(np.float32))
        mem.born[:used] = torch.from_numpy(per_cube["born"].astype(np.int64))
        mem.hits[:used] = torch.from_numpy(per_cube["hits"].astype(np.float32))
        mem.since[:used] = torch.from_numpy(per_cube["since"].astype(np.float32))
        mem.nn_sim[:used] = torch.from_numpy(per_cube["nn_sim"].astype(np.float32))
        mem.nn_idx[:used] = torch.from_numpy(per_cube["nn_idx"].astype(np.int64))
        mem.pinned[:used] = torch.from_numpy(per_cube["pinned"].astype(bool))
        mem._unit[:used] = torch.nn.functional.normalize(mem.state[:used], dim=1, eps=1e-8)
        mem.use_search(search)
        return mem

    @classmethod
    def from_bytes(cls, data: bytes, device: str | torch.device = "cpu", what: str = "patch memory",
                   search: str | None = None) -> PatchMemory:
        meta, arrays = read_archive(data, what)
        return cls.from_parts(meta, arrays, device, what, search)
