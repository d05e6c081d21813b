"""Pending writes: keys written by eq. (1) that wait, with their coefficients, to be folded into the store.

Several keys written in turn compose into ``M_i = a_i U_i + sum_j coef_ij K_j``, with ``U``
the stored spectrum (``spectral.py``) and ``K_j`` the packed keys.  A write therefore only
appends a key and updates ``a`` and ``coef`` (n numbers each); nothing state-sized is touched
until the set is full and ``fold`` computes ``U_i <- a_i U_i + sum_j coef_ij K_j``, sparsely
where few cubes changed.  The keys are kept in the accumulation dtype (float32 for a
half-precision state), so that ``M`` between folds is exactly what the tracked norms describe;
a fold rounds the result to the state's dtype once and takes the norms from what is stored.
"""

from __future__ import annotations

import torch

from .spectral import DENSE_FOLD, HALF_CHUNK, SpectralStore


class PendingKeys:
    """Up to ``capacity`` keys, in the store's layout: (npair, c, capacity, 2) and (nreal, c, capacity)."""

    def __init__(self, store: SpectralStore, capacity: int) -> None:
        self.store = store
        n, c, dev = store.n, store.c, store.device
        kdtype = store.dtype if store.complex else store.acc
        self.a = torch.ones(n, dtype=torch.float64, device=dev)
        self.coef = torch.zeros(n, capacity, dtype=torch.float64, device=dev)
        self.kp = torch.zeros(store.pack.npair, c, capacity, 2, dtype=kdtype, device=dev)
        self.kr = torch.zeros(store.pack.nreal, c, capacity, dtype=kdtype, device=dev)
        self.k = 0

    @property
    def capacity(self) -> int:
        return self.coef.shape[1]

    def views(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The k pending keys as maps: (npair, c, 2k) interleaved (Re, Im) and (nreal, c, k) views."""
        npair, c = self.store.pack.npair, self.store.c
        return self.kp.view(npair, c, 2 * self.capacity)[:, :, :2 * self.k], self.kr[:, :, :self.k]

    def add(self, a: torch.Tensor, coef: torch.Tensor, xp: torch.Tensor, xr: torch.Tensor) -> None:
        """Append B keys (packed pairs (npair, B, 2c), reals (nreal, B, c)) written after the pending
        ones: M_i <- a_i M_i + sum_b coef_ib x_b (a (n,), coef (n, B)); room must be there."""
        B, k0 = coef.shape[1], self.k
        assert k0 + B <= self.capacity
        self.a *= a
        self.coef[:, :k0] *= a[:, None]
        self.coef[:, k0:k0 + B] = coef
        self.kp[:, :, k0:k0 + B] = xp.view(self.store.pack.npair, B, 2, self.store.c).permute(0, 3, 1, 2)
        self.kr[:, :, k0:k0 + B] = xr.permute(0, 2, 1)
        self.k += B

    def mixed(self, coeffs: torch.Tensor, ab: torch.Tensor, xr: torch.Tensor, translation: bool) -> torch.Tensor:
        """Products of keys (ab, xr) with M = a U + pending keys, from their products ``coeffs`` with U."""
        if not self.k:
            return coeffs
        n, acc = self.store.n, self.store.acc
        coef_t, a = self.coef[:, :self.k].T.to(acc), self.a.to(acc)  # (k, n), (n,)
        keys = self.store.products(ab, xr, *self.views(), translation=translation)  # (K, B, k)
        return torch.addmm(coeffs.mul(a).view(-1, n), keys.view(-1, self.k), coef_t).view(coeffs.shape)

    def weighted_sum(self, z: torch.Tensor, idx: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """The pending keys' part of sum_i z_i M_i, z (nreal + 2 npair, B, m) over the columns ``idx``
        (all if None): key j gets sum_i z_i coef_ij."""
        acc, nr, npair = self.store.acc, self.store.pack.nreal, self.store.pack.npair
        coef = (self.coef[:, :self.k] if idx is None else self.coef[idx, :self.k]).to(acc)
        B = z.shape[1]
        zk = (z.view(-1, coef.shape[0]) @ coef).view(-1, B, self.k)
        zc, zs = zk[nr:].view(npair, 2, B, self.k).unbind(1)
        return self.store.phase_sum(zc, zs, zk[:nr], *self.views())

    def fold(self, write_eps: float) -> None:
        """U_i <- a_i U_i + sum_j coef_ij K_j; cubes whose write weight is below ``write_eps`` are left alone."""
        if not self.k:
            return
        s = self.store
        a, coef = self.a, self.coef[:, :self.k]
        changed = ((1 - a) >= write_eps) | (coef >= write_eps).any(1)
        idx = changed.nonzero().squeeze(1)
        kc, kr = self.views()  # (npair, c, 2k), (nreal, c, k)
        npair, nreal, c, n = s.pack.npair, s.pack.nreal, s.c, s.n
        if idx.numel() > n // DENSE_FOLD:  # dense, in place: one pass over the state
            spec = s.spec.view(npair, c, 2 * n)
            mix = _pair_mix(coef.T)  # (2k, 2n): (Re, Im) kept apart
            if s.complex:
                spec.mul_(a.repeat_interleave(2).to(s.dtype))
                spec.baddbmm_(kc, mix.to(s.dtype).expand(npair, -1, -1))
                s.reals.mul_(a.to(s.dtype))
                s.reals.baddbmm_(kr, coef.T.to(s.dtype).expand(nreal, -1, -1))
            else:  # half precision: widened a few frequencies at a time, rounded once, norms from what is stored
                a2, mix, cr = a.repeat_interleave(2).to(s.acc), mix.to(s.acc), coef.T.to(s.acc)
                for i in range(0, npair, HALF_CHUNK):
                    part = spec[i:i + HALF_CHUNK]
                    wide = part.to(s.acc).mul_(a2).baddbmm_(kc[i:i + HALF_CHUNK], mix.expand(part.shape[0], -1, -1))
                    part.copy_(wide)
                for i in range(0, nreal, HALF_CHUNK):
                    part = s.reals[i:i + HALF_CHUNK]
                    part.copy_(part.to(s.acc).mul_(a.to(s.acc)).baddbmm_(kr[i:i + HALF_CHUNK],
                                                                         cr.expand(part.shape[0], -1, -1)))
                s.sqnorm = s.stored_sqnorm()
        elif idx.numel():
            m = idx.numel()
            am, cm = a[idx].to(s.acc), coef[idx].T.to(s.acc)  # (m,), (k, m)
            p = s.gather(idx).reshape(npair, c, 2 * m).to(s.acc)  # in place from here: no more copies
            p.mul_(am.repeat_interleave(2)).baddbmm_(kc.to(s.acc), _pair_mix(cm).expand(npair, -1, -1))
            q = s.reals.index_select(2, idx).to(s.acc)
            q.mul_(am).baddbmm_(kr.to(s.acc), cm.expand(nreal, -1, -1))
            p, q = p.to(s.dtype), q.to(s.dtype)  # what is stored
            s.spec.index_copy_(2, idx, p.view(npair, c, m, 2))
            s.reals.index_copy_(2, idx, q)
            # the touched cubes are in hand: take their norms exactly (orthonormal packing)
            # (in float64, a few frequencies at a time: no state-sized temporary)
            sq = sum(part.to(torch.float64).pow(2).view(-1, m, 2).sum((0, 2)) for part in p.split(8))
            s.sqnorm[idx] = sq + q.to(torch.float64).pow(2).sum((0, 1))
        self.a.fill_(1.0)
        self.coef.zero_()
        self.k = 0
        s.forget_recent()


def _pair_mix(ct: torch.Tensor) -> torch.Tensor:
    """(k, m) coefficients -> (2k, 2m) acting on interleaved (Re, Im) columns alike."""
    k, m = ct.shape
    out = ct.new_zeros(2 * k, 2 * m)
    out[0::2, 0::2] = ct
    out[1::2, 1::2] = ct
    return out
