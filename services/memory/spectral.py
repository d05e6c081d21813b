"""Where the memory's cubes live: their packed spectrum, its column layout and its copies.

No equation of the paper is here (they are in ``memory.py``); this module only stores the
cubes of ``M`` and multiplies them with what the equations give it.

* ``SpectralPacking``: the orthonormal real packing of ``rfft2`` (exactly ``h*w`` reals per
  map, inner products preserved), as one small matrix.
* ``SpectralStore``: the stored spectrum ``U`` laid out ``(frequency, channel, cube, Re/Im)``,
  cubes last, so that one batched product per frequency streams it once at memory bandwidth;
  the squared norms of the cubes; which column holds which cube, and the re-laying that puts
  cubes read together side by side; cube-major copies of recently read scattered cubes.

Products are accumulated in float32 (float64 for a float64 state) whatever the stored dtype:
a half-precision state is widened a few frequencies at a time before each product.
"""

from __future__ import annotations

import math

import torch

DENSE_READ = 16  # sum eq. (4) over the whole state when more than n/16 cubes matter
DENSE_FOLD = 8  # fold pending keys into the whole state when more than n/8 cubes changed
MATCH_TOL = 0.02  # a key within this of a cube's best similarity so far claims the cube (its layout only)
HALF_CHUNK = 8  # frequencies widened at a time from a half-precision state (a few MB)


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


def bmm(a: torch.Tensor, b: torch.Tensor, acc: torch.dtype) -> torch.Tensor:
    """Batched a @ b in ``acc``: a half-precision operand is widened a few batches at a time."""
    if a.dtype == acc and b.dtype == acc:
        return torch.bmm(a, b)
    out = torch.empty(a.shape[0], a.shape[1], b.shape[2], dtype=acc, device=a.device)
    for i in range(0, a.shape[0], HALF_CHUNK):
        torch.bmm(a[i:i + HALF_CHUNK].to(acc), b[i:i + HALF_CHUNK].to(acc), out=out[i:i + HALF_CHUNK])
    return out


class SpectralStore:
    """The stored spectrum ``U`` of ``n`` cubes of shape (c, h, w), their norms and their layout.

    ``spec`` is (npair, c, n, 2) and ``reals`` (nreal, c, n), in the state's dtype; column q
    holds cube ``cube[q]`` (``col`` maps back; both None while the layout is the identity).
    ``sqnorm`` (n,) float64 is ``||M_i||^2`` of the memory as it is now (pending keys included),
    ``usage`` (n,) the total write weight each column received.
    """

    def __init__(self, n: int, c: int, h: int, w: int, dtype: torch.dtype, device: torch.device) -> None:
        self.n, self.c, self.dtype, self.device = n, c, dtype, device
        self.pack = SpectralPacking(h, w, device)
        self.acc = torch.float64 if dtype == torch.float64 else torch.float32  # accumulation dtype
        self.complex = dtype in (torch.float32, torch.float64)  # complex products need a complex dtype
        self.cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64

    # ------------------------------------------------------------------ contents
    def load_pixels(self, value: torch.Tensor) -> None:
        """Store an (n, c, h, w) pixel-domain state (in the accumulation dtype), laid out in cube order."""
        reals, pairs = self.pack.pack(value)  # (n, c, nreal), (n, c, npair, 2)
        self.reals = reals.permute(2, 1, 0).contiguous().to(self.dtype)  # (nreal, c, n)
        # (npair, c, n, 2): per frequency, channel rows of (Re, Im) interleaved, cubes last
        self.spec = pairs.permute(2, 1, 0, 3).contiguous().to(self.dtype)
        self.sqnorm = self.stored_sqnorm() if not self.complex else value.flatten(1).to(torch.float64).pow(2).sum(1)
        self.usage = torch.zeros(self.n, dtype=torch.float64, device=self.device)
        self.init_layout()
        self.init_recent()

    def load_packed(self, reals: torch.Tensor, pairs: torch.Tensor, sqnorm: torch.Tensor) -> None:
        """Store a spectrum as saved (cube order); the norms are taken from what is stored when it is rounded."""
        self.reals = reals.to(self.device, self.dtype).contiguous()
        self.spec = pairs.to(self.device, self.dtype).contiguous()
        same = reals.dtype == self.dtype and pairs.dtype == self.dtype
        self.sqnorm = sqnorm.to(self.device, torch.float64) if same else self.stored_sqnorm()
        self.usage = torch.zeros(self.n, dtype=torch.float64, device=self.device)  # the saved one, if any, follows
        self.init_layout()
        self.init_recent()

    def pixels(self) -> torch.Tensor:
        """The stored cubes as (n, c, h, w) in the accumulation dtype, in cube order."""
        reals = self.reals.permute(2, 1, 0).to(self.acc)  # (n, c, nreal)
        pairs = self.spec.permute(2, 1, 0, 3).to(self.acc)  # (n, c, npair, 2)
        return self.in_cube_order(self.pack.unpack(reals, pairs), 0)

    def stored_sqnorm(self, idx: torch.Tensor | None = None) -> torch.Tensor:
        """||U_i||^2 of what is stored (Parseval), a few frequencies at a time, in float64."""
        def sq(t: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
            t = t if idx is None else t.index_select(2, idx)
            return sum(part.to(torch.float64).pow(2).sum(dims) for part in t.split(HALF_CHUNK))
        return sq(self.spec, (0, 1, 3)) + sq(self.reals, (0, 1))

    def stored(self) -> tuple[torch.Tensor, torch.Tensor]:
        """U as (npair, c, 2n) interleaved (Re, Im) columns, and (nreal, c, n)."""
        return self.spec.view(self.pack.npair, self.c, 2 * self.n), self.reals

    def gather(self, idx: torch.Tensor) -> torch.Tensor:
        """The stored spectrum of some columns, (npair, c, m, 2): (Re, Im) pairs move together."""
        if self.complex:
            return torch.view_as_real(torch.view_as_complex(self.spec).index_select(2, idx))
        return self.spec.index_select(2, idx)

    def nbytes(self) -> int:
        t = (self.spec, self.reals, self.sqnorm, self.hot_p, self.hot_r)
        return sum(x.element_size() * x.numel() for x in t)

    # ------------------------------------------------------------------ products with the stored maps
    def products(self, ab: torch.Tensor, xr: torch.Tensor, pairs: torch.Tensor, reals: torch.Tensor,
                 translation: bool = True) -> torch.Tensor:
        """sum_c conj(X) U_i at every frequency, for the keys (ab, xr) and the maps (pairs, reals).

        Gives, stacked along the first dim, (nreal, B, m) products at the self-conjugate
        frequencies, then (npair, B, m) Re and (npair, B, m) Im at the others (Re only when
        reading without translation).  With the maps last, each frequency is one
        small-by-large matrix product that streams its block once at memory bandwidth: a real
        one, (2B x c) @ (c x 2m) on the interleaved (Re, Im) columns, for one or two keys; a
        complex one, (B x c) @ (c x m), for more.
        """
        nr, npair, B, m = self.pack.nreal, self.pack.npair, ab.shape[1] // 2, reals.shape[-1]
        coeffs = torch.empty(nr + (2 if translation else 1) * npair, B, m, dtype=self.acc, device=self.device)
        coeffs[:nr] = bmm(xr, reals, self.acc)
        re, im = coeffs[nr:nr + npair], coeffs[nr + npair:]
        if B > 2 and self.complex:
            g = torch.bmm(torch.complex(ab[:, :B], -ab[:, B:]), torch.view_as_complex(pairs.unflatten(-1, (m, 2))))
            re.copy_(g.real)
            if translation:
                im.copy_(g.imag)
            return coeffs
        g = bmm(ab, pairs, self.acc).view(npair, 2 * B, m, 2)  # rows a.(P, Q) then b.(P, Q)
        torch.add(g[:, :B, :, 0], g[:, B:, :, 1], out=re)  # Re: a.P + b.Q
        if translation:
            torch.sub(g[:, :B, :, 1], g[:, B:, :, 0], out=im)  # Im: a.Q - b.P
        return coeffs

    def phase_sum(self, za: torch.Tensor, zb: torch.Tensor, zr: torch.Tensor, pairs: torch.Tensor,
                  reals: torch.Tensor, spans: list[tuple[int, int]] | None = None, complex_ok: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        """sum_i z_i U_i per frequency over maps (pairs (npair, c, 2m), reals (nreal, c, m)), z = za + j zb
        at the pairs, real zr at the self-conjugate frequencies -> (npair, B, c, 2), (nreal, B, c).

        ``spans``: the ranges [c0, c1) of the maps that z's columns stand for, in turn (default:
        all maps).  ``complex_ok``: complex products for several keys (torch's are slow for small ones).
        """
        B, npair, m = za.shape[1], za.shape[0], zr.shape[-1]
        if B > 1 and self.complex and complex_ok and spans is None:
            fr = torch.bmm(zr.to(self.dtype), reals.transpose(1, 2)).to(self.acc)  # (nreal, B, c)
            cols = torch.view_as_complex(pairs.unflatten(-1, (m, 2))).transpose(1, 2)
            return torch.view_as_real(torch.bmm(torch.complex(za, zb).to(self.cdtype), cols)).to(self.acc), fr
        # Re f = sum za P - zb Q, Im f = sum zb P + za Q, as one real product on interleaved columns
        z2 = torch.stack([torch.stack([za, -zb], -1), torch.stack([zb, za], -1)], 1)  # (npair, 2, B, m, 2)
        z2, zr = z2.reshape(npair, 2 * B, 2 * m).to(self.acc), zr.to(self.acc)
        g = fr = None
        j0 = 0
        for c0, c1 in spans or [(0, m)]:
            j1 = j0 + c1 - c0
            gp = bmm(z2[:, :, 2 * j0:2 * j1], pairs[:, :, 2 * c0:2 * c1].transpose(1, 2), self.acc)
            rp = bmm(zr[:, :, j0:j1], reals[:, :, c0:c1].transpose(1, 2), self.acc)
            g, fr = (gp, rp) if g is None else (g.add_(gp), fr.add_(rp))
            j0 = j1
        return g.view(npair, 2, B, self.c).permute(0, 2, 3, 1), fr

    def weighted_sum(self, z: torch.Tensor, idx: torch.Tensor, dense: bool, runs: list[tuple[int, int]] | None
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """sum_i z_i U_i over the columns ``idx`` (all columns if ``dense``), z as (nreal + 2 npair, B, m)
        [real | (cos, sin) per pair]: from the stored spectrum in place (whole, or the ``runs`` of
        adjacent columns), or from the cube-major copies of scattered cubes."""
        nr, npair, B, m = self.pack.nreal, self.pack.npair, z.shape[1], z.shape[2]
        if dense or runs is not None:
            zp = z[nr:].view(npair, 2, B, m)
            return self.phase_sum(zp[:, 0], zp[:, 1], z[:nr], *self.stored(), spans=runs, complex_ok=dense)
        slots, cap = self.recent(idx), self.hot_p.shape[0]
        if 2 * slots.numel() > cap:  # most copies needed: all of them, no gathering
            z = z.new_zeros(*z.shape[:2], cap).index_copy_(2, slots, z)
            hot_p, hot_r = self.hot_p, self.hot_r
        else:
            hot_p, hot_r = self.hot_p.index_select(0, slots), self.hot_r.index_select(0, slots)
        hot_p = torch.view_as_real(hot_p).flatten(-2).transpose(0, 1)  # (npair, m, 2c)
        # rows (cos, sin) x key, columns (channel, Re/Im): Re f = cos.P - sin.Q, Im f = cos.Q + sin.P
        o = torch.bmm(z[nr:].view(npair, 2 * B, z.shape[2]), hot_p).view(npair, 2, B, self.c, 2)
        fp = torch.stack([o[:, 0, ..., 0] - o[:, 1, ..., 1], o[:, 0, ..., 1] + o[:, 1, ..., 0]], -1)
        return fp, torch.bmm(z[:nr], hot_r.transpose(0, 1))

    def read_plan(self, idx: torch.Tensor) -> tuple[bool, list[tuple[int, int]] | None]:
        """How to sum over the columns ``idx``: (dense, runs) for ``weighted_sum``.

        Gathering a cube from the cubes-last layout touches a cache line per value: the whole
        state is read when more than n/16 cubes matter, unless a few ranges of adjacent columns
        hold them all (read in place), or they are all copied already.
        """
        m = idx.numel()
        dense = m > self.n // DENSE_READ
        runs = None
        if m <= self.n // 4 and (dense or bool((self.slot_of[idx] < 0).any())):
            runs = consecutive(idx, max(1, m // 2))
        return dense and runs is None, runs

    # ------------------------------------------------------------------ column layout
    def init_layout(self) -> None:
        """Cube i is column i, until a re-laying puts cubes read together side by side."""
        self.col: torch.Tensor | None = None  # column of each cube (None: the identity)
        self.cube: torch.Tensor | None = None  # cube in each column
        # per column: the best similarity S of any key read since the last re-laying, and which reading it was
        self.best = torch.full((self.n,), -math.inf, dtype=self.acc, device=self.device)
        self.match = torch.zeros(self.n, dtype=torch.long, device=self.device)
        self.reads = 0
        self.copied = 0  # cubes copied for scattered sparse readings since the last fold
        self.reorder_at = max(1, self.n // DENSE_FOLD)  # ...that make the fold re-lay the cubes

    def in_cube_order(self, v: torch.Tensor, dim: int = -1) -> torch.Tensor:
        """Per-column values along ``dim`` -> per-cube values (what the API returns)."""
        return v if self.col is None else v.index_select(dim, self.col)

    def reorder(self, order: torch.Tensor) -> None:
        """Move the stored cubes so that column q holds what column ``order[q]`` held (exact: a layout change).

        Only with no pending keys (their coefficients are per column): the caller folds them first.
        """
        for t in (self.spec.view(-1, self.n, 2), self.reals.view(-1, self.n)):
            rows = _as_words(t)  # one word per stored value of a cube (a (Re, Im) pair is one)
            for part in rows.split(max(1, (1 << 18) // self.n)):  # ~2 MB at a time: no state-sized temporary
                part.copy_(torch.gather(part, 1, order.expand(part.shape[0], -1)))
        self.sqnorm, self.usage, self.match = self.sqnorm[order], self.usage[order], self.match[order]
        self.best = self.best[order] - MATCH_TOL  # old matches fade, so that cubes given new content can move
        cube = order if self.cube is None else self.cube[order]
        self.cube, self.col = cube, torch.empty_like(cube)
        self.col[cube] = torch.arange(self.n, device=self.device)
        self.forget_recent()

    def note_matches(self, s: torch.Tensor) -> None:
        """Remember, per column, the latest reading whose key was about the most similar one so far (within
        MATCH_TOL in S): the cubes of one scene share it, and re-laying puts them side by side."""
        self.reads += 1
        best = s.max(0).values
        self.match = torch.where(best >= self.best - MATCH_TOL, self.reads, self.match)  # (ties: the latest)
        self.best = torch.maximum(best, self.best)

    def scattered(self) -> bool:
        """Whether the readings since the last fold copied enough scattered cubes to re-lay them."""
        return self.copied > self.reorder_at

    def relay_if_scattered(self) -> None:
        """Re-lay the cubes (no pending keys) when readings copied more than ``reorder_at`` scattered cubes."""
        base = max(1, self.n // DENSE_FOLD)
        if self.scattered():  # put the cubes that one key matched best side by side
            self.reorder(torch.sort(self.match, stable=True).indices)
            self.reorder_at *= 2  # if readings stay scattered (keys that never come back), wait longer each time
        elif self.copied <= base:
            self.reorder_at = base
        self.copied = 0

    # ------------------------------------------------------------------ copies of recently read cubes
    def init_recent(self) -> None:
        """Copies of recently read cubes, cube-major: (slot, frequency, channel), complex.

        The sparse reading sums over a few cubes; gathering them from the cubes-last state
        touches a cache line per value, copying them once makes the next readings of the same
        cubes (a camera sees the same scene frame after frame) read contiguous memory.  n/16
        cubes at most (1/16 of the state), least recently read replaced first, all forgotten
        when the pending keys are folded into the state (the only time a stored cube changes).
        """
        cap, dev = max(1, self.n // DENSE_READ), self.device
        self.hot_p = torch.zeros(cap, self.pack.npair, self.c, dtype=self.cdtype, device=dev)
        self.hot_r = torch.zeros(cap, self.pack.nreal, self.c, dtype=self.acc, device=dev)
        self.slot_of = torch.full((self.n,), -1, dtype=torch.long, device=dev)  # column -> slot, -1: none
        self.owner = torch.full((cap,), -1, dtype=torch.long, device=dev)  # slot -> column
        self.stamp = torch.full((cap,), -1, dtype=torch.long, device=dev)  # slot -> last reading, -1: free
        self.clock = 0  # readings of copies so far

    def forget_recent(self) -> None:
        self.slot_of.fill_(-1)
        self.owner.fill_(-1)
        self.stamp.fill_(-1)

    def recent(self, idx: torch.Tensor) -> torch.Tensor:
        """Slots of the copies of columns ``idx`` (at most n/16 of them), copying those not held yet."""
        slots = self.slot_of[idx]
        miss = (slots < 0).nonzero().squeeze(1)
        if miss.numel():
            stamp = self.stamp.clone()
            stamp[slots[slots >= 0]] = torch.iinfo(torch.long).max  # held and needed now: keep
            new = torch.topk(stamp, miss.numel(), largest=False).indices  # free first, then least recent
            old = self.owner[new]
            self.slot_of[old[old >= 0]] = -1
            cubes = idx[miss]
            for part, dst in zip(cubes.split(8), new.split(8), strict=True):  # 8 cubes at a time: small temporaries
                if self.complex:
                    pairs = torch.view_as_complex(self.spec).permute(2, 0, 1).index_select(0, part)
                else:  # (half precision: copied as float32)
                    pairs = torch.view_as_complex(self.spec.permute(2, 0, 1, 3).index_select(0, part).to(self.acc))
                self.hot_p[dst] = pairs
            self.hot_r[new] = self.reals.permute(2, 0, 1).index_select(0, cubes).to(self.acc)
            self.owner[new] = cubes
            self.copied += miss.numel()
            self.slot_of[cubes] = new
            slots[miss] = new
        self.clock += 1
        self.stamp[slots] = self.clock
        return slots


def consecutive(idx: torch.Tensor, limit: int) -> list[tuple[int, int]] | None:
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
