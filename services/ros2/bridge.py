"""What the ROS 2 bridge publishes for each camera, as CDR messages (pure: no Zenoh).

* ``<ns>/<camera>/score``, ``std_msgs/msg/Float32``: every frame scored, its smoothed score;
* ``<ns>/<camera>/event``, ``std_msgs/msg/String``: each interesting frame, JSON
  {camera, seq, stamp, score, rank};
* ``<ns>/<camera>/heatmap/compressed``, ``sensor_msgs/msg/CompressedImage``: frames with a novelty
  map (local preset), the map over the frame as JPEG, header stamp = the frame's capture time.

``<ns>`` is ``/ivm`` by default; a camera name is made a valid ROS name (``front-left`` -> ``front_left``).
"""

from __future__ import annotations

import json
import re
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from shared import ros2
from shared.config import Ros2Settings
from shared.wire import Event, Score

FRAMES_KEPT = 64  # frames kept per camera, waiting for their scores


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

    def __init__(self, settings: Ros2Settings, paper: bool = False) -> None:
        self.settings, self.vmax = settings, (1.0 if paper else None)
        self.frames: dict[str, OrderedDict[int, np.ndarray]] = {}

    def topics(self, camera: str) -> list[tuple[str, str]]:
        """(topic, msgtype) of what is published for a camera."""
        base = f"{self.settings.namespace.rstrip('/')}/{ros_name(camera)}"
        out = [(f"{base}/score", ros2.FLOAT32), (f"{base}/event", ros2.STRING)]
        if self.settings.heatmap:
            out.append((f"{base}/heatmap/compressed", ros2.COMPRESSED))
        return out

    def frame(self, camera: str, seq: int, image: np.ndarray) -> None:
        """A frame (RGB uint8) its heat map will be drawn on."""
        kept = self.frames.setdefault(camera, OrderedDict())
        kept[seq] = image
        while len(kept) > FRAMES_KEPT:
            kept.popitem(last=False)

    def score(self, s: Score) -> list[RosMessage]:
        """The score message, and the heat map when the frame and its map are there."""
        (score_topic, _), *_rest = self.topics(s.camera)
        out = [RosMessage(score_topic, ros2.FLOAT32, ros2.float32_msg(s.score))]
        frames = self.frames.get(s.camera, {})
        image = frames.pop(s.seq, None) if self.settings.heatmap else None
        for old in [k for k in frames if k < s.seq]:
            del frames[old]
        if image is not None and s.map is not None and s.seq % self.settings.heatmap_every == 0:
            over = ros2.overlay(image, np.asarray(s.map, dtype=np.float32), vmax=self.vmax)
            out.append(RosMessage(self.topics(s.camera)[2][0], ros2.COMPRESSED,
                                  ros2.compressed_msg(ros2.jpeg(over), s.capture_time, ros_name(s.camera))))
        return out

    def event(self, e: Event) -> RosMessage:
        body = json.dumps({"camera": e.camera, "seq": e.seq, "stamp": e.capture_time, "score": e.score,
                           "rank": e.rank})
        return RosMessage(self.topics(e.camera)[1][0], ros2.STRING, ros2.string_msg(body))
