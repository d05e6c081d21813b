"""Local novelty: which part of a frame is new, through patch memories of appearance and motion.

A frame arrives as one tensor (C, gh, gw) on a grid covering the whole image: the first
channels are appearance descriptors, the optional last ones motion codes (see
``services/encoder/motion.py``).  Each cue has its own ``PatchMemory``; every cell of the
grid is a key, read at any position.  Per cue, a cell's novelty is 1 - the cosine of its key
and its reading; it is put on a common scale (``(v - median) / (q99 - median)`` of the
frame scores a normal stream gives, calibrated during short-term learning, else taken from
the stream's own past frames) and the cues are summed into the frame's novelty map.  The
frame's score is the mean of the map's ``pool_top`` highest cells ("some part is new") plus half the mean of the
whole map ("how much of the view is new"), on one bounded scale (``frame_score``).

Interest fades on a time scale the user chooses: a frame's keys are written ``write_delay``
frames after it was read (0: at once, the paper's online order; then a scene or an object is
familiar from the next frame on, and the score falls).

The map can keep pointing at what is new for longer than the score stays high: with
``map_horizon`` H > 0 the map is read, from the same cosines, against the cubes that were
taken more than H written frames ago only (each cube keeps the frame it was taken at), i.e.
against what the memory knew H frames ago.  An object that entered and stays is then still on
the map for H frames, while the frame's score has already lost interest in it.

Example::

    >>> import torch
    >>> nov = LocalNovelty(appearance=8, motion=0, memory_size=256, write_delay=0)
    >>> x = torch.rand(8, 4, 4)
    >>> first = nov.step(x).score
    >>> nov.step(x).score < first                  # seen before: less novel
    True
"""

from __future__ import annotations

import io
import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from shared.files import atomic_write_bytes

from .errors import MemoryInputError
from .patches import MAX_CUBES, PatchMemory, read_archive

FORMAT = "ivm-local-novelty-1"
FAMILIAR_KEPT = 1000  # pooled novelty of the latest familiar frames kept per cue, for the absolute scale
MIN_FAMILIAR = 10  # before this many familiar frames, an uncalibrated cue's familiar level is 0
RECENT_STREAMS = 32  # streams whose latest frames are kept for continuity
FAMILIAR_SHARE = 0.98  # a frame is familiar when this share of its cells match familiar cubes
MOTION_LEAD = 1.0  # a motion code is the flow from the frame before: its familiarity counts from that frame
# A motion code lies on a curve (one speed per cell), so a fine match costs few cubes.  At 0.95 a cube averaged speeds
# up to ~1.5x apart, and a scene's own motion read back 0.015 novel whether seen before or not: at motion weight 6
# that noise alone gave a scene shown again after 1000 frames 0.29 of its first score; at 0.98, 0.11 (bench/README.md)
MOTION_MATCH = 0.98


MAX_NOVELTY = 2.0  # 1 - cosine: no novelty, pooled or not, is outside [0, 2]
# The score scale.  A cell's novelty on the cues' scales (0: what familiar frames score, 1: beyond normal) is kept as
# it is up to SCORE_KNEE and bounded above it, smoothly and strictly increasing, towards SCORE_TOP: a scene cut's
# cells (3-7 units) keep their values, and a stream's first frames against an empty memory (every cell ~10 units of
# appearance and ~50 of motion, x its weight) score ~9.9 instead of ~300, so they neither take every ranking window
# and budget nor need a log axis.  Rational, not tanh: cells far beyond the top keep their order in float32 (a
# still scene's learned scale puts a pasted object ~1e3 units up, and its map's peak must stay on it).
SCORE_KNEE, SCORE_TOP = 5.0, 10.0
# A frame's score adds to its pool_top most novel cells ("some part is new") WHOLE_WEIGHT x the mean of its cells, each
# counted from 0 ("how much of the view is new"): a scene cut renews the whole view, a car passing a still camera a
# part of it for as long as it passes, and the top cells alone rank a weak cut below the car's frames
# (bench/README.md: the onsets case).  The sum, at most (1 + WHOLE_WEIGHT) SCORE_TOP, is kept as it is up to
# SCORE_KNEE and compressed linearly above it to at most SCORE_TOP (``frame_score``).
WHOLE_WEIGHT = 0.5


def bounded(v: torch.Tensor) -> torch.Tensor:
    """Novelty on the cues' scales (any shape): v up to SCORE_KNEE, then ``knee + r u / (u + r)`` for u = v - knee
    and r = SCORE_TOP - knee (slope 1 at the knee, below SCORE_TOP for every finite v)."""
    r = SCORE_TOP - SCORE_KNEE
    u = (v - SCORE_KNEE).clamp(min=0.0)
    return torch.where(v > SCORE_KNEE, SCORE_KNEE + r * u / (u + r), v)


def top_mean(v: torch.Tensor, k: int) -> float:
    """The mean of the k (at most all) highest values of v (any shape)."""
    flat = v.reshape(-1)
    return float(flat.topk(min(k, flat.numel())).values.mean())


def frame_score(v: torch.Tensor, pool_top: int) -> float:
    """The score of a frame's (bounded) map v (any shape): the mean of its ``pool_top`` highest cells plus
    WHOLE_WEIGHT x the mean of all of them, each counted from 0 (a cell below what familiar frames score adds
    nothing new), kept up to SCORE_KNEE and compressed linearly above it, so that a map at SCORE_TOP everywhere
    scores SCORE_TOP (strictly increasing: the order of frames is the sum's)."""
    raw = top_mean(v, pool_top) + WHOLE_WEIGHT * float(v.clamp(min=0.0).mean())
    if raw <= SCORE_KNEE:
        return raw
    return SCORE_KNEE + (raw - SCORE_KNEE) * (SCORE_TOP - SCORE_KNEE) / ((1.0 + WHOLE_WEIGHT) * SCORE_TOP - SCORE_KNEE)


def _check_size(cue: str, m: dict, fit: bool) -> None:
    """ValueError unless a saved cue's n is one this machine may allocate (any, with ``fit``: not allocated)."""
    if not (fit or 2 <= int(m["n"]) <= MAX_CUBES):
        raise ValueError(f"{cue}: n = {m['n']} cubes (at most {MAX_CUBES})")


def _checked_scale(cue: str, familiar: object, unit: object) -> Scale:
    f, u = float(familiar), float(unit)
    if not (0.0 <= f <= MAX_NOVELTY and 0.0 < u <= MAX_NOVELTY):  # NaN fails too
        raise ValueError(f"scale of {cue}: familiar {f} and unit {u}, expected within [0, {MAX_NOVELTY}]")
    return Scale(f, u)


@dataclass
class Scale:
    """A cue's absolute scale: a cell's novelty v counts as ``(v - familiar) / unit``.

    ``familiar`` is what a frame with nothing new scores, ``unit`` what counts as new.  Learned
    (short-term learning): the normal frames' median and spread to their 99th percentile.  Else
    the median pooled novelty of the memory's own familiar frames, and the novelty of a patch at
    the match threshold (``1 - match``).  Either way a score of 1 is "beyond what normal looks
    like", whatever the stream's recent past, so a familiar stream stays near 0 instead of being
    scaled up to its own noise."""

    familiar: float = 0.0
    unit: float = 1.0

    def apply(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.familiar) / max(self.unit, 1e-3)

    @classmethod
    def of_normal(cls, scores: list[float]) -> Scale:
        """The scale of normal frames' pooled novelty (short-term learning): their median, and the spread up
        to their 99th percentile as the unit (at least a quarter of the median, so that a site that was
        quiet in learning does not blow up)."""
        s = np.asarray(scores, dtype=np.float64)
        med = float(np.median(s))
        return cls(med, max(float(np.quantile(s, 0.99)) - med, 0.25 * abs(med), 1e-3))

@dataclass
class LocalStep:
    """One frame's result."""

    score: float  # the map's pool_top highest cells and its whole (``frame_score``), below SCORE_TOP
    map: torch.Tensor  # (gh, gw) combined novelty (on the cues' scales, ``bounded``)
    cues: dict[str, torch.Tensor] = field(default_factory=dict)  # (gh, gw) raw 1 - cosine per cue
    cue_scores: dict[str, float] = field(default_factory=dict)  # pooled raw novelty per cue


class LocalNovelty:
    """Appearance (and motion) patch memories, delayed writes, scales and pooling.

    A frame is its features x (C, gh, gw): ``appearance`` channels, then ``motion`` channels (the
    encoder's layout, ``shared/features.py``); every cell is a key.  ``stream`` names the camera, so
    that delayed writes, continuity and familiarity count frames per camera.

    Example::

        >>> import torch
        >>> mem = LocalNovelty(appearance=8, motion=0, memory_size=64)
        >>> x = torch.nn.functional.normalize(torch.rand(8, 4, 4), dim=0)
        >>> first = mem.step(x, "front")                  # read, score, then write
        >>> first.map.shape, mem.cubes_in_use() > 0
        (torch.Size([4, 4]), True)
    """

    def __init__(self, appearance: int, motion: int = 0, memory_size: int = 8192, motion_memory_size: int = 2048,
                 read_rate: float = 5.0, write_rate: float = 5.0, match: float = 0.9,
                 motion_match: float = MOTION_MATCH, top: int = 16, write_delay: int = 0, pool_top: int = 5,
                 motion_weight: float = 1.0, map_horizon: int = 0, tangent: bool = True, seed: int = 0,
                 device: str | torch.device = "cpu", backbone: str = "", familiar_after: float = 1.0,
                 search: str = "exact") -> None:
        if appearance < 1 or motion < 0:
            raise MemoryInputError(f"local novelty: needs appearance channels >= 1 and motion >= 0, got {appearance}, "
                               f"{motion}")
        if write_delay < 0 or pool_top < 1:
            raise MemoryInputError(f"local novelty: write_delay >= 0 and pool_top >= 1, got {write_delay}, {pool_top}")
        self.channels = {"appearance": int(appearance), "motion": int(motion)}
        self.mems: dict[str, PatchMemory] = {"appearance": PatchMemory(
            memory_size, appearance, read_rate, write_rate, match, top, tangent, seed, device, familiar_after,
            search=search)}
        if motion:
            # motion codes are not grouped: averaging a frame's speed codes would blur the normal spread that
            # calibrates the cue (UCSD Ped2: 89.0 pooled ungrouped, 73.6 grouped)
            # the lead: motion seen at frame t was under way at t - 1, so a new motion fades with the appearance
            # that came with it (bikes.mp4's 4th frame against an empty memory scores 14.3 without the lead, 1.4
            # with it, at motion weight 6: the stream's first 3 frames are its new scene, not 4)
            self.mems["motion"] = PatchMemory(motion_memory_size, motion, read_rate, write_rate, motion_match, top,
                                              tangent, seed, device, familiar_after, group=False, lead=MOTION_LEAD,
                                              search=search)
        self.write_delay, self.pool_top, self.motion_weight = int(write_delay), int(pool_top), float(motion_weight)
        self.map_horizon = int(map_horizon)
        self.backbone, self.device = backbone, torch.device(device)
        self.encoder = ""  # fingerprint of the encoder whose features it holds ("" until known)
        self.scales: dict[str, Scale] | None = None  # calibrated by short-term learning; None: familiar frames
        # what a reset returns to: the scales of short-term learning (the configuration's), never a peer's
        self.own_scales: dict[str, Scale] | None = None
        self._pending: dict[str, deque[torch.Tensor]] = {}
        self._turns: deque[str] = deque(maxlen=64)  # the streams of the latest frames stepped
        # per stream, the unit keys of its latest frames (a patch that continues one of them is not new)
        self._recent: dict[str, deque[dict[str, torch.Tensor]]] = {}
        # pooled raw novelty of familiar frames (all streams): what "nothing new" scores, per cue
        self.familiar: dict[str, deque[float]] = {cue: deque(maxlen=FAMILIAR_KEPT) for cue in self.mems}
        self.last_write_time: float | None = None
        self._frames_written = 0
        self.wal: str | None = None  # the generation of the write log this state goes with (wal.py)
        self.feedback_counts = {"interesting": 0, "not_interesting": 0}  # the operator's feedback (``feedback``)

    # ------------------------------------------------------------------ shape and counters
    @property
    def c(self) -> int:
        return sum(self.channels.values())

    @property
    def n(self) -> int:
        return sum(m.n for m in self.mems.values())

    @property
    def writes(self) -> int:
        """Frames written (the appearance memory's key count divided by the cells per frame)."""
        return self._frames_written

    def cubes_in_use(self) -> int:
        return sum(m.used for m in self.mems.values())

    def nbytes(self) -> int:
        return sum(m.nbytes() for m in self.mems.values())

    @property
    def read_rate(self) -> float:
        return self.mems["appearance"].read_rate

    @read_rate.setter
    def read_rate(self, v: float) -> None:
        for m in self.mems.values():
            m.read_rate = float(v)

    @property
    def write_rate(self) -> float:
        return self.mems["appearance"].write_rate

    @write_rate.setter
    def write_rate(self, v: float) -> None:
        for m in self.mems.values():
            m.write_rate = float(v)

    def search_stats(self) -> dict[str, dict]:
        """Each memory's search: its kind and, for a graph, what it indexed and searched (``GraphSearch.stats``)."""
        return {cue: m.search.stats() for cue, m in self.mems.items()}

    def use_search(self, kind: str) -> None:
        """Search each memory's cubes with ``kind`` ("exact", "graph", "auto": ``search.make_search``)."""
        for m in self.mems.values():
            m.use_search(kind)

    # ------------------------------------------------------------------ one frame
    def _keys(self, x: torch.Tensor) -> tuple[dict[str, torch.Tensor], tuple[int, int]]:
        if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[0] != self.c:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise MemoryInputError(f"features: expected ({self.c}, gh, gw) ({self.channels['appearance']} appearance + "
                               f"{self.channels['motion']} motion channels), got {shape}")
        if not bool(torch.isfinite(x).all()):
            raise MemoryInputError("features: contains NaN or infinite values")
        gh, gw = x.shape[1:]
        flat = x.to(self.device, torch.float32).reshape(self.c, -1).T  # (cells, C)
        a = self.channels["appearance"]
        keys = {"appearance": flat[:, :a]}
        if "motion" in self.mems:
            keys["motion"] = flat[:, a:]
        return keys, (gh, gw)

    def _scale(self, cue: str) -> Scale:
        """The cue's absolute scale: calibrated by short-term learning, else the memory's own familiar frames
        (the same for every stream, whatever its recent past), else the identity."""
        if self.scales is not None and cue in self.scales:
            return self.scales[cue]
        h, unit = self.familiar[cue], 1.0 - self.mems[cue].match
        return Scale(float(np.median(list(h))) if len(h) >= MIN_FAMILIAR else 0.0, unit)

    @property
    def _lag(self) -> int:
        """How many frames back continuity looks: the frames a new thing stays new (written late, then fading)."""
        return self.write_delay + max(1, math.ceil(self.mems["appearance"].familiar_after))

    def _continued(self, cue: str, k: torch.Tensor, stream: str) -> torch.Tensor | None:
        """(B,) 1 - the best cosine of each key (B, c) with the keys, at any position, of the stream's frame
        ``_lag`` frames ago; None before there is one."""
        ring = self._recent.get(stream)
        if ring is None or len(ring) < self._lag:
            return None
        u = torch.nn.functional.normalize(k, dim=1, eps=1e-8)
        return (1.0 - (u @ ring[0][cue].T).amax(1)).clamp_(0.0, 2.0)

    def _keep_recent(self, keys: dict[str, torch.Tensor], stream: str) -> None:
        ring = self._recent.pop(stream, None) or deque(maxlen=self._lag)
        ring.append({c: torch.nn.functional.normalize(k, dim=1, eps=1e-8) for c, k in keys.items()})
        self._recent[stream] = ring  # the most recent stream last
        while len(self._recent) > RECENT_STREAMS:
            self._recent.pop(next(iter(self._recent)))

    def _read(self, keys: dict[str, torch.Tensor], grid: tuple[int, int],
              stream: str = "") -> tuple[LocalStep, dict, bool]:
        """The frame's step, the readings' nearest cubes (for its write), and whether the frame is familiar
        (``FAMILIAR_SHARE`` of its appearance cells match familiar cubes)."""
        gh, gw = grid
        span = max(1, len(set(self._turns)))  # cameras taking turns: familiar_after counts frames of each
        now = torch.zeros(gh * gw, device=self.device)
        old = torch.zeros_like(now) if self.map_horizon else None
        cues, pooled, nears = {}, {}, {}
        known = False
        for cue, k in keys.items():
            mem = self.mems[cue]
            r = mem.read(k, self.map_horizon, checked=True, span=span, stream=stream, grid=grid)  # _keys checked them
            if cue == "appearance" and r.familiar is not None:
                known = float(((r.best >= mem.match) & (r.familiar >= 0.99)).float().mean()) >= FAMILIAR_SHARE
            cont = self._continued(cue, k, stream) if cue == "appearance" else None
            if cont is not None:  # a view that continues the frame familiar_after frames ago is not new now
                r.novelty = torch.minimum(r.novelty, cont)
            cues[cue] = r.novelty.reshape(gh, gw).cpu()
            pooled[cue] = top_mean(r.novelty, self.pool_top)
            nears[cue] = r.near
            weight = self.motion_weight if cue == "motion" else 1.0
            scale = self._scale(cue)
            now += weight * scale.apply(r.novelty)
            if old is not None:
                old += weight * scale.apply(r.older)
        now = bounded(now)
        nmap = (bounded(old) if old is not None else now).reshape(gh, gw).cpu()
        return LocalStep(frame_score(now, self.pool_top), nmap, cues, pooled), nears, known

    def read(self, x: torch.Tensor, stream: str = "") -> LocalStep:
        """Novelty of one frame x (C, gh, gw) against the memories, nothing written: its score, its (gh, gw)
        map and each cue's raw (gh, gw) map."""
        keys, grid = self._keys(x)
        return self._read(keys, grid)[0]

    def _remember(self, step: LocalStep, known: bool) -> None:
        if known:
            for cue, v in step.cue_scores.items():
                self.familiar[cue].append(v)

    def _write_keys(self, keys: dict[str, torch.Tensor], nears: dict | None = None, familiar: bool = False) -> None:
        for cue, k in keys.items():
            self.mems[cue].write(k, (nears or {}).get(cue), checked=True, familiar=familiar)
        self._frames_written += 1
        self.last_write_time = time.time()

    def step(self, x: torch.Tensor, stream: str = "") -> LocalStep:
        """Online (Sec. 4.3): read and score the frame x (C, gh, gw) of ``stream``, then write that stream's frame
        of ``write_delay`` frames ago (this one at 0).  Returns the frame's score and (gh, gw) maps."""
        keys, grid = self._keys(x)
        self._turns.append(stream)
        res, nears, known = self._read(keys, grid, stream)
        self._remember(res, known)
        self._keep_recent(keys, stream)
        if self.write_delay == 0:
            self._write_keys(keys, nears)  # the state the reading saw: its similarities serve the write
            return res
        q = self._pending.pop(stream, None) or deque()
        self._pending[stream] = q  # the stream stepped most recently last
        q.append(torch.cat([keys[c] for c in keys], 1))
        while len(q) > self.write_delay:
            self._write_keys(self._split(q.popleft()))
        while len(self._pending) > RECENT_STREAMS:  # the stream stepped least recently: its delayed writes now
            for flat in self._pending.pop(next(iter(self._pending))):
                self._write_keys(self._split(flat))
        return res

    def _split(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        a = self.channels["appearance"]
        return {"appearance": flat[:, :a], **({"motion": flat[:, a:]} if "motion" in self.mems else {})}

    def learn(self, x: torch.Tensor, stream: str = "") -> LocalStep:
        """Short-term learning (Sec. 4.2) of one frame x (C, gh, gw): read (its score feeds the calibration), then
        write at once, as familiar (what short-term learning is shown is uninteresting by definition)."""
        keys, grid = self._keys(x)
        res, nears, _ = self._read(keys, grid)
        self._write_keys(keys, nears, familiar=True)
        return res

    def feedback(self, x: torch.Tensor, interesting: bool, stream: str = "") -> None:
        """An operator's word on a frame's features x (C, gh, gw): not interesting, its keys are written at once (as
        ``learn`` does); interesting, the cubes nearest its keys are pinned (kept, never evicted).  Counted in
        ``feedback_counts``."""
        keys, _ = self._keys(x)
        if interesting:
            for cue, k in keys.items():
                self.mems[cue].pin(k)
        else:
            self._write_keys(keys, familiar=True)  # familiar at once, as what short-term learning is shown
        self.feedback_counts["interesting" if interesting else "not_interesting"] += 1

    def pinned(self) -> int:
        """Cubes kept by the operator's "interesting" feedback."""
        return sum(int(m.pinned.sum()) for m in self.mems.values())

    def calibrate(self, cue_scores: list[dict[str, float]]) -> dict[str, Scale]:
        """Fix each cue's scale from the pooled novelty of normal frames (read before written)."""
        if not cue_scores:
            raise MemoryInputError("calibrate: no frame scores")
        self.scales = {cue: Scale.of_normal([s[cue] for s in cue_scores]) for cue in self.mems}
        self.own_scales = dict(self.scales)
        return self.scales

    def forget_stream(self, stream: str) -> None:
        """Drop a stream's pending writes and latest frames (e.g. at the end of a clip)."""
        self._pending.pop(stream, None)
        self._recent.pop(stream, None)

    def reset(self, seed: int | None = None) -> None:
        """Empty: no cubes, no pending writes or recent frames, no familiar scores or feedback; the scales back to
        those of short-term learning (none if it did not run: what a merge brought goes too) and the encoder's
        fingerprint unknown until the next frame or merge check sets it."""
        self.scales = None if self.own_scales is None else dict(self.own_scales)
        self.encoder = ""
        for m in self.mems.values():
            m.reset(seed)
        self._pending.clear()
        self._recent.clear()
        for h in self.familiar.values():
            h.clear()
        self._frames_written = 0
        self.last_write_time = None
        self.feedback_counts = {"interesting": 0, "not_interesting": 0}

    # ------------------------------------------------------------------ what a peer learned
    def check_merge(self, other: LocalNovelty) -> None:
        """MemoryInputError (one line) unless ``other`` can be merged: same channels and backbone, and features of
        this memory's encoder (its fingerprint known: a peer's never stands in for it)."""
        for cue, m in other.mems.items():
            if cue not in self.mems or m.c != self.mems[cue].c:
                raise MemoryInputError(f"merge: the peer's {cue} memory has {m.c} channels, this one "
                                   f"{self.mems[cue].c if cue in self.mems else 'no such cue'}")
        if other.backbone and self.backbone and other.backbone != self.backbone:
            raise MemoryInputError(f"merge: the peer's memory holds backbone {other.backbone!r}, this one "
                               f"{self.backbone!r}")
        if not self.encoder:
            raise MemoryInputError("merge: refused: whose features this memory holds is not known yet (no frame of "
                                   "its encoder taken, no fingerprint configured)")
        if not other.encoder or other.encoder != self.encoder:
            raise MemoryInputError(f"merge: refused: the peer's memory holds features of encoder "
                               f"{other.encoder or 'unknown'}, this one of encoder {self.encoder or 'unknown'} "
                               "(the encoders' fingerprints must match)")

    def merge(self, other: LocalNovelty, batch: int = 256) -> dict[str, int]:
        """Write ``other``'s cubes into this memory as keys, through each cue's normal write path.

        Each cue's cubes in use go, oldest first, in batches of ``batch`` keys through
        ``PatchMemory.write``, as familiar (the peer has seen them): a patch this memory knows is
        written into its cubes by eqs. (1)-(2), a new one takes a free cube, or one freed by
        consolidation, as with its own frames.  What the peer's familiar frames scored joins this memory's
        (before its own, which are kept first when the pool is full), and a peer's calibrated scales serve a
        memory that has none: what the peer found boring reads as boring at once, on the same scale.  The frame
        count and streams stay this memory's.  Returns cue -> keys written.  ``check_merge`` first: nothing
        changes when it refuses."""
        self.check_merge(other)
        written = {}
        for cue, m in other.mems.items():
            order = m.born[:m.used].argsort(stable=True)  # oldest first: the freshest last
            keys = m.state[:m.used][order].to(self.device, torch.float32)
            for k in range(0, len(keys), batch):
                self.mems[cue].write(keys[k:k + batch], familiar=True, group=False)
            written[cue] = len(keys)
            own = list(self.familiar[cue])
            self.familiar[cue].clear()
            self.familiar[cue].extend(list(other.familiar.get(cue, ())) + own)
        if self.scales is None and other.scales is not None:
            self.scales = dict(other.scales)
        self.last_write_time = time.time()
        return written

    # ------------------------------------------------------------------ persistence
    def metadata(self) -> dict:
        return {"format": FORMAT, "channels": self.channels, "write_delay": self.write_delay,
                "map_horizon": self.map_horizon, "wal": self.wal,
                "pool_top": self.pool_top, "motion_weight": self.motion_weight, "backbone": self.backbone,
                "encoder": self.encoder,
                "writes": self._frames_written, "last_write_time": self.last_write_time,
                "feedback": dict(self.feedback_counts),
                "scales": None if self.scales is None else {k: [s.familiar, s.unit] for k, s in self.scales.items()},
                "own_scales": None if self.own_scales is None else {k: [s.familiar, s.unit]
                                                                    for k, s in self.own_scales.items()},
                "familiar": {k: [round(v, 6) for v in h] for k, h in self.familiar.items()},
                "recent": list(self._recent),
                "memories": {k: m.metadata() for k, m in self.mems.items()}}

    def to_bytes(self) -> bytes:
        """An .npz archive (no pickle): metadata, then each memory's cubes.  Pending writes are not kept."""
        buf = io.BytesIO()
        arrays = {f"{cue}.{k}": v for cue, m in self.mems.items() for k, v in m.arrays().items()}
        for j, ring in enumerate(self._recent.values()):
            for cue in self.mems:
                arrays[f"recent.{j}.{cue}"] = torch.stack([f[cue] for f in ring]).cpu().numpy()
        np.savez(buf, meta=np.frombuffer(json.dumps(self.metadata()).encode(), np.uint8), **arrays)
        return buf.getvalue()

    def save(self, path: str | Path) -> Path:
        """Write the memory atomically (temporary file, fsync, rename)."""
        return atomic_write_bytes(path, self.to_bytes())

    @classmethod
    def from_bytes(cls, data: bytes, device: str | torch.device = "cpu", what: str = "memory",
                   search: str | None = None, fit: bool = False) -> LocalNovelty:
        """A memory saved by ``to_bytes``; its cubes searched as ``search`` says (default: as when saved).
        ``fit``: room for its cubes in use only (a peer's memory, read out cube by cube by a merge), whatever the
        size its metadata claims.  Sizes are checked before anything is allocated."""
        meta, arrays = read_archive(data, what)
        try:
            if meta.get("format") != FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
            ch, mm = meta["channels"], meta["memories"]
            for cue, m in mm.items():
                _check_size(cue, m, fit)
            app = mm["appearance"]
            mot = mm.get("motion", {})
            nov = cls(int(ch["appearance"]), int(ch["motion"]), 2 if fit else int(app["n"]),
                      2 if fit else int(mot.get("n", 2)),
                      float(app["read_rate"]), float(app["write_rate"]), float(app["match"]),
                      float(mot.get("match", MOTION_MATCH)), int(app["top"]), int(meta["write_delay"]),
                      int(meta["pool_top"]), float(meta["motion_weight"]), int(meta.get("map_horizon", 0)),
                      bool(app["tangent"]), int(app["seed"]), device, str(meta.get("backbone", "")),
                      float(app.get("familiar_after", 1.0)))
            for j, name in enumerate(meta.get("recent") or []):
                frames = {cue: arrays[f"recent.{j}.{cue}"] for cue in nov.mems}
                if any(a.ndim != 3 or a.shape[2] != nov.channels[cue] or not np.isfinite(a).all()
                       for cue, a in frames.items()):
                    raise ValueError(f"recent frames of stream {name!r}: bad shape or values")
                ring = deque(maxlen=nov._lag)
                for i in range(min(len(a) for a in frames.values())):
                    ring.append({cue: torch.from_numpy(a[i].astype(np.float32)).to(nov.device)
                                 for cue, a in frames.items()})
                nov._recent[str(name)] = ring
            for cue in nov.mems:
                part = {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(cue + ".")}
                nov.mems[cue] = PatchMemory.from_parts(mm[cue], part, device, f"{what} ({cue})", search, fit)
                if cue == "motion" and "lead" not in mm[cue]:  # saved before motion had its lead
                    nov.mems[cue].lead = MOTION_LEAD
            if meta.get("scales"):
                nov.scales = {k: _checked_scale(k, a, b) for k, (a, b) in meta["scales"].items()}
            # saved before own scales were kept apart: its scales are taken as its own
            own = meta["own_scales"] if "own_scales" in meta else meta.get("scales")
            if own:
                nov.own_scales = {k: _checked_scale(k, a, b) for k, (a, b) in own.items()}
            for cue, h in (meta.get("familiar") or {}).items():
                if cue in nov.familiar:
                    h = [float(v) for v in h[-FAMILIAR_KEPT:]]
                    if not all(0.0 <= v <= MAX_NOVELTY for v in h):  # NaN fails too
                        raise ValueError(f"familiar scores of {cue} outside [0, {MAX_NOVELTY}]")
                    nov.familiar[cue].extend(h)
            nov._frames_written = int(meta.get("writes", 0))
            nov.last_write_time = meta.get("last_write_time")
            nov.wal = meta.get("wal") if isinstance(meta.get("wal"), str) else None
            nov.encoder = str(meta.get("encoder") or "")
            nov.feedback_counts.update({k: int(v) for k, v in (meta.get("feedback") or {}).items()
                                        if k in nov.feedback_counts})
        except (KeyError, TypeError, ValueError) as e:
            raise MemoryInputError(f"{what}: bad metadata ({e})") from None
        return nov
