"""Frame sources: video files, image folders (sorted), camera indices, stream URLs and ROS bags.

Frames come out as RGB uint8 (H, W, 3), resized to the input size.  A bag (ROS 1 ``.bag``, a
rosbag2 folder or its ``.mcap``/``.db3``) gives the images of one topic in message order, and
``FrameSource.stamps`` keeps each one's header stamp and log time.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # FFmpeg's own log lines: quiet (ours name what is wrong)

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from shared import rmw

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv"}


class SourceError(ValueError):
    """A frame source cannot be opened or read."""


def resize(frame: np.ndarray, size: int | tuple[int, int]) -> np.ndarray:
    """An image (H, W, 3) resized to (size, size, 3), or to (h, w, 3) for ``size`` (h, w); area-averaged."""
    h, w = (size, size) if isinstance(size, int) else size
    if frame.shape[:2] == (h, w):
        return frame
    return cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA)


def decode_image(data: bytes | np.ndarray, what: str = "image") -> np.ndarray:
    """Decode encoded image bytes (JPEG, PNG, ...) to RGB uint8; SourceError when they are not an image."""
    try:
        return rmw.decode_encoded(data, what)
    except rmw.RosError as e:
        raise SourceError(str(e)) from None


def jpeg_preview(image: np.ndarray, width: int, quality: int = 70) -> tuple[bytes, int, int]:
    """An RGB uint8 image as a JPEG at most ``width`` wide: (bytes, width, height)."""
    h, w = image.shape[:2]
    if w > width:
        image = cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise SourceError("preview: JPEG encoding failed")
    return buf.tobytes(), image.shape[1], image.shape[0]


def read_image(path: str | Path) -> np.ndarray:
    """The image file at ``path`` as RGB uint8 (H, W, 3); SourceError naming the file when it cannot be read."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SourceError(f"image {path}: cannot read ({e.strerror})") from None
    return decode_image(data, f"image {path}")


class FrameSource:
    """Iterate (index, RGB frame) over one source, resized to ``size``.

    ``spec`` is a video file, a folder of images (sorted by name), a camera index ("0") or
    a stream URL (rtsp://, http://, ...).  ``stride`` keeps every stride-th frame and
    ``limit`` stops after that many frames; ``start`` skips (without decoding them in full) the
    frames before index ``start``, which still count towards ``limit``.
    """

    def __init__(self, spec: str | Path, size: int | tuple[int, int] | None = 320, stride: int = 1,
                 limit: int | None = None, skip_bad: bool = True, start: int = 0, topic: str | None = None) -> None:
        self.spec, self.size, self.stride, self.limit, self.skip_bad = str(spec), size, max(1, stride), limit, skip_bad
        self.start = max(0, start)
        self.topic = topic
        self.kind = self._kind()
        self.errors: list[str] = []
        self.stamps: dict[int, tuple[float, int]] = {}  # bags: index -> (header stamp s, log time ns)
        if self.kind == "bag":
            try:
                topics = rmw.bag_image_topics(self.spec)
            except rmw.RosError as e:
                raise SourceError(str(e)) from None
            if topic is None and len(topics) != 1:
                raise SourceError(f"bag {self.spec}: give --topic, one of its image topics: "
                                  f"{', '.join(topics) or 'none'}")
            if topic is not None and topic not in topics:
                raise SourceError(f"bag {self.spec}: no image topic {topic} (image topics: "
                                  f"{', '.join(topics) or 'none'})")
            self.topic = topic or next(iter(topics))
            self.messages = topics[self.topic][1]
        if self.kind == "folder":
            self.files = sorted(p for p in Path(self.spec).iterdir() if p.suffix.lower() in IMAGE_EXTS)
            if not self.files:
                raise SourceError(f"image folder {self.spec}: contains no images ({', '.join(sorted(IMAGE_EXTS))})")
        elif self.kind == "video":
            cap = cv2.VideoCapture(self.spec)
            ok = cap.isOpened() and cap.read()[0]
            cap.release()
            if not ok:
                raise SourceError(f"video {self.spec}: cannot be opened or has no readable frame")

    def _kind(self) -> str:
        s = self.spec
        if s.isdigit():
            return "camera"
        if "://" in s:
            return "url"
        p = Path(s)
        if rmw.is_bag(p):
            return "bag"
        if p.is_dir():
            return "folder"
        if p.is_file():
            return "image" if p.suffix.lower() in IMAGE_EXTS else "video"
        raise SourceError(f"source {s}: no such file, folder, camera index or URL")

    def __len__(self) -> int:
        """Number of frames this source will give, or 0 when unknown (live sources)."""
        if self.kind == "folder":
            n = len(self.files)
        elif self.kind == "image":
            n = 1
        elif self.kind == "bag":
            n = self.messages
        elif self.kind == "video":
            cap = cv2.VideoCapture(self.spec)
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
        else:
            return 0
        n = (n + self.stride - 1) // self.stride
        return min(n, self.limit) if self.limit else n

    def _prep(self, frame: np.ndarray) -> np.ndarray:
        return resize(frame, self.size) if self.size else frame

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        count = 0
        if self.kind == "bag":
            try:
                for f in rmw.read_bag(self.spec, self.topic, self.errors):
                    if self.limit and count >= self.limit:
                        return
                    if f.index % self.stride == 0:
                        self.stamps[f.index] = (f.stamp, f.log_time_ns)
                        yield f.index, self._prep(f.image)
                        count += 1
            except rmw.RosError as e:
                raise SourceError(str(e)) from None
            return
        if self.kind in ("folder", "image"):
            files = self.files if self.kind == "folder" else [Path(self.spec)]
            for i, f in enumerate(files[::self.stride]):
                if self.limit and count >= self.limit:
                    return
                if i * self.stride < self.start:
                    count += 1
                    continue
                try:
                    yield i * self.stride, self._prep(read_image(f))
                    count += 1
                except SourceError as e:
                    if not self.skip_bad:
                        raise
                    self.errors.append(str(e))
            return
        cap = cv2.VideoCapture(int(self.spec) if self.kind == "camera" else self.spec)
        if not cap.isOpened():
            raise SourceError(f"{self.kind} {self.spec}: cannot be opened")
        try:
            i = 0
            while not (self.limit and count >= self.limit):
                if i < self.start and self.kind == "video":
                    if not cap.grab():
                        break
                    count += i % self.stride == 0
                    i += 1
                    continue
                ok, bgr = cap.read()
                if not ok:
                    break
                if i % self.stride == 0 and i >= self.start:
                    yield i, self._prep(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                    count += 1
                i += 1
        finally:
            cap.release()
