"""The scorer as a service holds it: per-camera ranking of raw scores; no Zenoh here.

Example::

    >>> from shared.config import IvmConfig
    >>> from shared.wire import RawScore
    >>> node = ScorerNode(IvmConfig(window=3, top_k=1))
    >>> score, event = node.push(RawScore(camera="c", seq=0, capture_time=0, memory="m", raw=0.5, cubes=[0.5],
    ...                                   writes=1))
    >>> score.rank, score.interesting, event is not None
    (1, True, True)
"""

from __future__ import annotations

import collections
import time
from pathlib import Path
from typing import TextIO

from shared.config import IvmConfig
from shared.wire import Event, RawScore, Score, ScorerTop, ScorerWindow, TopEntry

from .ranking import StreamRanker


class CameraRanking:
    """One camera's ranker, its frames' sequence numbers, and its results file."""

    def __init__(self, camera: str, cfg: IvmConfig, results: Path | None) -> None:
        self.camera = camera
        self.ranker = StreamRanker.from_config(cfg)
        self.seqs: collections.deque[int] = collections.deque(maxlen=cfg.window)
        self.seq_at: dict[int, int] = {}  # stream position -> seq, for the frames in the top list only
        self.last_seq = -1
        self.file: TextIO | None = None
        if results:
            results.mkdir(parents=True, exist_ok=True)
            self.file = (results / f"{camera}.txt").open("a", buffering=1)  # whole lines, flushed each

    def push(self, raw: RawScore) -> tuple[Score, Event | None]:
        r = self.ranker.push(raw.raw)
        self.seqs.append(raw.seq)
        self.seq_at[r.frame] = raw.seq
        kept = {p for p, _ in self.ranker.top()}
        self.seq_at = {p: q for p, q in self.seq_at.items() if p in kept}  # bounded on a long mission
        self.last_seq = raw.seq
        latency = max(0.0, (time.time() - raw.capture_time) * 1e3) if raw.capture_time else 0.0
        score = Score(camera=self.camera, seq=raw.seq, capture_time=raw.capture_time, raw=r.raw, score=r.score,
                      rank=r.rank, window=len(self.seqs), interesting=r.interesting, latency_ms=round(latency, 2),
                      map=raw.map)
        if self.file:
            self.file.write(f"{raw.seq} {r.score:.6f}\n")  # SubT results format: frame index, score
        event = Event(camera=self.camera, seq=raw.seq, capture_time=raw.capture_time, score=r.score,
                      rank=r.rank) if r.interesting else None
        return score, event

    def top(self) -> ScorerTop:
        return ScorerTop(camera=self.camera, frames=self.ranker.frames,
                         top=[TopEntry(seq=self.seq_at[p], score=s) for p, s in self.ranker.top()])

    def window(self) -> ScorerWindow:
        return ScorerWindow(camera=self.camera, seqs=list(self.seqs), scores=self.ranker.recent())

    def close(self) -> None:
        if self.file:
            self.file.close()


MAX_GAP = 1_000_000  # frames a camera's sequence number may jump (drops of a live camera are far fewer)


class ScorerNode:
    """Rankings of every camera seen; frames out of order or far ahead are refused.

    ``cameras``: the configured camera names; others are ranked too (a camera added to a running
    robot), up to ``max_other`` of them, so that made-up names cannot grow the scorer without bound.
    """

    def __init__(self, cfg: IvmConfig, results_dir: str | Path | None = None, cameras: list[str] | None = None,
                 max_other: int = 32) -> None:
        self.cfg = cfg
        self.results = Path(results_dir) if results_dir else None
        self.cameras: dict[str, CameraRanking] = {}
        self.configured, self.max_other = set(cameras or []), max_other

    def push(self, raw: RawScore) -> tuple[Score, Event | None]:
        cam = self.cameras.get(raw.camera)
        if cam is None:
            others = sum(1 for c in self.cameras if c not in self.configured)
            if raw.camera not in self.configured and others >= self.max_other:
                raise ValueError(f"camera {raw.camera}: not configured, and {others} other cameras are ranked "
                                 "already (the most this scorer takes)")
            cam = self.cameras[raw.camera] = CameraRanking(raw.camera, self.cfg, self.results)
        if raw.seq <= cam.last_seq:
            raise ValueError(f"camera {raw.camera}: frame {raw.seq} after frame {cam.last_seq} (out of order)")
        if cam.last_seq >= 0 and raw.seq > cam.last_seq + MAX_GAP:
            raise ValueError(f"camera {raw.camera}: frame {raw.seq} is {raw.seq - cam.last_seq} frames after frame "
                             f"{cam.last_seq} (more than {MAX_GAP}: not a frame of this stream)")
        return cam.push(raw)

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()
