"""ivm's results as Foxglove channels (pure: the foxglove SDK's channels in one Context, no Zenoh).

Per camera ``<cam>`` (every message stamped with the frame's capture time, as its log time and,
for images, its ``timestamp``):

* ``/ivm/<cam>/image``: ``foxglove.CompressedImage`` (protobuf), the frame as JPEG;
* ``/ivm/<cam>/novelty``: ``foxglove.CompressedImage``, the novelty map as a picture of the frame's
  size (JET on the fixed range ``web.map_range``: familiar is dark blue, never red), aligned to it;
* ``/ivm/<cam>/score``: JSON ``ivm.Score`` {seq, score, raw, rank, window, interesting, decision,
  latency_ms}: ``decision`` is the online decision as 0/1, for Foxglove's plot;
* ``/ivm/<cam>/event``: JSON ``ivm.Event`` {seq, score, rank, stamp} per interesting frame;

and ``/ivm/memory/<name>/state``: JSON ``ivm.MemoryState`` (the memory's state, ``phase`` start,
poll or end).  Where the sinks are (an MCAP file, a WebSocket server, or both) is the caller's
``Context``.  A frame and its score may come in either order (the services' previews come
first): the novelty picture is made when both are there, from the bounded memory of each.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import foxglove
from foxglove.channels import CompressedImageChannel
from foxglove.messages import CompressedImage, Timestamp

from shared.overlay import MAP_RANGE, colorize, encode_jpeg

PREFIX = "/ivm"
KEPT = 32  # frames (sizes) and maps kept per camera waiting for their other half
MAX_CAMERAS = 64  # a publisher inventing camera names must not grow the channels without bound

SCORE_SCHEMA = {
    "title": "ivm.Score", "type": "object",
    "properties": {
        "seq": {"type": "integer", "description": "frame number of the camera"},
        "score": {"type": "number", "description": "interestingness (smoothed)"},
        "raw": {"type": "number", "description": "the memory's raw score"},
        "rank": {"type": "integer", "description": "rank in the sliding window (1: most interesting)"},
        "window": {"type": "integer", "description": "frames in the window"},
        "interesting": {"type": "boolean", "description": "the online decision"},
        "decision": {"type": "integer", "description": "the online decision, 0 or 1 (for plots)"},
        "latency_ms": {"type": "number", "description": "capture to score"},
    },
}
EVENT_SCHEMA = {
    "title": "ivm.Event", "type": "object",
    "properties": {"seq": {"type": "integer"}, "score": {"type": "number"}, "rank": {"type": "integer"},
                   "stamp": {"type": "number", "description": "capture time, unix seconds"}},
}
STATE_SCHEMA = {
    "title": "ivm.MemoryState", "type": "object",
    "properties": {"phase": {"type": "string", "enum": ["start", "poll", "end"]}, "name": {"type": "string"},
                   "n": {"type": "integer"}, "writes": {"type": "integer"}, "cubes_in_use": {"type": "integer"},
                   "frames": {"type": "integer"}},
}


def open_mcap(part: Path, context: foxglove.Context) -> foxglove.MCAPWriter:
    """An MCAP writer on ``part`` (its folder made); ValueError in one line if it cannot be written."""
    try:
        part.parent.mkdir(parents=True, exist_ok=True)
        return foxglove.open_mcap(str(part), allow_overwrite=True, context=context)
    except Exception as e:  # noqa: BLE001 - OSError, or the SDK's own error
        raise ValueError(f"--mcap {part.with_suffix('')}: cannot be written ({getattr(e, 'strerror', None) or e})") \
            from None


def json_schema(schema: dict) -> foxglove.Schema:
    return foxglove.Schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())


def ns(stamp: float) -> int:
    """Unix seconds as integer nanoseconds (0 for an unset stamp)."""
    return max(0, round(stamp * 1e9))


def timestamp(stamp: float) -> Timestamp:
    t = ns(stamp)
    return Timestamp(sec=t // 10**9, nsec=t % 10**9)


@dataclass
class CameraChannels:
    image: CompressedImageChannel
    novelty: CompressedImageChannel
    score: foxglove.Channel
    event: foxglove.Channel
    sizes: OrderedDict  # seq -> (width, height, stamp) of frames logged
    maps: OrderedDict  # seq -> (map, stamp) of scores logged
    newest: int = -1  # the newest frame logged


class Recorder:
    """Logs frames, scores, maps, events and memory states to the Foxglove channels of a Context."""

    def __init__(self, context: foxglove.Context, map_range: tuple[float, float] = MAP_RANGE) -> None:
        self.context, self.map_range = context, tuple(map_range)
        self.cameras: dict[str, CameraChannels] = {}
        self.memories: dict[str, foxglove.Channel] = {}
        self.counts = {"image": 0, "novelty": 0, "score": 0, "event": 0, "state": 0, "stale": 0}

    @staticmethod
    def topics(camera: str) -> list[str]:
        """A camera's topics: image, novelty, score, event."""
        return [f"{PREFIX}/{camera}/{what}" for what in ("image", "novelty", "score", "event")]

    def camera(self, name: str) -> CameraChannels:
        """A camera's channels, advertised on first use; ValueError beyond ``MAX_CAMERAS`` cameras."""
        if name not in self.cameras:
            if len(self.cameras) >= MAX_CAMERAS:
                raise ValueError(f"camera {name!r}: {MAX_CAMERAS} cameras have channels already")
            img, nov, score, event = self.topics(name)
            ctx = self.context
            self.cameras[name] = CameraChannels(
                CompressedImageChannel(img, context=ctx), CompressedImageChannel(nov, context=ctx),
                foxglove.Channel(score, schema=json_schema(SCORE_SCHEMA), message_encoding="json", context=ctx),
                foxglove.Channel(event, schema=json_schema(EVENT_SCHEMA), message_encoding="json", context=ctx),
                OrderedDict(), OrderedDict())
        return self.cameras[name]

    def frame(self, camera: str, seq: int, stamp: float, jpeg: bytes, width: int, height: int) -> None:
        """A frame (JPEG of ``width`` x ``height``); its novelty picture too if its map came first.  A frame older
        than the newest logged (an event's own picture, sent once its score rose) is left out: the image topic stays
        in time order, and a live panel does not step back."""
        ch = self.camera(camera)
        if seq <= ch.newest:
            self.counts["stale"] += 1
            return
        ch.newest = seq
        ch.image.log(CompressedImage(timestamp=timestamp(stamp), frame_id=camera, data=jpeg, format="jpeg"),
                     log_time=ns(stamp))
        self.counts["image"] += 1
        got = ch.maps.pop(seq, None)
        if got is not None:
            self._novelty(ch, camera, got[0], width, height, stamp)
        else:
            _keep(ch.sizes, seq, (width, height, stamp))

    def score(self, camera: str, seq: int, stamp: float, score: float, raw: float, rank: int, window: int,
              interesting: bool, nmap: Any = None, latency_ms: float | None = None) -> None:
        """A frame's score and online decision; its novelty picture too if its frame came first."""
        ch = self.camera(camera)
        body = {"seq": seq, "score": float(score), "raw": float(raw), "rank": int(rank), "window": int(window),
                "interesting": bool(interesting), "decision": int(bool(interesting))}
        if latency_ms is not None:
            body["latency_ms"] = float(latency_ms)
        ch.score.log(body, log_time=ns(stamp))
        self.counts["score"] += 1
        if nmap is None:
            return
        size = ch.sizes.pop(seq, None)
        if size is not None:
            self._novelty(ch, camera, nmap, size[0], size[1], stamp)
        else:
            _keep(ch.maps, seq, (nmap, stamp))

    def event(self, camera: str, seq: int, stamp: float, score: float, rank: int) -> None:
        self.camera(camera).event.log({"seq": seq, "score": float(score), "rank": int(rank), "stamp": stamp},
                                      log_time=ns(stamp))
        self.counts["event"] += 1

    def memory(self, state: dict, phase: str, stamp: float) -> None:
        """A memory's state (``phase``: start, poll or end) on ``/ivm/memory/<name>/state``."""
        name = str(state.get("name", "memory"))
        if name not in self.memories:
            if len(self.memories) >= MAX_CAMERAS:
                return
            self.memories[name] = foxglove.Channel(f"{PREFIX}/memory/{name}/state", schema=json_schema(STATE_SCHEMA),
                                                   message_encoding="json", context=self.context)
        self.memories[name].log({"phase": phase, **state}, log_time=ns(stamp))
        self.counts["state"] += 1

    def _novelty(self, ch: CameraChannels, camera: str, nmap: Any, width: int, height: int, stamp: float) -> None:
        jpeg = encode_jpeg(colorize(nmap, width, height, self.map_range))
        ch.novelty.log(CompressedImage(timestamp=timestamp(stamp), frame_id=camera, data=jpeg, format="jpeg"),
                       log_time=ns(stamp))
        self.counts["novelty"] += 1


def _keep(d: OrderedDict, key: int, value: Any) -> None:
    d[key] = value
    while len(d) > KEPT:
        d.popitem(last=False)
