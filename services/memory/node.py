"""One named memory as the memory service holds it: wire bytes in, wire bytes out.

No Zenoh here (the service in ``service.py`` only moves bytes): every operation of the
service is a method that takes the request's payload and returns the reply's, or raises
``WireError`` / ``MemoryInputError`` with a one-line message, having changed nothing.

Example::

    >>> from shared.config import IvmConfig, MemorySettings
    >>> cfg = IvmConfig(preset="paper", memory_size=10)
    >>> node = MemoryNode(MemorySettings(name="m"), cfg, channels=8, feature_hw=(4, 4))
    >>> node.state().n, node.state().writes
    (10, 0)
"""

from __future__ import annotations

import collections
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from shared.config import IvmConfig, MemorySettings
from shared.seqs import Seq, judge_seq, too_far
from shared.wire import (
    Features,
    FeedbackRequest,
    MemoryReply,
    MemoryRequest,
    MemoryState,
    MergeReply,
    RatesRequest,
    RawScore,
    RecentScores,
    ResetRequest,
    Snapshot,
    StreamPositions,
    WireError,
    decode,
    encode,
    from_json,
    to_json,
)

from .build import check_fits, memory_from_bytes, open_memory
from .cubes import step_frames
from .errors import MemoryInputError
from .local import LocalNovelty
from .wal import WriteLog, new_generation


class DuplicateFrame(WireError):
    """A camera's frame that the memory has taken already (or a later one)."""


class Answer(NamedTuple):
    """The reply to one operation of ``memory/<name>/<op>``: its bytes, framed (else JSON), and a line to log."""

    payload: bytes
    framed: bool = False
    note: str = ""


def positions_file(file: Path) -> Path:
    """Beside the memory file: the last frame of each camera stream at the last snapshot."""
    return file.with_name(file.name + ".positions.json")


def read_positions(path: Path) -> dict[str, int]:
    try:
        data = json.loads(path.read_text())
        return {str(k): int(v) for k, v in data.items()} if isinstance(data, dict) else {}
    except (OSError, ValueError, TypeError):
        return {}


def write_positions(path: Path, last: dict[str, int]) -> None:
    """Atomically; an older file only makes frames replayed from the log count again (taken as the max)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(last))
    os.replace(tmp, path)


def remove_leftovers(file: Path) -> None:
    """Temporaries of saves and compactions that a crash left beside the memory file."""
    for prefix in (f".{file.name}.", f".{file.name}.wal."):
        for p in file.parent.glob(prefix + "*"):
            p.unlink(missing_ok=True)


RECENT_CAMERAS = 32  # cameras whose recent scores the memory keeps
CAMERAS_FOLLOWED = 4 * RECENT_CAMERAS  # cameras whose positions the memory keeps (``_make_room``)
RECENT_MAPS = 50  # ... the last of them with their novelty maps (a scorer started late publishes them)
FEATURE_LIMIT = 1e4  # backbone features are far below (ReLU6 <= 6, VGG pool5 ~1e2, patch descriptors <= 1)
REPLAY_BATCH = 64  # a paper memory's logged frames written at a time at a restart (its pending keys' room)
REPLAY_SHARE = 0.25  # a paper memory's replay of a logged frame against its step (0.15 measured; ``_recover``)


class MemoryNode:
    """A memory, its file, and its counters; used from one thread at a time."""

    def __init__(self, settings: MemorySettings, cfg: IvmConfig, channels: int, feature_hw: tuple[int, int],
                 backbone: str = "", encoder_fingerprint: Callable[[], str] | None = None) -> None:
        self.settings, self.cfg, self.name = settings, cfg, settings.name
        H, W = feature_hw
        self.feature_shape = (channels, H, W)
        self.max_payload = (64 << 10) + 8 * channels * H * W  # one frame's features, float64 at most, and a header
        self.backbone = backbone
        self._encoder_fp: str | None = None  # ``configured_encoder``
        self.encoder_fingerprint: Callable[[], str] | None = encoder_fingerprint
        self.file = Path(settings.file) if settings.file else None
        self.frames = self.refused = self.dropped = self.duplicates = self.reclaimed = 0
        self.last_seq: dict[str, int] = {}  # camera -> the highest frame taken (stepped or queued)
        self.taken_at: dict[str, float] = {}  # camera -> unix time its last frame was taken (this run)
        self.saved_time: float | None = None
        self.cameras: set[str] = set()
        self.log = WriteLog(self.file.with_name(self.file.name + ".wal")) if self.file else None
        if self.file:
            remove_leftovers(self.file)
        self.loaded_at = time.time()  # when the positions read from disk were taken, at the latest
        if self.file:
            self.last_seq = read_positions(positions_file(self.file))
            # taken at the latest when the log (appended with each frame) or the positions last changed
            stamps = [p.stat().st_mtime for p in (positions_file(self.file), self.log.path) if p.exists()]
            self.loaded_at = max(stamps, default=self.loaded_at)
        exists = bool(self.file and self.file.exists())
        self.memory = open_memory(cfg, self.feature_shape, backbone, self.file if exists else None)
        if exists:
            self.saved_time = self.file.stat().st_mtime
        self._saved_writes = self.memory.writes
        self._save_clock = time.monotonic()
        self.replayed = 0
        self.step_ms = 0.0  # a moving average of a frame's step: what replaying a logged frame costs
        self.recent: dict[str, collections.deque[RawScore]] = {}  # each camera's last raw scores
        self.kept: dict[str, collections.OrderedDict[int, torch.Tensor]] = {}  # camera -> seq -> features (float16)
        if self.log is not None:
            self._recover()

    # ------------------------------------------------------------------ durability (wal.py)
    def _recover(self) -> None:
        """The snapshot plus its log's records, replayed in order; then a log to append to.

        A paper memory's logged frames are replayed as writes, up to ``REPLAY_BATCH`` at a time: the
        state after one batch of writes is the state after the same writes in turn (eq. (1) composed
        exactly, to float rounding), its reads change nothing, and a batch takes one pass over the state
        (~10 ms a frame against ~65 ms for a step at n=1000 on a 2-core Xeon).  A local memory's
        writes depend on its reads, so its frames are stepped again one by one."""
        gen = self.memory.wal
        if gen:
            frames: list[tuple[Features, torch.Tensor]] = []
            for kind, payload in self.log.replay(gen):
                try:
                    if kind == b"F" and not isinstance(self.memory, LocalNovelty):
                        msg, arr = decode(payload, Features)
                        frames.append((msg, self.frames_tensor(arr, "logged frame")))
                        self.replayed += 1
                        if len(frames) >= REPLAY_BATCH:
                            self._replay_writes(frames)
                        continue
                    self._replay_writes(frames)
                    self._apply(kind, payload)
                    self.replayed += 1
                except Exception:  # noqa: BLE001 - refused when it came, refused again: nothing changed
                    pass
            self._replay_writes(frames)
        if self.log.generation != gen or not gen:  # no log of this snapshot: a snapshot that names a new one
            self._compact()
        self._saved_writes = -1 if self.replayed else self.memory.writes

    def _replay_writes(self, frames: list[tuple[Features, torch.Tensor]]) -> None:
        """Logged frames of a paper memory written as one batch (and the list emptied)."""
        if not frames:
            return
        batch = frames[:]
        frames.clear()
        step_frames(self.memory, torch.cat([t for _, t in batch]), "write", self.cfg.cube_reduce)
        self._taken([m for m, _ in batch])

    def _taken(self, msgs: list[Features]) -> None:
        """Frames written (stepped, or replayed from the log): counted, their cameras and positions noted, and the
        first ones tell whose features this memory holds."""
        if not self.memory.encoder:
            self.memory.encoder = next((m.encoder for m in msgs if m.encoder), "")
        for m in msgs:
            self.cameras.add(m.camera)
            self.last_seq[m.camera] = max(self.last_seq.get(m.camera, -1), m.seq)  # a logged frame, replayed
        self.frames += len(msgs)

    def _apply(self, kind: bytes, payload: bytes) -> None:
        if kind == b"F":
            msg, arr = decode(payload, Features)
            self.online([(msg, self.frames_tensor(arr, "logged frame"))], logged=True)
        elif kind == b"Q":
            self.request(payload, logged=True)
        elif kind == b"R":
            self.rates(payload, logged=True)
        elif kind == b"B":
            self.feedback(payload, logged=True)
        elif kind == b"M":
            peer, _, snap = payload.partition(b"\n")
            self.merge(snap, peer.decode(), logged=True)
        else:
            raise WireError(f"write log: unknown record kind {kind!r}")

    def _log(self, records: list[tuple[bytes, bytes]]) -> None:
        if self.log is not None:
            self.log.append(records)  # on disk before the operation is applied and reported

    def _compact(self) -> None:
        """Snapshot and a new, empty log, in the crash-safe order of wal.py."""
        gen = new_generation()
        write_positions(positions_file(self.file), self.last_seq)  # before the log that holds them goes
        tmp = self.log.prepare(gen)
        self.memory.wal = gen
        self.memory.save(self.file)
        self.log.switch(tmp, gen)

    # ------------------------------------------------------------------ checks
    def frames_tensor(self, arr: np.ndarray | None, what: str) -> torch.Tensor:
        """A validated (B, c, H, W) float tensor from a decoded body, else WireError."""
        if arr is None:
            raise WireError(f"{what}: carries no tensor")
        if arr.dtype.kind != "f":
            raise WireError(f"{what}: dtype {arr.dtype} is not a float type")
        a = arr[None] if arr.ndim == 3 else arr
        if a.ndim != 4 or tuple(a.shape[1:]) != self.feature_shape:
            raise WireError(f"{what}: shape {list(arr.shape)} is not {list(self.feature_shape)} "
                            f"or [B, {', '.join(map(str, self.feature_shape))}] (memory {self.name})")
        t = torch.from_numpy(np.array(a, dtype=np.float32))
        peak = float(t.abs().max()) if t.numel() else 0.0
        if not np.isfinite(peak):
            raise WireError(f"{what}: contains NaN or infinite values")
        if peak > FEATURE_LIMIT:
            raise WireError(f"{what}: values up to {peak:g}, beyond the features' range (|x| <= {FEATURE_LIMIT:g})")
        return t

    def check_features(self, msg: Features) -> None:
        if self.backbone and msg.backbone != self.backbone:
            raise WireError(f"features of camera {msg.camera}: backbone {msg.backbone!r}, "
                            f"memory {self.name} holds {self.backbone!r}")
        if msg.encoder and self.memory.encoder and msg.encoder != self.memory.encoder:
            raise WireError(f"features of camera {msg.camera}: from encoder {msg.encoder}, memory {self.name} holds "
                            f"features of encoder {self.memory.encoder} (another model or weights)")

    # ------------------------------------------------------------------ streams: no frame twice
    def take(self, msg: Features, now: float | None = None) -> None:
        """Claim a camera's frame for stepping; WireError if that frame or a later one was taken already
        (``DuplicateFrame``), or if its number jumps too far ahead (``shared/seqs.py``: refused, not adopted).

        A frame sent again (an encoder that resumed after a cut, or restarted) is never written
        twice; the encoder learns where each stream stands from ``positions``."""
        now = time.time() if now is None else now
        last = self.last_seq.get(msg.camera)
        elapsed = now - self.taken_at.get(msg.camera, self.loaded_at)
        verdict = judge_seq(last, msg.seq, elapsed)
        if verdict is Seq.OLD:
            self.duplicates += 1
            raise DuplicateFrame(f"frame {msg.seq} of camera {msg.camera}: memory {self.name} has up to frame {last} "
                            "already (a frame sent again)")
        if verdict is Seq.TOO_FAR:
            raise WireError(too_far(f"frame of camera {msg.camera} (memory {self.name})", msg.seq, last, elapsed))
        if verdict is Seq.FIRST:
            self._make_room()
        self.last_seq[msg.camera] = msg.seq
        self.taken_at[msg.camera] = now

    def _make_room(self) -> None:
        """Room to follow one more camera: beyond ``CAMERAS_FOLLOWED``, the one heard from least recently (one not
        heard from this run first) is forgotten, its position, kept frames and recent scores.  A frame of it sent
        again later could then be written twice; refusing new cameras instead would let a flood of names
        silence a real one."""
        while len(self.last_seq) >= CAMERAS_FOLLOWED:
            gone = min(self.last_seq, key=lambda c: self.taken_at.get(c, 0.0))
            for held in (self.last_seq, self.taken_at, self.kept, self.recent):
                held.pop(gone, None)
            self.cameras.discard(gone)
            self.reclaimed += 1

    def positions(self) -> StreamPositions:
        return StreamPositions(memory=self.name, last=dict(self.last_seq))

    # ------------------------------------------------------------------ the online path
    def online(self, batch: list[tuple[Features, torch.Tensor]], logged: bool = False) -> list[RawScore]:
        """Online step (read, score, write) of frames from several cameras in one pass."""
        if not logged:
            self._log([(b"F", encode(m, t.numpy())) for m, t in batch])
        t0 = time.perf_counter()
        x = torch.cat([t for _, t in batch])
        res = step_frames(self.memory, x, "step", self.cfg.cube_reduce, [m.camera for m, _ in batch])
        ms = (time.perf_counter() - t0) * 1e3
        per = ms / len(batch)
        self.step_ms = per if not self.step_ms else 0.9 * self.step_ms + 0.1 * per
        self._taken([m for m, _ in batch])
        local = isinstance(self.memory, LocalNovelty)
        out = []
        for k, ((msg, _), score, cubes) in enumerate(zip(batch, res.scores, res.cubes, strict=True)):
            nmap = [[round(v, 4) for v in row] for row in res.novelty[k].tolist()] if local else None
            out.append(RawScore(camera=msg.camera, seq=msg.seq, capture_time=msg.capture_time, memory=self.name,
                                raw=score, cubes=[float(v) for v in cubes], writes=self.memory.writes,
                                step_ms=round(ms, 3), map=nmap))
            self._keep_recent(out[-1])
            self._keep_features(msg.camera, msg.seq, x[k])
        return out

    def _keep_features(self, camera: str, seq: int, x: torch.Tensor) -> None:
        """A frame's features (C, H, W), kept (float16, the last ``feedback_frames`` per camera) for feedback."""
        n = self.settings.feedback_frames
        if not n or not isinstance(self.memory, LocalNovelty):
            return
        ring = self.kept.get(camera)
        if ring is None:
            if len(self.kept) >= RECENT_CAMERAS:
                self.kept.pop(next(iter(self.kept)))
            ring = self.kept[camera] = collections.OrderedDict()
        ring[seq] = x.to(torch.float16)
        while len(ring) > n:
            ring.popitem(last=False)

    def feedback(self, data: bytes, logged: bool = False) -> MemoryState:
        """The operator's word on a kept frame: not interesting (learned: written at once) or interesting (its
        patches kept); logged with the frame's features, so a restart replays it."""
        if not isinstance(self.memory, LocalNovelty):
            raise WireError(f"feedback: memory {self.name} is a whole-frame (paper preset) memory; only the local "
                            "preset's patch memories take feedback")
        if logged:
            msg, arr = decode(data, FeedbackRequest)
            x = self.frames_tensor(arr, "logged feedback")[0]
        else:
            msg = from_json(data, FeedbackRequest)
            ring = self.kept.get(msg.camera, {})
            if msg.seq not in ring:
                have = f"frames {min(ring)}..{max(ring)}" if ring else "no frame"
                raise WireError(f"feedback: frame {msg.seq} of camera {msg.camera!r} is not kept (memory {self.name} "
                                f"keeps the last {self.settings.feedback_frames} frames of each camera; it has {have})")
            x = ring[msg.seq].to(torch.float32)
            self._log([(b"B", encode(msg, x[None].numpy()))])
        self.memory.feedback(x, msg.interesting, msg.camera)
        return self.state()

    def _keep_recent(self, raw: RawScore) -> None:
        q = self.recent.get(raw.camera)
        if q is None:
            if len(self.recent) >= RECENT_CAMERAS:
                self.recent.pop(next(iter(self.recent)))  # the camera heard of longest ago
            q = self.recent[raw.camera] = collections.deque(maxlen=self.cfg.window)
        q.append(raw)
        if len(q) > RECENT_MAPS:  # the older ones without their maps: a window of maps is large
            q[-RECENT_MAPS - 1] = q[-RECENT_MAPS - 1].model_copy(update={"map": None})

    def recent_scores(self) -> RecentScores:
        """The last ``window`` raw scores of each camera (what a restarted scorer needs)."""
        return RecentScores(memory=self.name, scores=[r for q in list(self.recent.values()) for r in list(q)])

    # ------------------------------------------------------------------ queries
    def request(self, data: bytes, logged: bool = False) -> bytes:
        """read | write | step | learn on framed frames; replies framed with the readings."""
        msg, arr = decode(data, MemoryRequest)
        x = self.frames_tensor(arr, f"{msg.op} request")
        if msg.backbone and self.backbone and msg.backbone != self.backbone:
            raise WireError(f"{msg.op} request: backbone {msg.backbone!r}, memory {self.name} holds {self.backbone!r}")
        if msg.op != "read" and not logged:
            self._log([(b"Q", bytes(data))])
        t0 = time.perf_counter()
        res = step_frames(self.memory, x, msg.op, self.cfg.cube_reduce)
        if msg.op == "step":
            self.frames += x.shape[0]
        reply = MemoryReply(op=msg.op, memory=self.name, scores=res.scores,
                            cubes=[[float(v) for v in row] for row in res.cubes], writes=self.memory.writes,
                            step_ms=round((time.perf_counter() - t0) * 1e3, 3))
        return encode(reply, None if res.reading is None else res.reading.numpy())

    def state(self) -> MemoryState:
        m = self.memory
        if isinstance(m, LocalNovelty):  # patch memories: cubes of c x 1 x 1
            h = w = 1
            dtype = "float32"
        else:
            h, w, dtype = m.h, m.w, str(m.dtype).removeprefix("torch.")
        return MemoryState(name=self.name, n=m.n, c=m.c, h=h, w=w, dtype=dtype,
                           device=str(m.device), read_rate=m.read_rate, write_rate=m.write_rate, writes=m.writes,
                           last_write_time=m.last_write_time, backbone=m.backbone, encoder=m.encoder,
                           cubes_in_use=m.cubes_in_use(),
                           nbytes=m.nbytes(), cameras=sorted(self.cameras), frames=self.frames,
                           refused=self.refused, dropped=self.dropped, duplicates=self.duplicates,
                           reclaimed=self.reclaimed,
                           file=str(self.file) if self.file else None, saved_time=self.saved_time,
                           unsaved=bool(self.file) and self.dirty,
                           feedback=dict(getattr(m, "feedback_counts", {})),
                           pinned=m.pinned() if isinstance(m, LocalNovelty) else 0)

    def snapshot(self) -> bytes:
        return encode(Snapshot(memory=self.name, writes=self.memory.writes), self.memory.to_bytes())

    def restore(self, data: bytes) -> MemoryState:
        """Replace the memory by a snapshot (checked first: a bad one changes nothing)."""
        _, body = decode(data, Snapshot)
        if body is None:
            raise WireError("restore: the snapshot carries no memory")
        mem = memory_from_bytes(body.tobytes(), self.cfg, "restore snapshot")
        check_fits(mem, self.feature_shape, self.backbone, "restore snapshot")
        self.check_same_kind(mem, "restore snapshot")
        self.memory = mem
        self._saved_writes = -1
        if self.log is not None:
            self._compact()  # the restored state is the snapshot from now on
            self._saved_writes = mem.writes
        return self.state()

    def check_same_kind(self, mem, what: str) -> None:
        """MemoryInputError unless ``mem`` is a memory of the settings' kind and size (and of this backbone)."""
        cur = self.memory
        if type(mem) is not type(cur):
            raise MemoryInputError(f"{what}: a {type(mem).__name__}, this memory is a {type(cur).__name__} (mode "
                               f"{self.cfg.mode})")
        if isinstance(cur, LocalNovelty):
            got = {k: (m.n, m.c) for k, m in mem.mems.items()}
            want = {k: (m.n, m.c) for k, m in cur.mems.items()}
        else:
            got, want = mem.shape, cur.shape
        if got != want:
            raise MemoryInputError(f"{what}: holds {got}, the settings give {want}")
        if self.backbone and mem.backbone != self.backbone:
            raise MemoryInputError(f"{what}: written with backbone {mem.backbone!r}, this memory "
                                   f"takes {self.backbone!r}")

    def merge(self, data: bytes, peer: str, logged: bool = False) -> MergeReply:
        """Merge a peer's snapshot (framed Snapshot bytes) into this memory (``LocalNovelty.merge``), logged first.

        Checked before anything is logged or changed: a local-preset memory of the same channels,
        backbone and encoder fingerprint, else one line (MemoryInputError / WireError)."""
        _, body = decode(data, Snapshot)
        if body is None:
            raise WireError(f"merge: the snapshot of {peer} carries no memory")
        if not isinstance(self.memory, LocalNovelty):
            raise MemoryInputError(f"merge: memory {self.name} is a whole-frame memory (--preset "
                                   f"paper); merging is for "
                               "the local preset's patch memories")
        # a peer's memory is only read out cube by cube: no index for it, and room for its cubes in use only
        other = memory_from_bytes(body.tobytes(), self.cfg, f"merge: the memory of {peer}", search="exact", fit=True)
        if not isinstance(other, LocalNovelty):
            raise MemoryInputError(f"merge: the memory of {peer} is not a patch memory (local preset)")
        if not self.memory.encoder:  # fresh, or reset: the configured encoder's, never the peer's
            # a merge replayed from this memory's own log was checked when it was logged
            self.memory.encoder = other.encoder if logged else self.configured_encoder()
        self.memory.check_merge(other)
        if not logged:
            self._log([(b"M", peer.encode() + b"\n" + bytes(data))])
        cubes = self.memory.merge(other)
        self._saved_writes = -1
        return MergeReply(memory=self.name, peer=peer, cubes=cubes, snapshot_bytes=len(data), state=self.state())

    def configured_encoder(self) -> str:
        """The fingerprint of the encoder the settings name, from ``encoder_fingerprint`` (given by whoever starts the
        memory: the services do not import each other), computed once; so that a memory that has taken no frame yet
        still knows whose features it may merge."""
        if self._encoder_fp is None:
            if self.encoder_fingerprint is None:
                raise MemoryInputError(f"merge: refused: memory {self.name} has taken no frame yet and was not told "
                                       "its encoder's fingerprint")
            try:
                self._encoder_fp = str(self.encoder_fingerprint())
            except (OSError, ValueError, RuntimeError, KeyError) as e:
                raise MemoryInputError(f"merge: cannot tell this memory's encoder from the settings "
                                       f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
        return self._encoder_fp

    def reset(self, data: bytes) -> MemoryState:
        req = from_json(data, ResetRequest) if data else ResetRequest()
        self.memory.reset(req.seed)
        self.frames = 0
        self._saved_writes = -1
        if self.log is not None:
            self._compact()
            self._saved_writes = self.memory.writes
        return self.state()

    def rates(self, data: bytes, logged: bool = False) -> MemoryState:
        req = from_json(data, RatesRequest) if data else RatesRequest()
        if not logged:
            self._log([(b"R", bytes(data))])
        if req.read_rate is not None:
            self.memory.read_rate = req.read_rate
        if req.write_rate is not None:
            self.memory.write_rate = req.write_rate
        return self.state()

    # ------------------------------------------------------------------ persistence
    @property
    def dirty(self) -> bool:
        return self.memory.writes != self._saved_writes

    def replay_estimate(self) -> float:
        """Seconds that replaying the log as it stands would take at a restart (from the measured step)."""
        if self.log is None:
            return 0.0
        share = 1.0 if isinstance(self.memory, LocalNovelty) else REPLAY_SHARE
        return self.log.records * self.step_ms * share / 1e3

    def save_if_due(self, force: bool = False) -> bool:
        """Save atomically when changed and ``save_every`` seconds passed, or before replaying the log would
        take longer than ``replay_budget`` seconds (a restart stays short whatever came), or when ``force``."""
        if not self.file or not self.dirty:
            return False
        due = (time.monotonic() - self._save_clock >= self.settings.save_every
               or self.replay_estimate() > self.settings.replay_budget)
        if not force and not due:
            return False
        self._compact()
        self.saved_time, self._saved_writes, self._save_clock = time.time(), self.memory.writes, time.monotonic()
        return True


# ---------------------------------------------------------------------- the operations, one handler each
def _frames(node: MemoryNode, data: bytes, extra: object) -> Answer:
    return Answer(node.request(data), framed=True)


def _restore(node: MemoryNode, data: bytes, extra: object) -> Answer:
    st = node.restore(data)
    return Answer(to_json(st), note=f"memory {node.name} restored from a snapshot ({st.writes} writes)")


def _reset(node: MemoryNode, data: bytes, extra: object) -> Answer:
    return Answer(to_json(node.reset(data)), note=f"memory {node.name} reset")


def _feedback(node: MemoryNode, data: bytes, extra: object) -> Answer:
    st = node.feedback(data)
    return Answer(to_json(st), note=f"memory {node.name} took the operator's feedback (now {st.feedback}, "
                                    f"{st.pinned} cubes kept)")


def _merge(node: MemoryNode, data: bytes, extra: object) -> Answer:
    """``extra``: (the peer, its snapshot's bytes), fetched by the service off the worker's thread."""
    if not (isinstance(extra, tuple) and len(extra) == 2):
        raise MemoryInputError("merge: no peer snapshot was fetched for this request")
    peer, snap = extra
    reply = node.merge(snap, peer)
    return Answer(to_json(reply), note=f"memory {node.name}: merged {peer}'s memory ({reply.snapshot_bytes} bytes; "
                                       f"keys written {', '.join(f'{c} {k}' for c, k in reply.cubes.items())})")


def _rates(node: MemoryNode, data: bytes, extra: object) -> Answer:
    st = node.rates(data)
    return Answer(to_json(st), note=f"memory {node.name} rates now {st.read_rate}/{st.write_rate}")


OPERATIONS: dict[str, Callable[[MemoryNode, bytes, object], Answer]] = {
    "read": _frames, "write": _frames, "step": _frames, "learn": _frames,
    "state": lambda node, data, extra: Answer(to_json(node.state())),
    "recent": lambda node, data, extra: Answer(to_json(node.recent_scores())),
    "snapshot": lambda node, data, extra: Answer(node.snapshot(), framed=True),
    "restore": _restore, "reset": _reset, "feedback": _feedback, "merge": _merge, "rates": _rates,
}
"""The operations a memory's worker answers (``last``, the streams' positions, is answered by the service at once)."""


def answer(node: MemoryNode, op: str, data: bytes, extra: object = None) -> Answer:
    """The reply to operation ``op`` on ``node`` with the request's payload ``data``; MemoryInputError for an
    operation that is not one (WireError / MemoryInputError from the handler: nothing changed)."""
    handler = OPERATIONS.get(op)
    if handler is None:
        raise MemoryInputError(f"unknown memory operation {op!r} (one of {', '.join(OPERATIONS)}, last)")
    return handler(node, data, extra)
