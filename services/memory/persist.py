"""A ``VisualMemory`` as bytes and back: an .npz archive (no pickle) of its stored spectrum and metadata.

The archive holds the packed spectrum itself (``reals``, ``pairs``, the norms, the usage) and
the pending writes as they are (their keys and coefficients: saving folds nothing in), in cube
order, so that a memory rebuilt from it is bit-identical and goes on exactly as the saved one
would have (its next fold comes after the same write); files of formats 1 (a pixel-domain
``state``) and 2 (no pending writes) still load.  Everything is checked before anything state-sized is
allocated: a header claiming a huge memory in a small payload allocates nothing.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from typing import Any, TypeVar

import numpy as np
import torch

from .errors import MemoryInputError
from .pending import PendingKeys

Memory = TypeVar("Memory")  # a VisualMemory: this module is below memory.py, which calls it

FORMAT_VERSION = 3  # 1: pixel-domain state; 2: the packed spectrum; 3: with the pending writes


def to_bytes(mem: Any) -> bytes:
    """The saved memory, its pending writes as they are."""
    s, p = mem.store, mem.pending
    arrays = {k: _numpy(s.in_cube_order(v, 2 if k == "pairs" else -1))  # files: cube i first
              for k, v in (("reals", s.reals), ("pairs", s.spec), ("sqnorm", s.sqnorm), ("usage", s.usage))}
    if p.k:
        kp, kr = p.views()
        arrays.update(pending_a=_numpy(s.in_cube_order(p.a)), pending_coef=_numpy(s.in_cube_order(p.coef[:, :p.k], 0)),
                      pending_pairs=_numpy(p.kp[:, :, :p.k]), pending_reals=_numpy(kr))
    buf = io.BytesIO()
    np.savez(buf, **arrays, meta=np.frombuffer(json.dumps(mem.metadata()).encode(), dtype=np.uint8))
    return buf.getvalue()


def from_bytes(cls: type[Memory], data: bytes, device: str | torch.device, dtype: torch.dtype,
               what: str) -> Memory:
    """Rebuild a memory from ``to_bytes`` output; MemoryInputError if it is not a valid one."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            arrays = {k: np.array(z[k]) for k in ("state", "reals", "pairs", "sqnorm", "usage", "pending_a",
                                                  "pending_coef", "pending_pairs", "pending_reals") if k in z}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as e:
        raise MemoryInputError(f"{what}: not a valid ivm memory file ({type(e).__name__}: {e})") from None
    try:
        shape = (int(meta["n"]), int(meta["c"]), int(meta["h"]), int(meta["w"]))
        check_stored_size(shape, arrays, int(meta.get("writes", 0)))  # before any state-sized allocation
        mem = cls(*shape, read_rate=float(meta["read_rate"]), write_rate=float(meta["write_rate"]),
                  seed=int(meta.get("seed", 0)), translation=bool(meta.get("translation", True)),
                  tangent=bool(meta.get("tangent", True)), device=device, dtype=dtype,
                  backbone=str(meta.get("backbone", "")), blank=True)  # the arrays below fill it
    except (KeyError, TypeError, ValueError) as e:
        raise MemoryInputError(f"{what}: bad metadata ({e})") from None
    if "reals" in arrays:  # format 2: the packed spectrum, restored bit for bit
        n, c = shape[:2]
        pack = mem.store.pack
        want = {"reals": (pack.nreal, c, n), "pairs": (pack.npair, c, n, 2), "sqnorm": (n,)}
        for k, sh in want.items():
            if k not in arrays or arrays[k].shape != sh:
                got = arrays[k].shape if k in arrays else "missing"
                raise MemoryInputError(f"{what}: {k} has shape {got}, its metadata needs {sh}")
        if not all(np.isfinite(arrays[k]).all() for k in want):
            raise MemoryInputError(f"{what}: contains NaN or infinite values")
        mem.store.load_packed(*(torch.from_numpy(arrays[k]) for k in ("reals", "pairs", "sqnorm")))
        _load_pending(mem, arrays, int(meta.get("pending_capacity", mem.pending_capacity)), what)
    elif "state" in arrays:
        state = torch.from_numpy(arrays["state"].astype(np.float32))
        if tuple(state.shape) != shape:
            raise MemoryInputError(f"{what}: state shape {tuple(state.shape)} does not match its metadata {shape}")
        mem.state = state
    else:
        raise MemoryInputError(f"{what}: holds neither a spectrum nor a state")
    usage = arrays.get("usage")
    if usage is not None and usage.shape == (mem.n,):
        mem.store.usage = torch.from_numpy(usage.astype(np.float64)).to(mem.device)
    mem.writes = int(meta.get("writes", 0))
    lwt = meta.get("last_write_time")
    if lwt is not None and (isinstance(lwt, bool) or not isinstance(lwt, int | float) or not math.isfinite(lwt)):
        raise MemoryInputError(f"{what}: bad metadata (last_write_time {lwt!r} is not a time)")
    mem.last_write_time = lwt
    mem.wal = meta.get("wal") if isinstance(meta.get("wal"), str) else None
    mem.encoder = str(meta.get("encoder") or "")
    return mem


def _load_pending(mem: Any, arrays: dict[str, np.ndarray], capacity: int, what: str) -> None:
    """The saved pending writes, checked against the memory's shape, into a pending set of the saved capacity."""
    if "pending_a" not in arrays:
        return
    pack, n, c = mem.store.pack, mem.n, mem.c
    k = arrays["pending_coef"].shape[-1] if "pending_coef" in arrays else -1
    want = {"pending_a": (n,), "pending_coef": (n, k), "pending_pairs": (pack.npair, c, k, 2),
            "pending_reals": (pack.nreal, c, k)}
    for name, sh in want.items():
        if name not in arrays or arrays[name].shape != sh or not 1 <= k <= 1 << 16:
            got = arrays[name].shape if name in arrays else "missing"
            raise MemoryInputError(f"{what}: {name} has shape {got}, its metadata needs {sh}")
        if not np.isfinite(arrays[name]).all():
            raise MemoryInputError(f"{what}: contains NaN or infinite values")
    capacity = max(k, min(capacity, mem.pending_capacity))  # (bounded by what the payload holds)
    mem.pending_capacity = capacity
    p = mem.pending = PendingKeys(mem.store, capacity)
    p.a.copy_(torch.from_numpy(arrays["pending_a"]))
    p.coef[:, :k] = torch.from_numpy(arrays["pending_coef"])
    p.kp[:, :, :k] = torch.from_numpy(arrays["pending_pairs"]).to(p.kp.dtype)
    p.kr[:, :, :k] = torch.from_numpy(arrays["pending_reals"]).to(p.kr.dtype)
    p.k = k


def check_stored_size(shape: tuple[int, int, int, int], arrays: dict[str, np.ndarray], writes: int) -> None:
    """ValueError unless the metadata's shape is what the stored arrays hold (checked from the
    arrays, which the payload bounds, so a header claiming a huge memory allocates nothing)."""
    n, c, h, w = shape
    if min(shape) < 1 or h * w > 1 << 16:
        raise ValueError(f"shape {shape} is not a memory's")
    if writes < 0:
        raise ValueError(f"writes {writes} < 0")
    if "reals" in arrays:
        reals, pairs = arrays["reals"], arrays.get("pairs")
        if (pairs is None or reals.ndim != 3 or pairs.ndim != 4 or reals.shape[1:] != (c, n)
                or pairs.shape[1:] != (c, n, 2) or reals.shape[0] + 2 * pairs.shape[0] != h * w):
            got = (reals.shape, None if pairs is None else pairs.shape)
            raise ValueError(f"stored spectrum of shapes {got} does not hold {n} cubes of {c}x{h}x{w}")
    elif "state" in arrays and arrays["state"].shape != shape:
        raise ValueError(f"state of shape {arrays['state'].shape} is not {shape}")


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A tensor as a numpy array; bfloat16 (which numpy lacks) as float32, exactly."""
    return (t.float() if t.dtype == torch.bfloat16 else t).cpu().numpy()
