"""A preview JPEG with its novelty map over it (pure: numpy and OpenCV only).

The map is the memory's novelty grid (gh rows of gw cells, row 0 at the top, covering the whole
frame; ``Score.map``), coloured on an absolute scale: the same fixed range ``(lo, hi)`` for every
frame (``web.map_range``, default 1 to 6 in the memory's absolute units), so that a cell at or
below ``lo`` (familiar) is never red, whatever the other cells of its frame.  Over a frame its
opacity grows with the square of the novelty, so that the usual, slightly novel cells leave the
frame visible.  ``colorize`` gives the
map alone as a picture of a given size (Foxglove's novelty image, aligned to its frame).

Example::

    >>> import cv2, numpy as np
    >>> jpeg = cv2.imencode(".jpg", np.zeros((40, 40, 3), np.uint8))[1].tobytes()
    >>> out = compose(jpeg, [[0.0, 6.0], [0.0, 0.0]])    # one cell at the top of the default range
    >>> img = cv2.imdecode(np.frombuffer(out, np.uint8), cv2.IMREAD_COLOR)
    >>> img.shape, bool(img[5, 35].sum() > img[35, 5].sum())
    ((40, 40, 3), True)
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

MAX_CELLS = 256  # a map is at most this many cells a side
MAP_RANGE = (1.0, 6.0)  # the default colour scale of a map (the memory's units): up to 1 familiar, 6 a scene cut


def decode_jpeg(jpeg: bytes) -> np.ndarray:
    """BGR uint8 image of JPEG (or PNG) bytes; ValueError if they are not an image."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR) if jpeg else None
    if img is None:
        raise ValueError(f"preview: {len(jpeg)} bytes are not a decodable JPEG")
    return img


def check_map(nmap: Sequence[Sequence[float]]) -> np.ndarray:
    """The map as a float32 (gh, gw) array; ValueError if ragged, empty, too large or not finite."""
    try:
        m = np.asarray(nmap, dtype=np.float32)
    except (ValueError, TypeError):
        raise ValueError("novelty map: rows of different lengths") from None
    if m.ndim != 2 or m.size == 0 or max(m.shape) > MAX_CELLS:
        raise ValueError(f"novelty map: expected 1 to {MAX_CELLS} rows of 1 to {MAX_CELLS} cells, got shape "
                         f"{list(m.shape)}")
    if not np.isfinite(m).all():
        raise ValueError("novelty map: NaN or infinite values")
    return m


def scaled(nmap: Sequence[Sequence[float]] | np.ndarray, width: int, height: int,
           vrange: tuple[float, float] = MAP_RANGE) -> np.ndarray:
    """The map resized to (height, width), float32 in [0, 1] on the fixed range: lo and below 0, hi and above 1."""
    lo, hi = vrange
    if not hi > lo:
        raise ValueError(f"map range {list(vrange)}: expected lo < hi")
    m = (check_map(nmap) - lo) / (hi - lo)
    return np.clip(cv2.resize(m, (width, height), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)


def colorize(nmap: Sequence[Sequence[float]] | np.ndarray, width: int, height: int,
             vrange: tuple[float, float] = MAP_RANGE) -> np.ndarray:
    """The map alone as a BGR uint8 (height, width, 3) picture, JET on the fixed range (lo: dark blue, hi: red)."""
    return cv2.applyColorMap((scaled(nmap, width, height, vrange) * 255).astype(np.uint8), cv2.COLORMAP_JET)


def encode_jpeg(bgr: np.ndarray, quality: int = 80) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("preview: JPEG encoding failed")
    return buf.tobytes()


def compose(jpeg: bytes, nmap: Sequence[Sequence[float]] | None, vrange: tuple[float, float] = MAP_RANGE,
            alpha: float = 0.6, quality: int = 80) -> bytes:
    """The preview with the map blended over it (opacity ``alpha`` x scaled novelty^2); no map: as it is."""
    img = decode_jpeg(jpeg)
    if nmap is None:
        return jpeg
    h, w = img.shape[:2]
    up = scaled(nmap, w, h, vrange)
    heat = cv2.applyColorMap((up * 255).astype(np.uint8), cv2.COLORMAP_JET).astype(np.float32)
    a = (alpha * up * up)[..., None]
    return encode_jpeg((img.astype(np.float32) * (1 - a) + heat * a).round().astype(np.uint8), quality)
