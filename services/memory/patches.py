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
  way, and its novelty high.
* Free cubes.  The memory starts empty (no random state: random cubes would absorb the first
  writes evenly and all converge to the mean patch).  A key whose best similarity is below
  ``match`` is unlike everything stored: it is written with weight 1 into a free cube, or, once
  all ``n`` are in use, into the cube least recently read or written (each cube keeps the
  clock of its last use, as the authors' later code keeps a usage counter per cube).  The
  other keys are written by eqs. (1)-(2).
* A batch of keys (the cells of one frame) is written at once: each key's eq. (1) update is
  taken against the state before the batch and the updates are summed; a cube whose total
  weight exceeds 1 becomes the weighted mean of its keys (its weight is capped at 1).  One key
  alone is exactly eq. (1).

Example::

    >>> import torch
    >>> mem = PatchMemory(64, 8, seed=0)
    >>> x = torch.rand(5, 8)
    >>> bool((mem.read(x).novelty == 1).all())     # empty: everything is new
    True
    >>> mem.write(x)
    >>> bool((mem.read(x).novelty < 1e-4).all())
    True
"""

from __future__ import annotations

import io
import json
import warnings
import zipfile
from dataclasses import dataclass

import numpy as np
import torch

from .memory import MemoryError_, sharpen

FORMAT = "ivm-patch-memory-1"


def _csr(crow: torch.Tensor, col: torch.Tensor, val: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """A sparse CSR matrix of weights (torch calls its CSR support beta: that one warning is silenced)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta", category=UserWarning)
        return torch.sparse_csr_tensor(crow, col, val, shape, check_invariants=False)


@dataclass
class PatchRead:
    """What a reading gave for B keys."""

    reading: torch.Tensor  # (B, c) eq. (4)
    novelty: torch.Tensor  # (B,) 1 - cos(x, f)
    best: torch.Tensor  # (B,) highest similarity to a stored cube (0 for an empty memory)
    older: torch.Tensor | None = None  # (B,) novelty against the cubes written before the horizon only
    near: tuple[torch.Tensor, torch.Tensor] | None = None  # the top similarities and cubes, for a write


class PatchMemory:
    """``n`` cubes of ``c`` values; reads and writes batches of keys (B, c)."""

    def __init__(self, n: int, c: int, read_rate: float = 5.0, write_rate: float = 5.0, match: float = 0.9,
                 top: int = 16, tangent: bool = True, seed: int = 0, device: str | torch.device = "cpu") -> None:
        if n < 1 or c < 1:
            raise MemoryError_(f"patch memory: n and c must be >= 1, got n={n}, c={c}")
        if not -1.0 <= match <= 1.0:
            raise MemoryError_(f"patch memory: match must be a cosine in [-1, 1], got {match}")
        self.n, self.c, self.top, self.match, self.tangent = int(n), int(c), max(1, int(top)), float(match), tangent
        self.read_rate, self.write_rate = float(read_rate), float(write_rate)
        self.seed, self.device = seed, torch.device(device)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """Empty the memory (the seed only orders ties; kept for the common interface)."""
        self.seed = self.seed if seed is None else seed
        self.state = torch.zeros(self.n, self.c, device=self.device)
        self._unit = torch.zeros_like(self.state)  # the cubes scaled to unit norm
        self.last_use = torch.zeros(self.n, dtype=torch.long, device=self.device)
        self.born = torch.zeros(self.n, dtype=torch.long, device=self.device)  # batch written into a free cube
        self.pinned = torch.zeros(self.n, dtype=torch.bool, device=self.device)  # kept: never evicted (feedback)
        self.used = 0
        self.batches = 0  # batches written
        self.writes = 0  # keys written
        self.clock = 0  # batches read or written

    # ------------------------------------------------------------------ eqs. (3)-(5)
    def _check(self, x: torch.Tensor, what: str) -> torch.Tensor:
        if not isinstance(x, torch.Tensor) or x.dim() != 2 or x.shape[1] != self.c:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise MemoryError_(f"{what}: expected keys of shape (B, {self.c}), got {shape}")
        if not bool(torch.isfinite(x).all()):
            raise MemoryError_(f"{what}: contains NaN or infinite values")
        return x.to(self.device, torch.float32)

    def _cosines(self, x: torch.Tensor) -> torch.Tensor:
        """eq. (3) against every cube in use: (B, used)."""
        return torch.nn.functional.normalize(x, dim=1, eps=1e-8) @ self._unit[:self.used].T

    def _top(self, s: torch.Tensor, k: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``k`` (default ``top``) highest similarities (B, k), best first, and their cube indices."""
        k = min(k or self.top, s.shape[1])
        return s.topk(k, dim=1) if k < s.shape[1] else s.sort(dim=1, descending=True)

    def _similarities(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._top(self._cosines(x))

    def _recall(self, x: torch.Tensor, weights: list[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
        """eq. (4) for each (similarities (B, k), cube indices (B, k)) pair, and the novelty 1 - cos(x, f).

        The weights of eq. (5) are taken over each row's k cubes.  All readings are one sparse
        product (B x k weights per reading, the same k) with the cubes: no (B, k, c) copy of them."""
        r = sharpen(torch.stack([sims for sims, _ in weights]), self.read_rate, True)  # eq. (5), (R, B, k)
        n, b, k = r.shape
        crow = torch.arange(0, n * b * k + 1, k, device=self.device)
        r = _csr(crow, torch.stack([idx for _, idx in weights]).reshape(-1), r.reshape(-1), (n * b, self.used))
        f = (r @ self.state[:self.used]).view(n, b, self.c)  # eq. (4)
        nov = 1.0 - torch.nn.functional.cosine_similarity(x[None], f, dim=2, eps=1e-8)
        return [f[0]] + list(nov.clamp_(0.0, 2.0))

    def read(self, x: torch.Tensor, horizon: int = 0, checked: bool = False) -> PatchRead:
        """eqs. (4)-(5) for each key, and its novelty 1 - cos(x, f).

        With ``horizon`` > 0, also the novelty against the cubes taken more than ``horizon``
        written batches ago (``older``): what the memory knew then; when it knew nothing then,
        against every cube (what it knows now).  It is read from the 2 x ``top`` most similar
        cubes: a key with no older cube among them gets 1 - the last of their similarities (its
        best older cube is no more similar than that).  ``checked``: x is known to be (B, c),
        float32 and finite (the caller checked it).
        """
        x = x if checked else self._check(x, "patch read")
        if self.used == 0:
            z = torch.zeros(len(x), device=self.device)
            return PatchRead(torch.zeros_like(x), z + 1.0, z, z + 1.0 if horizon else None)
        s = self._cosines(x)
        young = self.born[:self.used] > self.batches - horizon if horizon else None
        split = young is not None and bool(young.any()) and not bool(young.all())
        wide, wide_idx = self._top(s, 2 * self.top if split else self.top)
        sims, idx = wide[:, :self.top], wide_idx[:, :self.top]
        if split:
            yk = young[wide_idx]
            o_sims, o = wide.masked_fill(yk, -1.0).topk(min(self.top, wide.shape[1]), dim=1)
            f, nov, older = self._recall(x, [(sims, idx), (o_sims, wide_idx.gather(1, o))])
            none_old = yk.all(1)
            older[none_old] = torch.maximum(nov[none_old], 1.0 - wide[none_old, -1])
        else:
            f, nov = self._recall(x, [(sims, idx)])
            older = nov if horizon else None
        self.clock += 1
        self.last_use[idx[:, 0]] = self.clock
        return PatchRead(f, nov, sims[:, 0], older, (sims, idx))

    # ------------------------------------------------------------------ eqs. (1)-(2)
    def write(self, x: torch.Tensor, near: tuple[torch.Tensor, torch.Tensor] | None = None,
              checked: bool = False) -> None:
        """Write a batch of keys (B, c): free cubes for unmatched keys, eqs. (1)-(2) for the rest.

        ``near``: the keys' top similarities and cubes from a reading of the same state (it saves
        computing them again); ``checked`` as for ``read``."""
        x = x if checked else self._check(x, "patch write")
        if len(x) == 0:
            return
        self.clock += 1
        self.batches += 1
        if self.used:
            sims, idx = near if near is not None else self._similarities(x)
            matched = sims[:, 0] >= self.match
        else:
            matched = torch.zeros(len(x), dtype=torch.bool, device=self.device)
        changed = []
        if bool(matched.any()):
            w = sharpen(sims[matched], self.write_rate, self.tangent)  # eq. (2), over the top cubes
            # the weights as a sparse (cubes hit x keys) matrix, rows sorted by cube
            cube = idx[matched].reshape(-1)
            order = cube.argsort(stable=True)
            hit, counts = torch.unique_consecutive(cube[order], return_counts=True)
            wv = w.reshape(-1)[order]
            key = torch.arange(len(w), device=self.device).repeat_interleave(w.shape[1])[order]
            crow = torch.cat([counts.new_zeros(1), counts.cumsum(0)])
            total = torch.zeros(len(hit), device=self.device).index_add_(
                0, torch.arange(len(hit), device=self.device).repeat_interleave(counts), wv)
            pulled = _csr(crow, key, wv, (len(hit), len(w))) @ x[matched]
            scale = 1.0 / total.clamp(min=1.0)  # a cube's weight is capped at 1
            a = (total * scale)[:, None]
            self.state[hit] = (1.0 - a) * self.state[hit] + scale[:, None] * pulled  # eq. (1)
            self.last_use[hit] = self.clock
            changed.append(hit)
        new = x[~matched]
        if len(new):
            slots = self._free(len(new))
            new = new[-len(slots):]  # more new keys than cubes: the last ones win
            self.state[slots] = new  # eq. (1) with w = 1 on a free cube
            self.last_use[slots] = self.clock
            self.born[slots] = self.batches
            changed.append(slots)
        for rows in changed:
            self._unit[rows] = torch.nn.functional.normalize(self.state[rows], dim=1, eps=1e-8)
        self.writes += len(x)

    def _free(self, k: int) -> torch.Tensor:
        """k cubes to write new keys into: free ones first, then the least recently used."""
        take = min(k, self.n - self.used)
        slots = [torch.arange(self.used, self.used + take, device=self.device)]
        self.used += take
        if k > take:
            old = self.last_use[:self.used].clone()
            keep = self.pinned[:self.used].clone()
            keep[slots[0]] = True  # not the ones just taken, nor a pinned one
            old[keep] = torch.iinfo(torch.long).max
            slots.append(old.topk(min(k - take, int((~keep).sum())), largest=False).indices)
        return torch.cat(slots)

    def pin(self, x: torch.Tensor) -> int:
        """Keep the cube nearest each key (B, c) for good (``_free`` never evicts it); how many were newly pinned."""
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
        return 2 * self.state.numel() * 4 + self.last_use.numel() * 8

    # ------------------------------------------------------------------ persistence
    def metadata(self) -> dict:
        return {"format": FORMAT, "n": self.n, "c": self.c, "read_rate": self.read_rate,
                "write_rate": self.write_rate, "match": self.match, "top": self.top, "tangent": self.tangent,
                "seed": self.seed, "used": self.used, "writes": self.writes, "clock": self.clock,
                "batches": self.batches}

    def arrays(self) -> dict[str, np.ndarray]:
        u = self.used
        return {"state": self.state[:u].cpu().numpy(), "last_use": self.last_use[:u].cpu().numpy(),
                "born": self.born[:u].cpu().numpy(), "pinned": self.pinned[:u].cpu().numpy()}

    def to_bytes(self) -> bytes:
        """An .npz archive (no pickle): metadata and the cubes in use."""
        buf = io.BytesIO()
        np.savez(buf, meta=np.frombuffer(json.dumps(self.metadata()).encode(), np.uint8), **self.arrays())
        return buf.getvalue()

    @classmethod
    def from_parts(cls, meta: dict, arrays: dict[str, np.ndarray], device: str | torch.device = "cpu",
                   what: str = "patch memory") -> PatchMemory:
        try:
            if meta.get("format") != FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
            mem = cls(int(meta["n"]), int(meta["c"]), float(meta["read_rate"]), float(meta["write_rate"]),
                      float(meta["match"]), int(meta["top"]), bool(meta["tangent"]), int(meta["seed"]), device)
            used = int(meta["used"])
            state, last = arrays["state"], arrays["last_use"]  # KeyError if missing
            if not 0 <= used <= mem.n or state.shape != (used, mem.c) or last.shape != (used,):
                raise ValueError(f"arrays of shapes {state.shape}, {last.shape} for {used} cubes of {mem.c}")
            if not np.isfinite(state).all():
                raise ValueError("the cubes contain NaN or infinite values")
        except (KeyError, TypeError, ValueError) as e:
            raise MemoryError_(f"{what}: bad contents ({e})") from None
        mem.used, mem.writes, mem.clock = used, int(meta.get("writes", 0)), int(meta.get("clock", 0))
        mem.batches = int(meta.get("batches", 0))
        mem.state[:used] = torch.from_numpy(state.astype(np.float32))
        mem.last_use[:used] = torch.from_numpy(last.astype(np.int64))
        born = arrays.get("born")
        if born is not None and born.shape == (used,):
            mem.born[:used] = torch.from_numpy(born.astype(np.int64))
        pinned = arrays.get("pinned")
        if pinned is not None and pinned.shape == (used,):
            mem.pinned[:used] = torch.from_numpy(pinned.astype(bool))
        mem._unit[:used] = torch.nn.functional.normalize(mem.state[:used], dim=1, eps=1e-8)
        return mem

    @classmethod
    def from_bytes(cls, data: bytes, device: str | torch.device = "cpu", what: str = "patch memory") -> PatchMemory:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                arrays = {k: np.array(z[k]) for k in ("state", "last_use", "born", "pinned") if k in z.files}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as e:
            raise MemoryError_(f"{what}: not a valid ivm patch memory ({type(e).__name__})") from None
        return cls.from_parts(meta, arrays, device, what)
