"""The reconstruction model of long-term learning (paper Sec. 4.1): encoder + decoder.

Example::

    >>> import torch
    >>> model = Autoencoder(build_encoder("efficientnet-lite0", pretrained=False))
    >>> model(torch.zeros(1, 3, 320, 320)).shape
    torch.Size([1, 3, 320, 320])
"""

from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np
import torch
from torch import nn

from shared.features import BACKBONES, LOCAL_CHANNELS

from .backbones import VGG16, EfficientNetLite0, EncoderError, load_lite0, load_vgg16


class Encoder(nn.Module):
    """A backbone with its own input normalisation: uint8 RGB (B, 3, H, W) in, features out."""

    def __init__(self, net: nn.Module, name: str, mean: tuple[float, ...], std: tuple[float, ...],
                 local: bool = False) -> None:
        super().__init__()
        self.net, self.name, self.local = net, name, local
        self.out_channels = LOCAL_CHANNELS if local else int(net.out_channels)
        self.channels_last = False  # set on the copies of ``for_inference``
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1), persistent=False)

    @property
    def fingerprint(self) -> str:
        """16 hex digits of SHA-256 over the backbone's weights: features of two encoders with the same
        fingerprint are the same (taken once; an encoder being trained is fingerprinted when saved)."""
        if getattr(self, "_fingerprint", None) is None:
            self._fingerprint = weights_fingerprint(self.net)
        return self._fingerprint

    def normalise(self, rgb: torch.Tensor) -> torch.Tensor:
        return (rgb.float() - self.mean) / self.std

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        x = self.normalise(rgb)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.local:
            y = self.net.local_features(x)
        else:
            y = self.net.features(x) if isinstance(self.net, EfficientNetLite0) else self.net(x)
        return y.contiguous() if self.channels_last else y

    def for_inference(self) -> Encoder:
        """A frozen copy to run online: BatchNorm folded into the convolutions (EfficientNet) and
        channels-last activations, ~1.5-2x faster on a CPU.  The same features to float rounding
        (~1e-6), and the same fingerprint (that of the weights as trained)."""
        fp = self.fingerprint
        net = self.net.folded() if isinstance(self.net, EfficientNetLite0) else copy.deepcopy(self.net)
        enc = Encoder(net, self.name, tuple(self.mean.flatten().tolist()), tuple(self.std.flatten().tolist()),
                      local=self.local).to(self.mean.device)
        enc._fingerprint, enc.channels_last = fp, True
        return enc.eval().requires_grad_(False)


def build_encoder(name: str = "efficientnet-lite0", weights: str | Path | None = None,
                  pretrained: bool = True) -> Encoder:
    """Build a backbone by id; Lite0 takes the ImageNet checkpoint, VGG16 the user's file."""
    if name in ("efficientnet-lite0", "efficientnet-lite0-head", "efficientnet-lite0-local"):
        head = name.endswith("-head")
        net = load_lite0(head) if pretrained else EfficientNetLite0(head)
        if weights:
            net.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True), strict=True)
        # the checkpoint's (x - 127) / 128
        return Encoder(net, name, (127.0,) * 3, (128.0,) * 3, local=name.endswith("-local"))
    if name == "vgg16":
        net = load_vgg16(weights) if pretrained or weights else VGG16()
        return Encoder(net, name, (123.675, 116.28, 103.53), (58.395, 57.12, 57.375))  # ImageNet mean/std
    raise EncoderError(f"backbone: unknown id {name!r}; choose one of {', '.join(BACKBONES)}")


def weights_fingerprint(net: nn.Module) -> str:
    """SHA-256 (16 hex digits) of a module's state dict: names, dtypes, shapes and bytes, in order."""
    h = hashlib.sha256()
    for name, t in net.state_dict().items():
        t = t.detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}:{t.dtype}:{t.numel()};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def encoder_from_settings(backbone: str, weights: str | Path | None = None, model: str | Path | None = None
                          ) -> Encoder:
    """The encoder the settings name: a train-long model's (``model``), else the backbone with its weights."""
    if model and weights:
        raise EncoderError("settings: give either model (a train-long file) or weights (a backbone file), not both")
    if not model:
        return build_encoder(backbone, weights)
    enc = load_model(model)[0].encoder
    if enc.name != backbone:
        raise EncoderError(f"model file {model}: trained with backbone {enc.name}, the settings say {backbone} "
                           f"(--backbone {enc.name})")
    return enc


class Decoder(nn.Module):
    """Five transposed-conv blocks (stride 2, BatchNorm, ReLU) and a 1x1 conv to RGB.

    Channels ``cin -> 512 -> 256 -> 128 -> 64 -> 32 -> 3``: stride 32 features back to the
    input size.  The output is in the encoder's normalised input space.
    """

    def __init__(self, cin: int, widths: tuple[int, ...] = (512, 256, 128, 64, 32)) -> None:
        super().__init__()
        self.widths = tuple(widths)
        layers: list[nn.Module] = []
        for w in widths:
            layers += [nn.ConvTranspose2d(cin, w, 3, stride=2, padding=1, output_padding=1),
                       nn.BatchNorm2d(w), nn.ReLU(inplace=True)]
            cin = w
        layers.append(nn.Conv2d(cin, 3, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.layers(z)


def decoder_for(encoder: Encoder) -> Decoder:
    """A decoder back to the input size: 5 blocks from stride 32, 4 from the stride-16 patch descriptors."""
    return Decoder(encoder.out_channels, (256, 128, 64, 32) if encoder.local else (512, 256, 128, 64, 32))


class Autoencoder(nn.Module):
    """Encoder + decoder, trained by reconstruction (MSE) without labels."""

    def __init__(self, encoder: Encoder, decoder: Decoder | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder or decoder_for(encoder)

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(rgb))

    def loss(self, rgb: torch.Tensor, reconstruction: torch.Tensor) -> torch.Tensor:
        return nn.functional.mse_loss(reconstruction, self.encoder.normalise(rgb))


def frames_to_tensor(frames: list[np.ndarray] | np.ndarray) -> torch.Tensor:
    """RGB uint8 frames (H, W, 3) -> a (B, 3, H, W) uint8 tensor."""
    arr = np.stack(list(frames)) if not isinstance(frames, np.ndarray) or frames.ndim == 3 else frames
    if arr.ndim == 3:
        arr = arr[None]
    return torch.from_numpy(np.ascontiguousarray(arr)).permute(0, 3, 1, 2)


MODEL_FORMAT = "ivm-model-1"


def save_model(model: Autoencoder, path: str | Path, extra: dict | None = None) -> None:
    """Save encoder and decoder as one file, atomically: weights, architecture and the encoder's fingerprint.

    The decoder records the fingerprint of the encoder it was trained with, so that a decoder
    is never paired with another encoder's features.
    """
    from shared.files import atomic_write
    fp = weights_fingerprint(model.encoder.net)
    model.encoder._fingerprint = fp
    widths = [m.out_channels for m in model.decoder.layers if isinstance(m, nn.ConvTranspose2d)]
    state = {"format": MODEL_FORMAT, "backbone": model.encoder.name, "fingerprint": fp,
             "architecture": {"backbone": model.encoder.name, "decoder_widths": widths,
                              "feature_channels": model.encoder.out_channels},
             "encoder": model.encoder.net.state_dict(), "decoder": model.decoder.state_dict(), **(extra or {})}
    atomic_write(path, lambda tmp: torch.save(state, tmp))


def load_model(path: str | Path) -> tuple[Autoencoder, dict]:
    """Load a model saved by ``save_model`` (weights only, no code from the file), its fingerprint checked."""
    path = Path(path)
    if not path.is_file():
        raise EncoderError(f"model file {path} does not exist")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
        enc = build_encoder(ck["backbone"], pretrained=False)
        enc.net.load_state_dict(ck["encoder"], strict=True)
        widths = tuple(ck.get("architecture", {}).get("decoder_widths") or decoder_for(enc).widths)
        dec = Decoder(enc.out_channels, widths)
        dec.load_state_dict(ck["decoder"], strict=True)
    except EncoderError:
        raise
    except Exception as e:  # noqa: BLE001 - a corrupt file of any kind
        raise EncoderError(f"model file {path}: not a valid ivm model ({type(e).__name__})") from None
    fp = weights_fingerprint(enc.net)
    if ck.get("fingerprint", fp) != fp:
        raise EncoderError(f"model file {path}: its encoder weights are not the ones its decoder was trained with "
                           f"(fingerprint {fp}, recorded {ck['fingerprint']})")
    enc._fingerprint = fp
    return Autoencoder(enc, dec).eval(), ck
