"""The scorer as a service holds it: per-camera ranking of raw scores; no Zenoh here.

Example::

    >>> from shared.config import IvmConfig
    >>> from shared.wire import RawScore
    >>> node = ScorerNode(IvmConfig(window=3, top_k=1))
    >>> score, event = node.push(RawScore(camera="c", seq=0, capture_time=0, memory="m", raw=2.0, cubes=[2.0],
    ...                                   writes=1))              # above the local preset's interest_floor
    >>> score.rank, score.interesting, event is not None
    (1, True, True)
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

from shared.config import IvmConfig
from shared.seqs import Seq, judge_seq, too_far
from shared.wire import Event, InterestingScores, RawScore, Score, ScorerTop, ScorerWindow, TopEntry

from .ranking import StreamRanker

KEEP_INTERESTING = 512  # interesting frames kept per camera for an uplink that was down (~3% of frames: minutes)


class CameraRanking:
    """One camera's ranker, its frames' sequence numbers, and its results file."""

    def __init__(self, camera: str, cfg: IvmConfig, results: Path | None) -> None:
        self.camera = camera
        self.ranker = StreamRanker.from_config(cfg)
        self.seqs: collections.deque[int] = collections.deque(maxlen=cfg.window)
        self.seq_at: dict[int, int] = {}  # stream position -> seq, for the frames in the top list only
        self.last_seq = -1
        self.taken_at = 0.0  # unix time of the last frame ranked
        self.interesting: collections.deque[Score] = collections.deque(maxlen=KEEP_INTERESTING)
        self.file: TextIO | None = None
        self.written = -1  # the last frame already in the results file (from an earlier run of the scorer)
        if results:
            results.mkdir(parents=True, exist_ok=True)
            path = results / f"{camera}.txt"
            cut_torn_line(path)
            self.written = last_frame_in(path)
            self.file = path.open("a", buffering=1)  # whole lines, flushed each

    def push(self, raw: RawScore) -> tuple[Score, Event | None]:
        """Rank a frame; frames already in the results file (a restarted scorer recovering its
        window) are ranked but written and published again by nobody: see ``ScorerNode.recover``."""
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
        if self.file and raw.seq > self.written:
            self.file.write(f"{raw.seq} {r.score:.6f}\n")  # SubT results format: frame index, score
        event = Event(camera=self.camera, seq=raw.seq, capture_time=raw.capture_time, score=r.score,
                      rank=r.rank) if r.interesting else None
        if r.interesting:
            self.interesting.append(score)
        return score, event

    def top(self) -> ScorerTop:
        return ScorerTop(camera=self.camera, frames=self.ranker.frames,
                         top=[TopEntry(seq=self.seq_at[p], score=s) for p, s in self.ranker.top()])

    def window(self) -> ScorerWindow:
        return ScorerWindow(camera=self.camera, seqs=list(self.seqs), scores=self.ranker.recent())

    def interesting_after(self, seq: int = -1) -> InterestingScores:
        """The kept interesting frames after frame ``seq``, oldest first (the last ``KEEP_INTERESTING``)."""
        return InterestingScores(camera=self.camera, scores=[s for s in self.interesting if s.seq > seq])

    def close(self) -> None:
        if self.file:
            self.file.close()


class ScorerNode:
    """Rankings of every camera seen; frames out of order or far ahead (``shared/seqs.py``) are refused.

    ``cameras``: the configured camera names; others are ranked too (a camera added to a running
    robot), up to ``max_other`` of them at a time: beyond, the one heard of least recently is
    forgotten (its ranking closed; its name in ``evicted`` until the service takes it), so that
    made-up names can neither grow the scorer without bound nor keep a real new camera out.
    """

    def __init__(self, cfg: IvmConfig, results_dir: str | Path | None = None, cameras: list[str] | None = None,
                 max_other: int = 32, clock: Callable[[], float] = time.time) -> None:
        self.cfg, self.clock = cfg, clock
        self.results = Path(results_dir) if results_dir else None
        self.cameras: dict[str, CameraRanking] = {}
        self.configured, self.max_other = set(cameras or []), max_other
        self.others: collections.OrderedDict[str, None] = collections.OrderedDict()  # least recently heard first
        self.evicted: list[str] = []  # cameras forgotten, until the service has undeclared their publishers
        self.refused = 0  # frames refused: out of order, or too far ahead

    def _camera(self, name: str) -> CameraRanking:
        """The ranking of camera ``name``, a new one made room for if it is not configured."""
        cam = self.cameras.get(name)
        if name not in self.configured:
            if cam is None and len(self.others) >= self.max_other:
                old, _ = self.others.popitem(last=False)
                self.cameras.pop(old).close()
                self.evicted.append(old)
            self.others[name] = None
            self.others.move_to_end(name)
        if cam is None:
            cam = self.cameras[name] = CameraRanking(name, self.cfg, self.results)
        return cam

    def push(self, raw: RawScore, since: float | None = None) -> tuple[Score, Event | None]:
        """Rank one raw score; ValueError (counted in ``refused``) for a frame out of order or too far ahead of the
        camera's last, ranked at ``since`` (unix time; default: when it was ranked)."""
        cam = self.cameras.get(raw.camera)
        now = self.clock()
        last = cam.last_seq if cam is not None else -1
        elapsed = now - (since if since is not None else cam.taken_at if cam is not None else now)
        verdict = judge_seq(last, raw.seq, elapsed)
        if verdict is Seq.OLD:
            self.refused += 1
            raise ValueError(f"camera {raw.camera}: frame {raw.seq} after frame {last} (out of order)")
        if verdict is Seq.TOO_FAR:
            self.refused += 1
            raise ValueError(too_far(f"camera {raw.camera}", raw.seq, last, elapsed) + ": not a frame of this stream")
        cam = self._camera(raw.camera)
        cam.taken_at = now
        return cam.push(raw)

    def recover(self, raws: list[RawScore]) -> tuple[list[tuple[Score, Event | None]], list[str]]:
        """A (restarted) scorer's windows from the memory's recent raw scores.

        Frames this scorer had already handled (up to the last line of its results file, when it
        keeps one) refill the windows silently; the later ones, scored while it was down, are
        ranked as if they had just come, and returned to be published.  Also after a cut: the
        memory's recent scores with the live ones held meanwhile, each frame once, in order.  A
        score that cannot be ranked is skipped: its reason is in the second list returned."""
        out, refused = [], []
        # each judged against the time its camera was last ranked before this batch (frames of a camera not ranked
        # yet: as they come), not against its neighbour in the batch, ranked a moment ago
        since = {name: cam.taken_at for name, cam in self.cameras.items()}
        for raw in sorted(raws, key=lambda r: (r.camera, r.seq)):
            cam = self.cameras.get(raw.camera)
            if cam is not None and raw.seq <= cam.last_seq:
                continue  # had already (live, or the same frame twice in ``raws``)
            try:
                result = self.push(raw, since.get(raw.camera, 0.0))
            except ValueError as e:
                refused.append(str(e))
                continue
            if raw.seq > self.cameras[raw.camera].written:
                out.append(result)
        return out, refused

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()


def cut_torn_line(path: Path) -> None:
    """Drop a last line that a killed scorer left without its newline."""
    try:
        with path.open("rb+") as fh:
            fh.seek(0, 2)
            size = fh.tell()
            fh.seek(max(0, size - 4096))
            tail = fh.read()
            if tail and not tail.endswith(b"\n"):
                fh.truncate(size - len(tail) + tail.rfind(b"\n") + 1)
    except OSError:
        pass


def last_frame_in(path: Path) -> int:
    """The frame index on the last complete line of a SubT results file (-1 if none)."""
    try:
        with path.open("rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - 4096))
            lines = fh.read().split(b"\n")
    except OSError:
        return -1
    for line in reversed(lines[:-1]):  # the part after the last newline is not a complete line
        try:
            return int(line.split()[0])
        except (ValueError, IndexError):
            continue
    return -1
