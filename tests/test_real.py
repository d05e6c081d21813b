"""Real weights, real video: the encoder, the memory on real features, losing interest."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from services.encoder import EncoderError, build_encoder, read_image
from services.memory import VisualMemory
from services.memory.reference import PlainMemory

from .conftest import DATA

IMAGENET_CATS = set(range(281, 286))  # tabby, tiger cat, Persian, Siamese, Egyptian cat


def test_lite0_imagenet_weights_classify_a_cat(lite0):
    img = cv2.resize(read_image(DATA / "chelsea.png"), (224, 224), interpolation=cv2.INTER_AREA)
    x = lite0.normalise(torch.from_numpy(img).permute(2, 0, 1)[None])
    with torch.no_grad():
        top5 = lite0.net(x).topk(5).indices[0].tolist()
    assert top5[0] in IMAGENET_CATS, top5


def test_lite0_features_at_stride_32(lite0):
    with torch.no_grad():
        f = lite0(torch.zeros(2, 3, 320, 320, dtype=torch.uint8))
    assert f.shape == (2, 320, 10, 10)


def test_same_padding_without_a_padded_copy_equals_tensorflows_same():
    """The zero-first-row kernel trick of SameConv2d against an explicitly padded input, values and grads."""
    import math

    import torch.nn.functional as F

    from services.encoder.backbones import SameConv2d
    torch.manual_seed(0)
    for k, stride, size, groups in ((3, 2, 32, 1), (3, 2, 33, 1), (5, 2, 20, 4), (5, 2, 21, 4), (3, 1, 16, 4),
                                    (1, 1, 9, 1), (4, 2, 10, 1)):
        conv = SameConv2d(4, 8, k, stride=stride, groups=groups)
        x = torch.randn(2, 4, size, size, requires_grad=True)
        p = max((math.ceil(size / stride) - 1) * stride + k - size, 0)
        want = F.conv2d(F.pad(x, [p // 2, p - p // 2] * 2), conv.weight, conv.bias, stride, 0, 1, groups)
        got = conv(x)
        assert got.shape == want.shape and torch.allclose(got, want, atol=1e-5), (k, stride, size)
        g1 = torch.autograd.grad(got.sum(), (x, conv.weight))
        g2 = torch.autograd.grad(want.sum(), (x, conv.weight))
        assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(g1, g2, strict=True)), (k, stride, size)


def test_inference_copy_gives_the_same_features_and_fingerprint(lite0):
    """BatchNorm folded, channels-last: the features of a real frame to float rounding, the same fingerprint."""
    img = cv2.resize(read_image(DATA / "chelsea.png"), (320, 320), interpolation=cv2.INTER_AREA)
    x = torch.from_numpy(img).permute(2, 0, 1)[None]
    for enc in (lite0, build_encoder("efficientnet-lite0-local")):
        fast = enc.for_inference()
        with torch.no_grad():
            a, b = enc(x), fast(x)
        assert fast.fingerprint == enc.fingerprint and b.is_contiguous()
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(a.abs().max())), float((a - b).abs().max())
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in enc.modules())  # the original is untouched


def test_openvino_runs_the_same_features_as_torch_and_caches_its_conversion(bikes, tmp_path, monkeypatch):
    """The default CPU runtime is OpenVINO: features of real frames equal torch's to float rounding, for the
    local and the paper backbone; the converted model is cached, and a damaged cache entry is converted again."""
    from services.encoder import FrameSource
    from services.encoder.extract import build_extractor
    from shared.config import IvmConfig
    monkeypatch.setenv("IVM_CACHE", str(tmp_path / "cache"))
    frames = [f for _, f in FrameSource(bikes, 320, limit=40)][::10]
    torch_features = {}
    for preset in ("local", "paper"):
        ov, pt = build_extractor(IvmConfig(preset=preset)), build_extractor(IvmConfig(preset=preset,
                                                                                     encoder_runtime="torch"))
        assert (ov.runtime, pt.runtime) == ("openvino", "torch")
        a, b = ov(frames, ["s"] * 4), pt(frames, ["s"] * 4)
        assert a.shape == b.shape and float((a - b).abs().max()) < 1e-4, float((a - b).abs().max())
        torch_features[preset] = b
    cached = sorted((tmp_path / "cache" / "openvino").iterdir())
    assert [p.name.split("-e")[0] for p in cached] == ["efficientnet-lite0", "efficientnet-lite0-local"]
    (cached[1] / "model.xml").write_text("garbage")
    again = build_extractor(IvmConfig())
    assert float((again(frames[:1], ["t"]) - torch_features["local"][:1]).abs().max()) < 1e-4
    assert (cached[1] / "model.xml").read_text() != "garbage"  # converted again and cached anew


def test_openvino_runs_where_its_cache_cannot_be_written(tmp_path, monkeypatch):
    """A cache folder that cannot be made (here: a file in its way) costs a conversion at each start, nothing else."""
    from services.encoder.extract import build_extractor
    from shared.config import IvmConfig
    (tmp_path / "cache").write_text("a file, not a folder")
    monkeypatch.setenv("IVM_CACHE", str(tmp_path / "cache"))
    ex = build_extractor(IvmConfig(preset="paper", input_size=64))
    assert ex.runtime == "openvino" and ex([np.zeros((64, 64, 3), np.uint8)]).shape == (1, 320, 2, 2)
    assert (tmp_path / "cache").read_text() == "a file, not a folder"


def test_openvino_asked_for_where_it_cannot_run_is_a_clear_error():
    from services.encoder.runtime import resolve_runtime
    with pytest.raises(EncoderError, match="runs on a CPU only, the device is cuda"):
        resolve_runtime("openvino", "cuda")
    assert resolve_runtime("auto", "cuda") == "torch" and resolve_runtime("auto", "cpu") == "openvino"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU on this machine")
def test_ivm_up_on_cuda_scores_as_the_cpu_does(tmp_path, bikes):
    """``ivm up --device cuda``: the encoder and the memory on the GPU, end to end through the three services;
    every frame scored, the scores those of ``ivm run`` on the CPU (to float rounding and its consequences)."""
    import subprocess
    import sys

    import yaml

    from services.encoder import FrameSource

    from .conftest import clean_env, run_ivm
    clip = tmp_path / "clip"
    clip.mkdir()
    for i, f in FrameSource(bikes, None, limit=40):
        cv2.imwrite(str(clip / f"{i:03d}.png"), f[..., ::-1])
    from ivm.netutil import free_port
    port = free_port()
    cfg = {"robot": "gpu", "hub": [f"tcp/127.0.0.1:{port}"], "router": None,
           "zenoh": {"mode": "peer", "connect": [f"tcp/127.0.0.1:{port}"], "listen": ["tcp/127.0.0.1:0"]},
           "cameras": [{"name": "front", "source": str(clip)}], "scorer": {"results_dir": str(tmp_path / "gpu")},
           "settings": {"device": "cuda"}}
    (tmp_path / "gpu.yaml").write_text(yaml.safe_dump(cfg))
    up = subprocess.run([sys.executable, "-m", "ivm", "up", "-c", str(tmp_path / "gpu.yaml"), "--exit-when-done",
                         "--run-dir", str(tmp_path / "run")], capture_output=True, text=True, timeout=600,
                        env=clean_env())
    assert up.returncode == 0, up.stderr[-2000:]
    logs = {p.stem: p.read_text() for p in (tmp_path / "run").glob("*.log")}
    # the services say where they run: a --device ignored somewhere would compare the CPU with itself
    assert all(" on cuda" in logs.get(service, "") for service in ("encoder", "memory")), logs
    run_ivm("run", str(clip), "--out", str(tmp_path / "cpu"), "--device", "cpu")
    gpu = np.loadtxt(tmp_path / "gpu" / "front.txt", usecols=1)
    cpu = np.loadtxt(tmp_path / "cpu" / "results.txt", usecols=1)
    assert len(gpu) == len(cpu) == 40
    # float rounding differs on the GPU, and a cosine at the memory's match threshold may then write otherwise
    assert np.corrcoef(gpu, cpu)[0, 1] > 0.999 and np.abs(gpu - cpu).max() < 0.05 * np.abs(cpu).max(), (gpu, cpu)


def test_vgg16_is_the_papers_pool5_and_needs_weights(tmp_path):
    with pytest.raises(EncoderError, match="no ImageNet VGG16 weights"):
        build_encoder("vgg16")
    enc = build_encoder("vgg16", pretrained=False)
    with torch.no_grad():
        assert enc(torch.zeros(1, 3, 320, 320, dtype=torch.uint8)).shape == (1, 512, 10, 10)
    path = tmp_path / "vgg.pt"
    torch.save(enc.net.state_dict(), path)
    loaded = build_encoder("vgg16", weights=path)
    assert torch.equal(loaded.net.features[0].weight, enc.net.features[0].weight)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(EncoderError, match="cannot read weights"):
        build_encoder("vgg16", weights=bad)


def _oracle(feats: torch.Tensor) -> tuple[list[float], dict[int, torch.Tensor]]:
    """The plain equations in float64 over the frames: each step's score, and the readings every 25th frame."""
    plain = PlainMemory(VisualMemory(100, 320, 10, 10, seed=0, dtype=torch.float64).state)
    scores, readings = [], {}
    for t, x in enumerate(feats):
        if t % 25 == 0:
            readings[t] = plain.read(x.double()).features
        scores.append(plain.online_step(x.double()))
    return scores, readings


def _worst_gap(feats: torch.Tensor, dtype: torch.dtype, oracle) -> tuple[float, float]:
    """The fast memory in ``dtype`` against the oracle (which starts from the same seeded state, in float64: a
    float32 memory's start is that state rounded, 1.3e-7 apart)."""
    mem = VisualMemory(100, 320, 10, 10, seed=0, dtype=dtype)
    scores, readings = oracle
    worst_s, worst_f = 0.0, 0.0
    for t, x in enumerate(feats):
        if t in readings:  # readings, compared relative to their size
            a, b = mem.read(x.to(dtype)).features.double(), readings[t]
            worst_f = max(worst_f, float((a - b).norm() / b.norm()))
        worst_s = max(worst_s, abs(mem.online_step(x.to(dtype)) - scores[t]))
    return worst_s, worst_f


def test_online_steps_on_real_features_match_the_oracle(bikes_features):
    """Same arithmetic precision on both sides: the fast route (sparsity included) is the same maths.

    In float32 both the plain equations and the fast memory drift from the float64 truth by up
    to ~5e-5 on this clip (the tangent amplifies rounding near D = 1); that cost is bounded here too.
    """
    # 250 steps: the clip's first half (a cut at 30) twice, so that scenes come back (D near 1, where the tangent
    # amplifies rounding most)
    feats = torch.cat([bikes_features[:125], bikes_features[:125]])
    oracle = _oracle(feats)  # once: the plain equations are the slow side
    worst_s, worst_f = _worst_gap(feats, torch.float64, oracle)
    assert worst_s < 1e-5, worst_s
    assert worst_f < 1e-4, worst_f
    worst_s32, worst_f32 = _worst_gap(feats, torch.float32, oracle)
    assert worst_s32 < 2e-4 and worst_f32 < 1e-3, (worst_s32, worst_f32)


def test_losing_interest_faster_with_a_larger_write_rate(bikes_features):
    clip = bikes_features[40:70]  # one scene, shown three times
    drops = {}
    for rate in (1.0, 0.2):
        mem = VisualMemory(100, 320, 10, 10, write_rate=rate, seed=0)
        scores = np.array([mem.online_step(x) for x in torch.cat([clip] * 3)])
        first, third = scores[:30].mean(), scores[60:].mean()
        assert third < first
        drops[rate] = first - third
    assert drops[1.0] > drops[0.2]


def test_scene_cuts_score_higher_than_the_frames_before(bikes_features):
    mem = VisualMemory(1000, 320, 10, 10, seed=0)
    scores = np.array([mem.online_step(x) for x in bikes_features])
    for cut in (30, 187, 242):
        before = scores[cut - 15:cut - 1]
        after = scores[cut:cut + 2].max()
        assert after > before.max() + 0.3, (cut, after, before.max())
