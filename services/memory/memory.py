"""Translation-invariant visual memory (paper Sec. 3), fast and exact.

The memory ``M`` holds ``n`` cubes of shape ``(c, h, w)``.  Each equation of the paper is
computed in exactly one place below, marked with its number:

* eq. (1)  write:  ``M_i <- (1 - w_i) M_i + w_i x``                     -> ``_apply_writes``
* eq. (2)  write weights: ``w = softmax(gamma_w tan(pi/2 D(x, M)))``    -> ``sharpen``
* eq. (3)  cosine similarity ``D_i`` of flattened cubes                  -> ``_correlate`` (zero shift)
* eq. (4)  reading ``f = sum_i r_i M_i^(x,y)``                           -> ``_recall``
* eq. (5)  reading weights ``r = softmax(gamma_r tan(pi/2 S(x, M)))``    -> ``sharpen``
* eq. (6)  ``S_i`` = max over circular shifts of the cosine, by FFT     -> ``_correlate``
* eq. (7)  the best shift ``(x, y) = argmax`` of the cross-correlation   -> ``_correlate``
* eq. (9)  ablation "w/o tangent": ``w = softmax(gamma D)``              -> ``sharpen(tangent=False)``
* Sec. 4.3 interestingness: 1 - channel-averaged cosine of ``x`` and ``f`` -> ``interest_score``

How it is fast without changing the maths
------------------------------------------
The state is never stored in the pixel domain.  Each cube is kept as its 2-D real FFT,
*packed*: of the ``h x (w//2+1)`` complex ``rfft2`` entries only the independent ones are
kept (self-conjugate entries as one real, the others as real and imaginary part), scaled so
that the packing is an orthonormal real transform.  A cube therefore takes exactly
``c*h*w`` numbers, the same as the plain state, and inner products are preserved
(Parseval).  Because the transform is linear and orthonormal:

* eq. (1) is applied to the packed spectrum with the same weights (writing is linear), so a
  read never re-transforms the memory;
* the cross-correlation of eq. (6) for all cubes and all shifts is, per frequency, a product
  of a few rows built from ``x`` with that frequency's block of the spectrum: one batched
  matrix product (``bmm``) that streams the state once at memory bandwidth, followed by a
  tiny inverse FFT of ``n`` correlation maps;
* the packing is one orthonormal (h*w x h*w) real matrix: a key is packed, and a reading
  unpacked, by one small matrix product; the inverse FFT of the correlation maps is one too;
* the spectrum is laid out ``(frequency, channel, cube, Re/Im)``, cubes last: the product is
  then (2B x c) @ (c x 2n) per frequency, the shape the CPU's BLAS runs at bandwidth (the
  cube-major layout measured 1.5x slower here); for more than two keys the same storage is
  read as complex, (B x c) @ (c x n), which costs fewer flops per key;
* the cosine ``D`` of eq. (3) is the zero-shift value of that same correlation, so the online
  step (read, then write on the same state) streams the state once; the learn step (write,
  then read) too: the write only adds pending keys (below), so the stream of the stored
  spectrum taken before the write serves the read after it;
* the squared norms ``||M_i||^2`` are updated in closed form from ``D``'s numerator:
  ``||(1-w)M + w x||^2 = (1-w)^2 ||M||^2 + 2w(1-w) <M, x> + w^2 ||x||^2``;
* a shift is a phase in the Fourier domain, so eq. (4)'s translated sum is another batched
  product over the cubes whose weight matters, followed by one inverse FFT of ``c`` maps;
* several keys written in turn (eq. (1) applied sequentially) compose into
  ``M_i <- a_i M_i + sum_j B_ij x_j``; the weights of each later key are computed exactly
  from the earlier ones because ``<x_j, M_i>`` after a write is
  ``(1-w_i) <x_j, M_i> + w_i <x_j, x_k>``.  Written keys wait as *pending keys* with these
  coefficients (64 by default) and are folded into the stored spectrum when the set is full,
  so a write touches no state-sized memory.

Sparsity, with a stated bound
------------------------------
The sum of eq. (4) skips cubes with ``r_i < read_eps / n``, so the reading weight left out
is below ``read_eps`` in total (default 1e-6).  Folding pending keys skips cubes whose total
write weight is below ``write_eps`` (default 1e-7): such a cube would change by less than
``write_eps * |x - M_i|`` elementwise, which is below float32 rounding of ``M_i``.  With the
cubes last, gathering one cube touches a cache line per value, so the sparse paths are taken
only while few cubes matter: the reading sums over the whole state when more than n/16
cubes matter, and folding is dense (in place, one pass) when more than n/8 cubes changed.

Cubes read together are laid side by side.  Which column of the stored arrays holds which
cube is free (the results are per cube), and a line of the state holds a value of 8 adjacent
cubes: the sparse reading reads a few ranges of adjacent columns in place, which costs a few
lines per value instead of one per cube.  Each column remembers the latest reading whose key
was within ``MATCH_TOL`` of its best similarity so far (a scene's cubes share it); when the
readings since the last fold had to copy more than n/8 scattered cubes, the fold re-lays the
cubes in that order (a memory that is only read does it at a reading; a bit-exact move, a few
MB at a time; the next re-laying waits for twice as many copies if readings stay scattered,
as with keys that never come back).  Scattered
readings use cube-major copies of the cubes they gathered (n/16 at most, least recently read
replaced, all dropped when pending keys are folded in, the only time a stored cube changes):
a camera that stays on a scene reads them from contiguous copies instead of gathering again.

Batched steps (several cameras, one memory): every key in a batch *reads* the state as it
was before the batch (cameras in one batch do not see each other's writes when reading);
the *writes* are then applied in batch order, each key's weights computed against the state
after the earlier keys' writes, exactly as if written one after another.

Example::

    >>> import torch
    >>> from services.memory import VisualMemory
    >>> mem = VisualMemory(100, 8, 6, 6, seed=0)
    >>> x = torch.rand(8, 6, 6)
    >>> first = mem.online_step(x)          # read, score, then write
    >>> again = mem.online_step(x)          # seen before: less interesting
    >>> again < first
    True
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from shared.config import MAX_RATE  # rate * tan(3.14159 / 2) stays far from float32's range
from shared.files import write_atomically

TAN_SCALE = 3.14159 / 2  # slightly below pi/2, so that tan() stays finite at similarity 1
_EPS = 1e-12
DENSE_READ = 16  # sum eq. (4) over the whole state when more than n/16 cubes matter
DENSE_FOLD = 8  # fold pending keys into the whole state when more than n/8 cubes changed
MATCH_TOL = 0.02  # a key within this of a cube's best similarity so far claims the cube (its layout only)
FORMAT_VERSION = 2  # 1: pixel-domain state; 2: the packed spectrum


class MemoryError_(ValueError):
    """Invalid input to the memory (wrong shape, non-finite values, corrupt file)."""


def sharpen(similarity: torch.Tensor, rate: float, tangent: bool = True) -> torch.Tensor:
    """Softmax weights over the last dim: eq. (2) / eq. (5), or eq. (9) with tangent=False."""
    s = similarity.clamp(-1.0, 1.0)  # rounding may push a cosine past 1, where tan() flips
    logits = rate * torch.tan(TAN_SCALE * s) if tangent else rate * s
    return torch.softmax(logits, dim=-1)


def interest_score(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Sec. 4.3: 1 - mean over channels of the cosine (over h*w positions) of x and f.

    x, f: (..., c, h, w) -> (...,).  A channel that is zero everywhere counts as cosine 0,
    as in torch's ``cosine_similarity``.
    """
    xs, fs = x.flatten(-2), f.flatten(-2)
    cos = torch.nn.functional.cosine_similarity(xs, fs, dim=-1, eps=1e-8)
    return 1.0 - cos.mean(-1)


def novelty_map(x: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Per-position novelty: 1 - cosine over channels of x[:, u, v] and f[:, u, v] -> (h, w)."""
    return 1.0 - torch.nn.functional.cosine_similarity(x, f, dim=-3, eps=1e-8)


def check_features(x: torch.Tensor, shape: tuple[int, int, int], what: str = "features") -> torch.Tensor:
    """Return x as a (B, c, h, w) batch, or raise MemoryError_ naming what is wrong."""
    if not isinstance(x, torch.Tensor):
        raise MemoryError_(f"{what}: expected a torch.Tensor, got {type(x).__name__}")
    if not (x.is_floating_point()):
        raise MemoryError_(f"{what}: expected floating point values, got dtype {x.dtype}")
    if x.dim() == 3:
        x = x.unsqueeze(0)
    if x.dim() != 4 or tuple(x.shape[1:]) != tuple(shape):
        raise MemoryError_(f"{what}: shape {tuple(x.shape)} does not match the memory cube {tuple(shape)} "
                           "(expected (c, h, w) or (batch, c, h, w))")
    if x.shape[0] == 0:
        raise MemoryError_(f"{what}: empty batch")
    # a NaN or an infinity makes the sum non-finite; a finite sum that overflows is checked in full
    if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
        raise MemoryError_(f"{what}: contains NaN or infinite values")
    return x


class SpectralPacking:
    """Orthonormal real packing of ``rfft2`` for real (h, w) maps: exactly h*w reals."""

    def __init__(self, h: int, w: int, device: torch.device | str = "cpu") -> None:
        self.h, self.w, self.w2 = h, w, w // 2 + 1
        self.size = h * w
        real, pair = [], []
        for u in range(h):
            for v in range(self.w2):
                pu, pv = (-u) % h, (-v) % w
                flat = u * self.w2 + v
                if (pu, pv) == (u, v):
                    real.append(flat)
                elif pv != v:  # partner lies outside the half grid: this entry stands for two
                    pair.append(flat)
                elif u < pu:  # partner in the half grid (v == 0 or v == w/2): keep the lower u
                    pair.append(flat)  # (the higher u is its conjugate: not kept)
        dev = torch.device(device)
        self.real, self.pair = torch.tensor(real, dtype=torch.long), torch.tensor(pair, dtype=torch.long)
        self.nreal, self.npair = len(real), len(pair)
        assert self.nreal + 2 * self.npair == self.size
        uu = torch.tensor([i // self.w2 for i in pair], dtype=torch.float64)
        vv = torch.tensor([i % self.w2 for i in pair], dtype=torch.float64)
        self.pair_freq = torch.stack([uu / h, vv / w], 1).to(dev)  # cycles per cell, (npair, 2)
        ur = torch.tensor([i // self.w2 for i in real], dtype=torch.float64)
        vr = torch.tensor([i % self.w2 for i in real], dtype=torch.float64)
        self.real_freq = torch.stack([ur / h, vr / w], 1).to(dev)
        self._s_real = 1.0 / math.sqrt(self.size)
        self._s_pair = math.sqrt(2.0 / self.size)
        # the same transform as one orthonormal (h*w, h*w) matrix: columns [reals | (Re, Im) of each pair]
        basis = torch.eye(self.size, dtype=torch.float64).view(self.size, h, w)
        reals, pairs = self._fft_pack(basis)
        self.matrix = torch.cat([reals, pairs.flatten(-2)], -1).to(dev)
        self._matrices = {torch.float64: self.matrix}

    def _fft_pack(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        spec = torch.fft.rfft2(x).flatten(-2)
        reals = spec[..., self.real].real * self._s_real
        p = spec[..., self.pair]
        return reals, torch.stack([p.real, p.imag], -1) * self._s_pair

    def _matrix(self, dtype: torch.dtype) -> torch.Tensor:
        if dtype not in self._matrices:
            self._matrices[dtype] = self.matrix.to(dtype)
        return self._matrices[dtype]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., h, w) real -> (..., h*w) packed: [reals (nreal) | pairs (npair x (Re, Im))]."""
        return torch.matmul(x.flatten(-2), self._matrix(x.dtype))

    def inverse(self, packed: torch.Tensor) -> torch.Tensor:
        """Inverse of ``forward`` (the transpose: the packing is orthonormal) -> (..., h, w)."""
        return torch.matmul(packed, self._matrix(packed.dtype).T).unflatten(-1, (self.h, self.w))

    def pack(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(..., h, w) real -> (reals (..., nreal), pairs (..., npair, 2))."""
        packed = self.forward(x if x.dtype == torch.float64 else x.float())
        return packed[..., :self.nreal], packed[..., self.nreal:].unflatten(-1, (self.npair, 2))

    def unpack(self, reals: torch.Tensor, pairs: torch.Tensor) -> torch.Tensor:
        """Inverse of ``pack``: (..., nreal), (..., npair, 2) -> (..., h, w) real."""
        return self.inverse(torch.cat([reals, pairs.flatten(-2)], -1))


@dataclass
class ReadResult:
    """A memory reading (eq. 4) with what led to it.

    features: (c, h, w) the reading f; similarity: (n,) S of eq. (6); weights: (n,) r of
    eq. (5); shifts: (n, 2) integer (dy, dx) such that ``torch.roll(M_i, (dy, dx), (-2, -1))``
    lines up with x.  Batched reads carry a leading batch dimension on each.
    """

    features: torch.Tensor
    similarity: torch.Tensor
    weights: torch.Tensor
    shifts: torch.Tensor

    def __getitem__(self, b: int) -> ReadResult:
        return ReadResult(self.features[b], self.similarity[b], self.weights[b], self.shifts[b])


@dataclass
class StepResult:
    """Outcome of a batched online or learn step."""

    scores: torch.Tensor  # (B,) interestingness of each key (Sec. 4.3)
    reading: ReadResult  # batched reading
    write_weights: torch.Tensor  # (B, n) eq. (2) weights of each key, in write order


@dataclass
class _Pass:
    """The products of keys with the stored spectrum U (before the pending keys are mixed in)."""

    ab: torch.Tensor  # (npair, 2B, c) the keys' rows: Re parts (alpha), then Im parts (beta)
    xr: torch.Tensor  # (nreal, B, c)
    coeffs: torch.Tensor  # (nreal + npair [+ npair], B, n): [real | Re | Im] per frequency


@dataclass
class _Correlation:
    best: torch.Tensor  # (B, n) max over shifts of <x, shifted M_i>
    shift: torch.Tensor  # (B, n) flat index s of the best shift: corr[s] = sum_u x[u] M[u + s]
    dots: torch.Tensor  # (B, n) zero-shift inner products <x, M_i>


class VisualMemory:
    """The 4-D visual memory M (n x c x h x w) of the paper, Sec. 3.

    Args:
        n, c, h, w: number of cubes and the shape of each cube.
        read_rate, write_rate: gamma_r and gamma_w of eqs. (5) and (2), settable at run time.
        seed: seed of the initial state, normal(0.05, 0.027) clamped at 0 (authors' code).
        translation: False reads by plain cosine (no shift), the paper's ablation.
        tangent: False writes with softmax(gamma_w D), eq. (9), the paper's ablation.
        device, dtype: where and how the state is held (float16/bfloat16 halve its size).
        read_eps, write_eps: sparsity bounds, see the module docstring.
    """

    def __init__(self, n: int, c: int, h: int, w: int, read_rate: float = 5.0, write_rate: float = 5.0,
                 seed: int = 0, translation: bool = True, tangent: bool = True,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                 read_eps: float = 1e-6, write_eps: float = 1e-7, backbone: str = "",
                 pending_capacity: int = 64) -> None:
        if min(n, c, h, w) < 1:
            raise MemoryError_(f"memory shape must be positive, got n={n} c={c} h={h} w={w}")
        self.n, self.c, self.h, self.w = int(n), int(c), int(h), int(w)
        self.read_rate = read_rate
        self.write_rate = write_rate
        self.translation, self.tangent = translation, tangent
        self.device, self.dtype = torch.device(device), dtype
        self.read_eps, self.write_eps = read_eps, write_eps
        self.backbone = backbone
        self.wal: str | None = None  # the generation of the write log this state goes with (wal.py)
        self.seed = seed
        self.pack = SpectralPacking(self.h, self.w, self.device)
        self._acc = torch.float64 if dtype == torch.float64 else torch.float32  # accumulation dtype
        self._out = self._acc  # dtype of what the API returns
        self._complex = dtype in (torch.float32, torch.float64)  # complex products need a complex dtype
        self._cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        self.pending_capacity = max(1, int(pending_capacity))
        inverse = self._inverse_matrix()
        self._inverse = inverse.to(self._acc)
        # phases of a shift s at each frequency k: rows [cos (reals) | (cos, sin) of each pair], (nreal + 2 npair, h*w)
        nr, npair = self.pack.nreal, self.pack.npair
        self._phases = torch.cat([inverse[:nr], torch.stack([inverse[nr:nr + npair], -inverse[nr + npair:]], 1)
                                  .flatten(0, 1)]).to(self._acc)
        self.writes = 0
        self.last_write_time: float | None = None
        g = torch.Generator().manual_seed(seed)
        init = torch.normal(0.05, 0.027, (self.n, self.c, self.h, self.w), generator=g).clamp_(min=0)
        self.state = init

    def _inverse_matrix(self) -> torch.Tensor:
        """(nreal + 2 npair, h*w): packed correlation spectrum -> correlation at every shift s."""
        sy = torch.arange(self.h, dtype=torch.float64).repeat_interleave(self.w)
        sx = torch.arange(self.w, dtype=torch.float64).repeat(self.h)
        def angles(freq: torch.Tensor) -> torch.Tensor:
            return 2 * math.pi * (freq[:, 0:1].cpu() * sy[None] + freq[:, 1:2].cpu() * sx[None])
        tr, tp = angles(self.pack.real_freq), angles(self.pack.pair_freq)
        return torch.cat([torch.cos(tr), torch.cos(tp), -torch.sin(tp)], 0).to(self.device)

    # ------------------------------------------------------------------ settings & state
    @property
    def read_rate(self) -> float:
        return self._read_rate

    @read_rate.setter
    def read_rate(self, value: float) -> None:
        self._read_rate = _positive_rate("read_rate", value)

    @property
    def write_rate(self) -> float:
        return self._write_rate

    @write_rate.setter
    def write_rate(self, value: float) -> None:
        self._write_rate = _positive_rate("write_rate", value)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.n, self.c, self.h, self.w)

    @property
    def state(self) -> torch.Tensor:
        """The memory as an (n, c, h, w) tensor in the pixel domain (a new tensor)."""
        self._flush()
        reals = self._reals.permute(2, 1, 0).to(self._acc)  # (n, c, nreal)
        pairs = self._spec.permute(2, 1, 0, 3).to(self._acc)  # (n, c, npair, 2)
        return self._in_cube_order(self.pack.unpack(reals, pairs).to(self._out), 0)

    @state.setter
    def state(self, value: torch.Tensor) -> None:
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != self.shape:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise MemoryError_(f"state: expected shape {self.shape}, got {got}")
        if not bool(torch.isfinite(value).all()):
            raise MemoryError_("state: contains NaN or infinite values")
        value = value.to(self.device, self._acc)
        reals, pairs = self.pack.pack(value)  # (n, c, nreal), (n, c, npair, 2)
        self._reals = reals.permute(2, 1, 0).contiguous().to(self.dtype)  # (nreal, c, n)
        # (npair, c, n, 2): per frequency, channel rows of (Re, Im) interleaved, cubes last
        self._spec = pairs.permute(2, 1, 0, 3).contiguous().to(self.dtype)
        self._sqnorm = value.flatten(1).to(torch.float64).pow(2).sum(1)  # ||M_i||_F^2
        self.usage = torch.zeros(self.n, dtype=torch.float64, device=self.device)
        self._init_order()
        self._init_pending(self.pending_capacity)
        self._init_recent()

    def _init_order(self) -> None:
        """Cube i is column i of the stored arrays, until a re-ordering puts cubes read together side by side."""
        self._col: torch.Tensor | None = None  # column of each cube (None: the identity)
        self._cube: torch.Tensor | None = None  # cube in each column
        # per column: the best similarity S of any key read since the last re-ordering, and which reading it was
        self._best = torch.full((self.n,), -math.inf, dtype=self._acc, device=self.device)
        self._match = torch.zeros(self.n, dtype=torch.long, device=self.device)
        self._reads = 0
        self._copied = 0  # cubes copied for scattered sparse readings since the last fold
        self._reorder_at = max(1, self.n // DENSE_FOLD)  # ...that make the fold re-lay the cubes

    def _in_cube_order(self, v: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """Per-column values along ``dim`` -> per-cube values (what the API returns)."""
        return v if self._col is None else v.index_select(dim, self._col)

    def _reorder(self, order: torch.Tensor) -> None:
        """Move the stored cubes so that column q holds what column ``order[q]`` held (exact: a layout change).

        Gathering a few cubes from the cubes-last layout reads a cache line per value and cube;
        cubes read together, once side by side, are read in place as a few column ranges.
        """
        if self._k:
            self._fold()
        for t in (self._spec.view(-1, self.n, 2), self._reals.view(-1, self.n)):
            rows = _as_words(t)  # one word per stored value of a cube (a (Re, Im) pair is one)
            for part in rows.split(max(1, (1 << 18) // self.n)):  # ~2 MB at a time: no state-sized temporary
                part.copy_(torch.gather(part, 1, order.expand(part.shape[0], -1)))
        self._sqnorm, self.usage, self._match = self._sqnorm[order], self.usage[order], self._match[order]
        self._best = self._best[order] - MATCH_TOL  # old matches fade, so that cubes given new content can move
        cube = order if self._cube is None else self._cube[order]
        self._cube, self._col = cube, torch.empty_like(cube)
        self._col[cube] = torch.arange(self.n, device=self.device)
        self._forget_recent()

    def _init_pending(self, capacity: int) -> None:
        """Pending keys: M_i = a_i U_i + sum_j coef_ij K_j, folded into U every few writes."""
        f64 = dict(dtype=torch.float64, device=self.device)
        self._a = torch.ones(self.n, **f64)
        self._coef = torch.zeros(self.n, capacity, **f64)
        self._kp = torch.zeros(self.pack.npair, self.c, capacity, 2, dtype=self.dtype, device=self.device)
        self._kr = torch.zeros(self.pack.nreal, self.c, capacity, dtype=self.dtype, device=self.device)
        self._k = 0

    def _init_recent(self) -> None:
        """Copies of recently read cubes, cube-major: (slot, frequency, channel), complex.

        The sparse reading sums over a few cubes; gathering them from the cubes-last state
        touches a cache line per value, copying them once makes the next readings of the same
        cubes (a camera sees the same scene frame after frame) read contiguous memory.  n/16
        cubes at most (1/16 of the state), least recently read replaced first, all forgotten
        when the pending keys are folded into the state (the only time a stored cube changes).
        """
        cap, dev = max(1, self.n // DENSE_READ), self.device
        self._hot_p = torch.zeros(cap, self.pack.npair, self.c, dtype=self._cdtype, device=dev)
        self._hot_r = torch.zeros(cap, self.pack.nreal, self.c, dtype=self._acc, device=dev)
        self._slot_of = torch.full((self.n,), -1, dtype=torch.long, device=dev)  # cube -> slot, -1: none
        self._owner = torch.full((cap,), -1, dtype=torch.long, device=dev)  # slot -> cube
        self._stamp = torch.full((cap,), -1, dtype=torch.long, device=dev)  # slot -> last reading, -1: free
        self._clock = 0  # readings of copies so far

    def _forget_recent(self) -> None:
        self._slot_of.fill_(-1)
        self._owner.fill_(-1)
        self._stamp.fill_(-1)

    def _recent(self, idx: torch.Tensor) -> torch.Tensor:
        """Slots of the copies of cubes ``idx`` (at most n/16 of them), copying those not held yet."""
        slots = self._slot_of[idx]
        miss = (slots < 0).nonzero().squeeze(1)
        if miss.numel():
            stamp = self._stamp.clone()
            stamp[slots[slots >= 0]] = torch.iinfo(torch.long).max  # held and needed now: keep
            new = torch.topk(stamp, miss.numel(), largest=False).indices  # free first, then least recent
            old = self._owner[new]
            self._slot_of[old[old >= 0]] = -1
            cubes = idx[miss]
            for part, dst in zip(cubes.split(8), new.split(8), strict=True):  # 8 cubes at a time: small temporaries
                if self._complex:
                    pairs = torch.view_as_complex(self._spec).permute(2, 0, 1).index_select(0, part)
                else:  # (half precision: copied as float32)
                    pairs = torch.view_as_complex(self._spec.permute(2, 0, 1, 3).index_select(0, part).to(self._acc))
                self._hot_p[dst] = pairs
            self._hot_r[new] = self._reals.permute(2, 0, 1).index_select(0, cubes).to(self._acc)
            self._owner[new] = cubes
            self._copied += miss.numel()
            self._slot_of[cubes] = new
            slots[miss] = new
        self._clock += 1
        self._stamp[slots] = self._clock
        return slots

    def cubes_in_use(self, threshold: float = 0.5) -> int:
        """Cubes that received at least ``threshold`` of a key in total write weight."""
        return int((self.usage >= threshold).sum())

    def nbytes(self) -> int:
        """Bytes held by the state (spectrum, pending keys and their coefficients)."""
        t = (self._spec, self._reals, self._kp, self._kr, self._coef, self._a, self._sqnorm, self._hot_p, self._hot_r)
        return sum(x.element_size() * x.numel() for x in t)

    # ------------------------------------------------------------------ core equations
    def _pack_keys(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, c, h, w) -> packed reals (nreal, B, c), pairs (npair, B, 2c) [Re | Im], Gram matrix (B, B)."""
        packed = self.pack.forward(x.to(self.device, self._acc))  # (B, c, h*w)
        B, nr = x.shape[0], self.pack.nreal
        xr = packed[..., :nr].permute(2, 0, 1).contiguous()
        xp = packed[..., nr:].unflatten(-1, (self.pack.npair, 2)).permute(2, 0, 3, 1).reshape(
            self.pack.npair, B, 2 * self.c)
        flat = packed.flatten(1)
        return xr, xp, (flat @ flat.T).to(torch.float64)  # Parseval: <x_j, x_k>

    def _stored(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The stored spectrum U as (npair, c, 2n) interleaved (Re, Im) columns, and (nreal, c, n)."""
        return self._spec.view(self.pack.npair, self.c, 2 * self.n), self._reals

    def _pending(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The k pending keys in the same layout: (npair, c, 2k) and (nreal, c, k) views."""
        k, cap = self._k, self._kr.shape[-1]
        return self._kp.view(self.pack.npair, self.c, 2 * cap)[:, :, :2 * k], self._kr[:, :, :k]

    def _stream(self, xr: torch.Tensor, xp: torch.Tensor) -> _Pass:
        """The one pass over the stored spectrum U: per-frequency products of every cube with every key."""
        c = self.c
        ab = torch.cat([xp[..., :c], xp[..., c:]], 1).to(self.dtype)  # (npair, 2B, c): rows alpha, then beta
        xr_ = xr.to(self.dtype)
        return _Pass(ab, xr_, self._products(ab, xr_, *self._stored()))

    def _products(self, ab: torch.Tensor, xr: torch.Tensor, pairs: torch.Tensor, reals: torch.Tensor
                  ) -> torch.Tensor:
        """sum_c conj(X) U_i at every frequency, for the keys (ab, xr) and the maps (pairs, reals).

        Gives, stacked along the first dim, (nreal, B, m) products at the self-conjugate
        frequencies, then (npair, B, m) Re and (npair, B, m) Im at the others (Re only when
        reading without translation).  With the maps last, each frequency is one
        small-by-large matrix product that streams its block once at memory bandwidth: a real
        one, (2B x c) @ (c x 2m) on the interleaved (Re, Im) columns, for one or two keys; a
        complex one, (B x c) @ (c x m), for more.
        """
        nr, npair, B, m = self.pack.nreal, self.pack.npair, ab.shape[1] // 2, reals.shape[-1]
        coeffs = torch.empty(nr + (2 if self.translation else 1) * npair, B, m, dtype=self._acc, device=self.device)
        coeffs[:nr] = torch.bmm(xr, reals)
        re, im = coeffs[nr:nr + npair], coeffs[nr + npair:]
        if B > 2 and self._complex:
            g = torch.bmm(torch.complex(ab[:, :B], -ab[:, B:]), torch.view_as_complex(pairs.unflatten(-1, (m, 2))))
            re.copy_(g.real)
            if self.translation:
                im.copy_(g.imag)
            return coeffs
        g = torch.bmm(ab, pairs).to(self._acc).view(npair, 2 * B, m, 2)  # rows a.(P, Q) then b.(P, Q)
        torch.add(g[:, :B, :, 0], g[:, B:, :, 1], out=re)  # Re: a.P + b.Q
        if self.translation:
            torch.sub(g[:, :B, :, 1], g[:, B:, :, 0], out=im)  # Im: a.Q - b.P
        return coeffs

    def _mixed(self, p: _Pass) -> torch.Tensor:
        """The products with the memory as it is now, M_i = a_i U_i + sum_j coef_ij K_j (pending keys).

        Small work (the pending keys only): a learn step uses one stream before and after its write.
        """
        if not self._k:
            return p.coeffs
        coef_t, a = self._coef[:, :self._k].T.to(self._acc), self._a.to(self._acc)  # (k, n), (n,)
        keys = self._products(p.ab, p.xr, *self._pending())  # (K, B, k)
        return torch.addmm(p.coeffs.mul(a).view(-1, self.n), keys.view(-1, self._k), coef_t).view(p.coeffs.shape)

    def _zero_shift(self, coeffs: torch.Tensor) -> torch.Tensor:
        """<x_b, M_i>, (B, n): the correlation at shift 0 (numerator of eq. 3), by Parseval."""
        return coeffs[:self.pack.nreal + self.pack.npair].sum(0)

    def _correlate(self, p: _Pass) -> _Correlation:
        """Eqs. (3), (6), (7): circular cross-correlation of every key with every cube, by FFT."""
        coeffs = self._mixed(p)
        dots = self._zero_shift(coeffs)
        if not self.translation:  # plain cosine: only the zero shift
            return _Correlation(dots, torch.zeros_like(dots, dtype=torch.long), dots)
        # inverse FFT of the n correlation spectra as one small real matrix product:
        # corr[s] = sum_real v cos(t_ks) + sum_pair (Re cos(t_ks) - Im sin(t_ks))
        corr = torch.matmul(coeffs.permute(1, 2, 0), self._inverse)  # (B, n, h*w)
        best, shift = corr.max(-1)  # eq. (7): location of the maximum response
        return _Correlation(best, shift, dots)

    def _cosines(self, numerators: torch.Tensor, xx: torch.Tensor) -> torch.Tensor:
        """Divide inner products (B, n) by ||x|| ||M_i|| (eqs. 3 and 6)."""
        denom = (xx.clamp_min(0).sqrt()[:, None] * self._sqnorm.sqrt()[None, :]).clamp_min(_EPS)
        return (numerators.to(torch.float64) / denom).to(self._acc)

    def _phase_sum(self, za: torch.Tensor, zb: torch.Tensor, zr: torch.Tensor, pairs: torch.Tensor,
                   reals: torch.Tensor, spans: list[tuple[int, int]] | None = None, complex_ok: bool = False
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """sum_i z_i U_i per frequency over maps (pairs (npair, c, 2m), reals (nreal, c, m)), z = za + j zb
        at the pairs, real zr at the self-conjugate frequencies -> (npair, B, c, 2), (nreal, B, c).

        ``spans``: the ranges [c0, c1) of the maps that z's columns stand for, in turn (default:
        all maps).  ``complex_ok``: complex products for several keys (torch's are slow for small ones).
        """
        B, npair, m = za.shape[1], za.shape[0], zr.shape[-1]
        if B > 1 and self._complex and complex_ok and spans is None:
            fr = torch.bmm(zr.to(self.dtype), reals.transpose(1, 2)).to(self._acc)  # (nreal, B, c)
            cols = torch.view_as_complex(pairs.unflatten(-1, (m, 2))).transpose(1, 2)
            return torch.view_as_real(torch.bmm(torch.complex(za, zb).to(self._cdtype), cols)).to(self._acc), fr
        # Re f = sum za P - zb Q, Im f = sum zb P + za Q, as one real product on interleaved columns
        z2 = torch.stack([torch.stack([za, -zb], -1), torch.stack([zb, za], -1)], 1)  # (npair, 2, B, m, 2)
        z2, zr = z2.reshape(npair, 2 * B, 2 * m).to(self.dtype), zr.to(self.dtype)
        g = fr = None
        j0 = 0
        for c0, c1 in spans or [(0, m)]:
            j1 = j0 + c1 - c0
            gp = torch.bmm(z2[:, :, 2 * j0:2 * j1], pairs[:, :, 2 * c0:2 * c1].transpose(1, 2)).to(self._acc)
            rp = torch.bmm(zr[:, :, j0:j1], reals[:, :, c0:c1].transpose(1, 2)).to(self._acc)
            g, fr = (gp, rp) if g is None else (g.add_(gp), fr.add_(rp))
            j0 = j1
        return g.view(npair, 2, B, self.c).permute(0, 2, 3, 1), fr

    def _gather(self, idx: torch.Tensor) -> torch.Tensor:
        """The stored spectrum of some cubes, (npair, c, m, 2): (Re, Im) pairs move together."""
        if self._complex:
            return torch.view_as_real(torch.view_as_complex(self._spec).index_select(2, idx))
        return self._spec.index_select(2, idx)

    def _recall(self, r: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """Eq. (4): f = sum_i r_i M_i translated by its best shift, as phases on the spectrum."""
        idx = (r >= self.read_eps / self.n).any(0).nonzero().squeeze(1)
        m = idx.numel()
        dense = m > self.n // DENSE_READ  # gathering a cube touches a cache line per value
        runs = None  # a few ranges of adjacent columns hold every cube that matters: read them in place
        if m <= self.n // 4 and (dense or bool((self._slot_of[idx] < 0).any())):  # (not when all are copied)
            runs = _runs(idx, max(1, m // 2))
        dense = dense and runs is None
        if not dense:
            r, shift = r[:, idx], shift[:, idx]
        # aligned M_i[u] = M_i[u + s]: its FFT is exp(+2 pi j k.s / N) * M_i_hat(k), so each cube
        # comes with r_i exp(j theta_ik), theta_ik = 2 pi k.s_i / N (a table over the h*w shifts)
        nr, npair, (B, m) = self.pack.nreal, self.pack.npair, r.shape
        z = self._phases[:, shift] * r.to(self._acc)  # (nreal + 2 npair, B, m): [real | (cos, sin) per pair]
        zu = z * (self._a if dense else self._a[idx]).to(self._acc)  # M_i = a_i U_i + pending keys
        if dense or runs is not None:  # the stored spectrum itself: all of it, or the ranges in place
            zp = zu[nr:].view(npair, 2, B, m)
            fp, fr = self._phase_sum(zp[:, 0], zp[:, 1], zu[:nr], *self._stored(), spans=runs, complex_ok=dense)
        else:  # scattered cubes: from their cube-major copies
            slots, cap = self._recent(idx), self._hot_p.shape[0]
            if 2 * slots.numel() > cap:  # most copies needed: all of them, no gathering
                zu = zu.new_zeros(*zu.shape[:2], cap).index_copy_(2, slots, zu)
                hot_p, hot_r = self._hot_p, self._hot_r
            else:
                hot_p, hot_r = self._hot_p.index_select(0, slots), self._hot_r.index_select(0, slots)
            hot_p = torch.view_as_real(hot_p).flatten(-2).transpose(0, 1)  # (npair, m, 2c)
            # rows (cos, sin) x key, columns (channel, Re/Im): Re f = cos.P - sin.Q, Im f = cos.Q + sin.P
            o = torch.bmm(zu[nr:].view(npair, 2 * B, -1), hot_p).view(npair, 2, B, self.c, 2)
            fp = torch.stack([o[:, 0, ..., 0] - o[:, 1, ..., 1], o[:, 0, ..., 1] + o[:, 1, ..., 0]], -1)
            fr = torch.bmm(zu[:nr], hot_r.transpose(0, 1))
        if self._k:  # pending keys j: coefficient sum_i r_i coef_ij exp(j theta_ik)
            coef = (self._coef[:, :self._k] if dense else self._coef[idx, :self._k]).to(self._acc)
            zk = (z.view(-1, m) @ coef).view(-1, B, self._k)
            zc, zs = zk[nr:].view(npair, 2, B, self._k).unbind(1)
            kp, kr = self._phase_sum(zc, zs, zk[:nr], *self._pending())
            fp, fr = fp + kp, fr + kr
        f = self.pack.unpack(fr.permute(1, 2, 0), fp.permute(1, 2, 0, 3))
        return f.to(self._out)

    def _read(self, xr: torch.Tensor, xp: torch.Tensor, xx: torch.Tensor, p: _Pass | None = None
              ) -> tuple[ReadResult, _Correlation]:
        corr = self._correlate(p if p is not None else self._stream(xr, xp))
        s = self._cosines(corr.best, xx)  # eq. (6)
        self._note_matches(s)
        r = sharpen(s, self.read_rate)  # eq. (5)
        f = self._recall(r, corr.shift)  # eq. (4)
        shift = corr.shift
        shifts = torch.stack([(-(shift // self.w)) % self.h, (-(shift % self.w)) % self.w], -1)
        s, r, shifts = (self._in_cube_order(v, 1) for v in (s.to(self._out), r.to(self._out), shifts))
        return ReadResult(f, s, r, shifts), corr

    def _note_matches(self, s: torch.Tensor) -> None:
        """Remember, per column, the latest reading whose key was about the most similar one so far (within
        MATCH_TOL in S): the cubes of one scene share it, and the fold re-lays the cubes in that order."""
        self._reads += 1
        best = s.max(0).values
        self._match = torch.where(best >= self._best - MATCH_TOL, self._reads, self._match)  # (ties: the latest)
        self._best = torch.maximum(best, self._best)

    def _apply_writes(self, xr: torch.Tensor, xp: torch.Tensor, dots: torch.Tensor, gram: torch.Tensor
                      ) -> torch.Tensor:
        """Eq. (1) for each key in turn, composed exactly; returns the (B, n) weights of eq. (2).

        The keys join the pending set with their coefficients; nothing of the state is touched
        until the pending set is full and is folded in (``_flush``), sparsely where it can be.
        """
        B = dots.shape[0]
        dots = dots.to(torch.float64).clone()
        gram = gram.to(torch.float64)
        a = torch.ones(self.n, dtype=torch.float64, device=self.device)
        coef = torch.zeros(self.n, B, dtype=torch.float64, device=self.device)
        sq = self._sqnorm
        weights = []
        for k in range(B):
            d, g = dots[k], gram[k, k]
            denom = (g.clamp_min(0).sqrt() * sq.sqrt()).clamp_min(_EPS)
            w = sharpen(d / denom, self.write_rate, self.tangent)  # eqs. (2)/(3), or (9)
            weights.append(w)
            om = 1 - w
            sq = om * (om * sq + 2 * w * d) + (w * w) * g  # ||M_i||^2 after eq. (1)
            if k + 1 < B:
                dots[k + 1:] = om * dots[k + 1:] + w * gram[k + 1:, k:k + 1]
            a *= om
            coef *= om[:, None]
            coef[:, k] += w
        self._reserve(B)  # a no-op after the step's own _reserve
        k0 = self._k
        self._a *= a
        self._coef[:, :k0] *= a[:, None]
        self._coef[:, k0:k0 + B] = coef
        self._kp[:, :, k0:k0 + B] = xp.view(self.pack.npair, B, 2, self.c).permute(0, 3, 1, 2)  # state layout
        self._kr[:, :, k0:k0 + B] = xr.permute(0, 2, 1)
        self._k += B
        self._sqnorm = sq
        self.usage += 1 - a
        self.writes += B
        self.last_write_time = time.time()
        return self._in_cube_order(torch.stack(weights).to(self._out))

    def _flush(self) -> None:
        """Fold the pending keys into the spectrum, then re-lay the cubes if readings were scattered."""
        if self._k:
            self._fold()
            self._relay_if_scattered()

    def _fold(self) -> None:
        """U_i <- a_i U_i + sum_j coef_ij K_j for the pending keys K_j."""
        a, coef = self._a, self._coef[:, :self._k]
        changed = ((1 - a) >= self.write_eps) | (coef >= self.write_eps).any(1)
        idx = changed.nonzero().squeeze(1)
        kc, kr = self._pending()  # (npair, c, 2k), (nreal, c, k)
        npair, c = self.pack.npair, self.c
        if idx.numel() > self.n // DENSE_FOLD:  # dense, in place: one pass over the state
            spec = self._spec.view(npair, c, 2 * self.n)
            spec.mul_(a.repeat_interleave(2).to(self.dtype))
            mix = _pair_mix(coef.T).to(self.dtype)  # (2k, 2n): (Re, Im) kept apart
            spec.baddbmm_(kc, mix.expand(npair, -1, -1))
            self._reals.mul_(a.to(self.dtype))
            self._reals.baddbmm_(kr, coef.T.to(self.dtype).expand(self.pack.nreal, -1, -1))
        elif idx.numel():
            m = idx.numel()
            am, cm = a[idx].to(self._acc), coef[idx].T.to(self._acc)  # (m,), (k, m)
            p = self._gather(idx).reshape(npair, c, 2 * m).to(self._acc)  # in place from here: no more copies
            p.mul_(am.repeat_interleave(2)).baddbmm_(kc.to(self._acc), _pair_mix(cm).expand(npair, -1, -1))
            q = self._reals.index_select(2, idx).to(self._acc)
            q.mul_(am).baddbmm_(kr.to(self._acc), cm.expand(self.pack.nreal, -1, -1))
            self._spec.index_copy_(2, idx, p.view(npair, c, m, 2).to(self.dtype))
            self._reals.index_copy_(2, idx, q.to(self.dtype))
            # the touched cubes are in hand: take their norms exactly (orthonormal packing)
            # (in float64, a few frequencies at a time: no state-sized temporary)
            sq = sum(part.to(torch.float64).pow(2).view(-1, m, 2).sum((0, 2)) for part in p.split(8))
            self._sqnorm[idx] = sq + q.to(torch.float64).pow(2).sum((0, 1))
        self._a.fill_(1.0)
        self._coef.zero_()
        self._k = 0
        self._forget_recent()

    def _relay_if_scattered(self) -> None:
        """After a fold (or at a reading, for a memory only read): re-lay the cubes when the
        readings since the last time copied more than ``_reorder_at`` scattered cubes."""
        base = max(1, self.n // DENSE_FOLD)
        if self._copied > self._reorder_at:  # put the cubes that one key matched best side by side
            self._reorder(torch.sort(self._match, stable=True).indices)
            self._reorder_at *= 2  # if readings stay scattered (keys that never come back), wait longer each time
        elif self._copied <= base:
            self._reorder_at = base
        self._copied = 0

    # ------------------------------------------------------------------ public API
    def _prepare(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        x = check_features(x, (self.c, self.h, self.w)).to(self.device)
        return (x, *self._pack_keys(x))

    def read(self, x: torch.Tensor) -> ReadResult:
        """Read the memory with x (c, h, w) or a batch (B, c, h, w): eqs. (4)-(7)."""
        single = x.dim() == 3 if isinstance(x, torch.Tensor) else False
        x, xr, xp, gram = self._prepare(x)
        if self._copied > self._reorder_at:  # a memory only read has no folds: re-lay here
            self._relay_if_scattered()  # (re-laying folds any pending keys first)
        res, _ = self._read(xr, xp, torch.diagonal(gram))
        return res[0] if single else res

    def write(self, x: torch.Tensor) -> torch.Tensor:
        """Write x (c, h, w), or each key of a batch in turn: eqs. (1)-(3). Returns weights."""
        single = x.dim() == 3 if isinstance(x, torch.Tensor) else False
        x, xr, xp, gram = self._prepare(x)
        self._reserve(x.shape[0])
        w = self._apply_writes(xr, xp, self._zero_shift(self._mixed(self._stream(xr, xp))), gram)
        return w[0] if single else w

    def _reserve(self, B: int) -> None:
        """Make room for B pending keys now, so that one stream of the state serves a whole step."""
        if self._k + B > self._coef.shape[1]:
            self._flush()
            if B > self._coef.shape[1]:
                self._init_pending(B)

    def online_step_batch(self, x: torch.Tensor) -> StepResult:
        """Online learning (Sec. 4.3) for a batch: read, score, then write, one pass over the state."""
        x, xr, xp, gram = self._prepare(x)
        self._reserve(x.shape[0])
        res, corr = self._read(xr, xp, torch.diagonal(gram))
        scores = interest_score(x.to(res.features.dtype), res.features)
        w = self._apply_writes(xr, xp, corr.dots, gram)  # D of eq. (3) = the read's zero shift
        return StepResult(scores, res, w)

    def online_step(self, x: torch.Tensor) -> float:
        """Read, score, then write one key (c, h, w); returns its interestingness."""
        if isinstance(x, torch.Tensor) and x.dim() != 3:
            raise MemoryError_(f"features: online_step takes one (c, h, w) key, got shape {tuple(x.shape)}")
        return float(self.online_step_batch(x).scores[0])

    def learn_step_batch(self, x: torch.Tensor) -> StepResult:
        """Short-term learning (Sec. 4.2): write each key, then read them back, one pass over the state.

        The stream of U is taken once: the write's D uses it with the pending keys before the
        write, the read uses it with the pending keys after (the write only changes those).
        """
        x, xr, xp, gram = self._prepare(x)
        self._reserve(x.shape[0])
        p = self._stream(xr, xp)
        w = self._apply_writes(xr, xp, self._zero_shift(self._mixed(p)), gram)
        res, _ = self._read(xr, xp, torch.diagonal(gram), p)
        return StepResult(interest_score(x.to(res.features.dtype), res.features), res, w)

    def learn_step(self, x: torch.Tensor) -> ReadResult:
        """Write then read one key or a batch; returns the reading."""
        single = x.dim() == 3 if isinstance(x, torch.Tensor) else False
        res = self.learn_step_batch(x).reading
        return res[0] if single else res

    def reset(self, seed: int | None = None) -> None:
        """Back to a fresh seeded initial state."""
        seed = self.seed if seed is None else seed
        try:
            g = torch.Generator().manual_seed(seed)
        except (RuntimeError, TypeError, OverflowError, ValueError):
            raise MemoryError_(f"seed: must be an integer in [0, 2**63), got {seed!r}") from None
        self.state = torch.normal(0.05, 0.027, self.shape, generator=g).clamp_(min=0)
        self.seed = seed  # only once the state is the new one
        self.writes, self.last_write_time = 0, None

    # ------------------------------------------------------------------ persistence
    def metadata(self) -> dict:
        return {"format": FORMAT_VERSION, "n": self.n, "c": self.c, "h": self.h, "w": self.w,
                "read_rate": self.read_rate, "write_rate": self.write_rate, "backbone": self.backbone,
                "writes": self.writes, "last_write_time": self.last_write_time,
                "translation": self.translation, "tangent": self.tangent, "seed": self.seed,
                "dtype": str(self.dtype).removeprefix("torch."), "cubes_in_use": self.cubes_in_use(),
                "wal": self.wal}

    def to_bytes(self) -> bytes:
        """The saved state as bytes (an .npz archive, no pickle).

        It holds the packed spectrum itself (``reals``, ``pairs``, the norms), so that a
        memory rebuilt from it is bit-identical; ``VisualMemory.from_bytes(...).state`` gives
        the (n, c, h, w) state.  Files of format 1 (a pixel-domain ``state``) still load.
        """
        import io
        self._flush()
        buf = io.BytesIO()
        arrays = {k: _numpy(self._in_cube_order(v, 2 if k == "pairs" else -1))  # files: cube i first
                  for k, v in (("reals", self._reals), ("pairs", self._spec), ("sqnorm", self._sqnorm),
                               ("usage", self.usage))}
        np.savez(buf, **arrays,
                 meta=np.frombuffer(json.dumps(self.metadata()).encode(), dtype=np.uint8))
        return buf.getvalue()

    def save(self, path: str | os.PathLike) -> Path:
        """Write the memory atomically: a temporary file in the same folder, then rename."""
        return write_atomically(path, self.to_bytes())

    @classmethod
    def from_bytes(cls, data: bytes, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                   what: str = "memory") -> VisualMemory:
        """Rebuild a memory from ``to_bytes`` output; MemoryError_ if it is not a valid one."""
        import io
        import zipfile
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                arrays = {k: np.array(z[k]) for k in ("state", "reals", "pairs", "sqnorm", "usage") if k in z}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as e:
            raise MemoryError_(f"{what}: not a valid ivm memory file ({type(e).__name__}: {e})") from None
        try:
            shape = (int(meta["n"]), int(meta["c"]), int(meta["h"]), int(meta["w"]))
            _check_stored_size(shape, arrays, int(meta.get("writes", 0)))  # before any state-sized allocation
            mem = cls(*shape, read_rate=float(meta["read_rate"]), write_rate=float(meta["write_rate"]),
                      seed=int(meta.get("seed", 0)), translation=bool(meta.get("translation", True)),
                      tangent=bool(meta.get("tangent", True)), device=device, dtype=dtype,
                      backbone=str(meta.get("backbone", "")))
        except (KeyError, TypeError, ValueError) as e:
            raise MemoryError_(f"{what}: bad metadata ({e})") from None
        if "reals" in arrays:  # format 2: the packed spectrum, restored bit for bit
            n, c = shape[:2]
            want = {"reals": (mem.pack.nreal, c, n), "pairs": (mem.pack.npair, c, n, 2), "sqnorm": (n,)}
            for k, sh in want.items():
                if k not in arrays or arrays[k].shape != sh:
                    got = arrays[k].shape if k in arrays else "missing"
                    raise MemoryError_(f"{what}: {k} has shape {got}, its metadata needs {sh}")
            if not all(np.isfinite(arrays[k]).all() for k in want):
                raise MemoryError_(f"{what}: contains NaN or infinite values")
            mem._reals = torch.from_numpy(arrays["reals"]).to(mem.device, mem.dtype).contiguous()
            mem._spec = torch.from_numpy(arrays["pairs"]).to(mem.device, mem.dtype).contiguous()
            mem._sqnorm = torch.from_numpy(arrays["sqnorm"]).to(mem.device, torch.float64)
        elif "state" in arrays:
            state = torch.from_numpy(arrays["state"].astype(np.float32))
            if tuple(state.shape) != shape:
                raise MemoryError_(f"{what}: state shape {tuple(state.shape)} does not match its metadata {shape}")
            mem.state = state
        else:
            raise MemoryError_(f"{what}: holds neither a spectrum nor a state")
        usage = arrays.get("usage")
        if usage is not None and usage.shape == (mem.n,):
            mem.usage = torch.from_numpy(usage.astype(np.float64)).to(mem.device)
        mem.writes = int(meta.get("writes", 0))
        lwt = meta.get("last_write_time")
        if lwt is not None and (isinstance(lwt, bool) or not isinstance(lwt, int | float) or not math.isfinite(lwt)):
            raise MemoryError_(f"{what}: bad metadata (last_write_time {lwt!r} is not a time)")
        mem.last_write_time = lwt
        mem.wal = meta.get("wal") if isinstance(meta.get("wal"), str) else None
        return mem

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> VisualMemory:
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise MemoryError_(f"memory file {path}: cannot read ({e.strerror})") from None
        return cls.from_bytes(data, device=device, dtype=dtype, what=f"memory file {path}")


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A tensor as a numpy array; bfloat16 (which numpy lacks) as float32, exactly."""
    return (t.float() if t.dtype == torch.bfloat16 else t).cpu().numpy()


def _runs(idx: torch.Tensor, limit: int) -> list[tuple[int, int]] | None:
    """Ranges [start, stop) of consecutive values of the sorted ``idx``, or None if more than ``limit``."""
    breaks = ((idx[1:] - idx[:-1]) != 1).nonzero().squeeze(1)
    if breaks.numel() >= limit:
        return None
    v, cuts = idx.tolist(), [0, *(breaks + 1).tolist(), idx.numel()]
    return [(v[a], v[b - 1] + 1) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


def _as_words(t: torch.Tensor) -> torch.Tensor:
    """One word per stored value of a cube, for moving cubes bit for bit: (rows, n, 2) or (rows, n) -> (rows, n)."""
    if t.dim() == 3 and t.dtype == torch.float64:
        return torch.view_as_complex(t)  # a (Re, Im) pair of doubles: one complex128
    width = t.element_size() * (t.shape[-1] if t.dim() == 3 else 1)
    words = t.view({2: torch.int16, 4: torch.int32, 8: torch.int64}[width])
    return words.squeeze(-1) if t.dim() == 3 else words


def _pair_mix(ct: torch.Tensor) -> torch.Tensor:
    """(k, m) coefficients -> (2k, 2m) acting on interleaved (Re, Im) columns alike."""
    k, m = ct.shape
    out = ct.new_zeros(2 * k, 2 * m)
    out[0::2, 0::2] = ct
    out[1::2, 1::2] = ct
    return out


def _check_stored_size(shape: tuple[int, int, int, int], arrays: dict[str, np.ndarray], writes: int) -> None:
    """ValueError unless the metadata's shape is what the stored arrays hold (checked from the
    arrays, which the payload bounds, so a header claiming a huge memory allocates nothing)."""
    n, c, h, w = shape
    if min(shape) < 1 or h * w > 1 << 16:
        raise ValueError(f"shape {shape} is not a memory's")
    if writes < 0:
        raise ValueError(f"writes {writes} < 0")
    if "reals" in arrays:
        reals, pairs = arrays["reals"], arrays.get("pairs")
        if (pairs is None or reals.ndim != 3 or pairs.ndim != 4 or reals.shape[1:] != (c, n)
                or pairs.shape[1:] != (c, n, 2) or reals.shape[0] + 2 * pairs.shape[0] != h * w):
            got = (reals.shape, None if pairs is None else pairs.shape)
            raise ValueError(f"stored spectrum of shapes {got} does not hold {n} cubes of {c}x{h}x{w}")
    elif "state" in arrays and arrays["state"].shape != shape:
        raise ValueError(f"state of shape {arrays['state'].shape} is not {shape}")


def _positive_rate(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MemoryError_(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or not 0 < v <= MAX_RATE:
        raise MemoryError_(f"{name}: must be a number in (0, {MAX_RATE:g}], got {value!r}")
    return v
