"""Local novelty: which part of a frame is new, through patch memories of appearance and motion.

A frame arrives as one tensor (C, gh, gw) on a grid covering the whole image: the first
channels are appearance descriptors, the optional last ones motion codes (see
``services/encoder/motion.py``).  Each cue has its own ``PatchMemory``; every cell of the
grid is a key, read at any position.  Per cue, a cell's novelty is 1 - the cosine of its key
and its reading; it is put on a common scale (``(v - median) / (q99 - median)`` of the
frame scores a normal stream gives, calibrated during short-term learning, else taken from
the stream's own past frames) and the cues are summed into the frame's novelty map.  The
frame's score is the mean of the map's ``pool_top`` highest cells ("some part is new").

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
import time
import zipfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from shared.files import write_atomically

from .memory import MemoryError_
from .patches import PatchMemory

FORMAT = "ivm-local-novelty-1"
HISTORY = 500  # frame scores kept per camera and cue for the online scale
MIN_HISTORY = 50  # before this many frames of a stream, an uncalibrated cue's scale is the identity


@dataclass
class Scale:
    """A cue's scale: a cell's novelty v counts as (v - median) / (q99 - median)."""

    median: float = 0.0
    q99: float = 1.0

    def apply(self, v: torch.Tensor) -> torch.Tensor:
        # a spread of at least a quarter of the median: a stream that was quiet so far does not blow up
        return (v - self.median) / max(self.q99 - self.median, 0.25 * abs(self.median), 1e-3)

    @classmethod
    def of(cls, scores: list[float] | np.ndarray) -> Scale:
        s = np.asarray(scores, dtype=np.float64)
        return cls(float(np.median(s)), float(np.quantile(s, 0.99)))


@dataclass
class LocalStep:
    """One frame's result."""

    score: float  # mean of the map's pool_top highest cells
    map: torch.Tensor  # (gh, gw) combined novelty (on the cues' scales)
    cues: dict[str, torch.Tensor] = field(default_factory=dict)  # (gh, gw) raw 1 - cosine per cue
    cue_scores: dict[str, float] = field(default_factory=dict)  # pooled raw novelty per cue


class LocalNovelty:
    """Appearance (and motion) patch memories, delayed writes, scales and pooling."""

    def __init__(self, appearance: int, motion: int = 0, memory_size: int = 8192, motion_memory_size: int = 2048,
                 read_rate: float = 5.0, write_rate: float = 5.0, match: float = 0.9, motion_match: float = 0.95,
                 top: int = 16, write_delay: int = 0, pool_top: int = 5, motion_weight: float = 1.0,
                 map_horizon: int = 0,
                 tangent: bool = True, seed: int = 0, device: str | torch.device = "cpu", backbone: str = "") -> None:
        if appearance < 1 or motion < 0:
            raise MemoryError_(f"local novelty: needs appearance channels >= 1 and motion >= 0, got {appearance}, "
                               f"{motion}")
        if write_delay < 0 or pool_top < 1:
            raise MemoryError_(f"local novelty: write_delay >= 0 and pool_top >= 1, got {write_delay}, {pool_top}")
        self.channels = {"appearance": int(appearance), "motion": int(motion)}
        self.mems: dict[str, PatchMemory] = {"appearance": PatchMemory(
            memory_size, appearance, read_rate, write_rate, match, top, tangent, seed, device)}
        if motion:
            self.mems["motion"] = PatchMemory(motion_memory_size, motion, read_rate, write_rate, motion_match, top,
                                              tangent, seed, device)
        self.write_delay, self.pool_top, self.motion_weight = int(write_delay), int(pool_top), float(motion_weight)
        self.map_horizon = int(map_horizon)
        self.backbone, self.device = backbone, torch.device(device)
        self.encoder = ""  # fingerprint of the encoder whose features it holds ("" until known)
        self.scales: dict[str, Scale] | None = None  # calibrated; None: each stream's own past
        self._pending: dict[str, deque[torch.Tensor]] = {}
        self._history: dict[str, dict[str, deque[float]]] = {}
        self.last_write_time: float | None = None
        self._frames_written = 0
        self.wal: str | None = None  # the generation of the write log this state goes with (wal.py)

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

    # ------------------------------------------------------------------ one frame
    def _keys(self, x: torch.Tensor) -> tuple[dict[str, torch.Tensor], tuple[int, int]]:
        if not isinstance(x, torch.Tensor) or x.dim() != 3 or x.shape[0] != self.c:
            shape = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise MemoryError_(f"features: expected ({self.c}, gh, gw) ({self.channels['appearance']} appearance + "
                               f"{self.channels['motion']} motion channels), got {shape}")
        if not bool(torch.isfinite(x).all()):
            raise MemoryError_("features: contains NaN or infinite values")
        gh, gw = x.shape[1:]
        flat = x.to(self.device, torch.float32).reshape(self.c, -1).T  # (cells, C)
        a = self.channels["appearance"]
        keys = {"appearance": flat[:, :a]}
        if "motion" in self.mems:
            keys["motion"] = flat[:, a:]
        return keys, (gh, gw)

    def _pool(self, v: torch.Tensor) -> float:
        k = min(self.pool_top, v.numel())
        return float(v.reshape(-1).topk(k).values.mean())

    def _scale(self, cue: str, stream: str) -> Scale:
        if self.scales is not None and cue in self.scales:
            return self.scales[cue]
        h = self._history.get(stream, {}).get(cue)
        return Scale.of(list(h)) if h is not None and len(h) >= MIN_HISTORY else Scale()

    def _read(self, keys: dict[str, torch.Tensor], grid: tuple[int, int], stream: str) -> tuple[LocalStep, dict]:
        gh, gw = grid
        now = torch.zeros(gh * gw, device=self.device)
        old = torch.zeros_like(now) if self.map_horizon else None
        cues, pooled, nears = {}, {}, {}
        for cue, k in keys.items():
            r = self.mems[cue].read(k, self.map_horizon, checked=True)  # _keys checked them
            cues[cue] = r.novelty.reshape(gh, gw).cpu()
            pooled[cue] = self._pool(r.novelty)
            nears[cue] = r.near
            weight = self.motion_weight if cue == "motion" else 1.0
            scale = self._scale(cue, stream)
            now += weight * scale.apply(r.novelty)
            if old is not None:
                old += weight * scale.apply(r.older)
        nmap = (old if old is not None else now).reshape(gh, gw).cpu()
        return LocalStep(self._pool(now), nmap, cues, pooled), nears

    def read(self, x: torch.Tensor, stream: str = "") -> LocalStep:
        """Novelty of one frame's cells against the memories (nothing is written)."""
        keys, grid = self._keys(x)
        return self._read(keys, grid, stream)[0]

    def _remember(self, step: LocalStep, stream: str) -> None:
        hist = self._history.setdefault(stream, {})
        for cue, v in step.cue_scores.items():
            hist.setdefault(cue, deque(maxlen=HISTORY)).append(v)

    def _write_keys(self, keys: dict[str, torch.Tensor], nears: dict | None = None) -> None:
        for cue, k in keys.items():
            self.mems[cue].write(k, (nears or {}).get(cue), checked=True)
        self._frames_written += 1
        self.last_write_time = time.time()

    def step(self, x: torch.Tensor, stream: str = "") -> LocalStep:
        """Online: read and score this frame, then write the frame seen ``write_delay`` frames ago."""
        keys, grid = self._keys(x)
        res, nears = self._read(keys, grid, stream)
        self._remember(res, stream)
        if self.write_delay == 0:
            self._write_keys(keys, nears)  # the state the reading saw: its similarities serve the write
            return res
        q = self._pending.setdefault(stream, deque())
        q.append(torch.cat([keys[c] for c in keys], 1))
        while len(q) > self.write_delay:
            self._write_keys(self._split(q.popleft()))
        return res

    def _split(self, flat: torch.Tensor) -> dict[str, torch.Tensor]:
        a = self.channels["appearance"]
        return {"appearance": flat[:, :a], **({"motion": flat[:, a:]} if "motion" in self.mems else {})}

    def learn(self, x: torch.Tensor, stream: str = "") -> LocalStep:
        """Short-term learning of one frame: read (its score feeds the calibration), then write at once."""
        keys, grid = self._keys(x)
        res, nears = self._read(keys, grid, stream)
        self._write_keys(keys, nears)
        return res

    def calibrate(self, cue_scores: list[dict[str, float]]) -> dict[str, Scale]:
        """Fix each cue's scale from the pooled novelty of normal frames (read before written)."""
        if not cue_scores:
            raise MemoryError_("calibrate: no frame scores")
        self.scales = {cue: Scale.of([s[cue] for s in cue_scores]) for cue in self.mems}
        return self.scales

    def forget_stream(self, stream: str) -> None:
        """Drop a stream's pending writes and score history (e.g. at the end of a clip)."""
        self._pending.pop(stream, None)
        self._history.pop(stream, None)

    def reset(self, seed: int | None = None) -> None:
        for m in self.mems.values():
            m.reset(seed)
        self._pending.clear()
        self._history.clear()
        self._frames_written = 0
        self.last_write_time = None

    # ------------------------------------------------------------------ what a peer learned
    def check_merge(self, other: LocalNovelty) -> None:
        """MemoryError_ (one line) unless ``other`` can be merged: same channels, backbone and encoder."""
        for cue, m in other.mems.items():
            if cue not in self.mems or m.c != self.mems[cue].c:
                raise MemoryError_(f"merge: the peer's {cue} memory has {m.c} channels, this one "
                                   f"{self.mems[cue].c if cue in self.mems else 'no such cue'}")
        if other.backbone and self.backbone and other.backbone != self.backbone:
            raise MemoryError_(f"merge: the peer's memory holds backbone {other.backbone!r}, this one "
                               f"{self.backbone!r}")
        if not other.encoder or (self.encoder and other.encoder != self.encoder):
            raise MemoryError_(f"merge: refused: the peer's memory holds features of encoder "
                               f"{other.encoder or 'unknown'}, this one of encoder {self.encoder or 'unknown'} "
                               "(the encoders' fingerprints must match)")

    def merge(self, other: LocalNovelty, batch: int = 256) -> dict[str, int]:
        """Write ``other``'s cubes into this memory as keys, through each cue's normal write path.

        Each cue's cubes in use go, least recently used first, in batches of ``batch`` keys through
        ``PatchMemory.write``: a patch this memory knows is consolidated into its cubes by eqs.
        (1)-(2), a new one takes a free (or the least recently used) cube, as with its own frames.
        The frame count, scales and stream histories stay this memory's.  Returns cue -> keys
        written.  ``check_merge`` first: nothing changes when it refuses."""
        self.check_merge(other)
        written = {}
        for cue, m in other.mems.items():
            order = m.last_use[:m.used].argsort(stable=True)  # least recently used first: the freshest last
            keys = m.state[:m.used][order].to(self.device, torch.float32)
            for k in range(0, len(keys), batch):
                self.mems[cue].write(keys[k:k + batch])
            written[cue] = len(keys)
        self.encoder = self.encoder or other.encoder
        self.last_write_time = time.time()
        return written

    # ------------------------------------------------------------------ persistence
    def metadata(self) -> dict:
        return {"format": FORMAT, "channels": self.channels, "write_delay": self.write_delay,
                "map_horizon": self.map_horizon, "wal": self.wal,
                "pool_top": self.pool_top, "motion_weight": self.motion_weight, "backbone": self.backbone,
                "encoder": self.encoder,
                "writes": self._frames_written, "last_write_time": self.last_write_time,
                "scales": None if self.scales is None else {k: [s.median, s.q99] for k, s in self.scales.items()},
                "memories": {k: m.metadata() for k, m in self.mems.items()}}

    def to_bytes(self) -> bytes:
        """An .npz archive (no pickle): metadata, then each memory's cubes.  Pending writes are not kept."""
        buf = io.BytesIO()
        arrays = {f"{cue}.{k}": v for cue, m in self.mems.items() for k, v in m.arrays().items()}
        np.savez(buf, meta=np.frombuffer(json.dumps(self.metadata()).encode(), np.uint8), **arrays)
        return buf.getvalue()

    def save(self, path: str | Path) -> Path:
        """Write the memory atomically (temporary file, fsync, rename)."""
        return write_atomically(path, self.to_bytes())

    @classmethod
    def from_bytes(cls, data: bytes, device: str | torch.device = "cpu", what: str = "memory") -> LocalNovelty:
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode())
                arrays = {k: np.array(z[k]) for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as e:
            raise MemoryError_(f"{what}: not a valid ivm memory file ({type(e).__name__})") from None
        try:
            if meta.get("format") != FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
            ch, mm = meta["channels"], meta["memories"]
            app = mm["appearance"]
            mot = mm.get("motion", {})
            nov = cls(int(ch["appearance"]), int(ch["motion"]), int(app["n"]), int(mot.get("n", 1)),
                      float(app["read_rate"]), float(app["write_rate"]), float(app["match"]),
                      float(mot.get("match", 0.95)), int(app["top"]), int(meta["write_delay"]), int(meta["pool_top"]),
                      float(meta["motion_weight"]), int(meta.get("map_horizon", 0)), bool(app["tangent"]),
                      int(app["seed"]), device, str(meta.get("backbone", "")))
            for cue in nov.mems:
                part = {k.split(".", 1)[1]: v for k, v in arrays.items() if k.startswith(cue + ".")}
                nov.mems[cue] = PatchMemory.from_parts(mm[cue], part, device, f"{what} ({cue})")
            if meta.get("scales"):
                nov.scales = {k: Scale(float(a), float(b)) for k, (a, b) in meta["scales"].items()}
            nov._frames_written = int(meta.get("writes", 0))
            nov.last_write_time = meta.get("last_write_time")
            nov.wal = meta.get("wal") if isinstance(meta.get("wal"), str) else None
            nov.encoder = str(meta.get("encoder") or "")
        except (KeyError, TypeError, ValueError) as e:
            raise MemoryError_(f"{what}: bad metadata ({e})") from None
        return nov
