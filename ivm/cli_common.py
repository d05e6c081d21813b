"""What the ``ivm`` commands share: their parsers as tables, the deployment flags, the deployment they give.

A command is a :class:`Command`: its name, help, function and parts in the order they are added
(a part is an :func:`arg` -- one ``add_argument`` -- or a function that adds a group of flags to
the parser, or :data:`SETTINGS`: the settings' flags, as the caller adds them).

Example::

    >>> sub = argparse.ArgumentParser(prog="ivm").add_subparsers(dest="cmd")
    >>> add_commands(sub, [Command("hello", "say hello", print, (arg("--name", help="who"), add_identity_flag))])
    >>> sorted(vars(sub.choices["hello"].parse_args(["--name", "x"])))
    ['func', 'identity', 'name']
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from shared.config import DeployConfig, load_deploy

# ---------------------------------------------------------------------------- parsers as tables
SETTINGS = "settings"  # a part: the settings' flags, added by the function the caller gives add_commands


@dataclass(frozen=True)
class Arg:
    """One ``add_argument(*flags, **kwargs)``."""

    flags: tuple[str, ...]
    kwargs: dict[str, Any]


def arg(*flags: str, **kwargs: Any) -> Arg:
    """An argument of a command's table, written as ``add_argument`` takes it."""
    return Arg(flags, kwargs)


Part = Arg | Callable[[argparse.ArgumentParser], None] | str


@dataclass(frozen=True)
class Command:
    """A subcommand: ``name`` with ``help``, run by ``func(args)``, its parts added in this order."""

    name: str
    help: str
    func: Callable[[argparse.Namespace], Any]
    parts: tuple[Part, ...] = ()


def add_parts(p: argparse.ArgumentParser, parts: Sequence[Part],
              settings: Callable[[argparse.ArgumentParser], None] | None = None) -> None:
    """Add ``parts`` to ``p`` in order (:data:`SETTINGS`: ``settings(p)``)."""
    for part in parts:
        if isinstance(part, Arg):
            # a copy: a table's list default is not shared by the namespaces of two parsers
            p.add_argument(*part.flags, **copy.deepcopy(part.kwargs))
        elif part == SETTINGS:
            if settings is None:
                raise TypeError("a command with the settings' flags needs add_commands(..., settings=...)")
            settings(p)
        else:
            part(p)


def add_commands(sub: argparse._SubParsersAction, commands: Sequence[Command],
                 settings: Callable[[argparse.ArgumentParser], None] | None = None) -> None:
    """A parser of ``sub`` per command, in order, each with its parts and ``func``."""
    for c in commands:
        p = sub.add_parser(c.name, help=c.help)
        add_parts(p, c.parts, settings)
        p.set_defaults(func=c.func)


# ---------------------------------------------------------------------------- the deployment flags
def add_zenoh_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("deployment (defaults < -c file < IVM_* environment < these flags)")
    g.add_argument("-c", "--config", help="ivm deploy file (YAML/JSON), e.g. deploy/local.yaml")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], help="Zenoh session mode")
    g.add_argument("-e", "--connect", action="append", help="Zenoh endpoint to connect to, e.g. tcp/HOST:7447")
    g.add_argument("-l", "--listen", action="append", help="Zenoh endpoint to listen on")
    g.add_argument("--robot", help="robot name: keys are ivm/<robot>/... (default 'robot')")
    add_zenoh_file_flags(g)


def add_zenoh_file_flags(g) -> None:
    """``--zenoh-config FILE`` and ``--cfg KEY:VALUE``, as zenoh-python's examples have them."""
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh JSON5 config file, used as written (its mode and endpoints are not overridden "
                        "unless -m/-e/-l are given)")
    g.add_argument("--cfg", action="append", metavar="KEY:VALUE",
                   help="a Zenoh config change, VALUE in JSON5, e.g. --cfg 'transport/link/tx/lease:1000'; repeat")


def add_identity_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--identity", metavar="NAME", help="secure deployments: use this identity's certificate "
                   "(NAME/NAME.pem, NAME/NAME.key of $IVM_CERTS), e.g. operator or viewer "
                   "(default security.identities.client)")


def add_camera_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--camera", action="append", metavar="NAME=SOURCE",
                   help="a camera (video, image folder, camera index, URL, bag, zenoh/KEY, ros2:/TOPIC); repeat")


def deploy_from(args: argparse.Namespace, settings_keys: list[str] | None = None,
                extra: dict | None = None) -> DeployConfig:
    """The deployment of a command: its file, environment and flags (``extra``: more dotted flags)."""
    from shared.config import IvmConfig
    over: dict = {"zenoh.mode": args.mode, "zenoh.connect": args.connect, "zenoh.listen": args.listen,
                  "zenoh.config_file": getattr(args, "zenoh_config", None), "zenoh.cfg": getattr(args, "cfg", None),
                  "robot": args.robot, **(extra or {})}
    for k in settings_keys or [k for k in IvmConfig.model_fields if hasattr(args, k)]:
        over[f"settings.{k}"] = getattr(args, k)
    deploy = load_deploy(args.config, over)
    cams = getattr(args, "camera", None)
    if cams:
        parsed = []
        for spec in cams:
            name, sep, source = spec.partition("=")
            if not sep or not name or not source:
                raise ValueError(f"--camera {spec!r}: expected NAME=SOURCE, e.g. front=video.mp4")
            parsed.append({"name": name, "source": source})
        deploy = DeployConfig.model_validate({**deploy.model_dump(), "cameras": parsed})
    return deploy
