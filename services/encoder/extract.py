"""What the encoder publishes for a frame: appearance features, and motion codes in local mode.

``Extractor`` runs the backbone over a batch of frames (from any cameras) and, when motion is
on, appends each frame's motion codes (``motion.py``) as extra channels on the same grid;
the motion cue keeps the previous frame of each stream, so frames of one stream must come in
order.

Example::

    >>> import numpy as np
    >>> from services.encoder import build_encoder
    >>> ex = Extractor(build_encoder("efficientnet-lite0-local", pretrained=False), 64, motion=True)
    >>> ex([np.zeros((64, 64, 3), np.uint8)], ["cam"]).shape
    torch.Size([1, 244, 4, 4])
"""

from __future__ import annotations

import numpy as np
import torch

from shared.features import feature_shape

from .model import Encoder, frames_to_tensor
from .motion import BINS, MotionCue
from .runtime import OpenVinoForward, resolve_runtime


class Extractor:
    """Encoder features, plus per-stream motion channels when ``motion`` is on."""

    def __init__(self, encoder: Encoder, input_size: int, motion: bool = False, max_streams: int = 256,
                 runtime: str = "torch", threads: int = 0) -> None:
        self.encoder, self.input_size, self.motion, self.max_streams = encoder, input_size, motion, max_streams
        self.runtime = runtime  # torch, or openvino (``runtime.py``): the same features
        self.forward = OpenVinoForward(encoder, threads) if runtime == "openvino" else encoder
        c, gh, gw = feature_shape(encoder.name, input_size)
        self.grid = (gh, gw)
        self.shape = (c + (BINS if motion else 0), gh, gw)
        self._cues: dict[str, MotionCue] = {}

    @property
    def name(self) -> str:
        return self.encoder.name

    @property
    def fingerprint(self) -> str:
        return self.encoder.fingerprint

    def cue(self, stream: str) -> MotionCue:
        if stream not in self._cues:
            if len(self._cues) >= self.max_streams:
                self._cues.pop(next(iter(self._cues)))  # the oldest stream's previous frame
            self._cues[stream] = MotionCue(self.grid, size=max(64, self.input_size * 3 // 4))
        return self._cues[stream]

    def reset(self, stream: str) -> None:
        """Forget a stream's previous frame (a new clip, a reopened camera)."""
        self._cues.pop(stream, None)

    @property
    def chunk(self) -> int:
        """Frames per forward pass: 1 on a CPU (a batch of 4 costs ~2x per frame there, measured on a
        2-core Xeon: its activations no longer fit the caches), 16 on an accelerator."""
        return 1 if next(self.encoder.parameters()).device.type == "cpu" else 16

    @torch.no_grad()
    def __call__(self, frames: list[np.ndarray], streams: list[str] | None = None) -> torch.Tensor:
        """RGB uint8 frames (one per stream entry) -> (B, C, gh, gw) float32 features."""
        dev = next(self.encoder.parameters()).device
        n = self.chunk
        feats = torch.cat([self.forward(frames_to_tensor(frames[i:i + n]).to(dev)).float().cpu()
                           for i in range(0, len(frames), n)])
        if not self.motion:
            return feats
        streams = streams or [""] * len(frames)
        mot = torch.stack([self.cue(s)(f) for f, s in zip(frames, streams, strict=True)])
        return torch.cat([feats, mot], 1)


def build_extractor(cfg) -> Extractor:
    """The settings' encoder (``IvmConfig``: a train-long model's, else the backbone), with motion channels
    in local mode when ``motion`` is on, run where ``encoder_runtime`` says."""
    from .model import encoder_from_settings
    runtime = resolve_runtime(cfg.encoder_runtime, cfg.device)
    enc = encoder_from_settings(cfg.backbone, cfg.weights, cfg.model).eval().to(cfg.device).for_inference()
    return Extractor(enc, cfg.input_size, motion=cfg.mode == "local" and cfg.motion, runtime=runtime,
                     threads=torch.get_num_threads())


def as_extractor(encoder: Encoder | Extractor, input_size: int) -> Extractor:
    return encoder if isinstance(encoder, Extractor) else Extractor(encoder, input_size)
