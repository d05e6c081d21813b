"""A fleet: ``ivm uplink`` (a robot's events to the base station), ``ivm base`` (the station), and ``ivm up --fleet N``
(a base and N robots on this machine, each an ``ivm up`` of its own, made from deploy/fleet/)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from ivm import COMMAND
from shared.config import load_deploy

from .cli_common import Command, add_zenoh_flags, deploy_from
from .cli_procs import Procs, spawn, stop_processes, supervise
from .supervisor import FleetPolicy, GiveUp


def cmd_uplink(args: argparse.Namespace) -> None:
    from services.fleet.service import uplink_main
    uplink_main(deploy_from(args))


def cmd_base(args: argparse.Namespace) -> None:
    from services.fleet.service import base_main
    base_main(deploy_from(args))


FLEET_FILES = Path(__file__).resolve().parents[1] / "deploy" / "fleet"


def fleet_files(n: int, run_dir: Path, base_listen: str, base_for, robot_listen, settings: dict | None = None,
                cameras: list[dict] | None = None, fleet: dict | None = None) -> list[Path]:
    """deploy/fleet/ for a base and ``n`` robots: [base file, robot 1's, ...], written under ``run_dir``.

    Only what differs is set: the base's router listens on ``base_listen``; robot i (named rover<i>) has its
    router on ``robot_listen(i)``, joined to the base's at ``base_for(i)``; its cameras (none: the bundled
    clip), memory file, outbox and results under ``run_dir``; ``settings`` and ``fleet`` on every robot."""
    from shared.config import load_deploy, read_config_file
    run_dir.mkdir(parents=True, exist_ok=True)
    base = read_config_file(FLEET_FILES / "base.yaml")
    base.update(router=[base_listen])
    base["zenoh"]["connect"] = [base_listen.replace("0.0.0.0", "127.0.0.1")]
    base["fleet"]["store_dir"] = str(run_dir / "base" / "fleet")
    files = [run_dir / "base.json"]
    files[0].write_text(json.dumps(base, indent=1))
    for i in range(1, n + 1):
        robot = read_config_file(FLEET_FILES / "robot.yaml")
        robot.update(robot=f"rover{i}", router=[robot_listen(i)])
        robot["zenoh"]["connect"] = [robot_listen(i).replace("0.0.0.0", "127.0.0.1")]
        robot["fleet"].update(connect=[base_for(i)], queue_dir=str(run_dir / f"rover{i}" / "uplink"), **(fleet or {}))
        robot["memories"][0]["file"] = str(run_dir / f"rover{i}" / "main.npz")
        robot["scorer"]["results_dir"] = str(run_dir / f"rover{i}" / "results")
        robot["cameras"] = cameras or []
        robot["settings"].update(settings or {})
        files.append(run_dir / f"rover{i}.json")
        files[-1].write_text(json.dumps(robot, indent=1))
    for f in files:
        load_deploy(f, environ={})  # a bad value fails here, in one line
    return files


@dataclass
class FleetPlan:
    """Everything ``ivm up --fleet`` starts: an ``ivm up`` per deploy file (the base first, then the robots)."""

    run_dir: Path  # the files, each ivm up's log (<name>.log) and its run folder (<name>/)
    files: list[Path]  # base.json, rover1.json, ...
    launches: list[tuple[str, list[str]]]  # (name, command): base, rover1, ...


def resolve_fleet(args: argparse.Namespace) -> FleetPlan:
    """The deploy files of ``ivm up --fleet N`` (written into the run folder) and the ``ivm up`` of each."""
    from shared.config import IvmConfig
    if args.fleet < 1:
        raise ValueError(f"--fleet {args.fleet}: at least 1 robot")
    if args.config or args.camera and len(args.camera) != 1:
        raise ValueError("--fleet N: the robots are made from deploy/fleet/ (no -c); --camera NAME=SOURCE once: "
                         "every robot drives that source")
    run_dir = Path(args.run_dir or tempfile.mkdtemp(prefix="ivm-fleet-"))
    settings = {k: getattr(args, k) for k in IvmConfig.model_fields if getattr(args, k, None) is not None}
    cams = None
    if args.camera:
        name, _, source = args.camera[0].partition("=")
        cams = [{"name": name, "source": source}]
    here = f"tcp/127.0.0.1:{args.fleet_port}"
    files = fleet_files(args.fleet, run_dir, here, lambda i: here, lambda i: f"tcp/127.0.0.1:{args.fleet_port + i}",
                        settings, cams)
    base = [*COMMAND, "up", "--max-restarts", str(args.max_restarts), "--start-timeout",
            str(args.start_timeout), *(["--no-standby"] if args.no_standby else [])]
    web = ["--web", *(["--web-port", str(args.web_port)] if args.web_port else [])] if args.web else []
    launches = [(f.stem, base + ["-c", str(f), "--run-dir", str(run_dir / f.stem),
                                 *(["--exit-when-done"] if args.exit_when_done and f.stem != "base" else []),
                                 *(web if f.stem == "base" else [])])  # the base's page: the fleet's events
                for f in files]
    return FleetPlan(run_dir, files, launches)


def fleet_up(args: argparse.Namespace) -> int:
    """``ivm up --fleet N``: a base station and N robots on this machine, each an ``ivm up`` of its own."""
    from shared.keys import Keys
    from shared.transport import RemoteError, StopFlag, get, open_session, zenoh_config
    from shared.wire import FleetEvents, from_json
    plan = resolve_fleet(args)
    run_dir = plan.run_dir
    stop = StopFlag().install()
    procs: Procs = []
    try:
        for name, cmd in plan.launches:
            procs.append((name, spawn(cmd, run_dir, name)))
        print(f"ivm up --fleet {args.fleet}: base station (router tcp/127.0.0.1:{args.fleet_port}) and robots "
              f"{', '.join(n for n, _ in procs[1:])} (routers on the next ports, joined to the base's); logs in "
              f"{run_dir}", flush=True)
        print(f"  try:     ivm watch --fleet -e tcp/127.0.0.1:{args.fleet_port}   |   ivm memory state -e "
              f"tcp/127.0.0.1:{args.fleet_port} --robot rover1", flush=True)
        if args.web:
            print(f"  web:     http://127.0.0.1:{args.web_port or 8080}/ (the base's page; see {run_dir}/base/web.log)",
                  flush=True)
        policy = FleetPolicy([n for n, _ in procs if n != "base"], exit_when_done=args.exit_when_done,
                             log_dir=str(run_dir))
        commands = dict(plan.launches)
        end = supervise(procs, policy, stop, commands.__getitem__, run_dir)
        if end is None:
            return 130
        if isinstance(end, GiveUp):
            return 1
        time.sleep(2.0)  # the last events' acknowledgements
        conf = zenoh_config(load_deploy(plan.files[0], environ={}).zenoh.model_copy(update={"mode": "client"}),
                            listen=[])
        with open_session(conf, "up") as session:
            try:
                data = get(session, Keys("base").fleet("*", "events"), timeout=10)[0][1]
                events = from_json(data, FleetEvents).events
            except RemoteError as e:
                print(f"ivm up --fleet: the base did not answer ({e})", file=sys.stderr)
                return 1
        for name, _ in procs[1:]:
            mine = [e for e in events if e.robot == name]
            print(f"  {name}: {len(mine)} events at the base (frames {', '.join(str(e.frame) for e in mine[:12])}"
                  f"{', ...' if len(mine) > 12 else ''}), {sum(e.jpeg_bytes for e in mine)} bytes of JPEG")
        return 0
    finally:
        stop_processes(procs[1:] + procs[:1], grace=60.0, what="ivm up --fleet")


FLEET_COMMANDS = [
    Command("uplink", "a fleet robot's uplink: its interesting events to the base station, under a budget, queued "
            "on disk while the link is down (deploy/fleet/)", cmd_uplink, (add_zenoh_flags,),
            group="fleet"),
    Command("base", "the fleet's base station: stores each robot's events once, acknowledges them", cmd_base,
            (add_zenoh_flags,), group="fleet"),
]
