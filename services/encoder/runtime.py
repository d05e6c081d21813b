"""Where the encoder's forward pass runs: torch, or OpenVINO on a CPU.

OpenVINO runs the same network with the same weights, converted from the torch module once for
each input shape (~4 s; kept in the cache folder, ``$IVM_CACHE`` or ``~/.cache/ivm``, named by the
weights' fingerprint, so a restart loads it in ~0.2 s), and gives the same features to float rounding
(~1e-7).  On a 2-core
Xeon (AVX-512, no VNNI) Lite0 to block 10 at 320 px takes 18-19 ms a frame there against
37-38 ms in torch with 2 threads, 30 ms against 55 ms with one (``bench/README.md``).

``resolve_runtime`` turns the setting into the one that runs: ``auto`` is OpenVINO on a CPU where
the package imports, else torch; ``openvino`` asked for where it cannot run is an error.

Example::

    >>> import torch
    >>> from services.encoder import build_encoder
    >>> enc = build_encoder("efficientnet-lite0-local", pretrained=False).eval()
    >>> resolve_runtime("torch", "cpu")
    'torch'
    >>> forward = OpenVinoForward(enc, threads=1)  # doctest: +SKIP
    >>> forward(torch.zeros(1, 3, 64, 64, dtype=torch.uint8)).shape  # doctest: +SKIP
    torch.Size([1, 232, 4, 4])
"""

from __future__ import annotations

import copy
import importlib.util
import os
import shutil
import tempfile
import threading
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .backbones import EncoderError

RUNTIMES = ("auto", "openvino", "torch")


def cache_dir() -> Path:
    """Where converted models are kept: ``$IVM_CACHE``, else ``$XDG_CACHE_HOME/ivm``, else ``~/.cache/ivm``."""
    if os.environ.get("IVM_CACHE"):
        return Path(os.environ["IVM_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ivm"


def openvino_available() -> bool:
    return importlib.util.find_spec("openvino") is not None


def resolve_runtime(runtime: str, device: str) -> str:
    """The runtime that runs for a setting (``auto``, ``openvino``, ``torch``) on ``device``."""
    if runtime not in RUNTIMES:
        raise EncoderError(f"encoder_runtime: unknown runtime {runtime!r}; choose one of {', '.join(RUNTIMES)}")
    cpu = torch.device(device).type == "cpu"
    if runtime == "auto":
        return "openvino" if cpu and openvino_available() else "torch"
    if runtime == "openvino":
        if not cpu:
            raise EncoderError(f"encoder_runtime openvino runs on a CPU only, the device is {device} "
                               "(--encoder-runtime torch)")
        if not openvino_available():
            raise EncoderError("encoder_runtime openvino: the package openvino is not installed (pip install openvino)")
    return runtime


class OpenVinoForward:
    """An encoder's forward pass in OpenVINO: uint8 RGB (B, 3, H, W) in, float32 features (B, C, h, w) out.

    One compiled model per input shape, made at its first frame (converted, or read from the cache);
    ``threads`` CPU threads (0: OpenVINO's default, every core).  ``encoder`` is an ``Encoder``: its
    ``name``, ``local`` and ``fingerprint`` name the cached model."""

    def __init__(self, encoder: nn.Module, threads: int = 0) -> None:
        import openvino as ov

        self._ov, self._core = ov, ov.Core()
        self.threads = int(threads)
        self.tag = f"{encoder.name}-{encoder.fingerprint}-ov{ov.get_version().split('-')[0]}"
        self.module = copy.copy(encoder)
        self.module.channels_last = False  # OpenVINO picks its own layout
        self._requests: dict[tuple[int, ...], object] = {}
        self._lock = threading.Lock()

    def _request(self, rgb: torch.Tensor):
        shape = tuple(rgb.shape)
        if shape not in self._requests:
            model = self._model(rgb)
            config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": "f32"}
            if self.threads:
                config["INFERENCE_NUM_THREADS"] = self.threads
            self._requests[shape] = self._core.compile_model(model, "CPU", config).create_infer_request()
        return self._requests[shape]

    def _model(self, rgb: torch.Tensor):
        """The converted model for this input's shape: from the cache, else converted and cached (atomically: a
        folder renamed into place, so that a reader never sees half a model)."""
        name = f"{self.tag}-{'x'.join(map(str, rgb.shape))}"
        where = cache_dir() / "openvino" / name
        if (where / "model.xml").is_file() and (where / "model.bin").is_file():
            try:
                return self._core.read_model(str(where / "model.xml"))
            except Exception:  # noqa: BLE001 - a damaged cache entry: converted again below, and replaced
                shutil.rmtree(where, ignore_errors=True)
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")  # the tracer's notes on shape arithmetic, fixed by the static shape
            model = self._ov.convert_model(self.module, example_input=rgb, input=[tuple(rgb.shape)])
        tmp: Path | None = None
        try:
            where.parent.mkdir(parents=True, exist_ok=True)
            tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=where.parent))
            self._ov.save_model(model, str(tmp / "model.xml"), compress_to_fp16=False)  # the weights as they are
            tmp.rename(where)
            tmp = None
        except Exception:  # noqa: BLE001 - a read-only or full disk, or another process cached it meanwhile: runs
            pass
        finally:
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
        return model

    def __call__(self, rgb: torch.Tensor) -> torch.Tensor:
        if rgb.dtype != torch.uint8 or rgb.dim() != 4:
            raise EncoderError(f"encoder input: expected uint8 (B, 3, H, W), got {rgb.dtype} {tuple(rgb.shape)}")
        with self._lock:
            out = self._request(rgb).infer({0: np.ascontiguousarray(rgb.numpy())})[0]
            return torch.from_numpy(np.array(out, dtype=np.float32))  # a copy: the request reuses its buffer
