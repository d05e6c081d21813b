"""Encoder core: backbones, decoder, frame sources, cameras (no Zenoh; `service.py` is the Zenoh service)."""

from .backbones import VGG16, EfficientNetLite0, EncoderError, load_lite0, load_vgg16
from .model import BACKBONES, Autoencoder, Decoder, Encoder, build_encoder, frames_to_tensor, load_model, save_model
from .sources import FrameSource, SourceError, decode_image, read_image

__all__ = ["BACKBONES", "Autoencoder", "Decoder", "EfficientNetLite0", "Encoder", "EncoderError", "FrameSource",
           "SourceError", "VGG16", "build_encoder", "decode_image", "frames_to_tensor", "load_lite0", "load_model",
           "load_vgg16", "read_image", "save_model"]
