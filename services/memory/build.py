"""A memory from the settings: fresh and seeded, or loaded from a file and checked against the features.

Used by the one-process pipeline and by the memory service alike.

Example::

    >>> from shared.config import IvmConfig
    >>> mem = open_memory(IvmConfig(memory_size=10, cube_size=(2, 2)), (8, 4, 4), "efficientnet-lite0")
    >>> mem.shape
    (10, 8, 2, 2)
"""

from __future__ import annotations

from pathlib import Path

import torch

from shared.config import IvmConfig

from .memory import MemoryError_, VisualMemory

STATE_DTYPES = {"float32": torch.float32, "float64": torch.float64, "float16": torch.float16,
                "bfloat16": torch.bfloat16}


def new_memory(cfg: IvmConfig, feature_shape: tuple[int, int, int], backbone: str) -> VisualMemory:
    """A fresh seeded memory whose cubes tile features of ``feature_shape`` (c, H, W)."""
    c, H, W = feature_shape
    h, w = cfg.cube_size or (H, W)
    if H % h or W % w:
        raise MemoryError_(f"cube_size {h}x{w} does not tile the {H}x{W} feature map of input_size {cfg.input_size}")
    return VisualMemory(cfg.memory_size, c, h, w, read_rate=cfg.read_rate, write_rate=cfg.write_rate, seed=cfg.seed,
                        translation=cfg.translation, tangent=cfg.tangent, device=cfg.device,
                        dtype=STATE_DTYPES[cfg.state_dtype], backbone=backbone)


def check_fits(mem: VisualMemory, feature_shape: tuple[int, int, int], backbone: str, what: str) -> None:
    """MemoryError_ unless the memory's cubes tile the features and its backbone is theirs."""
    c, H, W = feature_shape
    if mem.c != c or H % mem.h or W % mem.w:
        raise MemoryError_(f"{what}: cubes {mem.c}x{mem.h}x{mem.w} do not fit {backbone or 'the'} features {c}x{H}x{W}")
    if backbone and mem.backbone and mem.backbone != backbone:
        raise MemoryError_(f"{what}: written with backbone {mem.backbone}, not {backbone}")


def open_memory(cfg: IvmConfig, feature_shape: tuple[int, int, int], backbone: str,
                path: str | Path | None = None) -> VisualMemory:
    """The memory saved at ``path`` (checked, with the settings' rates and switches), else a fresh one."""
    if not path:
        return new_memory(cfg, feature_shape, backbone)
    mem = VisualMemory.load(path, device=cfg.device, dtype=STATE_DTYPES[cfg.state_dtype])
    check_fits(mem, feature_shape, backbone, f"memory file {path}")
    mem.read_rate, mem.write_rate = cfg.read_rate, cfg.write_rate
    mem.translation, mem.tangent = cfg.translation, cfg.tangent
    return mem
