"""From a robot's scores and previews to the events its uplink sends: pure (no Zenoh).

``Pictures`` keeps each camera's last previews (the encoder's small JPEGs, sent a few times a
second); an interesting score is paired with the newest preview at or before its frame (else
the nearest after), and its JPEG is bounded to ``max_bytes`` (re-encoded smaller and coarser
when it is larger).

Example::

    >>> import numpy as np
    >>> from shared.wire import Score
    >>> pics = Pictures()
    >>> ok, buf = cv2.imencode(".jpg", np.zeros((3, 4, 3), np.uint8))
    >>> pics.add("c", 10, buf.tobytes(), 4, 3)
    >>> s = Score(camera="c", seq=12, capture_time=0, raw=1, score=1, rank=1, window=9, interesting=True)
    >>> ev, jpeg = event_of(s, "r1", pics, max_bytes=2000)
    >>> ev.frame, ev.image_frame, (ev.width, ev.height), jpeg == buf.tobytes()
    (12, 10, (4, 3), True)
"""

from __future__ import annotations

import bisect
import collections
import time

import cv2
import numpy as np

from shared.wire import Score, UplinkEvent

KEEP = 32  # previews per camera (a few seconds at the encoder's preview rate)


class Pictures:
    """The newest previews of each camera: (frame, JPEG, width, height)."""

    def __init__(self, keep: int = KEEP, cameras: int = 64) -> None:
        self.keep, self.cameras = keep, cameras
        self.by_camera: dict[str, collections.deque[tuple[int, bytes, int, int]]] = {}

    def add(self, camera: str, frame: int, jpeg: bytes, width: int, height: int) -> None:
        q = self.by_camera.get(camera)
        if q is None:
            if len(self.by_camera) >= self.cameras:
                self.by_camera.pop(next(iter(self.by_camera)))
            q = self.by_camera[camera] = collections.deque(maxlen=self.keep)
        if q and frame < q[0][0]:  # a stream that started again: its older pictures are another pass
            q.clear()
        if q and frame <= q[-1][0]:  # an event's own picture, sent once its score came back: in its place
            if any(f == frame for f, *_ in q):
                return
            if len(q) == q.maxlen:
                q.popleft()  # a full deque refuses an insert: the oldest goes
            q.insert(bisect.bisect_left([f for f, *_ in q], frame), (frame, jpeg, width, height))
            return
        q.append((frame, jpeg, width, height))

    def exact(self, camera: str, frame: int) -> bool:
        """Whether the picture of this very frame is here."""
        return any(f == frame for f, *_ in self.by_camera.get(camera, ()))

    def of(self, camera: str, frame: int) -> tuple[int, bytes, int, int] | None:
        """The newest preview at or before ``frame``, else the first after it, else None."""
        q = list(self.by_camera.get(camera, ()))
        if not q:
            return None
        k = bisect.bisect_right([f for f, *_ in q], frame)
        return q[k - 1] if k else q[0]


def bounded_jpeg(jpeg: bytes, max_bytes: int) -> tuple[bytes, int, int]:
    """The JPEG as it is if small enough, else re-encoded (quality down to 40, then half the size): (bytes, w, h)."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("event picture: not a JPEG")
    h, w = img.shape[:2]
    if len(jpeg) <= max_bytes:
        return jpeg, w, h
    while True:
        for q in (70, 55, 40):
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
            if ok and len(buf) <= max_bytes:
                return buf.tobytes(), img.shape[1], img.shape[0]
        if min(img.shape[:2]) <= 16:
            raise ValueError(f"event picture: cannot fit {max_bytes} bytes")
        img = cv2.resize(img, (max(1, img.shape[1] // 2), max(1, img.shape[0] // 2)), interpolation=cv2.INTER_AREA)


def event_of(score: Score, robot: str, pictures: Pictures, max_bytes: int) -> tuple[UplinkEvent, bytes]:
    """The uplink event of an interesting score (its number is given when it is sent) and its JPEG."""
    pic = pictures.of(score.camera, score.seq)
    jpeg, w, h, shown = b"", 0, 0, -1
    if pic is not None:
        shown = pic[0]
        jpeg, w, h = bounded_jpeg(pic[1], max_bytes)
    ev = UplinkEvent(robot=robot, seq=0, camera=score.camera, frame=score.seq, image_frame=shown,
                     capture_time=score.capture_time, queued_time=time.time(), score=score.score, rank=score.rank,
                     width=w, height=h, map=score.map)
    return ev, jpeg
