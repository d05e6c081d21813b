"""Shared fixtures: the real bundled video and its EfficientNet-Lite0 features."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def bikes() -> Path:
    from ivm.data import bundled_video
    return bundled_video("bikes.mp4")


@pytest.fixture(scope="session")
def lite0():
    from services.encoder import build_encoder
    torch.set_num_threads(2)
    return build_encoder("efficientnet-lite0")


@pytest.fixture(scope="session")
def bikes_features(bikes, lite0) -> torch.Tensor:
    """(250, 320, 10, 10) features of every frame of bikes.mp4 at 320x320."""
    from ivm.pipeline import encode_source
    from services.encoder import FrameSource
    return torch.stack([x for _, _, x in encode_source(lite0, FrameSource(bikes, 320), 16)])
