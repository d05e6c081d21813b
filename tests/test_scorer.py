"""AUC-OP against the paper's own results files, ranking and ROC AUC."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from services.scorer import StreamRanker, auc_op, moving_average, roc_auc
from services.scorer.aucop import EvaluationError, auc_op_loop, pair_subt_folders, read_ground_truth, read_results

from .conftest import DATA, clean_env

SUBT = DATA / "subt"


@pytest.mark.parametrize("category,expected", [(1, [0.437, 0.633, 0.846]), (2, [0.260, 0.373, 0.523])])
def test_auc_op_reproduces_the_papers_row(category, expected):
    per_seq = [auc_op(read_results(r), read_ground_truth(g), (1, 2, 4), tol=1, min_object=1, resolution=100)
               for _, g, r in pair_subt_folders(SUBT / "ground-truth", SUBT / "results", category)]
    assert len(per_seq) == 7
    assert np.round(np.mean(per_seq, axis=0), 3).tolist() == expected


def test_auc_op_per_sequence_values():
    pairs = pair_subt_folders(SUBT / "ground-truth", SUBT / "results", 1)
    got = auc_op(read_results(pairs[0][2]), read_ground_truth(pairs[0][1]))
    assert np.round(got, 4).tolist() == [0.3232, 0.5090, 0.7187]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_auc_op_equals_the_direct_loop(seed):
    rng = np.random.default_rng(seed)
    L = int(rng.integers(50, 400))
    s = rng.random(L).round(int(rng.integers(1, 4)))  # ties too
    gt = np.sort(rng.choice(L, int(rng.integers(1, L // 3)), replace=False))
    tol, mo, res = int(rng.integers(0, 3)), int(rng.integers(1, 3)), int(rng.integers(10, 60))
    fast = auc_op(s, gt, (1, 2, 4), tol, mo, res)
    slow = [auc_op_loop(s, gt, d, tol, mo, res) for d in (1, 2, 4)]
    assert np.allclose(fast, slow, atol=1e-12)


def test_auc_op_refuses_bad_input(tmp_path):
    with pytest.raises(EvaluationError, match="frame indices"):
        auc_op(np.zeros(10), np.array([3, 12]))
    bad = tmp_path / "r.txt"
    bad.write_text("0 0.5\n1 oops\n")
    with pytest.raises(EvaluationError, match="line 2"):
        read_results(bad)
    with pytest.raises(EvaluationError, match="cannot read"):
        read_results(tmp_path / "missing.txt")


def test_evaluate_cli_json_on_subt_folders(tmp_path):
    plot = tmp_path / "curves.png"
    out = subprocess.run([sys.executable, "-m", "ivm.cli", "evaluate", "--ground-truth", str(SUBT / "ground-truth"),
                          "--results", str(SUBT / "results"), "--json", "--plot", str(plot)],
                         capture_output=True, text=True, check=True, env=clean_env())
    res = json.loads(out.stdout)
    assert res["delta"] == [1, 2, 4]
    assert np.round(res["auc_op"], 3).tolist() == [0.437, 0.633, 0.846]
    assert len(res["sequences"]) == 7 and plot.stat().st_size > 1000


def test_stream_ranker_is_causal_and_keeps_the_top():
    r = StreamRanker(window=3, k=1, smoothing=1, keep_top=2)
    out = [r.push(s) for s in [0.1, 0.5, 0.2, 0.3, 0.25, 0.1]]
    assert [o.rank for o in out] == [1, 1, 2, 2, 2, 3]
    assert [o.interesting for o in out] == [True, True, False, False, False, False]
    assert r.top() == [(1, 0.5), (3, 0.3)]
    sep = StreamRanker(window=10, k=1, keep_top=3, separation=2)
    for s in [0.9, 0.8, 0.7, 0.1, 0.1, 0.6, 0.65, 0.1]:
        sep.push(s)
    assert [f for f, _ in sep.top()] == [0, 6]
    with pytest.raises(ValueError, match="window"):
        StreamRanker(window=0)


def test_moving_average_uses_only_earlier_frames():
    assert moving_average([1, 2, 3, 4], 2).tolist() == [1.0, 1.5, 2.5, 3.5]
    assert moving_average([1, 2, 3], 1).tolist() == [1, 2, 3]
    sm = StreamRanker(window=5, k=1, smoothing=2)
    assert [sm.push(v).score for v in [1, 3, 5]] == [1.0, 2.0, 4.0]


def test_roc_auc():
    assert roc_auc(np.array([0.1, 0.4, 0.35, 0.8]), np.array([0, 0, 1, 1])) == 0.75
    assert roc_auc(np.array([1, 1, 1, 1.0]), np.array([0, 1, 0, 1])) == 0.5
    with pytest.raises(ValueError):
        roc_auc(np.ones(3), np.zeros(3))
