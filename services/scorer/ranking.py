"""Online ranking of interestingness scores: smoothing, sliding-window top-K, top-K so far.

Everything here is causal: a frame's decision uses only that frame and earlier ones.

Example::

    >>> r = StreamRanker(window=5, k=1, smoothing=1)
    >>> [r.push(s).interesting for s in [0.1, 0.5, 0.2, 0.3, 0.1]]
    [True, True, False, False, False]
"""

from __future__ import annotations

import heapq
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

SPREAD_FLOORS = 2.0  # with a floor, the event margin's spread counts at most this many floors


@dataclass(frozen=True)
class Ranked:
    """One frame's place in its stream."""

    frame: int  # index in the stream
    raw: float  # score as given
    score: float  # after the moving average
    rank: int  # 1 = highest among the last `window` frames (itself included)
    interesting: bool  # rank <= k


class StreamRanker:
    """Per-stream moving average, rank within the last ``window`` frames, and the top-K so far.

    With ``floor``, a frame is interesting only if its score is at least ``floor`` as well: the
    window says what stands out among its neighbours, the floor that it is new at all."""

    def __init__(self, window: int = 100, k: int = 5, smoothing: int = 1, keep_top: int = 10,
                 separation: int = 0, decision: str = "rank", floor: float | None = None) -> None:
        for name, v in (("window", window), ("k", k), ("smoothing", smoothing), ("keep_top", keep_top)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        if not isinstance(separation, int) or separation < 0:
            raise ValueError(f"separation: must be an integer >= 0, got {separation!r}")
        self.window, self.k, self.smoothing, self.keep_top = window, k, smoothing, keep_top
        if decision not in ("rank", "event"):
            raise ValueError(f"decision: 'rank' or 'event', got {decision!r}")
        if floor is not None and not np.isfinite(floor):
            raise ValueError(f"floor: must be finite or None, got {floor!r}")
        self.separation, self.decision, self.floor = separation, decision, floor
        self._raw: deque[float] = deque(maxlen=smoothing)
        self._recent: deque[float] = deque(maxlen=window)
        self._top: list[tuple[float, int]] = []  # min-heap of (score, frame)
        self.frames = 0

    def push(self, raw: float) -> Ranked:
        """Add the next frame's score; returns its smoothed score, rank and decision."""
        raw = float(raw)
        if not np.isfinite(raw):
            raise ValueError(f"score: must be finite, got {raw}")
        self._raw.append(raw)
        score = float(sum(self._raw) / len(self._raw))  # causal moving average
        self._recent.append(score)
        rank = 1 + sum(1 for s in self._recent if s > score)
        frame = self.frames
        self.frames += 1
        self._keep(score, frame)
        if self.floor is not None and score < self.floor:
            interesting = False  # not new to the memory, however it ranks among its neighbours
        else:
            interesting = rank <= self.k if self.decision == "rank" else self._starts_event()
        return Ranked(frame, raw, score, rank, interesting)

    def _starts_event(self) -> bool:
        """Whether the newest frame starts one of the window's top K distinct events.

        It must rise above the frames just before it (the ``separation`` frames before, at
        least 1) by a tenth of the window's spread (95th percentile - median: one extreme frame,
        such as a stream's first against an empty memory, does not hide the rest), and rank among the
        window's K highest events, picked greedily highest first, each hiding the frames within
        ``separation`` of it.  A rise to a new level is flagged on its first frame; the frames
        that stay at that level (a scene held, an object staying) are not.

        With a floor (an absolute scale) the spread counts at most ``SPREAD_FLOORS`` floors: a stream's
        first frames against an empty memory score tens of floors, and in a window of under 60 frames
        they are its 95th percentile, so without the bound they hid every rise of the next 100 frames
        under a few floors (bikes.mp4's cut at frame 30 with motion weight 4 or more).
        """
        scores = list(self._recent)
        sep, newest = max(1, self.separation), len(scores) - 1
        if newest == 0:
            return True
        new = scores[newest]
        spread = float(np.quantile(scores, 0.95) - np.median(scores))
        if self.floor is not None:
            spread = min(spread, SPREAD_FLOORS * abs(self.floor))
        margin = 0.1 * spread
        if new <= max(scores[max(0, newest - sep):newest]) + margin:
            return False
        picked: list[int] = []
        for i in sorted(range(len(scores)), key=lambda i: (-scores[i], i)):
            if any(abs(i - j) <= sep for j in picked):
                continue
            if i == newest:
                return True
            picked.append(i)
            if len(picked) >= self.k:
                return False
        return False

    @classmethod
    def from_config(cls, cfg) -> StreamRanker:
        """The ranker of the settings (``IvmConfig``): window, top_k, smoothing, separation, decision, floor."""
        return cls(cfg.window, cfg.top_k, cfg.smoothing, keep_top=max(12, cfg.top_k), separation=cfg.top_separation,
                   decision=cfg.decision, floor=cfg.interest_floor)

    def _keep(self, score: float, frame: int) -> None:
        """Top frames so far; with ``separation`` > 0 each is the best of its neighbourhood
        (frames within ``separation`` of a kept one count as the same event)."""
        item = (score, frame)
        if self.separation:
            near = [t for t in self._top if abs(t[1] - frame) <= self.separation]
            if any(t >= item for t in near):
                return
            if near:
                self._top = [t for t in self._top if t not in near]
                heapq.heapify(self._top)
        if len(self._top) < self.keep_top:
            heapq.heappush(self._top, item)
        elif item > self._top[0]:
            heapq.heapreplace(self._top, item)

    def top(self) -> list[tuple[int, float]]:
        """The highest-scoring frames so far (distinct events with ``separation``), best first."""
        return [(f, s) for s, f in sorted(self._top, reverse=True)]

    def recent(self) -> list[float]:
        """The smoothed scores of the current window, oldest first."""
        return list(self._recent)


def moving_average(scores: Iterable[float], window: int = 1) -> np.ndarray:
    """Causal moving average: mean of each score and the (window - 1) before it."""
    if window < 1:
        raise ValueError(f"window: must be >= 1, got {window}")
    s = np.asarray(list(scores), dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(s)])
    idx = np.arange(len(s))
    lo = np.maximum(0, idx - window + 1)
    return (c[idx + 1] - c[lo]) / (idx + 1 - lo)
