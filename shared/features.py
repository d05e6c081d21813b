"""The shape of the feature tensors that an encoder publishes, known without building one.

Every service must agree on it (the memory sizes its cubes from it, the wire checks it), so it
lives here rather than in the encoder: the memory and the benchmarks import it without torch
models.

Example::

    >>> from shared.config import IvmConfig
    >>> published_shape(IvmConfig(preset="paper", input_size=320))
    (320, 10, 10)
"""

from __future__ import annotations

from .config import MOTION_CHANNELS

BACKBONES = ("efficientnet-lite0-local", "efficientnet-lite0", "efficientnet-lite0-head", "vgg16")
LOCAL_BLOCKS = (4, 7, 10)  # stride 8 (40 ch), 16 (80 ch), 16 (112 ch): texture to parts of objects
LOCAL_CHANNELS = 40 + 80 + 112
CHANNELS = {"efficientnet-lite0-local": LOCAL_CHANNELS, "efficientnet-lite0": 320, "efficientnet-lite0-head": 1280,
            "vgg16": 512}
STRIDES = {"efficientnet-lite0-local": 16}  # patch descriptors; every other backbone downsamples by 32


class UnknownBackbone(ValueError):
    """A backbone id that no encoder builds."""


def feature_shape(backbone: str, input_size: int) -> tuple[int, int, int]:
    """(c, H, W) of a backbone's features for square ``input_size`` inputs."""
    if backbone not in CHANNELS:
        raise UnknownBackbone(f"backbone: unknown id {backbone!r}; choose one of {', '.join(BACKBONES)}")
    stride = STRIDES.get(backbone, 32)
    s = input_size // stride if backbone == "vgg16" else -(-input_size // stride)  # max-pool floors, SAME ceils
    return CHANNELS[backbone], s, s


def published_shape(cfg) -> tuple[int, int, int]:
    """(C, gh, gw) of one published frame with the settings ``cfg`` (an IvmConfig): the backbone's
    channels, then the motion codes' ``MOTION_CHANNELS`` where the local preset uses motion."""
    c, gh, gw = feature_shape(cfg.backbone, cfg.input_size)
    return c + (MOTION_CHANNELS if cfg.mode == "local" and cfg.motion else 0), gh, gw
