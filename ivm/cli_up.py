"""``ivm up``: resolve a deployment into the processes it starts (and the session that watches them), start them,
wait until each is alive, then supervise them (restarts in the standby process, ``--exit-when-done``)."""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from ivm import COMMAND
from shared.config import DeployConfig

from .cli_common import SETTINGS, Command, add_camera_flag, add_zenoh_flags, arg, deploy_from
from .cli_fleet import fleet_up
from .cli_procs import Procs, spawn, stop_processes, supervise, wait_started
from .standby import Standby
from .supervisor import CameraProgress, Done, GiveUp, Supervisor

if TYPE_CHECKING:
    import zenoh

SERVICE_ORDER = ("encoder", "memory", "scorer", "ros2", "uplink", "base")


def _print_top(session, keys) -> None:
    """The scorer's top frames of each camera, as `ivm up` ends."""
    from shared.transport import RemoteError, get
    from shared.wire import ScorerTop, from_json
    try:
        for _, data in get(session, keys.scorer("*", "top"), timeout=5.0, all_replies=True):
            top = from_json(data, ScorerTop)
            print(f"  {top.camera}: most interesting frames " + ", ".join(
                f"{t.seq} ({t.score:.3f})" for t in top.top[:8]))
    except RemoteError as e:
        print(f"ivm up: no top frames ({e})", file=sys.stderr)


def router_at(endpoint: str) -> bool:
    """Whether a Zenoh *router* (rmw_zenohd, ``ivm router``) answers at a ``tcp/HOST:PORT`` endpoint.

    Something else on the port (another ``ivm up``'s hub, a peer) is not one: ``ivm up`` then fails
    on the port in use (one line saying so) instead of joining it.
    """
    import socket

    import zenoh

    from shared.config import ZenohSettings
    from shared.transport import zenoh_config
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.split("#")[0].rpartition(":")
    if proto != "tcp" or not port.isdigit():
        return False
    host = host.strip("[]")
    host = "127.0.0.1" if host in ("", "0.0.0.0", "::", "localhost") else host
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            pass
    except OSError:
        return False
    target = f"tcp/{'[' + host + ']' if ':' in host else host}:{port}"
    try:
        with zenoh.open(zenoh_config(ZenohSettings(mode="client", connect=[target], listen=[]))) as s:
            return bool(list(s.info.routers_zid()))
    except zenoh.ZError:
        return False


# ---------------------------------------------------------------------------- ivm up: what it starts
@dataclass
class UpPlan:
    """Everything ``ivm up`` starts, resolved from its file, environment and flags before anything starts."""

    deploy: DeployConfig  # with ivm up's own defaults applied (the bundled clip, torch threads, attach)
    attach: bool  # a router already listens on the hub: every session is its client
    run_dir: Path  # deploy.json and each service's <name>.log
    launches: list[tuple[str, list[str]]]  # (name, command), in start order
    session: zenoh.Config  # ivm up's own session (it watches liveliness, statuses and scores)

    @property
    def cfg_file(self) -> Path:
        return self.run_dir / "deploy.json"

    def restart_command(self, name: str) -> list[str]:
        """The command a dead service is restarted with: the one it was started with (a restarted recorder
        goes on recording, to the same file)."""
        return dict(self.launches)[name]


def resolve_up(args: argparse.Namespace) -> UpPlan:
    """The deployment of ``ivm up`` (its processes and session included); makes the run folder, starts nothing.

    A bad value, Zenoh file or --cfg fails here in one line. Whether a router already listens on the hub
    is asked of the network (``router_at``).
    """
    from shared.transport import deploy_config, zenoh_config
    deploy = deploy_from(args, extra={"web.port": args.web_port, "foxglove.port": args.foxglove_port})
    if "encoder" in deploy.services and not deploy.cameras:
        from .data import bundled_video
        deploy.cameras = [{"name": "bikes", "source": str(bundled_video())}]  # validated by pydantic
    if not deploy.torch_threads and {"encoder", "memory"} <= set(deploy.services):
        # both torch services on these cores: one thread each (measured: 1 camera 10.4 -> 15.9 fps on 2 cores)
        deploy.torch_threads = 1
    if deploy.security is None:
        zenoh_config(deploy.zenoh)  # a bad Zenoh file or --cfg is one line now, before any service starts
    if args.foxglove:  # a secure deployment's Foxglove beyond loopback: refused now, not restarted for good
        from .foxglove.service import check_exposure
        check_exposure(deploy)
    attach = bool(deploy.security is None and deploy.hub and not deploy.router and router_at(deploy.hub[0]))
    if attach:  # e.g. rmw_zenohd on 7447: every ivm session becomes its client instead of taking the port
        print(f"ivm up: a router already listens on {deploy.hub[0]} (rmw_zenohd?): the services attach to it "
              "as clients", file=sys.stderr, flush=True)
        deploy.zenoh = deploy.zenoh.model_copy(update={"mode": "client", "connect": [deploy.hub[0]], "listen": []})
    elif deploy.hub and not deploy.router and any(c.source.startswith("ros2:") for c in deploy.cameras):
        print(f"ivm up: no Zenoh router answers on {deploy.hub[0]}: ivm's hub takes it, and ROS 2 nodes reach ivm "
              "only through it (start rmw_zenohd first, or see deploy/ros2/robot.yaml)", file=sys.stderr, flush=True)
    run_dir = Path(args.run_dir or tempfile.mkdtemp(prefix="ivm-up-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    cfg = ["-c", str(run_dir / "deploy.json")]
    base = list(COMMAND)
    launches: list[tuple[str, list[str]]] = []
    if deploy.router:
        launches.append(("router", base + ["router", *cfg]))
    if args.web:  # before the encoder, to see the first frames (identity: security.identities.web)
        launches.append(("web", base + ["web", *cfg]))
    if args.foxglove or args.mcap:  # also before the encoder; stopped first, so it logs the memory's end state
        launches.append(("foxglove", base + ["foxglove", *cfg] + (["--mcap", str(Path(args.mcap).resolve())]
                                                                 if args.mcap else [])
                         + ([] if args.foxglove else ["--no-server"])))
    launches += [(svc, base + [svc, *cfg]) for svc in SERVICE_ORDER if svc in deploy.services]
    if deploy.security is not None:  # secure: a TLS client of the router under security.identities.up (viewer)
        session = deploy_config(deploy, "up")
        if deploy.hub and not deploy.router:
            session.insert_json5("connect/endpoints", "[]")  # the hub is us
    elif attach or (deploy.zenoh.mode == "client" and not deploy.hub and not deploy.router):
        session = zenoh_config(deploy.zenoh)  # a client of the router the services use
    else:
        own = deploy.zenoh.model_copy(update={"mode": "peer"})
        session = zenoh_config(own, listen=deploy.hub if (deploy.hub and not deploy.router) else ["tcp/127.0.0.1:0"])
        if deploy.hub and not deploy.router:
            session.insert_json5("connect/endpoints", "[]")  # the hub is us
    return UpPlan(deploy, attach, run_dir, launches, session)


def write_deploy_file(plan: UpPlan) -> None:
    """deploy.json in the run folder: what every service of ``plan`` reads (``-c``)."""
    data = plan.deploy.model_dump(mode="json")
    data["zenoh"] = plan.deploy.zenoh.model_dump(mode="json", exclude_unset=True)  # a Zenoh file stays as written
    plan.cfg_file.write_text(json.dumps(data, indent=2))


def _print_banner(plan: UpPlan, args: argparse.Namespace, keys, elapsed: float) -> None:
    """Where everything is, once every service is alive (stdout)."""
    deploy, run_dir = plan.deploy, plan.run_dir
    print(f"ivm up: all running on robot '{deploy.robot}' ({elapsed:.1f}s)")
    for c in deploy.cameras:
        print(f"  camera {c.name}: {c.source}")
    print(f"  scores:  {keys.score()}   events: {keys.event()}")
    if "ros2" in deploy.services:
        ns = deploy.ros2.namespace.rstrip("/")
        print(f"  ROS 2:   {ns}/<camera>/score (std_msgs/Float32), {ns}/<camera>/event (std_msgs/String)"
              + (f", {ns}/<camera>/heatmap/compressed (sensor_msgs/CompressedImage)"
                 if deploy.ros2.heatmap else ""))
    print(f"  memory:  {keys.root}/memory/<name>/<op>   ({', '.join(m.name for m in deploy.memories)})")
    where = (f"-c {args.config} --identity {deploy.security.identity('client')}" if deploy.security else
             f"-e {(deploy.hub or deploy.router or deploy.zenoh.connect)[0]}")
    print(f"  try:     ivm watch {where}   |   ivm memory state {where}")
    if args.web:
        scheme = "https" if deploy.security else "http"  # a secure view: HTTPS and a login
        print(f"  web:     {scheme}://{deploy.web.host}:{deploy.web.port}/" if deploy.web.port else
              f"  web:     see {run_dir}/web.log for its port")
    if args.foxglove:
        print(f"  foxglove: ws://{deploy.foxglove.host}:{deploy.foxglove.port}" if deploy.foxglove.port else
              f"  foxglove: see {run_dir}/foxglove.log for its port")
    if args.mcap:
        print(f"  mcap:    {args.mcap} (complete when ivm up stops)")
    print(f"  logs:    {run_dir}   (Ctrl-C stops everything)", flush=True)


def _watch_services(session: zenoh.Session, keys, alive: dict[str, set[str]], progress: CameraProgress) -> list:
    """Subscribe ``ivm up``'s session: liveliness tokens into ``alive`` (service -> token ids), camera statuses and
    scores into ``progress``. Returns the subscribers."""
    import zenoh

    from shared.wire import CameraStatus, Score, WireError, from_json

    def on_alive(sample: zenoh.Sample) -> None:
        svc, ident = keys.alive_of(str(sample.key_expr))
        ids = alive.setdefault(svc, set())
        (ids.discard if sample.kind == zenoh.SampleKind.DELETE else ids.add)(ident)

    def on_status(sample: zenoh.Sample) -> None:
        try:
            s = from_json(sample.payload.to_bytes(), CameraStatus)
            line = progress.said(s, time.monotonic())  # a camera that cannot be opened, recovers or ends: said
            if line:
                print(line, file=sys.stderr, flush=True)
        except WireError:
            pass

    def on_score(sample: zenoh.Sample) -> None:
        try:
            s = from_json(sample.payload.to_bytes(), Score)
            progress.score(s.camera, s.seq)
        except WireError:
            pass

    return [session.liveliness().declare_subscriber(f"{keys.root}/alive/**", on_alive, history=True),
            session.declare_subscriber(keys.status("*"), on_status),
            session.declare_subscriber(keys.score("*"), on_score)]


def cmd_up(args: argparse.Namespace) -> int:
    """``ivm up``: resolve the deployment, start its processes, wait until they are alive, then supervise them."""
    from shared.keys import Keys
    from shared.transport import StopFlag, open_session
    if args.fleet is not None:
        return fleet_up(args)
    plan = resolve_up(args)
    deploy, run_dir = plan.deploy, plan.run_dir
    write_deploy_file(plan)
    keys = Keys(deploy.robot, deploy.prefix)
    stop = StopFlag().install()
    procs: Procs = []
    standby = None if args.no_standby else Standby(run_dir)
    try:
        for name, cmd in plan.launches:
            procs.append((name, spawn(cmd, run_dir, name)))
        with open_session(plan.session, "up") as session:
            alive: dict[str, set[str]] = {}
            progress = CameraProgress([c.name for c in deploy.cameras])
            subs = _watch_services(session, keys, alive, progress)
            wanted = [name for name, _ in procs]
            sup = Supervisor(wanted, t0=time.monotonic(), max_restarts=args.max_restarts,
                             start_timeout=args.start_timeout, log_dir=str(run_dir),
                             progress=progress if args.exit_when_done and deploy.cameras else None)
            print(f"ivm up: starting {', '.join(wanted)} (logs in {run_dir})", file=sys.stderr, flush=True)
            started = wait_started(procs, sup, stop, lambda: {n for n in wanted if alive.get(n)}, run_dir)
            if started is None:
                return 130
            _print_banner(plan, args, keys, started.elapsed)
            if standby is not None:
                standby.ready_at = time.monotonic()  # every service is up: the cores are free for its imports
            end = supervise(procs, sup, stop, plan.restart_command, run_dir, standby)
            if isinstance(end, GiveUp):
                return 1
            if isinstance(end, Done):
                print(end.message)
                _print_top(session, keys)
                return 0
            for s in subs:
                s.undeclare()
        return 0
    finally:
        if standby is not None:
            standby.stop()
        procs = [p for p in procs if p[0] != "router"] + [p for p in procs if p[0] == "router"]  # router last
        print("ivm up: stopping " + ", ".join(n for n, _ in procs), file=sys.stderr, flush=True)
        stop_processes(procs)


UP = Command("up", "start the Zenoh services as separate processes (and a router if asked)", cmd_up, (
    add_zenoh_flags,
    add_camera_flag,
    arg("--run-dir", help="folder for deploy.json and each service's log (default: a temp folder)"),
    arg("--start-timeout", type=float, default=180.0, help="seconds to wait for the services"),
    arg("--max-restarts", type=int, default=5,
        help="restart a service that dies, with back-off 0.5 s .. 30 s, at most this many times in 60 s; "
             "then stop everything and exit 1 (0: stop at the first death)"),
    arg("--no-standby", action="store_true",
        help="keep no standby process (one with a service's imports done, ~250 MB, that a dead service "
             "restarts in: 3-4 s sooner on 2 cores, ivm bench restart); a restart then starts a new process"),
    arg("--exit-when-done", action="store_true",
        help="stop when every (finite) camera has finished and its last frame was scored"),
    arg("--web", action="store_true", help="also start the live web view (ivm web; identity "
        "security.identities.web in a secure deployment)"),
    arg("--web-port", type=int, help="its HTTP port (default web.port of the config, 8080)"),
    arg("--foxglove", action="store_true", help="also start the Foxglove WebSocket server (ivm foxglove)"),
    arg("--foxglove-port", type=int, help="its port (default foxglove.port of the config, 8765)"),
    arg("--mcap", metavar="FILE", help="record every camera into this MCAP file (frames at the preview "
        "rate, scores, maps, events, memory states), finished when ivm up stops"),
    arg("--fleet", type=int, metavar="N", help="a fleet on this machine (deploy/fleet/): a base station "
        "and N robots, each with its own router joined to the base's, each robot driving the bundled clip "
        "(or --camera); --exit-when-done stops when every robot has and prints the base's events"),
    arg("--fleet-port", type=int, default=7470, help="--fleet: the base's router port (robot i: +i)"),
    SETTINGS,
), group="services")
