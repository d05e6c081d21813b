"""The feature cache (``ivm/featcache.py``): read back what was encoded, never a stale or altered file."""

from __future__ import annotations

import io

import numpy as np
import torch

from ivm.featcache import FeatureCache
from services.encoder import build_encoder
from services.encoder.extract import Extractor


def frames(seed: int, n: int = 3) -> list[np.ndarray]:
    return list(np.random.default_rng(seed).integers(0, 255, (n, 64, 64, 3), dtype=np.uint8))


def test_a_clip_is_encoded_once_and_read_back_equal_and_other_frames_or_settings_are_encoded_anew(tmp_path):
    ex = Extractor(build_encoder("efficientnet-lite0", pretrained=False).eval(), 64)
    cache, clip = FeatureCache(tmp_path), frames(0)
    first = cache.encoded(ex, clip, lambda: ex(clip))
    again = FeatureCache(tmp_path).encoded(ex, clip, lambda: torch.full_like(first, float("nan")))
    assert torch.equal(first, again) and (cache.hits, cache.misses) == (0, 1)
    other = frames(0)
    other[2][0, 0, 0] ^= 1  # one pixel of one frame
    assert cache.key(ex, other) != cache.key(ex, clip)
    motion = Extractor(ex.encoder, 64, motion=True)
    assert len({cache.key(ex, clip), cache.key(motion, clip), cache.key(ex, clip, tag="x")}) == 3


def test_an_altered_torn_or_misplaced_file_is_encoded_again_and_replaced(tmp_path):
    ex = Extractor(build_encoder("efficientnet-lite0", pretrained=False).eval(), 64)
    cache, clip = FeatureCache(tmp_path), frames(1)
    good = cache.encoded(ex, clip, lambda: ex(clip))
    key = cache.key(ex, clip)
    path = cache.path(key)
    with np.load(path) as z:  # a feature changed, the stored key and digest kept
        x, k, d = z["x"].copy(), z["key"], z["digest"]
    x.flat[7] += 1.0
    buf = io.BytesIO()
    np.savez(buf, x=x, key=k, digest=d)
    path.write_bytes(buf.getvalue())
    assert cache.get(key) is None and cache.bad == 1
    assert torch.equal(cache.encoded(ex, clip, lambda: ex(clip)), good) and cache.misses == 2  # and replaced
    assert torch.equal(cache.get(key), good)
    path.write_bytes(path.read_bytes()[:100])  # torn
    assert cache.get(key) is None and cache.bad == 3
    cache.encoded(ex, clip, lambda: ex(clip))
    other = frames(2)
    cache.path(cache.key(ex, other)).write_bytes(path.read_bytes())  # another clip's file under this key
    assert cache.get(cache.key(ex, other)) is None and cache.bad == 5
    assert torch.equal(cache.get(key), good)  # the positive control: the good file reads back


def test_bench_ucsd_with_a_feature_cache_encodes_each_clip_once_and_scores_as_before(bikes, tmp_path):
    """A UCSD-layout set made of real video: bikes.mp4's first shot to learn, then a test clip of that shot and the
    next (cut at frame 30, labelled anomalous); run twice with one cache: the second run encodes nothing."""
    import cv2

    from ivm.bench.ucsd import bench_ucsd
    from services.encoder import FrameSource
    from shared.config import IvmConfig
    video = [f for _, f in FrameSource(bikes, 320)][:44]
    for name, part in (("training/01", video[:20]), ("testing/01", video[12:44])):
        (tmp_path / name).mkdir(parents=True)
        for t, f in enumerate(part):
            cv2.imwrite(str(tmp_path / name / f"{t:03d}.jpg"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    np.save(tmp_path / "frame_labels_x.npy", (np.arange(12, 44) >= 30).astype(np.uint8)[None])
    cache = FeatureCache(tmp_path / "features")
    first = bench_ucsd(tmp_path, IvmConfig(), cache=cache)
    assert (cache.hits, cache.misses) == (0, 2)  # the training clip and the test clip, each encoded whole
    again = bench_ucsd(tmp_path, IvmConfig(), cache=cache)
    assert (cache.hits, cache.misses) == (2, 2) and again == first
    assert first["frames"] == 32 and first["auc"] > 0.5  # the new shot's frames above the learnt one's
