"""A memory from the settings: fresh, or loaded from a file and checked against the features.

``mode: paper`` gives the paper's whole-frame ``VisualMemory``; ``mode: local`` (the default)
gives ``LocalNovelty``, patch memories of appearance and motion.  Used by the one-process
pipeline and by the memory service alike.

Example::

    >>> from shared.config import MOTION_CHANNELS, IvmConfig
    >>> mem = open_memory(IvmConfig(preset="paper", memory_size=10, cube_size=(2, 2)), (8, 4, 4), "efficientnet-lite0")
    >>> mem.shape
    (10, 8, 2, 2)
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import torch

from shared.config import MOTION_CHANNELS, IvmConfig

from .errors import MemoryInputError
from .local import FORMAT as LOCAL_FORMAT
from .local import LocalNovelty
from .memory import VisualMemory
from .patches import check_unpacked

STATE_DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float16,
                "bfloat16": torch.bfloat16}

Memory = VisualMemory | LocalNovelty


def new_memory(cfg: IvmConfig, feature_shape: tuple[int, int, int], backbone: str) -> Memory:
    """A fresh memory for features of ``feature_shape`` (c, H, W), motion channels included."""
    c, H, W = feature_shape
    if cfg.mode == "local":
        motion = MOTION_CHANNELS if cfg.motion else 0
        if c <= motion:
            raise MemoryInputError(f"local memory: features of {c} channels leave none for appearance")
        return LocalNovelty(c - motion, motion, cfg.patch_memory_size, cfg.motion_memory_size, cfg.read_rate,
                            cfg.write_rate, cfg.match, write_delay=cfg.write_delay, pool_top=cfg.pool_top,
                            motion_weight=cfg.motion_weight, map_horizon=cfg.map_horizon,
                            tangent=cfg.tangent, seed=cfg.seed, device=cfg.device, backbone=backbone,
                            familiar_after=cfg.familiar_after, search=cfg.memory_search)
    h, w = cfg.cube_size or (H, W)
    if H % h or W % w:
        raise MemoryInputError(f"cube_size {h}x{w} does not tile the {H}x{W} feature map of "
                               f"input_size {cfg.input_size}")
    return VisualMemory(cfg.memory_size, c, h, w, read_rate=cfg.read_rate, write_rate=cfg.write_rate, seed=cfg.seed,
                        translation=cfg.translation, tangent=cfg.tangent, device=cfg.device,
                        dtype=STATE_DTYPES[cfg.state_dtype], backbone=backbone)


def describe_memory(memory: Memory) -> str:
    if isinstance(memory, LocalNovelty):
        return ("patch memories " + ", ".join(f"{k} {m.n}x{m.c}" for k, m in memory.mems.items())
                + f", rates {memory.read_rate}/{memory.write_rate}, written {memory.write_delay} frames late")
    return f"memory {memory.n}x{memory.c}x{memory.h}x{memory.w}, rates {memory.read_rate}/{memory.write_rate}"


def memory_from_bytes(data: bytes, cfg: IvmConfig, what: str, search: str | None = None, fit: bool = False) -> Memory:
    """A saved memory of either kind (told apart by the format in its metadata); a local one searches its cubes
    as ``search`` says (default: the settings' ``memory_search``), with room for its cubes in use only when
    ``fit`` (a peer's, read out by a merge)."""
    check_unpacked(data, what)
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            fmt = json.loads(bytes(z["meta"]).decode()).get("format")
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError, AttributeError) as e:
        raise MemoryInputError(f"{what}: not a valid ivm memory file ({type(e).__name__})") from None
    if fmt == LOCAL_FORMAT:
        return LocalNovelty.from_bytes(data, device=cfg.device, what=what, search=search or cfg.memory_search,
                                       fit=fit)
    return VisualMemory.from_bytes(data, device=cfg.device, dtype=STATE_DTYPES[cfg.state_dtype], what=what)


def check_fits(mem: Memory, feature_shape: tuple[int, int, int], backbone: str, what: str, encoder: str = "") -> None:
    """MemoryInputError unless the memory takes these features, its backbone is theirs, and so is its encoder
    (weights fingerprint) when both are known."""
    c, H, W = feature_shape
    if isinstance(mem, LocalNovelty):
        if mem.c != c:
            raise MemoryInputError(f"{what}: a local memory of {mem.channels['appearance']} appearance + "
                               f"{mem.channels['motion']} motion channels does not fit features {c}x{H}x{W}")
    elif mem.c != c or H % mem.h or W % mem.w:
        raise MemoryInputError(f"{what}: cubes {mem.c}x{mem.h}x{mem.w} do not fit "
                               f"{backbone or 'the'} features {c}x{H}x{W}")
    if backbone and mem.backbone and mem.backbone != backbone:
        raise MemoryInputError(f"{what}: written with backbone {mem.backbone}, not {backbone}")
    check_encoder(mem, encoder, what)


def check_encoder(mem: Memory, encoder: str, what: str) -> None:
    """MemoryInputError if the memory holds features of another encoder (weights fingerprint) than ``encoder``."""
    if encoder and mem.encoder and mem.encoder != encoder:
        raise MemoryInputError(f"{what}: holds features of encoder {mem.encoder}, these come from encoder {encoder} "
                           "(another model or weights: --model)")


def open_memory(cfg: IvmConfig, feature_shape: tuple[int, int, int], backbone: str,
                path: str | Path | None = None, encoder: str = "") -> Memory:
    """The memory saved at ``path`` (checked, with the settings' rates and switches), else a fresh one;
    ``encoder``: the fingerprint of the encoder whose features it will take (recorded, or checked)."""
    if not path:
        mem = new_memory(cfg, feature_shape, backbone)
        mem.encoder = encoder
        return mem
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise MemoryInputError(f"memory file {path}: cannot read ({e.strerror})") from None
    mem = memory_from_bytes(data, cfg, f"memory file {path}")
    check_fits(mem, feature_shape, backbone, f"memory file {path}", encoder)
    mem.encoder = mem.encoder or encoder
    mem.read_rate, mem.write_rate = cfg.read_rate, cfg.write_rate
    if isinstance(mem, VisualMemory):
        mem.translation, mem.tangent = cfg.translation, cfg.tangent
    else:  # how it is read and scored is the run's setting; what it learned (cubes, scales) is the file's
        mem.write_delay, mem.map_horizon = cfg.write_delay, cfg.map_horizon
        mem.pool_top, mem.motion_weight = cfg.pool_top, cfg.motion_weight
    return mem
