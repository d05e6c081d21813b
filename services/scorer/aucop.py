"""AUC-OP, the area under the curve of online precision (paper Sec. 5), vectorised.

A ground-truth frame ``o`` counts as detected at subsequence length ``N`` when, among the
window ``[lo, o]`` with ``lo = max(0, o - N + 1)`` (no later frame), some frame within ``tol``
of ``o`` scores at least the ``K``-th largest score of the window, where
``K = max(min_object, int(delta * #ground-truth frames in the window))``; a window shorter
than ``K`` frames counts as detected.  The curve has point 1 at N=0 and ``detected / #gt``
for ``N = idx * L // R``, ``idx = 1..R``; AUC-OP is the mean of its ``R + 1`` points.

Vectorised exactly: "some frame in the neighbourhood scores >= the K-th largest" holds
if and only if fewer than K frames of the window score strictly more than the best score
``m_o`` of the neighbourhood, so only the counts ``#{j in [lo, o]: s_j > m_o}`` are needed,
for all R window lengths at once, from one reversed cumulative sum per ground-truth frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


class EvaluationError(ValueError):
    """Unreadable or inconsistent ground-truth or results input."""


def online_precision_curves(scores: np.ndarray, ground_truth: np.ndarray, deltas: Sequence[float] = (1, 2, 4),
                            tol: int = 1, min_object: int = 1, resolution: int = 100, chunk: int = 256
                            ) -> np.ndarray:
    """The R + 1 points of the online-precision curve for each delta, (len(deltas), R + 1)."""
    s = np.asarray(scores, dtype=np.float64)
    L = len(s)
    gt = np.unique(np.asarray(ground_truth, dtype=np.int64))
    if L == 0:
        raise EvaluationError("results: no frames")
    if len(gt) == 0:
        raise EvaluationError("ground truth: no interesting frames")
    if gt.min() < 0 or gt.max() >= L:
        raise EvaluationError(f"ground truth: frame indices must lie in [0, {L - 1}] (the results' frames), "
                              f"got {gt.min()}..{gt.max()}")
    if resolution < 1 or tol < 0 or min_object < 1:
        raise EvaluationError("resolution and min_object must be >= 1 and tol >= 0")
    ns = np.arange(1, resolution + 1) * L // resolution  # window lengths N, (R,)
    # best score in each ground-truth frame's tolerance neighbourhood
    offs = np.arange(-tol, tol + 1)
    near = np.clip(gt[:, None] + offs[None, :], np.maximum(0, gt - tol)[:, None], np.minimum(gt + tol, L - 1)[:, None])
    m = s[near].max(1)
    gt_prefix = np.concatenate([[0], np.cumsum(np.isin(np.arange(L), gt))])  # #gt frames < p
    deltas = np.asarray(deltas, dtype=np.float64)
    detected = np.zeros((len(deltas), resolution), dtype=np.int64)
    rev = s[::-1]
    for start in range(0, len(gt), chunk):
        o, mo = gt[start:start + chunk], m[start:start + chunk]
        width = int(o.max()) + 1
        # above[g, t]: frame o_g - t scores more than m_g (t = 0 is o itself); reversed scores make
        # each row one contiguous slice
        rows = np.lib.stride_tricks.sliding_window_view(np.concatenate([rev, np.full(width, -np.inf)]), width)
        cum_above = np.cumsum(rows[L - 1 - o] > mo[:, None], axis=1, dtype=np.int32)
        lo = np.maximum(0, o[:, None] - ns[None, :] + 1)  # (G, R)
        span = o[:, None] - lo
        count_above = np.take_along_axis(cum_above, span, axis=1)  # #frames in [lo, o] above m
        n_gt = gt_prefix[o[:, None] + 1] - gt_prefix[lo]
        for i, d in enumerate(deltas):
            k = np.maximum(min_object, (d * n_gt).astype(np.int64))
            detected[i] += ((span + 1 < k) | (count_above < k)).sum(0)
    return np.concatenate([np.ones((len(deltas), 1)), detected / len(gt)], 1)


def auc_op(scores: np.ndarray, ground_truth: np.ndarray, deltas: Sequence[float] = (1, 2, 4), tol: int = 1,
           min_object: int = 1, resolution: int = 100) -> list[float]:
    """AUC-OP for each delta: the mean of the online-precision curve's R + 1 points."""
    curves = online_precision_curves(scores, ground_truth, deltas, tol, min_object, resolution)
    return [float(v) for v in curves.mean(1)]


def auc_op_loop(scores: np.ndarray, ground_truth: np.ndarray, delta: float, tol: int = 1, min_object: int = 1,
                resolution: int = 100) -> float:
    """The same metric as a direct loop over windows (slow; the reference for tests)."""
    s = np.asarray(scores, dtype=np.float64)
    L = len(s)
    gt = np.unique(np.asarray(ground_truth, dtype=np.int64))
    gts = set(gt.tolist())
    points = [1.0]
    for i in range(1, resolution + 1):
        n = i * L // resolution
        hits = 0
        for o in gt:
            lo = max(0, o - n + 1)
            k = max(min_object, int(delta * sum(1 for j in range(lo, o + 1) if j in gts)))
            window = s[lo:o + 1]
            if len(window) < k:
                hits += 1
                continue
            kth = np.sort(window)[::-1][k - 1]
            near = s[max(0, o - tol):min(o + tol, L - 1) + 1]
            hits += int(near.max() >= kth)
        points.append(hits / len(gt))
    return float(np.mean(points))


def read_results(path: str | Path) -> np.ndarray:
    """Scores from a results file, one line ``frame_index score`` per frame, in line order."""
    path = Path(path)
    try:
        lines = path.read_text().split("\n")
    except OSError as e:
        raise EvaluationError(f"results file {path}: cannot read ({e.strerror})") from None
    out = []
    for no, line in enumerate(lines, 1):
        if not line.strip():
            continue
        parts = line.split()
        try:
            out.append(float(parts[1]))
        except (IndexError, ValueError):
            raise EvaluationError(f"results file {path}, line {no}: expected 'frame_index score', got {line!r}") \
                from None
    if not out:
        raise EvaluationError(f"results file {path}: no result lines")
    arr = np.asarray(out)
    if not np.isfinite(arr).all():
        raise EvaluationError(f"results file {path}: contains NaN or infinite scores")
    return arr


def read_ground_truth(path: str | Path) -> np.ndarray:
    """0-based interesting frame indices, one per line."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise EvaluationError(f"ground truth file {path}: cannot read ({e.strerror})") from None
    try:
        return np.asarray([int(float(t)) for t in text.split()], dtype=np.int64)
    except ValueError as e:
        raise EvaluationError(f"ground truth file {path}: expected frame indices ({e})") from None


SUBT_SEQUENCES = ("0817-ugv0-tunnel0", "0817-ugv1-tunnel0", "0818-ugv0-tunnel1", "0818-ugv1-tunnel1",
                  "0820-ugv0-tunnel1", "0821-ugv0-tunnel0", "0821-ugv1-tunnel0")


def pair_subt_folders(gt_dir: Path, results_dir: Path, category: int = 1) -> list[tuple[str, Path, Path]]:
    """Match ``SubTF-<k>-*.txt`` results to ``<sequence k>-interest-<category>.txt`` ground truth."""
    pairs = []
    for res in sorted(results_dir.glob("SubTF-*.txt")):
        try:
            k = int(res.name.split("-")[1])
            seq = SUBT_SEQUENCES[k]
        except (IndexError, ValueError):
            raise EvaluationError(f"results file {res}: expected a name SubTF-<0..6>-...txt") from None
        gt = gt_dir / f"{seq}-interest-{category}.txt"
        if not gt.exists():
            raise EvaluationError(f"ground truth file {gt} for {res.name} is missing")
        pairs.append((seq, gt, res))
    if not pairs:
        raise EvaluationError(f"no SubTF-*.txt results files in {results_dir}")
    return pairs
