"""The three learning stages in one process: long-term, short-term and online (paper Sec. 4).

These functions wire the pure cores together (encoder, memory, ranking); the CLI and the
Zenoh services call them.  Nothing here uses a later frame to score an earlier one.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from services.encoder import Autoencoder, Encoder, FrameSource, frames_to_tensor
from services.encoder.extract import Extractor, as_extractor
from services.encoder.model import encoder_from_settings, load_model, save_model
from services.memory.build import Memory, open_memory
from services.memory.cubes import merge_cubes, split_cubes, step_frames
from services.memory.errors import MemoryInputError
from services.memory.local import LocalNovelty
from services.scorer import StreamRanker
from shared.config import IvmConfig
from shared.files import atomic_write


class Progress:
    """Progress on stderr (``stream``: another): a line every ``every`` seconds with rate and ETA.  The stderr
    of when it prints, not of when this module was imported (one redirected then may be closed by now)."""

    def __init__(self, what: str, total: int = 0, every: float = 2.0, stream=None) -> None:
        self.what, self.total, self.every, self.stream = what, total, every, stream
        self.start = self.last = time.monotonic()
        self.count = 0

    def update(self, n: int = 1, note: str = "") -> None:
        self.count += n
        now = time.monotonic()
        if now - self.last >= self.every or (self.total and self.count >= self.total):
            self.last = now
            rate = self.count / max(now - self.start, 1e-9)
            tot = f"/{self.total}" if self.total else ""
            eta = f", eta {max(self.total - self.count, 0) / rate:.0f}s" if self.total and rate > 0 else ""
            print(f"  {self.what} {self.count}{tot} ({rate:.1f}/s{eta}){' ' + note if note else ''}",
                  file=sys.stderr if self.stream is None else self.stream, flush=True)


def memory_for(cfg: IvmConfig, encoder: Encoder | Extractor, path: str | Path | None = None) -> Memory:
    """A memory for this encoder's features (c, H, W): fresh, or the one saved at ``path`` (checked against
    them and the encoder's fingerprint)."""
    ex = as_extractor(encoder, cfg.input_size)
    return open_memory(cfg, ex.shape, ex.name, path, ex.fingerprint)


def batched(it: Iterable, n: int) -> Iterator[list]:
    buf: list = []
    for x in it:
        buf.append(x)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf


def configured_fingerprint(cfg: IvmConfig) -> str:
    """The fingerprint of the encoder the settings name (a hash of its weights, as its features carry it)."""
    from services.encoder.model import encoder_from_settings
    return encoder_from_settings(cfg.backbone, cfg.weights, cfg.model).fingerprint


def encode_source(encoder: Encoder | Extractor, source: FrameSource, batch_size: int, what: str = "frames"
                  ) -> Iterator[tuple[int, np.ndarray, torch.Tensor]]:
    """(index, frame, features) for every frame of a source, encoded in batches, with progress.

    With an ``Extractor`` whose motion is on, the source is one stream (its motion cue starts
    afresh at the source's first frame)."""
    ex = as_extractor(encoder, source.size if isinstance(source.size, int) else 320)
    ex.reset(str(source.spec))
    prog = Progress(what, len(source))
    for batch in batched(source, batch_size):
        feats = ex([f for _, f in batch], [str(source.spec)] * len(batch))
        for (i, frame), x in zip(batch, feats, strict=True):
            yield i, frame, x
        prog.update(len(batch))


def encode_ahead(encoder: Encoder | Extractor, source: FrameSource, batch_size: int, what: str = "frames"
                 ) -> Iterator[tuple[int, np.ndarray, torch.Tensor]]:
    """``encode_source``, run ``ahead`` of its consumer when the source has a known length.  A live source (its
    length unknown) is read by the consumer's thread, as it comes: its newest frame is taken when the consumer is
    free, and its own Ctrl-C handler works only in the main thread."""
    frames = encode_source(encoder, source, batch_size, what)
    return ahead(frames, depth=2 * batch_size) if len(source) else frames


def ahead(items: Iterable, depth: int = 2) -> Iterator:
    """The items of ``items``, produced in a thread up to ``depth`` ahead of the consumer.

    The encoder (OpenVINO, torch, OpenCV's flow: all release the GIL) then works on the next
    batch while the memory steps this one: on 2 cores the demo runs ~7% faster (``encode_ahead``
    uses it for sources of known length only).  An exception of the producer is raised here, in
    order; leaving the loop early stops it."""
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    done, stop = object(), threading.Event()

    def put(entry: tuple) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce() -> None:
        try:
            for item in items:
                if not put((item, None)):
                    return
            put((done, None))
        except BaseException as e:  # noqa: BLE001 - handed to the consumer, which raises it
            put((done, e))

    thread = threading.Thread(target=produce, name="ivm-encode-ahead", daemon=True)
    thread.start()
    try:
        while True:
            item, error = q.get()
            if item is done:
                if error is not None:
                    raise error
                return
            yield item
    finally:
        stop.set()
        thread.join(timeout=5)


@dataclass
class FrameResult:
    index: int
    score: float  # after smoothing
    raw: float
    rank: int
    interesting: bool
    novelty: np.ndarray  # (gh, gw) the novelty map (local mode) or per-position 1 - cosine (paper mode)


@dataclass
class OnlineRun:
    """What ``run_online`` produced."""

    frames: list[FrameResult] = field(default_factory=list)
    top: list[tuple[int, float]] = field(default_factory=list)
    thumbs: dict[int, np.ndarray] = field(default_factory=dict)
    seconds: float = 0.0


class OnlineScorer:
    """Online learning for one stream: encoder features -> memory step -> ranking."""

    def __init__(self, memory: Memory, cfg: IvmConfig, stream: str = "") -> None:
        self.memory, self.cfg, self.stream = memory, cfg, stream
        self.ranker = StreamRanker.from_config(cfg)

    def step(self, features: torch.Tensor) -> tuple[float, np.ndarray, object]:
        """Online step of one frame's features (c, H, W): its raw score, novelty map, ranking."""
        res = step_frames(self.memory, features, "step", self.cfg.cube_reduce, [self.stream])  # read, score, write
        raw = res.scores[0]
        return raw, res.novelty[0].numpy(), self.ranker.push(raw)


def run_online(source: FrameSource, cfg: IvmConfig, encoder: Encoder | Extractor, memory: Memory,
               keep_thumbs: int = 12, on_result: Callable[[FrameResult], None] | None = None) -> OnlineRun:
    """Score every frame of a stream online: read, score, then write; no later frame is used.

    ``on_result`` is called with each frame's result as soon as it is scored (``--mcap``)."""
    scorer = OnlineScorer(memory, cfg, str(source.spec))
    run = OnlineRun()
    t0 = time.monotonic()
    for i, frame, x in encode_ahead(encoder, source, cfg.batch_size):
        raw, nov, ranked = scorer.step(x)
        run.frames.append(FrameResult(i, ranked.score, raw, ranked.rank, ranked.interesting, nov))
        if on_result is not None:
            on_result(run.frames[-1])
        top_ids = {j for j, _ in scorer.ranker.top()[:keep_thumbs]}  # stream positions
        if ranked.frame in top_ids:
            run.thumbs[i] = frame
        for k in [k for k in run.thumbs if k not in {run.frames[j].index for j in top_ids}]:
            del run.thumbs[k]
    run.seconds = time.monotonic() - t0
    run.top = [(run.frames[j].index, s) for j, s in scorer.ranker.top()]
    if not run.frames:
        raise MemoryInputError(f"source {source.spec}: gave no readable frame")
    return run


def write_results(run: OnlineRun, path: Path) -> None:
    """DIR/results.txt in the SubT format: one line 'frame_index score' per frame."""
    def w(tmp: Path) -> None:
        tmp.write_text("".join(f"{f.index} {f.score:.6f}\n" for f in run.frames))
    atomic_write(path, w)


def save_maps(run: OnlineRun, path: Path) -> None:
    """DIR/maps.npy: float32 (frames, gh, gw), row 0 at the top of the frame, the grid covering it all."""
    maps = np.stack([f.novelty for f in run.frames]).astype(np.float32)
    atomic_write(path, lambda p: np.save(p, maps, allow_pickle=False))


def save_online_outputs(run: OnlineRun, out: Path, source: str, cfg: IvmConfig, top_n: int = 8,
                        maps: bool = False) -> dict:
    """results.txt, summary.json and the pictures (montage, timeline, heat maps) in out; maps.npy if asked."""
    from . import plots
    out.mkdir(parents=True, exist_ok=True)
    write_results(run, out / "results.txt")
    if maps:
        save_maps(run, out / "maps.npy")
    top = run.top[:top_n]
    by_index = {f.index: f for f in run.frames}
    plots.timeline(run, out / "timeline.png", [i for i, _ in top], title=f"interestingness of {Path(source).name}",
                   floor=cfg.interest_floor)
    shown = [(i, s) for i, s in top if i in run.thumbs]
    plots.montage([run.thumbs[i] for i, _ in shown], [f"frame {i}  {s:.3f}" for i, s in shown], out / "top_frames.png")
    plots.heatmaps([run.thumbs[i] for i, _ in shown], [by_index[i].novelty for i, _ in shown],
                   [f"frame {i}" for i, _ in shown], out / "heatmaps.png",
                   vmax=1.0 if cfg.mode == "paper" else None)
    summary = {"source": str(source), "frames": len(run.frames), "seconds": round(run.seconds, 2),
               "fps": round(len(run.frames) / max(run.seconds, 1e-9), 2),
               "top": [{"frame": i, "score": round(s, 6)} for i, s in run.top],
               "interesting": [f.index for f in run.frames if f.interesting],
               "config": cfg.model_dump(mode="json"),
               "files": {k: str(out / v) for k, v in (("results", "results.txt"), ("timeline", "timeline.png"),
                                                       ("top_frames", "top_frames.png"),
                                                       ("heatmaps", "heatmaps.png"))}}
    if maps:
        summary["files"]["maps"] = str(out / "maps.npy")
    atomic_write(out / "summary.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
    return summary


# ---------------------------------------------------------------------------- short-term learning
@torch.no_grad()
def learn_short_local(sources: list[FrameSource], cfg: IvmConfig, encoder: Encoder | Extractor, memory: LocalNovelty,
                      log: Callable[[str], None] = print, encode: Callable = encode_ahead) -> list[dict]:
    """Short-term learning of patch memories: one pass, each frame read (scored) then written.

    Every patch unlike the stored ones takes its own cube at once, so one pass learns the
    images; the scores of the second half of the frames, read before they are written, fix
    each cue's scale (what "normal" novelty is on this site).  ``encode``: how a source's frames become features
    (``encode_ahead``'s signature; a feature cache's, ``ivm.featcache.cached_encode``).
    """
    t0, cues, total = time.monotonic(), [], 0.0
    for src in sources:
        for _, _, x in encode(encoder, src, cfg.batch_size, what=f"learning {Path(src.spec).name}"):
            res = memory.learn(x, str(src.spec))
            cues.append(res.cue_scores)
            total += res.score
        memory.forget_stream(str(src.spec))
    if not cues:
        raise MemoryInputError("learn-short: no readable image in the inputs")
    scales = memory.calibrate(cues[len(cues) // 2:])
    rec = {"epoch": 1, "loss": total / len(cues), "frames": len(cues), "seconds": time.monotonic() - t0,
           "kind": "mean frame novelty before writing", "scales": {k: [v.familiar, v.unit] for k, v in scales.items()}}
    log(f"learned {len(cues)} frames in {rec['seconds']:.1f}s; cubes in use "
        + ", ".join(f"{k} {m.used}/{m.n}" for k, m in memory.mems.items()) + "; scales (familiar, unit) "
        + ", ".join(f"{k} {v.familiar:.4f}, {v.unit:.4f}" for k, v in scales.items()))
    return [rec]


def learn_short(sources: list[FrameSource], cfg: IvmConfig, encoder: Encoder | Extractor, memory: Memory,
                decoder: torch.nn.Module | None = None, epochs: int = 10, patience: int = 2, min_delta: float = 0.01,
                log: Callable[[str], None] = print, encode: Callable | None = None) -> list[dict]:
    """Short-term learning (Sec. 4.2): write then read each image with the frozen model.

    The loss per epoch is the decoder's reconstruction MSE of the reading when a decoder is
    given (the paper's signal), else the feature-space MSE between reading and encoding.
    Stops when the loss improves by less than ``min_delta`` (relative) ``patience`` times.  ``encode``: how a
    source's frames become (index, frame, features) (default: encoded here; ``ivm.featcache.cached_encode``).
    """
    if isinstance(memory, LocalNovelty):
        return learn_short_local(sources, cfg, encoder, memory, log, encode or encode_ahead)
    enc = as_extractor(encoder, cfg.input_size).encoder
    feats, frames_of = [], encode or encode_source
    for src in sources:
        for _, frame, x in frames_of(encoder, src, cfg.batch_size, what=f"encoding {Path(src.spec).name}"):
            feats.append((frame, x) if decoder is not None else (None, x))
    if not feats:
        raise MemoryInputError("learn-short: no readable image in the inputs")
    history: list[dict] = []
    best, stale = math.inf, 0
    for epoch in range(1, epochs + 1):
        t0 = time.monotonic()
        total, recon, count = 0.0, 0.0, 0
        prog = Progress(f"epoch {epoch}", len(feats))
        for frame, x in feats:
            tiles = split_cubes(x, (memory.h, memory.w))
            res = memory.learn_step_batch(tiles)  # write, then read
            f = res.reading.features.float()
            total += float(torch.nn.functional.mse_loss(f, tiles.float()))
            if decoder is not None:
                H, W = x.shape[-2:]
                reading = merge_cubes(f, (H // memory.h, W // memory.w))
                rgb = frames_to_tensor([frame])
                recon += float(torch.nn.functional.mse_loss(decoder(reading[None]), enc.normalise(rgb)))
            count += 1
            prog.update()
        loss = (recon if decoder is not None else total) / count
        rec = {"epoch": epoch, "loss": loss, "feature_mse": total / count, "seconds": time.monotonic() - t0,
               "kind": "decoder reconstruction MSE" if decoder is not None else "feature MSE (no decoder given)"}
        history.append(rec)
        log(f"epoch {epoch}: loss {loss:.5f} ({rec['kind']}; feature MSE {total / count:.5f}, "
            f"{rec['seconds']:.1f}s, cubes in use {memory.cubes_in_use()})")
        if best - loss < min_delta * abs(best if math.isfinite(best) else loss):
            stale += 1
            if stale >= patience:
                log(f"stopping: loss plateaued (improved < {min_delta:.0%} for {patience} epochs)")
                break
        else:
            stale = 0
        best = min(best, loss)
    return history


# ---------------------------------------------------------------------------- long-term learning
def shuffled_frames(sources: list[FrameSource], buffer: int, gen: torch.Generator, max_frames: int | None = None
                    ) -> Iterator[np.ndarray]:
    """The sources' frames streamed in a shuffled order: a buffer of ``buffer`` frames, one drawn at
    random as each new frame comes in (memory bounded by the buffer, whatever the data's size)."""
    pool: list[np.ndarray] = []
    count = 0
    for src in sources:
        for _, frame in src:
            if max_frames and count >= max_frames:
                break
            count += 1
            if len(pool) < buffer:
                pool.append(frame)
                continue
            i = int(torch.randint(len(pool), (1,), generator=gen))
            yield pool[i]
            pool[i] = frame
    for i in torch.randperm(len(pool), generator=gen).tolist():
        yield pool[i]


def train_long(sources: list[FrameSource], cfg: IvmConfig, out: Path, epochs: int = 2, lr: float = 1e-3,
               fine_tune: bool = False, resume: bool = True, max_frames: int | None = None,
               log: Callable[[str], None] = print, buffer: int = 512) -> list[dict]:
    """Long-term learning (Sec. 4.1): unsupervised reconstruction, encoder frozen by default.

    Frames are streamed from the sources at every epoch (folders or videos of any size: at most
    ``buffer`` frames are held, for shuffling).  The model (encoder + decoder, one file with the
    encoder's fingerprint) is saved after every epoch to ``out``, and a checkpoint (model,
    optimiser, epoch) to ``out`` + ".ckpt"; with ``resume`` an existing one is continued.
    ``cfg.model`` starts from an earlier model's encoder.
    """
    ckpt_path = out.with_name(out.name + ".ckpt")
    encoder = encoder_from_settings(cfg.backbone, cfg.weights, cfg.model)
    model = Autoencoder(encoder)
    for p in model.encoder.parameters():
        p.requires_grad_(fine_tune)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=lr)
    start = 1
    if resume and ckpt_path.exists():
        try:
            ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
            model.decoder.load_state_dict(ck["decoder"])
            model.encoder.net.load_state_dict(ck["encoder"])
            opt.load_state_dict(ck["optimizer"])
            start = int(ck["epoch"]) + 1
            log(f"resuming from {ckpt_path} after epoch {start - 1}")
        except Exception as e:  # noqa: BLE001
            raise MemoryInputError(f"checkpoint {ckpt_path}: cannot resume ({type(e).__name__}); "
                                   "delete it to restart") from None
    known = sum(len(src) for src in sources)
    total = min(known, max_frames) if max_frames and known else known
    history = []
    for epoch in range(start, epochs + 1):
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)  # a resumed epoch draws the same order
        model.train()
        if not fine_tune:
            model.encoder.eval()  # frozen BatchNorm statistics too
        loss_sum, count, t0 = 0.0, 0, time.monotonic()
        prog = Progress(f"epoch {epoch}/{epochs}", total)
        for batch in batched(shuffled_frames(sources, buffer, gen, max_frames), cfg.batch_size):
            rgb = frames_to_tensor(batch)
            with torch.set_grad_enabled(fine_tune):
                z = model.encoder(rgb)
            loss = model.loss(rgb, model.decoder(z))
            opt.zero_grad()
            loss.backward()
            opt.step()
            loss_sum += float(loss) * len(batch)
            count += len(batch)
            prog.update(len(batch), f"loss {loss_sum / count:.4f}")
        if not count:
            raise MemoryInputError("train-long: no readable frame in the inputs")
        rec = {"epoch": epoch, "loss": loss_sum / count, "frames": count, "seconds": time.monotonic() - t0}
        history.append(rec)
        log(f"epoch {epoch}/{epochs}: reconstruction MSE {rec['loss']:.4f} over {count} frames "
            f"({rec['seconds']:.0f}s)")
        state = {"decoder": model.decoder.state_dict(), "encoder": model.encoder.net.state_dict(),
                 "optimizer": opt.state_dict(), "epoch": epoch}
        atomic_write(ckpt_path, lambda p, s=state: torch.save(s, p))
        save_model(model.eval(), out, {"epoch": epoch, "loss": rec["loss"]})
    return history


def load_decoder(path: str | Path, encoder: Encoder) -> torch.nn.Module:
    """The decoder of a model saved by train-long, checked to belong to the encoder (same fingerprint)."""
    model, ck = load_model(path)
    if model.encoder.fingerprint != encoder.fingerprint:
        raise MemoryInputError(f"model {path}: its decoder was trained on encoder {model.encoder.fingerprint} "
                           f"({model.encoder.name}), the features come from encoder {encoder.fingerprint} "
                           f"({encoder.name})")
    return model.decoder.eval()
