"""``ivm up | router | encoder | memory | scorer | ros2 | uplink | base | certs | access | web | web-user | foxglove |
watch``: the Zenoh services and their clients.

The services' own commands (router, encoder, memory, scorer, ros2) are here; the others live by what they serve:
``cli_up.py`` (``ivm up``), ``cli_procs.py`` (its processes), ``cli_fleet.py`` (uplink, base, ``ivm up --fleet``),
``cli_security.py`` (certs, access), ``cli_views.py`` (watch, web, web-user, foxglove); ``cli_common.py`` has the
flags they share and the tables the parsers are made from.

Every command takes the shared flags of zenoh-python's examples (``-m/--mode``,
``-e/--connect``, ``-l/--listen``) and ``-c/--config`` for an ivm deploy file (see deploy/).
Precedence: defaults < config file < environment (IVM_ROBOT, IVM_CONNECT, IVM_LISTEN,
IVM_MODE, IVM_<SETTING>) < flags.
"""

from __future__ import annotations

import argparse
import signal

from .cli_common import (
    SETTINGS,
    Command,
    add_camera_flag,
    add_commands,
    add_identity_flag,
    add_zenoh_file_flags,
    add_zenoh_flags,
    arg,
    deploy_from,
)
from .cli_fleet import FLEET_COMMANDS, FleetPlan, fleet_files, resolve_fleet
from .cli_procs import stop_processes
from .cli_security import SECURITY_COMMANDS
from .cli_up import SERVICE_ORDER, UP, UpPlan, cmd_up, resolve_up, router_at, write_deploy_file
from .cli_views import VIEW_COMMANDS

# what other modules, tests and other branches import from here (moved into the cli_*.py modules)
__all__ = ["SERVICE_ORDER", "FleetPlan", "UpPlan", "add_camera_flag", "add_identity_flag", "add_service_parsers",
           "add_zenoh_file_flags", "add_zenoh_flags", "cmd_up", "deploy_from", "fleet_files", "resolve_fleet",
           "resolve_up", "router_at", "stop_processes", "write_deploy_file"]


# ---------------------------------------------------------------------------- one service each
def cmd_encoder(args: argparse.Namespace) -> None:
    from services.encoder.service import main
    main(deploy_from(args))


def cmd_scorer(args: argparse.Namespace) -> None:
    from services.scorer.service import main
    deploy = deploy_from(args)
    if args.results_dir:
        deploy.scorer.results_dir = args.results_dir
    main(deploy)


def cmd_ros2(args: argparse.Namespace) -> None:
    from services.ros2.service import main
    main(deploy_from(args))


def cmd_router(args: argparse.Namespace) -> None:
    """The router; in a secure deployment SIGHUP (``systemctl kill -s HUP ivm@router``) re-reads ``revoked.txt``:
    the session is reopened under the new access control, which drops every client's link (they reconnect)."""
    import threading

    from shared.keys import Keys
    from shared.transport import StopFlag, deploy_config, instance_id, log, open_session
    deploy = deploy_from(args)
    listen = args.listen or deploy.router or ["tcp/127.0.0.1:7447"]
    stop = StopFlag().install()
    reload = threading.Event()
    signal.signal(signal.SIGHUP, lambda *_: reload.set())
    sec = deploy.security
    while not stop:
        conf = deploy_config(deploy, "router", listen=listen)  # a bad revoked.txt: one line, and no router
        with open_session(conf, "router") as session:
            token = session.liveliness().declare_token(Keys(deploy.robot, deploy.prefix).alive(
                "router", instance_id("router")))
            log("router", f"routing on {', '.join(listen)}"
                + (f"; joined to the routers at {', '.join(deploy.fleet.connect)}" if deploy.fleet.connect else "")
                + ("" if sec is None else (
                f"; mutual TLS (CA {sec.folder() / 'ca.pem'})" + (", user/password" if sec.passwords else "")
                + f", access control: operators {', '.join(sec.operators)}, viewers {', '.join(sec.viewers)}, camera "
                f"boards {', '.join(f'{b} ({chr(44).join(c)})' for b, c in sec.boards.items())}; revoked: "
                f"{', '.join(sec.revoked()) or 'none'}")))
            while not stop.wait(0.2) and not reload.is_set():
                pass
            token.undeclare()
        if reload.is_set() and not stop:
            reload.clear()
            log("router", "reloading (SIGHUP): the revoked identities and the access control read again")


def cmd_memory(args: argparse.Namespace) -> None:
    if args.action == "serve":
        if args.identity:
            raise ValueError("--identity is for the clients (state, snapshot, ...); the service takes its identity "
                             "from security.identities of the config")
        from services.memory.service import main

        from .pipeline import configured_fingerprint
        deploy = deploy_from(args)
        main(deploy, names=args.name, encoder_fingerprint=lambda: configured_fingerprint(deploy.settings))
        return
    from .remote import memory_client
    memory_client(deploy_from(args), args)


SERVICES = [
    Command("router", "a Zenoh router (a Python session in mode router)", cmd_router, (add_zenoh_flags,)),
    Command("encoder", "the encoder service: cameras -> feature tensors", cmd_encoder,
            (add_zenoh_flags, add_camera_flag, SETTINGS)),
    Command("memory", "the memory service, or a client of it (state, snapshot, restore, ...)", cmd_memory, (
        arg("action", nargs="?", default="serve",
            choices=["serve", "state", "snapshot", "restore", "reset", "rates", "merge"],
            help="serve (default) runs the service; the others query a running one (merge: a peer's memory "
                 "into this one, over Zenoh, without stopping)"),
        arg("file", nargs="?", help="snapshot: file to write; restore: file to send"),
        arg("--name", action="append", help="memory name (serve: only these; clients: default all/'main')"),
        arg("--set-read-rate", type=float, help="rates: new gamma_r"),
        arg("--set-write-rate", type=float, help="rates: new gamma_w"),
        arg("--from", dest="peer", metavar="ROBOT", help="merge: the robot (or base) whose memory is merged"),
        arg("--from-memory", dest="peer_memory", default="main", metavar="NAME",
            help="merge: the peer's memory name (default main)"),
        arg("--timeout", type=float, default=60.0, help="clients: seconds to wait for the answer"),
        add_identity_flag,
        add_zenoh_flags,
        SETTINGS,
    )),
    Command("ros2", "the ROS 2 bridge: scores, events and heat maps as ROS 2 topics (rmw_zenoh)", cmd_ros2,
            (add_zenoh_flags, SETTINGS)),
    Command("scorer", "the scorer service: raw scores -> ranks, interesting events", cmd_scorer, (
        arg("--results-dir", help="write <camera>.txt in the SubT results format here"),
        add_zenoh_flags,
        SETTINGS,
    )),
]


def add_service_parsers(sub: argparse._SubParsersAction, add_settings) -> None:
    """The service commands, added to the ``ivm`` parser in the order its help lists them (``add_settings(p)``:
    the settings' flags, for the commands that take them)."""
    router, encoder, memory, ros2, scorer = SERVICES
    add_commands(sub, [UP, router, encoder, memory, ros2, *FLEET_COMMANDS, scorer, *SECURITY_COMMANDS,
                       *VIEW_COMMANDS], settings=add_settings)
