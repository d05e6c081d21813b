"""``ivm run ... --mcap FILE``: the run recorded as one MCAP file for Foxglove (the channels of ``channels.py``).

The frames are taken before they are resized for the encoder (so the recording keeps their
aspect ratio), at most ``foxglove.frame_width`` wide.  Capture times: a bag's or a ROS 2
topic's header stamps; a video file's own clock (its frame rate) from the run's start; else the
time each frame was read.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import foxglove
import numpy as np

from services.encoder.sources import jpeg_preview, resize

from .channels import Recorder, open_mcap

CAMERA = "run"  # the camera name of a one-process run's channels


class RecordingSource:
    """A frame source whose frames are kept as JPEGs (with their capture time) before being resized for the model."""

    def __init__(self, src, size: int, width: int) -> None:
        self.src, self.size, self.width, self.spec = src, size, width, src.spec
        self.kept: dict[int, tuple[bytes, int, int, float]] = {}  # index -> (jpeg, width, height, stamp)
        self.t0 = time.time()
        self.fps = 0.0
        if getattr(src, "kind", "") == "video":
            cap = cv2.VideoCapture(str(src.spec))
            self.fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            cap.release()

    def __len__(self) -> int:
        return len(self.src)

    @property
    def stamps(self):
        return self.src.stamps

    @property
    def errors(self):
        return self.src.errors

    def stamp(self, index: int) -> float:
        if index in self.src.stamps:
            return float(self.src.stamps[index][0])
        if self.fps > 0:
            return self.t0 + index / self.fps
        return time.time()

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for i, frame in self.src:
            jpeg, w, h = jpeg_preview(frame, self.width, quality=85)
            self.kept[i] = (jpeg, w, h, self.stamp(i))
            yield i, resize(frame, self.size)


def memory_state(memory, name: str = CAMERA) -> dict:
    """What a one-process run's memory reports (the fields of the services' MemoryState it has)."""
    return {"name": name, "n": int(memory.n), "writes": int(memory.writes), "cubes_in_use": int(memory.cubes_in_use()),
            "read_rate": float(memory.read_rate), "write_rate": float(memory.write_rate),
            "backbone": str(memory.backbone)}


class RunRecording:
    """An MCAP file being written for one run; ``close`` finishes it (or it is removed if the run failed)."""

    def __init__(self, path: str | Path, map_range: tuple[float, float]) -> None:
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")  # the file appears only once complete
        self.context = foxglove.Context()
        self.writer = open_mcap(self.part, self.context)
        self.recorder = Recorder(self.context, map_range)
        self.frames, self.last_stamp = 0, 0.0
        self.start: dict | None = None

    def begin(self, memory) -> None:
        """The memory's state before the run (logged at the first frame's capture time)."""
        self.start = memory_state(memory)

    def end(self, memory) -> None:
        """The memory's state after the run (at the last frame's capture time)."""
        self.recorder.memory(memory_state(memory), "end", self.last_stamp)

    def result(self, source: RecordingSource, f, window: int) -> None:
        """One scored frame (``pipeline.FrameResult``): its frame, score, novelty picture and event."""
        jpeg, w, h, stamp = source.kept.pop(f.index)
        for old in [k for k in source.kept if k < f.index]:
            del source.kept[old]  # frames the run skipped
        r = self.recorder
        if self.start is not None:
            r.memory(self.start, "start", stamp)
            self.start = None
        r.frame(CAMERA, f.index, stamp, jpeg, w, h)
        r.score(CAMERA, f.index, stamp, f.score, f.raw, f.rank, window, f.interesting, f.novelty)
        if f.interesting:
            r.event(CAMERA, f.index, stamp, f.score, f.rank)
        self.frames, self.last_stamp = self.frames + 1, max(self.last_stamp, stamp)

    def close(self, ok: bool = True) -> None:
        self.writer.close()
        if ok:
            self.part.replace(self.path)
        else:
            self.part.unlink(missing_ok=True)
