"""The live views and clients of a deployment: ``ivm watch`` (scores on a terminal), ``ivm web`` (the web view) and
``ivm web-user`` (its users file), ``ivm foxglove`` (a Foxglove WebSocket server, an MCAP recording, a layout)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .cli_common import Command, add_identity_flag, add_zenoh_flags, arg, deploy_from


def cmd_watch(args: argparse.Namespace) -> None:
    from .remote import watch
    watch(deploy_from(args), args.camera_name or "*", count=args.count, events=args.events,
          seconds=args.seconds, as_json=args.json, identity=args.identity, fleet=args.fleet)


def cmd_web(args: argparse.Namespace) -> None:
    from .web.service import main
    main(deploy_from(args, extra={"web.port": args.port, "web.host": args.host}), identity=args.identity)


def cmd_web_user(args: argparse.Namespace) -> None:
    """Add, change or remove a person of the web view's users file (the password read from stdin, or asked)."""
    import getpass

    from .web.auth import set_user
    if args.remove:
        set_user(args.file, args.name, None, None)
        print(f"ivm web-user: {args.file}: {args.name} removed")
        return
    if not args.identity:
        raise ValueError("web-user: give --identity (viewer, operator, ...: what this person may do) or --remove")
    if sys.stdin.isatty():
        password = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != password:
            raise ValueError("web-user: the two passwords differ")
    else:
        password = sys.stdin.readline().rstrip("\n")
    set_user(args.file, args.name, args.identity, password)
    print(f"ivm web-user: {args.file}: {args.name} as {args.identity} (scrypt hash; the web view reads it at start)")


def cmd_foxglove(args: argparse.Namespace) -> None:
    deploy = deploy_from(args, extra={"foxglove.port": args.port, "foxglove.host": args.host})
    if args.layout:
        from shared.files import atomic_write
        from shared.keys import check_name

        from .foxglove.layout import layout
        cams = [check_name(c, "camera") for c in args.layout_camera or []] or [c.name for c in deploy.cameras] \
            or ["bikes"]  # ivm up's default camera
        text = json.dumps(json.loads(layout(cams).to_json()), indent=2) + "\n"
        atomic_write(Path(args.layout), lambda tmp: tmp.write_text(text))
        print(f"ivm foxglove: layout of {', '.join(cams)} in {args.layout} (Foxglove: Layouts, Import from file)")
        return
    from .foxglove.service import main
    main(deploy, mcap=args.mcap, serve=not args.no_server, identity=args.identity)


VIEW_COMMANDS = [
    Command("web", "the live web view: cameras with their novelty maps, scores, interesting frames, memories and "
            "their controls", cmd_web, (
                arg("--port", type=int, help="HTTP port (default web.port of the config, 8080; 0: any free one)"),
                arg("--host", help="address to listen on (default web.host, 127.0.0.1)"),
                add_identity_flag,
                add_zenoh_flags,
            )),
    Command("web-user", "add, change or remove a person who may log in to the web view", cmd_web_user, (
        arg("file", help="the users file (web.users; secure default: $IVM_CERTS/https/users.json)"),
        arg("name", help="the user's login name"),
        arg("--identity", help="what the user may do: an identity of security.operators (e.g. operator) or "
            "security.viewers (e.g. viewer)"),
        arg("--remove", action="store_true", help="remove the user"),
    )),
    Command("foxglove", "every camera in Foxglove: a Foxglove WebSocket server (frames, novelty maps, scores, events, "
            "memory states) and/or an MCAP recording of them", cmd_foxglove, (
                arg("--port", type=int,
                    help="WebSocket port (default foxglove.port of the config, 8765; 0: any free)"),
                arg("--host", help="address to listen on (default foxglove.host, 127.0.0.1)"),
                arg("--mcap", metavar="FILE", help="also record into this MCAP file (complete at stop)"),
                arg("--no-server", action="store_true", help="only record (--mcap), no WebSocket server"),
                arg("--layout", metavar="FILE", help="write a Foxglove layout of the cameras (frame with its map, "
                    "the map, the score plot, events) to FILE and exit"),
                arg("--layout-camera", action="append", metavar="NAME",
                    help="--layout: this camera (repeat; default the config's cameras, else bikes; ivm run --mcap: "
                         "run)"),
                add_identity_flag,
                add_zenoh_flags,
            )),
    Command("watch", "print live scores (and events) per camera", cmd_watch, (
        arg("camera_name", nargs="?", help="one camera (default all)"),
        arg("--count", type=int, help="exit after this many scores"),
        arg("--seconds", type=float, help="exit after this many seconds"),
        arg("--events", action="store_true", help="only interesting frames"),
        arg("--json", action="store_true", help="one JSON message per line"),
        arg("--fleet", action="store_true", help="at a base station: every robot's events as the base "
            "stored them, with a robot column (fleet.base names the base)"),
        add_identity_flag,
        add_zenoh_flags,
    )),
]
