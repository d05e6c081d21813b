"""A preview JPEG with its novelty map over it (pure: numpy and OpenCV only).

The map is the memory's novelty grid (gh rows of gw cells, row 0 at the top, covering the whole
frame; ``Score.map``), coloured from 0 to ``vmax`` like ``heatmaps.png``; its opacity grows with
the square of the novelty, so that the usual, slightly novel cells leave the frame visible.

Example::

    >>> import cv2, numpy as np
    >>> jpeg = cv2.imencode(".jpg", np.zeros((40, 40, 3), np.uint8))[1].tobytes()
    >>> out = compose(jpeg, [[0.0, 1.0], [0.0, 0.0]])
    >>> img = cv2.imdecode(np.frombuffer(out, np.uint8), cv2.IMREAD_COLOR)
    >>> img.shape, bool(img[5, 35].sum() > img[35, 5].sum())
    ((40, 40, 3), True)
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

MAX_CELLS = 256  # a map is at most this many cells a side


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


def compose(jpeg: bytes, nmap: Sequence[Sequence[float]] | None, vmax: float = 1.0, alpha: float = 0.6,
            quality: int = 80) -> bytes:
    """The preview with the map blended over it (opacity ``alpha`` x (novelty / vmax)^2); no map: as it is."""
    img = decode_jpeg(jpeg)
    if nmap is None:
        return jpeg
    m = check_map(nmap)
    h, w = img.shape[:2]
    up = np.clip(cv2.resize(m / vmax, (w, h), interpolation=cv2.INTER_LINEAR), 0.0, 1.0)
    heat = cv2.applyColorMap((up * 255).astype(np.uint8), cv2.COLORMAP_JET).astype(np.float32)
    a = (alpha * up * up)[..., None]
    out = (img.astype(np.float32) * (1 - a) + heat * a).round().astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("preview: JPEG encoding failed")
    return buf.tobytes()
