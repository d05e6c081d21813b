"""The ivm command line as a user runs it: real processes, real video, bad input."""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from shared.config import ConfigError, load_config
from tests.conftest import clean_env, run_ivm

IVM = [sys.executable, "-m", "ivm.cli"]


def ivm(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return _ivm(*args, env=env)


def _ivm(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """``ivm ARGS`` as a process with none of the caller's IVM_* settings, only those of ``env``."""
    return subprocess.run([*IVM, *args], capture_output=True, text=True, timeout=600, env=clean_env(**(env or {})))


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory, bikes) -> Path:
    """A folder of 12 real frames of bikes.mp4 (every 10th)."""
    d = tmp_path_factory.mktemp("frames")
    cap = cv2.VideoCapture(str(bikes))
    i = 0
    while True:
        ok, f = cap.read()
        if not ok:
            break
        if i % 10 == 0 and i < 120:
            cv2.imwrite(str(d / f"{i:04d}.jpg"), f)
        i += 1
    return d


def test_frames_encoded_ahead_come_in_order_with_the_sources_error_in_its_place(bikes):
    import threading

    from ivm.pipeline import ahead
    from services.encoder import FrameSource
    frames = list(ahead(FrameSource(bikes, 64, limit=20), depth=3))
    assert [i for i, _ in frames] == list(range(20)) and frames[0][1].shape == (64, 64, 3)

    def failing():
        yield from FrameSource(bikes, 64, limit=3)
        raise ValueError("source broke after 3 frames")
    got = []
    with pytest.raises(ValueError, match="after 3 frames"):
        for i, _ in ahead(failing()):
            got.append(i)
    assert got == [0, 1, 2]
    before = set(threading.enumerate())
    early = ahead(FrameSource(bikes, 64), depth=2)
    next(early)
    mine = [t for t in threading.enumerate() if t.name == "ivm-encode-ahead" and t not in before]
    early.close()  # the consumer leaves: the producer must not keep decoding the clip
    assert len(mine) == 1 and not mine[0].is_alive()


def test_demo_reports_the_scene_cuts(tmp_path):
    out = tmp_path / "demo"
    res = ivm("demo", "--out", str(out))
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    top = [t["frame"] for t in summary["top"]]
    for cut in (30, 187, 242):
        assert any(abs(f - cut) <= 2 for f in top), (cut, top)
    lines = (out / "results.txt").read_text().splitlines()
    assert len(lines) == 250 and lines[0].split()[0] == "0" and lines[-1].split()[0] == "249"
    for name in ("timeline.png", "top_frames.png", "heatmaps.png"):
        assert (out / name).stat().st_size > 5000
    assert "scene cut near frame 187: rank" in res.stdout
    _the_timeline_shows_the_cuts_beside_the_first_frames(np.loadtxt(out / "results.txt")[:, 1], summary)


def _the_timeline_shows_the_cuts_beside_the_first_frames(scores: np.ndarray, summary: dict) -> None:
    """The demo's first frames score at the top of the bounded scale (an empty memory), and the cuts within the
    same range: on the timeline each cut stands well clear of the bottom, not a flat line under the first frames'
    peak (as they were at ~300 against 3-7)."""
    import matplotlib.pyplot as plt

    from ivm import plots
    from ivm.pipeline import FrameResult, OnlineRun
    flagged = set(summary["interesting"])
    run = OnlineRun([FrameResult(i, float(s), float(s), 1, i in flagged, np.zeros((1, 1))) for i, s in
                     enumerate(scores)])
    fig = plots.timeline_figure(run, [], floor=summary["config"]["interest_floor"])
    ax = fig.axes[0]
    from services.memory.local import SCORE_TOP
    assert scores[:3].min() > 0.9 * SCORE_TOP > scores.max() * 0.9 and scores[30] > 0  # the first frames: the top
    lo, hi = (ax.transData.transform((0, v))[1] for v in ax.get_ylim())
    for cut in (30, 187, 242):
        height = (ax.transData.transform((cut, scores[cut]))[1] - lo) / (hi - lo)
        assert height > 0.25, (cut, scores[cut], height)  # 0.02 of the axis on a linear one
    assert any(line.get_label().startswith("interest floor") for line in ax.get_lines())
    plt.close(fig)


def test_half_precision_states_keep_the_cuts_of_the_clip(tmp_path, bikes):
    """float16 and bfloat16 states (paper mode) run the clip's first 80 frames: the scores stay finite and
    close to float32's, and the cut at 30 ranks as it does in float32.  In this process (the command line's
    ``main``): what differs between the runs is the memory's precision, not how a process starts."""
    scores = {}
    for dtype in ("float32", "float16", "bfloat16"):
        out = tmp_path / dtype
        run_ivm("run", str(bikes), "--out", str(out), "--preset", "paper", "--state-dtype", dtype, "--limit", "80",
                "--memory-size", "200")
        scores[dtype] = np.loadtxt(out / "results.txt")[:, 1]
    for dtype in ("float16", "bfloat16"):
        assert np.isfinite(scores[dtype]).all() and np.abs(scores[dtype] - scores["float32"]).max() < 0.02, dtype
        rank = {d: int((scores[d] > scores[d][30]).sum()) for d in ("float32", dtype)}
        assert rank[dtype] == rank["float32"] and rank[dtype] < 5, (dtype, rank)


def test_learn_short_then_run_from_that_memory(tmp_path, frames_dir):
    mem = tmp_path / "short.ivm"
    res = ivm("learn-short", str(frames_dir), "--memory", str(mem), "--epochs", "3", "--memory-size", "50",
              "--preset", "paper")
    assert res.returncode == 0, res.stderr
    assert "epoch 1:" in res.stdout and mem.exists()
    losses = [float(line.split("loss ")[1].split()[0]) for line in res.stdout.splitlines() if line.startswith("epoch")]
    assert losses[-1] < losses[0]  # the memory has learned the images
    out = tmp_path / "run"
    res = ivm("run", str(frames_dir), "--memory", str(mem), "--out", str(out), "--memory-size", "50",
              "--save-memory", str(tmp_path / "after.ivm"), "--preset", "paper")
    assert res.returncode == 0, res.stderr
    assert len((out / "results.txt").read_text().splitlines()) == 12
    meta = json.loads(np.load(tmp_path / "after.ivm")["meta"].tobytes())
    assert meta["writes"] == 3 * 12 + 12


def _epochs(text: str) -> dict[int, float]:
    """{epoch: reconstruction MSE} from train-long's output lines ``epoch E/N: reconstruction MSE X ...``."""
    return {int(line.split()[1].split("/")[0]): float(line.split("MSE ")[1].split()[0])
            for line in text.splitlines() if line.startswith("epoch ") and "MSE" in line}


def test_train_long_streams_resumes_and_its_model_is_used_online(tmp_path, frames_dir):
    """Loss falls over epochs; a second call resumes after the last epoch; the fine-tuned encoder of
    the one model file makes the features of learn-short and run, and a memory refuses another encoder's."""
    model = tmp_path / "ae.pt"
    args = ["train-long", str(frames_dir), "--out", str(model), "--input-size", "64", "--batch-size", "4",
            "--preset", "paper", "--fine-tune", "--lr", "3e-3"]
    res = ivm(*args, "--epochs", "2")
    assert res.returncode == 0, res.stderr
    first = _epochs(res.stdout)
    assert sorted(first) == [1, 2] and model.exists() and Path(str(model) + ".ckpt").exists()
    assert "epoch 1/2 12/12" in res.stderr  # progress, with the streamed frame count
    res = ivm(*args, "--epochs", "4")
    assert res.returncode == 0, res.stderr
    assert "resuming from" in res.stdout and "after epoch 2" in res.stdout
    later = _epochs(res.stdout)
    assert sorted(later) == [3, 4]  # only the epochs left
    assert later[4] < first[1]  # the reconstruction has improved
    ck = torch.load(model, weights_only=True)
    assert ck["epoch"] == 4 and ck["format"] == "ivm-model-1" and len(ck["fingerprint"]) == 16
    mem = tmp_path / "m.ivm"
    common = ["--input-size", "64", "--memory-size", "20", "--preset", "paper"]
    res = ivm("learn-short", str(frames_dir), "--memory", str(mem), "--model", str(model), "--epochs", "1", *common)
    assert res.returncode == 0, res.stderr
    assert "decoder reconstruction MSE" in res.stdout
    meta = json.loads(np.load(mem)["meta"].tobytes())
    assert meta["encoder"] == ck["fingerprint"]  # the fine-tuned encoder made the features
    res = ivm("run", str(frames_dir), "--memory", str(mem), "--model", str(model), "--out", str(tmp_path / "r1"),
              *common)
    assert res.returncode == 0, res.stderr
    res = ivm("run", str(frames_dir), "--memory", str(mem), "--out", str(tmp_path / "r2"), *common)  # ImageNet's
    assert res.returncode == 2 and f"holds features of encoder {ck['fingerprint']}" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    bad = dict(ck, encoder={k: v + 1 if v.is_floating_point() else v for k, v in ck["encoder"].items()})
    torch.save(bad, tmp_path / "bad.pt")  # another encoder beside the decoder: refused
    res = ivm("run", str(frames_dir), "--model", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "r3"), *common)
    assert res.returncode == 2 and "not the ones its decoder was trained with" in res.stderr


def test_bad_inputs_give_one_line_errors_and_touch_nothing(tmp_path, frames_dir):
    results = []

    def ivm(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
        results.append(_ivm(*args, env=env))
        return results[-1]
    empty = tmp_path / "empty"
    empty.mkdir()
    res = ivm("run", str(empty), "--out", str(tmp_path / "o1"))
    assert res.returncode == 2 and "contains no images" in res.stderr and not (tmp_path / "o1").exists()
    corrupt = tmp_path / "video.mp4"
    corrupt.write_bytes(b"\x00garbage" * 100)
    res = ivm("run", str(corrupt), "--out", str(tmp_path / "o2"))
    assert res.returncode == 2 and "cannot be opened" in res.stderr
    bad_mem = tmp_path / "bad.ivm"
    bad_mem.write_bytes(b"not a memory")
    res = ivm("run", str(frames_dir), "--memory", str(bad_mem), "--out", str(tmp_path / "o3"))
    assert res.returncode == 2 and "not a valid ivm memory file" in res.stderr
    assert bad_mem.read_bytes() == b"not a memory" and not (tmp_path / "o3" / "results.txt").exists()
    res = ivm("run", str(frames_dir), "--out", str(tmp_path / "o4"), "--read-rate", "-1")
    assert res.returncode == 2 and "read_rate" in res.stderr
    res = ivm("run", str(frames_dir), "--out", str(tmp_path / "o5"), env={"IVM_MEMORY_SIZE": "lots"})
    assert res.returncode == 2 and "memory_size" in res.stderr and "IVM_MEMORY_SIZE" in res.stderr
    res = ivm("run", str(frames_dir), "--out", str(tmp_path / "o6"), "--backbone", "vgg16")
    assert res.returncode == 2 and "weights" in res.stderr
    res = ivm("run", str(tmp_path / "missing.mp4"), "--out", str(tmp_path / "o7"))
    assert res.returncode == 2 and "no such file" in res.stderr
    assert len(results) == 7
    for r in results:
        assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_corrupt_frame_in_a_folder_is_skipped(tmp_path, frames_dir):
    d = tmp_path / "mixed"
    d.mkdir()
    for p in sorted(frames_dir.iterdir())[:3]:
        (d / p.name).write_bytes(p.read_bytes())
    (d / "0001.jpg").write_bytes(b"broken jpeg")
    res = ivm("run", str(d), "--out", str(tmp_path / "o"), "--memory-size", "10")
    assert res.returncode == 0, res.stderr
    assert "skipped image" in res.stderr and "0001.jpg" in res.stderr
    assert len((tmp_path / "o" / "results.txt").read_text().splitlines()) == 3


def test_experiment_figures(tmp_path):
    for name in ("writing", "capacity"):
        png = tmp_path / f"{name}.png"
        res = ivm("experiment", name, "--out", str(png))
        assert res.returncode == 0, res.stderr
        img = cv2.imread(str(png))  # a real picture: decodes, a figure's size, not blank
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 300, name
        assert float(img.std()) > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20, name


def test_config_precedence_and_errors(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("read_rate: 2\nwrite_rate: 3\ncube_size: 5x5\n")
    cfg = load_config(f, {"write_rate": 4.0}, environ={"IVM_READ_RATE": "1.5", "IVM_WINDOW": "50"})
    assert (cfg.read_rate, cfg.write_rate, cfg.window, cfg.cube_size) == (1.5, 4.0, 50, (5, 5))
    f.write_text("top_k: 0\n")
    with pytest.raises(ConfigError, match="'top_k'"):
        load_config(f, environ={})
    f.write_text("unknown_setting: 1\n")
    with pytest.raises(ConfigError, match="unknown_setting"):
        load_config(f, environ={})
    f.write_text("state_dtype: float16\n")  # the local patch memories have no half-precision state
    with pytest.raises(ConfigError, match="state_dtype"):
        load_config(f, environ={})
    assert load_config(f, {"preset": "paper"}, environ={}).state_dtype == "float16"
    f.write_text("read_rate: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid"):
        load_config(f, environ={})


def test_bench_memory_prints_its_speed_against_the_plain_equations():
    out = ivm("bench", "memory", "--sizes", "100", "--steps", "3", "--no-half", "--json", "--patch-sizes", "256")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["bandwidth"]["gb_per_s"] > 0
    [row] = res["rows"]
    fast, plain = row["fast"], row["plain"]
    assert row["n"] == fast["n"] == plain["n"] == 100 and fast["steps"] == plain["steps"] == 3
    for key in ("read", "write", "online", "learn", "online_batch4", "footprint_mb"):
        assert fast[key] > 0
    c, h, w = res["c_h_w"]
    assert fast["state_mb"] == pytest.approx(100 * c * h * w * 4 / 2**20)
    assert 1 <= fast["active_read_cubes"] <= 100
    # the speeds and their ratios are the benchmark's to report (bench/README.md), not a test's to bound
    assert row["rounds"] == len(row["speedup_rounds"]) == 1 and plain["online"] > 0 and row["pass_ms"] > 0
    [patch] = res["patch"]
    assert patch["n"] == patch["used"] == 256 and patch["online"] > 0 and patch["read"] > 0  # timed on a full memory


# the headings of ivm --help, as issue 38 names them, in order
HEADINGS = ["run and view", "services", "memory", "fleet", "security", "benchmarks"]


def _help_blocks(text: str) -> dict[str, tuple[list[str], list[str]]]:
    """``ivm --help``'s blocks: heading -> (the commands listed, the example lines); a listed command is a line
    indented by two spaces (its help's continuation lines are indented further)."""
    blocks = {}
    for block in text.split("\n\n"):
        head, *lines = block.splitlines()
        if head.endswith(":") and lines:
            names = [ln.split()[0] for ln in lines if ln.startswith("  ") and not ln.startswith("   ")]
            examples = [n.removeprefix("example:").strip() for n in map(str.strip, lines) if n.startswith("example:")]
            blocks[head[:-1]] = ([n for n in names if n != "example:"], examples)
    return blocks


def test_top_level_help_lists_the_commands_by_group_each_with_an_example_and_hides_the_internal_ones():
    """``ivm --help`` (a narrow terminal: wrapped lines) starts with what to run first, then every command the
    parser has under one of the six headings, each group with an example that ivm parses; ``standby`` (ivm up's
    own) parses and has its own --help, but is not listed."""
    from ivm.cli import build_parser
    out = ivm("--help", env={"COLUMNS": "80"})
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert text.index("start here:") < text.index("run and view:")
    start = text[text.index("start here:"):].split("\n\n")[0].splitlines()[1:]
    first = [ln.split("  ")[1].strip() for ln in start if not ln.startswith("   ")]
    assert first == ["ivm demo", "ivm up --web"], start
    blocks = _help_blocks(text)
    assert [h for h in blocks if h in HEADINGS] == HEADINGS, list(blocks)
    parser = build_parser()
    [sub] = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    listed = [name for h in HEADINGS for name in blocks[h][0]]
    assert sorted(listed) == sorted(set(sub.choices) - {"standby"}), listed  # each once, every one but standby
    assert {"demo", "run", "watch"} <= set(blocks["run and view"][0]) and "up" in blocks["services"][0]
    assert {"uplink", "base"} <= set(blocks["fleet"][0]) and "certs" in blocks["security"][0]
    assert [len(blocks[h][1]) for h in HEADINGS] == [1] * len(HEADINGS)  # one example per group
    for example in first + [blocks[h][1][0] for h in HEADINGS]:
        argv = shlex.split(example)
        assert argv[0] == "ivm", example
        args = parser.parse_args(argv[1:])  # an example is a real command line: a typo fails here
        assert args.cmd in sub.choices and callable(args.func), example
    # hidden, yet there: a positive control that lists and a command line that still runs it
    assert "standby" in sub.choices and parser.parse_args(["standby"]).cmd == "standby"
    assert "standby" not in text
    sb = ivm("standby", "--help")
    assert sb.returncode == 0 and sb.stdout.startswith("usage: ivm standby"), sb.stdout + sb.stderr


def test_a_command_without_a_heading_of_the_help_is_refused_by_name():
    from ivm.cli_common import Command, command_listing
    ok = Command("hello", "say hello", print, group="fleet")
    assert "fleet:\n  hello  say hello\n  example: " in command_listing([ok], width=80)
    with pytest.raises(ValueError, match="without a group.*: stray"):
        command_listing([ok, Command("stray", "in no group", print)], width=80)
    with pytest.raises(ValueError, match=": typo"):
        command_listing([ok, Command("typo", "a misspelt group", print, group="fleets")], width=80)
