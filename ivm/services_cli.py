"""``ivm up | router | encoder | memory | scorer | watch | web | foxglove``: the Zenoh services and their clients.

Every command takes the shared flags of zenoh-python's examples (``-m/--mode``,
``-e/--connect``, ``-l/--listen``) and ``-c/--config`` for an ivm deploy file (see deploy/).
Precedence: defaults < config file < environment (IVM_ROBOT, IVM_CONNECT, IVM_LISTEN,
IVM_MODE, IVM_<SETTING>) < flags.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from shared.certs import CERT_DAYS
from shared.config import DeployConfig, load_deploy

from .standby import Standby
from .supervisor import (
    CameraProgress,
    Decision,
    Done,
    FleetPolicy,
    GiveUp,
    Policy,
    Restart,
    Started,
    StartFailed,
    Supervisor,
    failure_line,
)

if TYPE_CHECKING:
    import zenoh

    from shared.transport import StopFlag

SERVICE_ORDER = ("encoder", "memory", "scorer", "ros2", "uplink", "base")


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


def cmd_uplink(args: argparse.Namespace) -> None:
    from services.fleet.service import uplink_main
    uplink_main(deploy_from(args))


def cmd_base(args: argparse.Namespace) -> None:
    from services.fleet.service import base_main
    base_main(deploy_from(args))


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
        main(deploy_from(args), names=args.name)
        return
    from .remote import memory_client
    memory_client(deploy_from(args), args)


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


def cmd_access(args: argparse.Namespace) -> None:
    """Print the table of who may do what, rendered from the access rules the router of this config would use."""
    from shared.keys import Keys
    from shared.security import access_table
    deploy = deploy_from(args)
    if deploy.security is None:
        raise ValueError("access: not a secure deployment (no security: section): everything is allowed")
    revoked = deploy.security.revoked() if deploy.security.certs else []
    print(access_table(deploy.security, Keys(deploy.robot, deploy.prefix), revoked), end="")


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


def cmd_certs(args: argparse.Namespace) -> None:
    from shared.certs import default_ca_dir, make_certs, revoke
    if args.revoke:
        names = revoke(args.dir, args.revoke)
        print(f"ivm certs: {args.dir}/revoked.txt: {', '.join(names)}; the router refuses them once it reloads "
              "(kill -HUP its pid, or systemctl kill -s HUP ivm@router)")
        return
    ca_dir = args.ca_dir or default_ca_dir(args.dir)
    names = make_certs(args.dir, boards=args.board or [], hosts=args.host or [], days=args.days,
                       new_ca=args.new_ca, passwords=args.passwords, ca_dir=ca_dir, routers=args.fleet_router or [])
    print(f"ivm certs: {ca_dir}: ca.key, web-ca.key (keep them off the robot); {args.dir}: ca.pem, web-ca.pem and "
          f"for each identity NAME/ (mode 0700: NAME.pem, NAME.key"
          f"{', NAME.password' if args.passwords else ''}): {', '.join(names)}, and https/ (the web view's HTTPS)")
    print(f"  start: IVM_CERTS={args.dir} ivm up -c deploy/secure/local.yaml;  rotate: run this again before "
          f"{args.days} days pass (--new-ca replaces the CA too)")


# ---------------------------------------------------------------------------- ivm up
def _spawn(cmd: list[str], log_dir: Path, name: str) -> subprocess.Popen:
    log_file = (log_dir / f"{name}.log").open("ab")
    # a new process image (fork + exec, before this process opens any Zenoh session)
    return subprocess.Popen(cmd, stdout=log_file, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)


def stop_processes(procs: list[tuple[str, subprocess.Popen]], grace: float = 20.0, sig: int = signal.SIGTERM,
                   what: str = "ivm up") -> None:
    """Signal each process still running, wait ``grace`` seconds for it, then kill it (said on stderr)."""
    for name, p in procs:
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(grace)
            except subprocess.TimeoutExpired:
                print(f"{what}: {name} did not stop in {grace:.0f}s; killing it", file=sys.stderr)
                p.kill()
                p.wait()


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
    base = [sys.executable, "-m", "ivm"]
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
    base = [sys.executable, "-m", "ivm", "up", "--max-restarts", str(args.max_restarts), "--start-timeout",
            str(args.start_timeout), *(["--no-standby"] if args.no_standby else [])]
    web = ["--web", *(["--web-port", str(args.web_port)] if args.web_port else [])] if args.web else []
    launches = [(f.stem, base + ["-c", str(f), "--run-dir", str(run_dir / f.stem),
                                 *(["--exit-when-done"] if args.exit_when_done and f.stem != "base" else []),
                                 *(web if f.stem == "base" else [])])  # the base's page: the fleet's events
                for f in files]
    return FleetPlan(run_dir, files, launches)


# ---------------------------------------------------------------------------- ivm up: the processes
Procs = list[tuple[str, subprocess.Popen]]


def _last_line(log: Path) -> str:
    """Why a service ended, in one line of its log (its error line, or its traceback's exception and place)."""
    return failure_line(log.read_text(errors="replace")) if log.exists() else ""


def _report_exits(procs: Procs, policy: Policy, t: float, log_dir: Path) -> list[Decision]:
    """Tell the policy of each process that ended since (in start order), up to the first that ends the run."""
    out: list[Decision] = []
    for name, p in procs:
        if p.poll() is None or policy.handled(name):
            continue
        out += policy.exited(name, p.returncode, t, _last_line(log_dir / f"{name}.log"))
        if any(isinstance(d, (GiveUp, StartFailed)) for d in out):
            break
    return out


def wait_started(procs: Procs, sup: Supervisor, stop: StopFlag, alive: Callable[[], set[str]],
                 log_dir: Path) -> Started | None:
    """Until every service is alive (``alive()``: those with a liveliness token): Started, or None if stopped.

    Raises RuntimeError when one dies or not all are alive in time."""
    while True:
        now = time.monotonic()
        started = sup.alive(now, alive())
        if started:
            return started[0]
        failed = _report_exits(procs, sup, now, log_dir) or sup.tick(time.monotonic(), alive())
        if failed:
            raise RuntimeError(failed[0].message)
        if stop.wait(0.2):
            return None


POLL = 0.1  # seconds between looks at the processes: a death is seen this soon (a poll is one waitpid each)


def supervise(procs: Procs, policy: Policy, stop: StopFlag, command: Callable[[str], list[str]],
              log_dir: Path, standby: Standby | None = None) -> GiveUp | Done | None:
    """Watch the processes every :data:`POLL` s and do what the policy decides (restarts replace entries of
    ``procs``); a restart runs ``command(name)`` in the ``standby`` where one waits, else in a new process.

    Returns the GiveUp or Done that ended the run (Done's message not printed yet), None once stopped."""
    while not stop.wait(POLL):
        now = time.monotonic()
        for d in _report_exits(procs, policy, now, log_dir):
            print(d.message, file=sys.stderr, flush=True)
            if isinstance(d, GiveUp):
                return d
        for d in policy.tick(now):
            if isinstance(d, Restart):
                k = next(i for i, (n, _) in enumerate(procs) if n == d.service)
                cmd = command(d.service)
                taken = standby.take(cmd, log_dir / f"{d.service}.log", now) if standby else None
                procs[k] = (d.service, taken or _spawn(cmd, log_dir, d.service))
                print(d.message + (" (in the standby process)" if taken else ""), file=sys.stderr, flush=True)
            elif isinstance(d, Done):
                return d
        if standby is not None:
            standby.tick(now)
    return None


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
            procs.append((name, _spawn(cmd, run_dir, name)))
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
    where = (f"-c {args.config} --identity viewer" if deploy.security else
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
            procs.append((name, _spawn(cmd, run_dir, name)))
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


def add_service_parsers(sub: argparse._SubParsersAction, add_settings) -> None:
    """The service commands, added to the ``ivm`` parser."""
    u = sub.add_parser("up", help="start the Zenoh services as separate processes (and a router if asked)")
    add_zenoh_flags(u)
    add_camera_flag(u)
    u.add_argument("--run-dir", help="folder for deploy.json and each service's log (default: a temp folder)")
    u.add_argument("--start-timeout", type=float, default=180.0, help="seconds to wait for the services")
    u.add_argument("--max-restarts", type=int, default=5,
                   help="restart a service that dies, with back-off 0.5 s .. 30 s, at most this many times in 60 s; "
                        "then stop everything and exit 1 (0: stop at the first death)")
    u.add_argument("--no-standby", action="store_true",
                   help="keep no standby process (one with a service's imports done, ~250 MB, that a dead service "
                        "restarts in: 3-4 s sooner on 2 cores, ivm bench restart); a restart then starts a new process")
    u.add_argument("--exit-when-done", action="store_true",
                   help="stop when every (finite) camera has finished and its last frame was scored")
    u.add_argument("--web", action="store_true", help="also start the live web view (ivm web; identity "
                   "security.identities.web in a secure deployment)")
    u.add_argument("--web-port", type=int, help="its HTTP port (default web.port of the config, 8080)")
    u.add_argument("--foxglove", action="store_true", help="also start the Foxglove WebSocket server (ivm foxglove)")
    u.add_argument("--foxglove-port", type=int, help="its port (default foxglove.port of the config, 8765)")
    u.add_argument("--mcap", metavar="FILE", help="record every camera into this MCAP file (frames at the preview "
                   "rate, scores, maps, events, memory states), finished when ivm up stops")
    u.add_argument("--fleet", type=int, metavar="N", help="a fleet on this machine (deploy/fleet/): a base station "
                   "and N robots, each with its own router joined to the base's, each robot driving the bundled clip "
                   "(or --camera); --exit-when-done stops when every robot has and prints the base's events")
    u.add_argument("--fleet-port", type=int, default=7470, help="--fleet: the base's router port (robot i: +i)")
    add_settings(u)
    u.set_defaults(func=cmd_up)

    r = sub.add_parser("router", help="a Zenoh router (a Python session in mode router)")
    add_zenoh_flags(r)
    r.set_defaults(func=cmd_router)

    e = sub.add_parser("encoder", help="the encoder service: cameras -> feature tensors")
    add_zenoh_flags(e)
    add_camera_flag(e)
    add_settings(e)
    e.set_defaults(func=cmd_encoder)

    m = sub.add_parser("memory", help="the memory service, or a client of it (state, snapshot, restore, ...)")
    m.add_argument("action", nargs="?", default="serve",
                   choices=["serve", "state", "snapshot", "restore", "reset", "rates", "merge"],
                   help="serve (default) runs the service; the others query a running one (merge: a peer's memory "
                        "into this one, over Zenoh, without stopping)")
    m.add_argument("file", nargs="?", help="snapshot: file to write; restore: file to send")
    m.add_argument("--name", action="append", help="memory name (serve: only these; clients: default all/'main')")
    m.add_argument("--set-read-rate", type=float, help="rates: new gamma_r")
    m.add_argument("--set-write-rate", type=float, help="rates: new gamma_w")
    m.add_argument("--from", dest="peer", metavar="ROBOT", help="merge: the robot (or base) whose memory is merged")
    m.add_argument("--from-memory", dest="peer_memory", default="main", metavar="NAME",
                   help="merge: the peer's memory name (default main)")
    m.add_argument("--timeout", type=float, default=60.0, help="clients: seconds to wait for the answer")
    add_identity_flag(m)
    add_zenoh_flags(m)
    add_settings(m)
    m.set_defaults(func=cmd_memory)

    o = sub.add_parser("ros2", help="the ROS 2 bridge: scores, events and heat maps as ROS 2 topics (rmw_zenoh)")
    add_zenoh_flags(o)
    add_settings(o)
    o.set_defaults(func=cmd_ros2)

    f = sub.add_parser("uplink", help="a fleet robot's uplink: its interesting events to the base station, under "
                       "a budget, queued on disk while the link is down (deploy/fleet/)")
    add_zenoh_flags(f)
    f.set_defaults(func=cmd_uplink)

    b = sub.add_parser("base", help="the fleet's base station: stores each robot's events once, acknowledges them")
    add_zenoh_flags(b)
    b.set_defaults(func=cmd_base)

    s = sub.add_parser("scorer", help="the scorer service: raw scores -> ranks, interesting events")
    s.add_argument("--results-dir", help="write <camera>.txt in the SubT results format here")
    add_zenoh_flags(s)
    add_settings(s)
    s.set_defaults(func=cmd_scorer)

    c = sub.add_parser("certs", help="a CA and a certificate and key per identity, for deploy/secure/ (mutual TLS)")
    c.add_argument("dir", help="deployment folder to write: ca.pem and a folder per identity")
    c.add_argument("--ca-dir", metavar="DIR", help="where the CA keys are (kept if there) or go; outside the "
                   "deployment folder (default: DIR-ca beside it)")
    c.add_argument("--revoke", action="append", metavar="NAME",
                   help="add an identity to DIR/revoked.txt (the router refuses it after a reload); repeat")
    c.add_argument("--board", action="append", metavar="NAME",
                   help="a camera board's identity (its cameras are set in security.boards); repeat for more")
    c.add_argument("--fleet-router", action="append", metavar="NAME",
                   help="a fleet robot's router identity (serves its robot and joins the base's router: server and "
                        "client use); repeat for more")
    c.add_argument("--host", action="append", metavar="HOST",
                   help="another name or IP the router is reached at (the certificates always name 127.0.0.1 and "
                        "localhost); repeat for more")
    c.add_argument("--days", type=int, default=CERT_DAYS,
                   help=f"lifetime of the identities' certificates (default {CERT_DAYS})")
    c.add_argument("--new-ca", action="store_true", help="replace the CA too (then every board needs new files)")
    c.add_argument("--passwords", action="store_true",
                   help="also NAME.password per identity and the router's users.txt (security.passwords: true)")
    c.set_defaults(func=cmd_certs)

    a = sub.add_parser("access", help="print who may do what in a secure deployment (the router's access rules)")
    add_zenoh_flags(a)
    a.set_defaults(func=cmd_access)

    v = sub.add_parser("web", help="the live web view: cameras with their novelty maps, scores, interesting frames, "
                       "memories and their controls")
    v.add_argument("--port", type=int, help="HTTP port (default web.port of the config, 8080; 0: any free one)")
    v.add_argument("--host", help="address to listen on (default web.host, 127.0.0.1)")
    add_identity_flag(v)
    add_zenoh_flags(v)
    v.set_defaults(func=cmd_web)

    wu = sub.add_parser("web-user", help="add, change or remove a person who may log in to the web view")
    wu.add_argument("file", help="the users file (web.users; secure default: $IVM_CERTS/https/users.json)")
    wu.add_argument("name", help="the user's login name")
    wu.add_argument("--identity", help="what the user may do: an identity of security.operators (e.g. operator) or "
                    "security.viewers (e.g. viewer)")
    wu.add_argument("--remove", action="store_true", help="remove the user")
    wu.set_defaults(func=cmd_web_user)


    f = sub.add_parser("foxglove", help="every camera in Foxglove: a Foxglove WebSocket server (frames, novelty maps, "
                       "scores, events, memory states) and/or an MCAP recording of them")
    f.add_argument("--port", type=int, help="WebSocket port (default foxglove.port of the config, 8765; 0: any free)")
    f.add_argument("--host", help="address to listen on (default foxglove.host, 127.0.0.1)")
    f.add_argument("--mcap", metavar="FILE", help="also record into this MCAP file (complete at stop)")
    f.add_argument("--no-server", action="store_true", help="only record (--mcap), no WebSocket server")
    f.add_argument("--layout", metavar="FILE", help="write a Foxglove layout of the cameras (frame with its map, "
                   "the map, the score plot, events) to FILE and exit")
    f.add_argument("--layout-camera", action="append", metavar="NAME",
                   help="--layout: this camera (repeat; default the config's cameras, else bikes; ivm run --mcap: run)")
    add_identity_flag(f)
    add_zenoh_flags(f)
    f.set_defaults(func=cmd_foxglove)

    w = sub.add_parser("watch", help="print live scores (and events) per camera")
    w.add_argument("camera_name", nargs="?", help="one camera (default all)")
    w.add_argument("--count", type=int, help="exit after this many scores")
    w.add_argument("--seconds", type=float, help="exit after this many seconds")
    w.add_argument("--events", action="store_true", help="only interesting frames")
    w.add_argument("--json", action="store_true", help="one JSON message per line")
    w.add_argument("--fleet", action="store_true", help="at a base station: every robot's events as the base "
                   "stored them, with a robot column (fleet.base names the base)")
    add_identity_flag(w)
    add_zenoh_flags(w)
    w.set_defaults(func=cmd_watch)
