"""The paper's ablation experiments on the memory (Sec. 6): writing vector, capacity.

Two random keys f1, f2 are written five times each, in turn; after every write both are
read back and compared with what was written by cosine, eq. (10):
``S^c(r, f) = sum(r * f) / (||r|| ||f||)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from services.memory import VisualMemory


def reading_accuracy(mem: VisualMemory, f: torch.Tensor) -> float:
    """Eq. (10): cosine of the memory reading for f with f."""
    r = mem.read(f).features
    return float(torch.nn.functional.cosine_similarity(r.flatten(), f.flatten().to(r.dtype), dim=0))


def write_two_keys(n: int = 100, c: int = 32, h: int = 8, w: int = 8, rate: float = 5.0, tangent: bool = True,
                   repeats: int = 5, seed: int = 0) -> dict[str, list[float]]:
    """Write f1 `repeats` times then f2 `repeats` times; accuracy of both after every write."""
    g = torch.Generator().manual_seed(seed + 1)
    f1, f2 = torch.rand(c, h, w, generator=g), torch.rand(c, h, w, generator=g)
    mem = VisualMemory(n, c, h, w, read_rate=rate, write_rate=rate, seed=seed, tangent=tangent)
    acc = {"f1": [reading_accuracy(mem, f1)], "f2": [reading_accuracy(mem, f2)]}
    for key in [f1] * repeats + [f2] * repeats:
        mem.write(key)
        acc["f1"].append(reading_accuracy(mem, f1))
        acc["f2"].append(reading_accuracy(mem, f2))
    return acc


def writing_experiment(out: Path, **kw) -> dict:
    """Tangent writing (eq. 2) vs softmax(gamma D) (eq. 9): figure and numbers."""
    from .plots import curves
    tan = write_two_keys(tangent=True, **kw)
    plain = write_two_keys(tangent=False, **kw)
    x = np.arange(len(tan["f1"]))
    path = curves(x, {"f1, tangent (eq. 2)": np.array(tan["f1"]), "f2, tangent (eq. 2)": np.array(tan["f2"]),
                      "f1, softmax(gamma D) (eq. 9)": np.array(plain["f1"]),
                      "f2, softmax(gamma D) (eq. 9)": np.array(plain["f2"])},
                  out, "number of writes (f1 x5, then f2 x5)", "reading accuracy S^c (eq. 10)",
                  "The influence of the writing vector",
                  {"f1, tangent (eq. 2)": "b-o", "f2, tangent (eq. 2)": "r-o",
                   "f1, softmax(gamma D) (eq. 9)": "b--s", "f2, softmax(gamma D) (eq. 9)": "r--s"})
    return {"figure": str(path), "tangent": tan, "plain": plain}


def capacity_experiment(out: Path, capacities: tuple[int, ...] = (1, 2, 100), **kw) -> dict:
    """The same two keys written into memories of different capacity n."""
    from .plots import curves
    runs = {n: write_two_keys(n=n, **kw) for n in capacities}
    x = np.arange(len(next(iter(runs.values()))["f1"]))
    ys, styles = {}, {}
    for k, (n, acc) in enumerate(runs.items()):
        for key, col in (("f1", "b"), ("f2", "r")):
            ys[f"{key}, n={n}"] = np.array(acc[key])
            styles[f"{key}, n={n}"] = col + ("-o" if k else "--s")
    path = curves(x, ys, out, "number of writes (f1 x5, then f2 x5)", "reading accuracy S^c (eq. 10)",
                  "The influence of memory capacity", styles)
    return {"figure": str(path), **{f"n={n}": acc for n, acc in runs.items()}}
