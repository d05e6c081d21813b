"""Translation-invariant visual memory (paper Sec. 3): the equations and the public API.

The memory ``M`` holds ``n`` cubes of shape ``(c, h, w)``.  Each equation of the paper is
computed in exactly one place below, marked with its number:

* eq. (1)  write:  ``M_i <- (1 - w_i) M_i + w_i x``                     -> ``_apply_writes``
* eq. (2)  write weights: ``w = softmax(gamma_w tan(pi/2 D(x, M)))``    -> ``sharpen``
* eq. (3)  cosine similarity ``D_i`` of flattened cubes                  -> ``_correlate`` (zero shift), ``_cosines``
* eq. (4)  reading ``f = sum_i r_i M_i^(x,y)``                           -> ``_recall``
* eq. (5)  reading weights ``r = softmax(gamma_r tan(pi/2 S(x, M)))``    -> ``sharpen``
* eq. (6)  ``S_i`` = max over circular shifts of the cosine, by FFT     -> ``_correlate``
* eq. (7)  the best shift ``(x, y) = argmax`` of the cross-correlation   -> ``_correlate``
* eq. (9)  ablation "w/o tangent": ``w = softmax(gamma D)``              -> ``sharpen(tangent=False)``
* Sec. 4.3 interestingness: 1 - channel-averaged cosine of ``x`` and ``f`` -> ``interest_score``

Where the rest lives, each readable alone:

* ``spectral.py``: the stored cubes.  Each cube is kept as its 2-D real FFT, packed
  orthonormally into exactly ``c*h*w`` reals (Parseval: inner products are preserved), laid
  out ``(frequency, channel, cube, Re/Im)``, cubes last.  The cross-correlation of eq. (6) for
  all cubes and shifts is then, per frequency, one small-by-large matrix product that streams
  the state once at memory bandwidth, and a tiny inverse FFT of ``n`` correlation maps; a
  shift is a phase, so eq. (4)'s translated sum is another product.  Cubes read together are
  laid side by side (a layout change, bit-exact), scattered ones read from cube-major copies.
* ``pending.py``: writes.  Keys written in turn compose into ``M_i = a_i U_i + sum_j coef_ij K_j``;
  the weights of each later key are exact because ``<x_j, M_i>`` after a write is
  ``(1-w_i) <x_j, M_i> + w_i <x_j, x_k>``.  Written keys wait with their coefficients (64 by
  default) and are folded into the store when the set is full: a write touches nothing state-sized.
* ``persist.py``: files (an .npz of the stored spectrum, no pickle).

Two facts make one online step (read, then write) a single pass over the state: ``D`` of
eq. (3) is the zero-shift value of eq. (6)'s correlation, and the squared norms are updated in
closed form, ``||(1-w)M + w x||^2 = (1-w)^2 ||M||^2 + 2w(1-w) <M, x> + w^2 ||x||^2``.  A learn
step (write, then read) streams it once too: the write only adds pending keys.

Sparsity, with a stated bound: the sum of eq. (4) skips cubes with ``r_i < read_eps / n`` (the
reading weight left out is below ``read_eps`` in total, default 1e-6); folding skips cubes whose
total write weight is below ``write_eps`` (1e-7, below float32 rounding of ``M_i``).

Precision: products are accumulated in float32 (float64 for a float64 state) whatever the
state dtype; a float16/bfloat16 state halves the memory, its norms are taken from what is
stored at every fold, and cosines are clamped to [-1, 1] before the tangent.

Batched steps (several cameras, one memory): every key in a batch *reads* the state as it
was before the batch; the *writes* are then applied in batch order, each key's weights
computed against the state after the earlier keys' writes, exactly as if written one by one.

Example::

    >>> import torch
    >>> from services.memory import VisualMemory
    >>> mem = VisualMemory(100, 8, 6, 6, seed=0)
    >>> x = torch.rand(8, 6, 6, generator=torch.Generator().manual_seed(0))
    >>> first = mem.online_step(x)          # read, score, then write
    >>> again = mem.online_step(x)          # seen before: less interesting
    >>> again < first
    True
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from shared.config import MAX_RATE  # rate * tan(3.14159 / 2) stays far from float32's range
from shared.files import atomic_write_bytes

from . import persist
from .errors import MemoryInputError
from .pending import PendingKeys
from .persist import FORMAT_VERSION
from .spectral import SpectralStore

TAN_SCALE = 3.14159 / 2  # slightly below pi/2, so that tan() stays finite at similarity 1
_EPS = 1e-12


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
    """Return x as a (B, c, h, w) batch, or raise MemoryInputError naming what is wrong."""
    if not isinstance(x, torch.Tensor):
        raise MemoryInputError(f"{what}: expected a torch.Tensor, got {type(x).__name__}")
    if not (x.is_floating_point()):
        raise MemoryInputError(f"{what}: expected floating point values, got dtype {x.dtype}")
    if x.dim() == 3:
        x = x.unsqueeze(0)
    if x.dim() != 4 or tuple(x.shape[1:]) != tuple(shape):
        raise MemoryInputError(f"{what}: shape {tuple(x.shape)} does not match the memory cube {tuple(shape)} "
                           "(expected (c, h, w) or (batch, c, h, w))")
    if x.shape[0] == 0:
        raise MemoryInputError(f"{what}: empty batch")
    # a NaN or an infinity makes the sum non-finite; a finite sum that overflows is checked in full
    if not bool(torch.isfinite(x.sum())) and not bool(torch.isfinite(x).all()):
        raise MemoryInputError(f"{what}: contains NaN or infinite values")
    return x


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
class _Keys:
    """B keys, packed: reals (nreal, B, c), pairs as rows ab (npair, 2B, c) [Re rows | Im rows], Gram (B, B)."""

    x: torch.Tensor  # (B, c, h, w) as given
    xr: torch.Tensor
    xp: torch.Tensor  # (npair, B, 2c) [Re | Im]: the layout of pending keys
    ab: torch.Tensor
    gram: torch.Tensor  # <x_j, x_k>, float64 (Parseval)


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
        blank: no initial state (the store stays zero), for a load that fills it at once.
    """

    def __init__(self, n: int, c: int, h: int, w: int, read_rate: float = 5.0, write_rate: float = 5.0,
                 seed: int = 0, translation: bool = True, tangent: bool = True,
                 device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                 read_eps: float = 1e-6, write_eps: float = 1e-7, backbone: str = "",
                 pending_capacity: int = 64, blank: bool = False) -> None:
        if min(n, c, h, w) < 1:
            raise MemoryInputError(f"memory shape must be positive, got n={n} c={c} h={h} w={w}")
        self.n, self.c, self.h, self.w = int(n), int(c), int(h), int(w)
        self.read_rate = read_rate
        self.write_rate = write_rate
        self.translation, self.tangent = translation, tangent
        self.device, self.dtype = torch.device(device), dtype
        self.read_eps, self.write_eps = read_eps, write_eps
        self.backbone = backbone
        self.encoder = ""  # fingerprint of the encoder whose features it holds ("" until known)
        self.wal: str | None = None  # the generation of the write log this state goes with (wal.py)
        self.seed = seed
        self.store = SpectralStore(self.n, self.c, self.h, self.w, dtype, self.device)
        self.pack = self.store.pack
        self._acc = self.store.acc  # accumulation dtype, and the dtype of what the API returns
        self.pending_capacity = max(1, int(pending_capacity))
        self.pending = PendingKeys(self.store, self.pending_capacity)
        inverse = self._inverse_matrix()
        self._inverse = inverse.to(self._acc)
        # phases of a shift s at each frequency k: rows [cos (reals) | (cos, sin) of each pair], (nreal + 2 npair, h*w)
        nr, npair = self.pack.nreal, self.pack.npair
        self._phases = torch.cat([inverse[:nr], torch.stack([inverse[nr:nr + npair], -inverse[nr + npair:]], 1)
                                  .flatten(0, 1)]).to(self._acc)
        self.writes = 0
        self.last_write_time: float | None = None
        if not blank:
            g = torch.Generator().manual_seed(seed)
            self.state = torch.normal(0.05, 0.027, (self.n, self.c, self.h, self.w), generator=g).clamp_(min=0)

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
        self.flush()
        return self.store.pixels()

    @state.setter
    def state(self, value: torch.Tensor) -> None:
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != self.shape:
            got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
            raise MemoryInputError(f"state: expected shape {self.shape}, got {got}")
        if not bool(torch.isfinite(value).all()):
            raise MemoryInputError("state: contains NaN or infinite values")
        self.store.load_pixels(value.to(self.device, self._acc))
        self.pending = PendingKeys(self.store, self.pending_capacity)

    @property
    def usage(self) -> torch.Tensor:
        """(n,) total write weight each cube received, in cube order."""
        return self.store.in_cube_order(self.store.usage)

    def cubes_in_use(self, threshold: float = 0.5) -> int:
        """Cubes that received at least ``threshold`` of a key in total write weight."""
        return int((self.store.usage >= threshold).sum())

    def nbytes(self) -> int:
        """Bytes held by the state (spectrum, its copies, pending keys and their coefficients)."""
        p = self.pending
        return self.store.nbytes() + sum(x.element_size() * x.numel() for x in (p.kp, p.kr, p.coef, p.a))

    # ------------------------------------------------------------------ core equations
    def _keys(self, x: torch.Tensor) -> _Keys:
        """Check and pack the keys (B, c, h, w)."""
        x = check_features(x, (self.c, self.h, self.w)).to(self.device)
        packed = self.pack.forward(x.to(self._acc))  # (B, c, h*w)
        B, nr, npair, c = x.shape[0], self.pack.nreal, self.pack.npair, self.c
        xr = packed[..., :nr].permute(2, 0, 1).contiguous()
        xp = packed[..., nr:].unflatten(-1, (npair, 2)).permute(2, 0, 3, 1).reshape(npair, B, 2 * c)
        flat = packed.flatten(1)
        return _Keys(x, xr, xp, torch.cat([xp[..., :c], xp[..., c:]], 1), (flat @ flat.T).to(torch.float64))

    def _products(self, k: _Keys) -> torch.Tensor:
        """The one pass over the stored spectrum U: per-frequency products of every cube with every key."""
        return self.store.products(k.ab, k.xr, *self.store.stored(), translation=self.translation)

    def _mixed(self, k: _Keys, coeffs: torch.Tensor) -> torch.Tensor:
        """The products with the memory as it is now (stored spectrum and pending keys)."""
        return self.pending.mixed(coeffs, k.ab, k.xr, self.translation)

    def _zero_shift(self, coeffs: torch.Tensor) -> torch.Tensor:
        """<x_b, M_i>, (B, n): the correlation at shift 0 (numerator of eq. 3), by Parseval."""
        return coeffs[:self.pack.nreal + self.pack.npair].sum(0)

    def _correlate(self, coeffs: torch.Tensor) -> _Correlation:
        """Eqs. (3), (6), (7): circular cross-correlation of every key with every cube, by FFT."""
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
        denom = (xx.clamp_min(0).sqrt()[:, None] * self.store.sqnorm.clamp_min(0).sqrt()[None, :]).clamp_min(_EPS)
        return (numerators.to(torch.float64) / denom).to(self._acc)

    def _recall(self, r: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        """Eq. (4): f = sum_i r_i M_i translated by its best shift, as phases on the spectrum."""
        idx = (r >= self.read_eps / self.n).any(0).nonzero().squeeze(1)  # cubes whose weight matters
        dense, runs = self.store.read_plan(idx)
        if not dense:
            r, shift = r[:, idx], shift[:, idx]
        # aligned M_i[u] = M_i[u + s]: its FFT is exp(+2 pi j k.s / N) * M_i_hat(k), so each cube
        # comes with r_i exp(j theta_ik), theta_ik = 2 pi k.s_i / N (a table over the h*w shifts)
        z = self._phases[:, shift] * r.to(self._acc)  # (nreal + 2 npair, B, m): [real | (cos, sin) per pair]
        a = self.pending.a if dense else self.pending.a[idx]
        fp, fr = self.store.weighted_sum(z * a.to(self._acc), idx, dense, runs)  # M_i = a_i U_i + ...
        if self.pending.k:  # ... + sum_j coef_ij K_j
            kp, kr = self.pending.weighted_sum(z, None if dense else idx)
            fp, fr = fp + kp, fr + kr
        return self.pack.unpack(fr.permute(1, 2, 0), fp.permute(1, 2, 0, 3)).to(self._acc)

    def _read(self, k: _Keys, coeffs: torch.Tensor | None = None) -> tuple[ReadResult, _Correlation]:
        """Eqs. (4)-(7) for the keys; ``coeffs``: their products with U when already streamed."""
        corr = self._correlate(self._mixed(k, self._products(k) if coeffs is None else coeffs))
        s = self._cosines(corr.best, torch.diagonal(k.gram))  # eq. (6)
        self.store.note_matches(s)
        r = sharpen(s, self.read_rate)  # eq. (5)
        f = self._recall(r, corr.shift)  # eq. (4)
        shift = corr.shift
        shifts = torch.stack([(-(shift // self.w)) % self.h, (-(shift % self.w)) % self.w], -1)
        s, r, shifts = (self.store.in_cube_order(v, 1) for v in (s, r, shifts))
        return ReadResult(f, s, r, shifts), corr

    def _apply_writes(self, k: _Keys, dots: torch.Tensor) -> torch.Tensor:
        """Eq. (1) for each key in turn, composed exactly; returns the (B, n) weights of eq. (2).

        The keys join the pending set with their coefficients; nothing of the state is touched
        until the pending set is full and is folded in (``flush``), sparsely where it can be.
        """
        B = dots.shape[0]
        dots = dots.to(torch.float64).clone()
        gram = k.gram
        a = torch.ones(self.n, dtype=torch.float64, device=self.device)
        coef = torch.zeros(self.n, B, dtype=torch.float64, device=self.device)
        sq = self.store.sqnorm
        weights = []
        for j in range(B):
            d, g = dots[j], gram[j, j]
            denom = (g.clamp_min(0).sqrt() * sq.clamp_min(0).sqrt()).clamp_min(_EPS)
            w = sharpen(d / denom, self.write_rate, self.tangent)  # eqs. (2)/(3), or (9)
            weights.append(w)
            om = 1 - w
            sq = om * (om * sq + 2 * w * d) + (w * w) * g  # ||M_i||^2 after eq. (1)
            if j + 1 < B:
                dots[j + 1:] = om * dots[j + 1:] + w * gram[j + 1:, j:j + 1]
            a *= om
            coef *= om[:, None]
            coef[:, j] += w
        self._reserve(B)  # a no-op after the step's own _reserve
        self.pending.add(a, coef, k.xp.to(self.pending.kp.dtype), k.xr.to(self.pending.kr.dtype))
        self.store.sqnorm = sq
        self.store.usage += 1 - a
        self.writes += B
        self.last_write_time = time.time()
        return self.store.in_cube_order(torch.stack(weights).to(self._acc))

    def _reserve(self, B: int) -> None:
        """Make room for B pending keys now, so that one stream of the state serves a whole step."""
        if self.pending.k + B > self.pending.capacity:
            self.flush()
            if B > self.pending.capacity:
                self.pending = PendingKeys(self.store, B)

    def flush(self) -> None:
        """Fold the pending keys into the store, then re-lay the cubes if readings were scattered."""
        if self.pending.k:
            self.pending.fold(self.write_eps)
            self.store.relay_if_scattered()

    def _reorder(self, order: torch.Tensor) -> None:
        """Move the cubes to other columns (a layout change: no result changes), pending keys folded first."""
        self.pending.fold(self.write_eps)
        self.store.reorder(order)

    # ------------------------------------------------------------------ public API
    def read(self, x: torch.Tensor) -> ReadResult:
        """Read the memory with x (c, h, w) or a batch (B, c, h, w): eqs. (4)-(7)."""
        single = x.dim() == 3 if isinstance(x, torch.Tensor) else False
        k = self._keys(x)
        if self.store.scattered():  # a memory only read has no folds: re-lay here
            self.pending.fold(self.write_eps)
            self.store.relay_if_scattered()
        res, _ = self._read(k)
        return res[0] if single else res

    def write(self, x: torch.Tensor) -> torch.Tensor:
        """Write x (c, h, w), or each key of a batch in turn: eqs. (1)-(3). Returns weights."""
        single = x.dim() == 3 if isinstance(x, torch.Tensor) else False
        k = self._keys(x)
        self._reserve(k.x.shape[0])
        w = self._apply_writes(k, self._zero_shift(self._mixed(k, self._products(k))))
        return w[0] if single else w

    def online_step_batch(self, x: torch.Tensor) -> StepResult:
        """Online learning (Sec. 4.3) for a batch: read, score, then write, one pass over the state."""
        k = self._keys(x)
        self._reserve(k.x.shape[0])
        res, corr = self._read(k)
        scores = interest_score(k.x.to(res.features.dtype), res.features)
        w = self._apply_writes(k, corr.dots)  # D of eq. (3) = the read's zero shift
        return StepResult(scores, res, w)

    def online_step(self, x: torch.Tensor) -> float:
        """Read, score, then write one key (c, h, w); returns its interestingness."""
        if isinstance(x, torch.Tensor) and x.dim() != 3:
            raise MemoryInputError(f"features: online_step takes one (c, h, w) key, got shape {tuple(x.shape)}")
        return float(self.online_step_batch(x).scores[0])

    def learn_step_batch(self, x: torch.Tensor) -> StepResult:
        """Short-term learning (Sec. 4.2): write each key, then read them back, one pass over the state.

        The stream of U is taken once: the write's D uses it with the pending keys before the
        write, the read uses it with the pending keys after (the write only changes those).
        """
        k = self._keys(x)
        self._reserve(k.x.shape[0])
        coeffs = self._products(k)
        w = self._apply_writes(k, self._zero_shift(self._mixed(k, coeffs)))
        res, _ = self._read(k, coeffs)
        return StepResult(interest_score(k.x.to(res.features.dtype), res.features), res, w)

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
            raise MemoryInputError(f"seed: must be an integer in [0, 2**63), got {seed!r}") from None
        self.state = torch.normal(0.05, 0.027, self.shape, generator=g).clamp_(min=0)
        self.seed = seed  # only once the state is the new one
        self.writes, self.last_write_time = 0, None

    # ------------------------------------------------------------------ persistence (persist.py)
    def metadata(self) -> dict:
        return {"format": FORMAT_VERSION, "n": self.n, "c": self.c, "h": self.h, "w": self.w,
                "read_rate": self.read_rate, "write_rate": self.write_rate, "backbone": self.backbone,
                "encoder": self.encoder, "pending_capacity": self.pending.capacity, "writes": self.writes,
                "last_write_time": self.last_write_time,
                "translation": self.translation, "tangent": self.tangent, "seed": self.seed,
                "dtype": str(self.dtype).removeprefix("torch."), "cubes_in_use": self.cubes_in_use(),
                "wal": self.wal}

    def to_bytes(self) -> bytes:
        """The saved state as bytes (an .npz archive of the stored spectrum, no pickle); bit-identical on load."""
        return persist.to_bytes(self)

    def save(self, path: str | os.PathLike) -> Path:
        """Write the memory atomically: a temporary file in the same folder, then rename."""
        return atomic_write_bytes(path, self.to_bytes())

    @classmethod
    def from_bytes(cls, data: bytes, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32,
                   what: str = "memory") -> VisualMemory:
        """Rebuild a memory from ``to_bytes`` output; MemoryInputError if it is not a valid one."""
        return persist.from_bytes(cls, data, device, dtype, what)

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | torch.device = "cpu",
             dtype: torch.dtype = torch.float32) -> VisualMemory:
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as e:
            raise MemoryInputError(f"memory file {path}: cannot read ({e.strerror})") from None
        return cls.from_bytes(data, device=device, dtype=dtype, what=f"memory file {path}")


def _positive_rate(name: str, value: float) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MemoryInputError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or not 0 < v <= MAX_RATE:
        raise MemoryInputError(f"{name}: must be a number in (0, {MAX_RATE:g}], got {value!r}")
    return v
