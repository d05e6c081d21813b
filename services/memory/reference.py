"""The paper's equations written out directly: the oracle for tests and the benchmark baseline.

Every read transforms the whole memory with an FFT, translates every cube and sums them;
every write computes the dense cosine and updates every cube.  Slow on purpose: it has no
cleverness that could hide a mistake.  ``VisualMemory`` must give the same results.
"""

from __future__ import annotations

import torch

from .memory import ReadResult, check_features, interest_score, sharpen


class PlainMemory:
    """Direct eqs. (1)-(7) over a pixel-domain state (n, c, h, w)."""

    def __init__(self, state: torch.Tensor, read_rate: float = 5.0, write_rate: float = 5.0,
                 translation: bool = True, tangent: bool = True) -> None:
        self.state = state.clone()
        self.read_rate, self.write_rate = read_rate, write_rate
        self.translation, self.tangent = translation, tangent

    def read(self, x: torch.Tensor) -> ReadResult:
        x = check_features(x, tuple(self.state.shape[1:]))[0].to(self.state.dtype)
        m = self.state
        n, _, h, w = m.shape
        norms = x.norm() * m.flatten(1).norm(dim=1)
        if self.translation:
            xf = torch.fft.rfft2(x)
            mf = torch.fft.rfft2(m)  # the whole memory, every read
            corr = torch.fft.irfft2((xf.conj()[None] * mf).sum(1), s=(h, w))  # (n, h, w)
            best, flat = corr.flatten(1).max(1)
            s = best / norms.clamp_min(1e-12)  # eq. (6)
            dy, dx = (-(flat // w)) % h, (-(flat % w)) % w
        else:
            s = (m * x[None]).flatten(1).sum(1) / norms.clamp_min(1e-12)  # eq. (3)
            dy = dx = torch.zeros(n, dtype=torch.long)
        r = sharpen(s, self.read_rate)  # eq. (5)
        f = torch.zeros_like(x)
        for i in range(n):  # eq. (4), every cube translated by its own best shift
            f += r[i] * torch.roll(m[i], shifts=(int(dy[i]), int(dx[i])), dims=(-2, -1))
        return ReadResult(f, s, r, torch.stack([dy, dx], 1))

    def write(self, x: torch.Tensor) -> torch.Tensor:
        x = check_features(x, tuple(self.state.shape[1:]))[0].to(self.state.dtype)
        m = self.state
        d = (m * x[None]).flatten(1).sum(1) / (x.norm() * m.flatten(1).norm(dim=1)).clamp_min(1e-12)  # eq. (3)
        wts = sharpen(d, self.write_rate, self.tangent)  # eq. (2) or (9)
        self.state = (1 - wts)[:, None, None, None] * m + wts[:, None, None, None] * x[None]  # eq. (1)
        return wts

    def online_step(self, x: torch.Tensor) -> float:
        res = self.read(x)
        score = float(interest_score(x.to(res.features.dtype), res.features))
        self.write(x)
        return score

    def learn_step(self, x: torch.Tensor) -> ReadResult:
        self.write(x)
        return self.read(x)
