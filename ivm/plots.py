"""Pictures of results: score timeline, top-frame montage, novelty heat maps, curves."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import cv2  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from shared.files import atomic_write  # noqa: E402


def _save(fig, path: Path) -> Path:
    atomic_write(Path(path), lambda p: fig.savefig(p, dpi=110, bbox_inches="tight", format="png"))
    plt.close(fig)
    return Path(path)


LOG_ABOVE = 10.0  # scores (units of the absolute scale) past which the timeline's axis turns logarithmic


def _score_axis(ax, scores: np.ndarray, floor: float | None = None) -> None:
    """Give ax the y axis for a stream's scores: linear, or symmetric-log (linear within +-1) when a score passes
    ``LOG_ABOVE``.  On the absolute scale a stream's first frames against an empty memory score in the hundreds
    and a cut a few units: on a linear axis every later event would be a flat line.  ``floor``: the interest
    floor, drawn dashed."""
    log = bool(scores.size) and float(np.abs(scores).max()) > LOG_ABOVE
    if log:
        ax.set_yscale("symlog", linthresh=1.0, linscale=1.0)
    if floor is not None:
        ax.axhline(floor, color="tab:gray", lw=0.9, ls="--", label=f"interest floor {floor:g}")
    ax.set_ylabel("novelty score" + (" (log above 1)" if log else ""))


def timeline_figure(run, marked: Sequence[int], title: str = "interestingness", floor: float | None = None):
    """The score timeline of a run (its frames' scores, the online decisions, ``marked`` frames) as a figure."""
    idx = np.array([f.index for f in run.frames])
    score = np.array([f.score for f in run.frames])
    inter = np.array([f.interesting for f in run.frames], dtype=bool)
    fig, ax = plt.subplots(figsize=(11, 3.2))
    ax.plot(idx, score, lw=1.2, color="tab:blue", label="score (online)")
    ax.scatter(idx[inter], score[inter], s=10, color="tab:orange", zorder=3, label="interesting (online decision)")
    for k in marked:
        ax.axvline(k, color="tab:red", lw=0.8, alpha=0.6)
    if len(marked):
        ax.plot([], [], color="tab:red", lw=0.8, label="top frames overall")
    _score_axis(ax, score, floor)
    ax.set_xlabel("frame")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def timeline(run, path: Path, marked: Sequence[int], title: str = "interestingness",
             floor: float | None = None) -> Path:
    """``timeline_figure`` saved as a PNG at path."""
    return _save(timeline_figure(run, marked, title, floor), path)


def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = np.ascontiguousarray(img.copy())
    cv2.rectangle(img, (0, 0), (img.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(img, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def montage(frames: Sequence[np.ndarray], labels: Sequence[str], path: Path, cols: int = 4) -> Path:
    """A grid of RGB frames with labels, written as PNG."""
    path = Path(path)
    if not frames:
        frames, labels = [np.zeros((64, 64, 3), np.uint8)], ["no frames"]
    h, w = frames[0].shape[:2]
    cols = min(cols, len(frames))
    rows = (len(frames) + cols - 1) // cols
    grid = np.zeros((rows * h, cols * w, 3), np.uint8)
    for k, (f, t) in enumerate(zip(frames, labels, strict=True)):
        r, c = divmod(k, cols)
        grid[r * h:(r + 1) * h, c * w:(c + 1) * w] = _label(cv2.resize(f, (w, h)), t)
    atomic_write(path, lambda p: cv2.imwrite(str(p.with_suffix(".png")) if p.suffix != ".png" else str(p),
                                             cv2.cvtColor(grid, cv2.COLOR_RGB2BGR)))
    return path


def heatmaps(frames: Sequence[np.ndarray], maps: Sequence[np.ndarray], labels: Sequence[str], path: Path,
             cols: int = 4, vmax: float | None = 1.0) -> Path:
    """Each frame with its novelty map upsampled over it (0 to ``vmax``; None: the maps' own peak)."""
    over = []
    if vmax is None:
        vmax = max([float(np.max(m)) for m in maps] + [1e-6])
    for f, m in zip(frames, maps, strict=True):
        up = cv2.resize(m.astype(np.float32), (f.shape[1], f.shape[0]), interpolation=cv2.INTER_CUBIC)
        up = np.clip(up / vmax, 0, 1)
        col = cv2.applyColorMap((up * 255).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1]
        over.append((0.5 * f + 0.5 * col).astype(np.uint8))
    return montage(over, labels, path, cols)


def curves(x: np.ndarray, ys: dict[str, np.ndarray], path: Path, xlabel: str, ylabel: str, title: str,
           styles: dict[str, str] | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, y in ys.items():
        ax.plot(x, y, (styles or {}).get(name, "-"), label=name, lw=1.5)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
