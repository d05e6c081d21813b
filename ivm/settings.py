"""The settings' flags and their table, both made from the pydantic models of ``shared/config.py``.

``IvmConfig``'s fields are the one description of a setting: its name gives the flag
(``write_delay`` -> ``--write-delay``), its annotation the flag's type (a ``Literal`` its
choices), its ``description`` and default the help.  A boolean that is on by default is turned
off by ``--no-NAME``.  Flags default to None, so a setting not given on the command line comes
from the config file, the environment or the preset (``load_config``).

Example::

    >>> p = argparse.ArgumentParser()
    >>> add_config_flags(p)
    >>> vars(p.parse_args(["--write-delay", "3", "--no-motion"]))["motion"]
    False
"""

from __future__ import annotations

import argparse
import types
from typing import Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel
from pydantic.fields import FieldInfo

from shared.config import PRESETS, FoxgloveSettings, IvmConfig, MemorySettings, WebSettings

# Settings with no flag, and why (a config file or IVM_<FIELD> still sets them).
FLAGLESS: dict[str, str] = {
    # the preset sets it together with the backbone, motion and decision that go with it
    "mode": "set by `--preset`",
}

# Settings of the deploy file (``ivm up --deploy``) shown in the README's table beside IvmConfig's:
# (the name as written in the file, its model, the field).
DEPLOY_ROWS: list[tuple[str, type[BaseModel], str]] = [
    ("web.map_range", WebSettings, "map_range"),
    ("web.gallery_min_score", WebSettings, "gallery_min_score"),
    ("foxglove.port", FoxgloveSettings, "port"),
    ("foxglove.backlog", FoxgloveSettings, "backlog"),
    ("foxglove.frame_width", FoxgloveSettings, "frame_width"),
    ("foxglove.origins", FoxgloveSettings, "origins"),
    ("memories[].feedback_frames", MemorySettings, "feedback_frames"),
]

DEFAULT_PRESET: str = IvmConfig.model_fields["preset"].default


def flag_of(name: str) -> str:
    """The command-line flag of an IvmConfig field: ``write_delay`` -> ``--write-delay``; a boolean on by
    default -> ``--no-motion``."""
    dash = name.replace("_", "-")
    info = IvmConfig.model_fields[name]
    if _kind(info) is bool and info.default is True:
        return f"--no-{dash}"
    return f"--{dash}"


def _kind(info: FieldInfo) -> Any:
    """The field's annotation without ``None`` (``float | None`` -> ``float``)."""
    ann = info.annotation
    if get_origin(ann) in (Union, types.UnionType):
        args = [a for a in get_args(ann) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return ann


def fmt(value: Any) -> str:
    """A default as the help and the table write it: 3.0 -> 3, None -> none, (1.0, 6.0) -> [1, 6]."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple | list):
        return "[" + ", ".join(fmt(v) for v in value) + "]"
    return str(value)


def preset_defaults(name: str) -> dict[str, Any]:
    """The presets other than the default one that give this field another default: {"paper": "rank"}."""
    base = IvmConfig.model_fields[name].default
    return {p: v[name] for p, v in PRESETS.items() if p != DEFAULT_PRESET and name in v and v[name] != base}


def default_text(name: str, quote: str = "") -> str:
    """A field's default and the presets' others: ``event (paper: rank)``, each value between ``quote``."""
    default = f"{quote}{fmt(IvmConfig.model_fields[name].default)}{quote}"
    return default + "".join(f" ({p}: {quote}{fmt(v)}{quote})" for p, v in preset_defaults(name).items())


def flag_help(name: str) -> str:
    """The help of a field's flag: its description, then its default (and where a preset changes it)."""
    info = IvmConfig.model_fields[name]
    others = preset_defaults(name)
    if _kind(info) is bool:
        word = {True: "on", False: "off"}
        extra = "".join(f"; {p} preset: {word[bool(v)]}" for p, v in others.items())
        turns = "off" if info.default is True else "on"
        text = f"{info.description}; this flag turns it {turns} (default {word[bool(info.default)]}{extra})"
    else:
        extra = "".join(f"; {p} preset: {fmt(v)}" for p, v in others.items())
        text = f"{info.description} (default {fmt(info.default)}{extra})"
    return text.replace("%", "%%")  # argparse formats help with %


def add_config_flags(p: argparse.ArgumentParser, with_file: bool = True) -> None:
    """Every IvmConfig field not in FLAGLESS as a flag of ``p``; ``--config FILE`` too unless ``with_file``."""
    g = p.add_argument_group("settings (defaults < --config file < IVM_* environment < these flags)")
    if with_file:
        g.add_argument("--config", help="YAML or JSON file of settings")
    for name, info in IvmConfig.model_fields.items():
        if name in FLAGLESS:
            continue
        kind, flag, help_ = _kind(info), flag_of(name), flag_help(name)
        if kind is bool:
            g.add_argument(flag, dest=name, action="store_const", const=not info.default, help=help_)
        elif get_origin(kind) is Literal:
            g.add_argument(flag, choices=list(get_args(kind)), help=help_)
        elif kind in (int, float):
            g.add_argument(flag, type=kind, help=help_)
        else:  # str, or a value the model's validator parses (cube_size "5x5")
            g.add_argument(flag, help=help_)


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def settings_markdown() -> str:
    """The README's settings table: every IvmConfig field (default, flag, meaning), then DEPLOY_ROWS."""
    rows = ["| field | default | flag | meaning |", "|---|---|---|---|"]
    for name, info in IvmConfig.model_fields.items():
        default = default_text(name, "`")
        flag = f"none ({FLAGLESS[name]})" if name in FLAGLESS else f"`{flag_of(name)}`"
        rows.append(f"| `{name}` | {default} | {flag} | {_cell(info.description or '')} |")
    for dotted, model, field in DEPLOY_ROWS:
        info = model.model_fields[field]
        default = fmt(info.get_default(call_default_factory=True))
        rows.append(f"| `{dotted}` | `{default}` | deploy file | {_cell(info.description or '')} |")
    return "\n".join(rows) + "\n"


def settings_text() -> str:
    """Every IvmConfig field, one a line: name, default, flag, meaning (``ivm settings``)."""
    lines = []
    for name, info in IvmConfig.model_fields.items():
        flag = "(no flag)" if name in FLAGLESS else flag_of(name)
        lines.append(f"{name:20s} {default_text(name):26s} {flag:22s} {info.description}")
    return "\n".join(lines) + "\n"
