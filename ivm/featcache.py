"""Features encoded once and read back after: a folder of clips' features, keyed by what made them.

A clip's features depend on the extractor's weights (its fingerprint), how it runs (runtime, input
size, motion) and the frames' pixels.  The key is one SHA-256 of all of them, so frames decoded
differently, another model or other settings never meet a stale entry.  Each file holds its key and a
SHA-256 of its features, both checked when read: a file of another key, torn or altered is encoded
again and replaced.  Files are written atomically, so processes sharing a folder (the test suite's
workers, benchmark re-runs) never read half a file.  No pickle: ``.npz`` read with
``allow_pickle=False``.

Example::

    >>> import tempfile, numpy as np, torch
    >>> from services.encoder import build_encoder
    >>> from services.encoder.extract import Extractor
    >>> ex = Extractor(build_encoder("efficientnet-lite0", pretrained=False), 64)
    >>> cache, frames = FeatureCache(tempfile.mkdtemp()), [np.zeros((64, 64, 3), np.uint8)]
    >>> a = cache.encoded(ex, frames, lambda: ex(frames))
    >>> b = cache.encoded(ex, frames, lambda: torch.zeros(1))  # read back: not encoded again
    >>> torch.equal(a, b), cache.hits, cache.misses
    (True, 1, 1)
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from shared.files import atomic_write_bytes


def _digest(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


class FeatureCache:
    """Encoded clips in ``folder`` (made if missing); ``hits`` and ``misses`` count reads and encodes."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.hits = self.misses = self.bad = 0

    @staticmethod
    def key(ex, frames: Sequence[np.ndarray], tag: str = "") -> str:
        """The SHA-256 of the extractor's fingerprint and settings (the motion codes' version with them), ``tag`` and
        every frame's shape and pixels."""
        from services.encoder.motion import VERSION
        h = hashlib.sha256()
        motion = f"motion-{VERSION}" if ex.motion else "False"
        h.update(f"{ex.fingerprint}|{ex.runtime}|{ex.input_size}|{motion}|{tag}|{len(frames)}".encode())
        for f in frames:
            h.update(f"{f.shape}{f.dtype}".encode())
            h.update(np.ascontiguousarray(f).tobytes())
        return h.hexdigest()

    def path(self, key: str) -> Path:
        return self.folder / f"{key}.npz"

    def get(self, key: str) -> torch.Tensor | None:
        """The features stored under ``key``, or None where there are none or the file fails its checks."""
        p = self.path(key)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                x, stored, digest = z["x"], str(z["key"]), str(z["digest"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):  # torn, or no .npz
            self.bad += 1
            return None
        if stored != key or digest != _digest(x):
            self.bad += 1
            return None
        return torch.from_numpy(x)

    def put(self, key: str, x: torch.Tensor) -> None:
        a = x.detach().cpu().contiguous().numpy()
        buf = io.BytesIO()
        np.savez(buf, x=a, key=np.array(key), digest=np.array(_digest(a)))
        atomic_write_bytes(self.path(key), buf.getvalue())

    def encoded(self, ex, frames: Sequence[np.ndarray], encode: Callable[[], torch.Tensor],
                tag: str = "") -> torch.Tensor:
        """The frames' features by ``ex``: read back if stored, else ``encode()`` stored and returned."""
        key = self.key(ex, frames, tag)
        with open(self.folder / f".{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # another process encoding the same clip: wait, then read its file
            x = self.get(key)
            if x is not None:
                self.hits += 1
                return x
            self.misses += 1
            x = encode()
            self.put(key, x)
            return x


Encode = Callable[..., Iterator[tuple[int, np.ndarray, torch.Tensor]]]  # (encoder, source, batch_size, what) -> items


def cached_encode(cache: FeatureCache, encode: Encode) -> Encode:
    """``encode`` (``ivm.pipeline.encode_ahead``'s signature: an encoder, a frame source of known length, a batch
    size and what to call the progress; it yields (index, frame, features (C, gh, gw))) with each source's features
    read back from ``cache`` where it holds them for the same extractor and pixels, else encoded and stored whole."""
    from services.encoder.extract import as_extractor

    def run(encoder, source, batch_size: int, what: str = "frames") -> Iterator[tuple[int, np.ndarray, torch.Tensor]]:
        items = list(source)
        if not items:
            return
        ex = as_extractor(encoder, source.size if isinstance(source.size, int) else 320)
        feats = cache.encoded(ex, [f for _, f in items],
                              lambda: torch.stack([x for _, _, x in encode(encoder, source, batch_size, what)]))
        for (i, frame), x in zip(items, feats, strict=True):
            yield i, frame, x
    return run
