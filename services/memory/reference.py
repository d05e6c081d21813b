"""The paper's equations written out directly: the oracle for tests and the benchmark baseline.

Every read transforms the whole memory with an FFT, translates every cube and sums them;
every write computes the dense cosine and updates every cube.  Slow on purpose: it has no
cleverness that could hide a mistake.  ``VisualMemory`` must give the same results.

It shares no code with the fast memory: the softmax weights (eqs. 2, 5, 9) and the score
(Sec. 4.3) are written out here again, so that a mistake in either module shows up as a
difference between them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

HALF_PI = 3.14159 / 2  # the paper's tan(pi/2 D), with pi to 5 digits as in the authors' code (finite at D = 1)


@dataclass
class PlainRead:
    """features (c, h, w), similarity (n,), weights (n,), shifts (n, 2) as (dy, dx) rolls of each cube."""

    features: torch.Tensor
    similarity: torch.Tensor
    weights: torch.Tensor
    shifts: torch.Tensor


def plain_sharpen(s: torch.Tensor, rate: float, tangent: bool = True) -> torch.Tensor:
    """Eqs. (2)/(5): softmax(rate tan(pi/2 s)); eq. (9): softmax(rate s). Cosines clamped to [-1, 1]."""
    s = torch.clamp(s, -1.0, 1.0)
    logits = rate * torch.tan(HALF_PI * s) if tangent else rate * s
    e = torch.exp(logits - logits.max())
    return e / e.sum()


def plain_score(x: torch.Tensor, f: torch.Tensor) -> float:
    """Sec. 4.3: 1 - the mean over channels of cos(x_c, f_c), each over the h*w positions."""
    xs, fs = x.flatten(1), f.flatten(1)
    cos = (xs * fs).sum(1) / (xs.norm(dim=1).clamp_min(1e-8) * fs.norm(dim=1).clamp_min(1e-8))
    return float(1.0 - cos.mean())


def _key(x: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    if x.dim() == 4 and x.shape[0] == 1:
        x = x[0]
    if tuple(x.shape) != tuple(shape):
        raise ValueError(f"key of shape {tuple(x.shape)}, the memory's cubes are {tuple(shape)}")
    return x


class PlainMemory:
    """Direct eqs. (1)-(7) over a pixel-domain state (n, c, h, w)."""

    def __init__(self, state: torch.Tensor, read_rate: float = 5.0, write_rate: float = 5.0,
                 translation: bool = True, tangent: bool = True) -> None:
        self.state = state.clone()
        self.read_rate, self.write_rate = read_rate, write_rate
        self.translation, self.tangent = translation, tangent

    def read(self, x: torch.Tensor) -> PlainRead:
        x = _key(x, tuple(self.state.shape[1:])).to(self.state.dtype)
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
        r = plain_sharpen(s, self.read_rate)  # eq. (5)
        f = torch.zeros_like(x)
        for i in range(n):  # eq. (4), every cube translated by its own best shift
            f += r[i] * torch.roll(m[i], shifts=(int(dy[i]), int(dx[i])), dims=(-2, -1))
        return PlainRead(f, s, r, torch.stack([dy, dx], 1))

    def write(self, x: torch.Tensor) -> torch.Tensor:
        x = _key(x, tuple(self.state.shape[1:])).to(self.state.dtype)
        m = self.state
        d = (m * x[None]).flatten(1).sum(1) / (x.norm() * m.flatten(1).norm(dim=1)).clamp_min(1e-12)  # eq. (3)
        wts = plain_sharpen(d, self.write_rate, self.tangent)  # eq. (2) or (9)
        self.state = (1 - wts)[:, None, None, None] * m + wts[:, None, None, None] * x[None]  # eq. (1)
        return wts

    def online_step(self, x: torch.Tensor) -> float:
        res = self.read(x)
        score = plain_score(x.to(res.features.dtype), res.features)
        self.write(x)
        return score

    def learn_step(self, x: torch.Tensor) -> PlainRead:
        self.write(x)
        return self.read(x)
