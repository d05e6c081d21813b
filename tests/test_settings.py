"""The settings are defined once (shared/config.py): the flags and the README's table are made from the models."""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path

import pytest

from ivm.cli import build_parser, config_from, main
from ivm.settings import FLAGLESS, add_config_flags, flag_of, settings_markdown
from shared.config import IvmConfig

README = Path(__file__).resolve().parents[1] / "README.md"
# the commands that take the settings (and so every flag of add_config_flags)
WITH_SETTINGS = [("demo",), ("run",), ("learn-short",), ("train-long",), ("up",), ("encoder",), ("memory",),
                 ("scorer",), ("ros2",), ("bench", "pipeline"), ("bench", "recall"), ("bench", "paste"),
                 ("bench", "ucsd")]


def _subparser(path: tuple[str, ...]) -> argparse.ArgumentParser:
    p = build_parser()
    for name in path:
        [sub] = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
        p = sub.choices[name]
    return p


def _settings_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_config_flags(p)
    return p


def test_every_field_has_a_flag_or_is_a_documented_exclusion():
    assert set(FLAGLESS) <= set(IvmConfig.model_fields) and all(FLAGLESS.values())
    flags = {a.dest: a.option_strings for a in _settings_parser()._actions}
    for name, info in IvmConfig.model_fields.items():
        assert info.description, f"{name}: no description"
        if name in FLAGLESS:
            assert name not in flags
        else:
            assert flags[name] == [flag_of(name)], name


def test_the_flags_of_before_keep_their_names_and_dests():
    p = _settings_parser()
    args = p.parse_args(["--no-motion", "--no-translation", "--no-tangent", "--write-delay", "3", "--cube-size",
                         "5x5", "--interest-floor", "0.5", "--motion-memory-size", "64", "--wire-dtype", "float16"])
    assert (args.motion, args.translation, args.tangent) == (False, False, False)
    assert (args.write_delay, args.cube_size, args.interest_floor) == (3, "5x5", 0.5)
    assert (args.motion_memory_size, args.wire_dtype) == (64, "float16")
    with pytest.raises(SystemExit):
        p.parse_args(["--decision", "sometimes"])  # a Literal's choices
    # no flag given: every setting None, so the file, the environment and the preset decide
    assert all(getattr(p.parse_args([]), k) is None for k in IvmConfig.model_fields if k not in FLAGLESS)


def test_preset_dependent_defaults_resolve_as_before(monkeypatch):
    for k in list(os.environ):
        if k.startswith("IVM_"):
            monkeypatch.delenv(k)
    p = _settings_parser()
    paper = config_from(p.parse_args(["--preset", "paper"]))
    assert (paper.mode, paper.backbone, paper.motion, paper.decision, paper.interest_floor) == \
        ("paper", "efficientnet-lite0", False, "rank", None)
    local = config_from(p.parse_args([]))
    assert (local.mode, local.backbone, local.motion, local.decision, local.interest_floor) == \
        ("local", "efficientnet-lite0-local", True, "event", 1.5)
    given = config_from(p.parse_args(["--preset", "paper", "--decision", "event"]))
    assert given.decision == "event" and given.mode == "paper"


def test_the_help_gives_each_default_from_the_model():
    helps = {a.dest: a.help for a in _settings_parser()._actions}
    assert helps["patch_memory_size"].endswith("(default 16384)")
    assert helps["familiar_after"].endswith("(default 3)")
    assert helps["decision"].endswith("(default event; paper preset: rank)")
    assert helps["motion"].endswith("this flag turns it off (default on; paper preset: off)")


@pytest.mark.parametrize("path", WITH_SETTINGS, ids=" ".join)
def test_every_command_with_settings_takes_every_flag(path):
    dests = {a.dest for a in _subparser(path)._actions}
    assert {k for k in IvmConfig.model_fields if k not in FLAGLESS} <= dests


def test_bench_takes_each_benchmarks_own_flags_only():
    p = build_parser()
    args = p.parse_args(["bench", "memory", "--sizes", "100", "--rounds", "3", "--json"])
    assert (args.what, args.sizes, args.rounds, args.steps, args.json) == ("memory", [100], 3, 130, True)
    args = p.parse_args(["bench", "paste", "BASE", "--learn", "OTHER", "--preset", "paper"])
    assert (args.root, args.learn, args.crop_box, args.preset) == ("BASE", "OTHER", [140, 130, 200, 190], "paper")
    args = p.parse_args(["bench", "ucsd", "ROOT", "--train-stride", "5", "--feature-cache", "DIR"])
    assert (args.root, args.train_stride, args.epochs, args.feature_cache) == ("ROOT", 5, 1, "DIR")
    args = p.parse_args(["bench", "pipeline", "--cameras", "2", "--seconds", "6", "--json", "--preset", "paper",
                         "--memory-size", "50"])
    assert (args.cameras, args.seconds, args.warmup, args.preset, args.memory_size) == (2, 6.0, 15.0, "paper", 50)
    args = p.parse_args(["bench", "wire", "--frames", "60", "--no-scores"])
    assert (args.frames, args.no_scores, args.no_link) == (60, True, False)
    args = p.parse_args(["bench", "recall", "--gaps", "250", "1000", "--ped2", "ROOT"])
    assert (args.gaps, args.ped2, args.read_rate, args.shifts) == ([250, 1000], "ROOT", None, [0])
    assert p.parse_args(["bench", "recall", "--shifts", "0", "50"]).shifts == [0, 50]
    for wrong in (["bench", "memory", "--crop-box", "1", "2", "3", "4"], ["bench", "wire", "--preset", "paper"],
                  ["bench", "recall", "--frames", "3"], ["bench", "pipeline", "--sizes", "100"]):
        with pytest.raises(SystemExit):
            p.parse_args(wrong)


def test_the_readme_table_is_the_generated_one(capsys):
    text = README.read_text()
    m = re.search(r"<!-- settings:begin[^\n]*-->\n(.*?)<!-- settings:end -->", text, flags=re.S)
    assert m, "README.md: no settings markers"
    assert m.group(1) == settings_markdown(), ("README.md's settings table differs from the models: paste the "
                                               "output of `ivm settings --markdown` between the markers")
    assert main(["settings", "--markdown"]) == 0
    assert capsys.readouterr().out == settings_markdown()
