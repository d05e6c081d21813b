"""What the ROS 2 bridge publishes for each camera, as CDR messages (pure: no Zenoh).

* ``<ns>/<camera>/score``, ``std_msgs/msg/Float32``: every frame scored, its smoothed score;
* ``<ns>/<camera>/event``, ``std_msgs/msg/String``: each interesting frame, JSON
  {camera, seq, stamp, score, rank};
* ``<ns>/<camera>/heatmap/compressed``, ``sensor_msgs/msg/CompressedImage``: frames with a novelty
  map (local preset) and a preview from the encoder (``web.preview_fps``, 5 a second by default),
  the map over the frame as JPEG, header stamp = the frame's capture time.

``<ns>`` is ``/ivm`` by default; a camera name is made a valid ROS name (``front-left`` -> ``front_left``).
"""

from __future__ import annotations

import json
import re
from collections import OrderedDict
from dataclasses import dataclass

from shared import rmw
from shared.config import Ros2Settings
from shared.overlay import compose
from shared.wire import Event, Score

FRAMES_KEPT = 64  # frames kept per camera, waiting for their scores
MAX_CAMERAS = 64  # cameras whose frames are kept (a publisher inventing names must not grow memory)
MAX_PREVIEW = 4 << 20  # a preview JPEG (320 px wide by default) is tens of kB


def ros_name(camera: str) -> str:
    """A camera name as one ROS name part: letters, digits and '_', not starting with a digit."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", camera)
    return name if name[:1].isalpha() or name[:1] == "_" else f"c{name}"


@dataclass(frozen=True)
class RosMessage:
    topic: str
    msgtype: str
    payload: bytes


class Bridge:
    """Turns Score, Event and frames into ROS 2 messages; keeps each camera's last frames for the heat maps."""

    def __init__(self, settings: Ros2Settings) -> None:
        self.settings = settings
        self.frames: dict[str, OrderedDict[int, bytes]] = {}

    def topic(self, camera: str, what: str) -> str:
        """The ROS topic of a camera's ``score``, ``event`` or ``heatmap``."""
        base = f"{self.settings.namespace.rstrip('/')}/{ros_name(camera)}"
        return f"{base}/heatmap/compressed" if what == "heatmap" else f"{base}/{what}"

    def topics(self, camera: str) -> list[tuple[str, str]]:
        """(topic, msgtype) of what is published for a camera."""
        out = [(self.topic(camera, "score"), rmw.FLOAT32), (self.topic(camera, "event"), rmw.STRING)]
        if self.settings.heatmap:
            out.append((self.topic(camera, "heatmap"), rmw.COMPRESSED))
        return out

    def frame(self, camera: str, seq: int, jpeg: bytes) -> None:
        """The encoder's preview (JPEG) of a frame, its heat map drawn when its score comes; ValueError if too
        large or beyond ``MAX_CAMERAS`` cameras."""
        if len(jpeg) > MAX_PREVIEW:
            raise ValueError(f"preview of {len(jpeg)} bytes: more than {MAX_PREVIEW}")
        if camera not in self.frames and len(self.frames) >= MAX_CAMERAS:
            raise ValueError(f"camera {camera!r}: frames of {MAX_CAMERAS} cameras are kept already")
        kept = self.frames.setdefault(camera, OrderedDict())
        kept[seq] = jpeg
        while len(kept) > FRAMES_KEPT:
            kept.popitem(last=False)

    def score(self, s: Score) -> list[RosMessage]:
        """The score message, and the heat map when the frame and its map are there."""
        out = [RosMessage(self.topic(s.camera, "score"), rmw.FLOAT32, rmw.float32_msg(s.score))]
        frames = self.frames.get(s.camera, {})
        image = frames.pop(s.seq, None) if self.settings.heatmap else None
        for old in [k for k in frames if k < s.seq]:
            del frames[old]
        if image is not None and s.map is not None:  # ivm web's overlay: the same picture as its page
            out.append(RosMessage(self.topic(s.camera, "heatmap"), rmw.COMPRESSED,
                                  rmw.compressed_msg(compose(image, s.map), s.capture_time, ros_name(s.camera))))
        return out

    def event(self, e: Event) -> RosMessage:
        body = json.dumps({"camera": e.camera, "seq": e.seq, "stamp": e.capture_time, "score": e.score,
                           "rank": e.rank})
        return RosMessage(self.topic(e.camera, "event"), rmw.STRING, rmw.string_msg(body))
