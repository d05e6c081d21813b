"""A robot's boards on one machine: Linux network namespaces joined by veth pairs (needs root).

``Boards`` makes a main board and N camera boards, each a network namespace of its own; camera
board i is joined to the main board by one veth pair, 10.203.i.2/24 on the board and
10.203.i.1/24 on the main board (addresses only inside these namespaces).  ``link(i, False)``
pulls board i's cable (its end of the pair goes down), ``counters(i)`` reads the bytes its end
sent and received (MTU 1500, one packet per segment: Ethernet, IP and TCP headers counted as on
a wired link).  Processes run in a board with ``ip netns exec``.  Everything is removed on
``close()``, at exit, and (namespaces of dead owners) at the next start.

The services are configured from the robot's own files, ``deploy/robot/main-board.yaml`` and
``deploy/robot/camera-board.yaml`` (``board_configs``), with only the addresses, files and
cameras set for these boards.  ``observe`` (``python -m ivm.boards observe CONFIG``) prints
what a main-board client sees, one JSON line each: liveliness tokens, camera status, scores.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from ivm import COMMAND

PREFIX = "ivmb"  # every namespace these boards make is named ivmb<pid>-<board>
NET = "10.203"  # 10.203.<board>.1 (main board's end), .2 (camera board's end): inside the namespaces only
FLEET_PREFIX, FLEET_NET = "ivmfleet", "10.204"  # a fleet: ivmfleet<pid>-base, -robot<i>; 10.204.<robot>.1 the base
PORT = 7447
ROOT = Path(__file__).resolve().parents[1]
ROBOT_FILES = ROOT / "deploy" / "robot"


SBIN = os.pathsep.join(("/usr/local/sbin", "/usr/sbin", "/sbin"))  # root's tools, on PATH or not (tc is there only)


def tool(name: str) -> str | None:
    """The path of an iproute2 command (``ip``, ``tc``) on PATH or in the sbin folders; None where it is missing."""
    return shutil.which(name) or shutil.which(name, path=SBIN)


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run([tool("ip") or "ip", *args], capture_output=True, text=True, check=check, timeout=30)


def unavailable() -> str | None:
    """Why namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    for name in ("ip", "tc"):
        if tool(name) is None:
            return f"the {name} command (iproute2) is missing"
    name = f"{PREFIX}{os.getpid()}-probe"
    try:
        _ip("netns", "add", name)
    except subprocess.CalledProcessError as e:
        return f"ip netns add failed: {e.stderr.strip()}"
    _ip("netns", "del", name, check=False)
    return None


def remove_stale(prefix: str = PREFIX) -> None:
    """Namespaces of these boards whose owner process is gone."""
    out = _ip("netns", "list", check=False).stdout
    for line in out.splitlines():
        name = line.split()[0] if line.split() else ""
        if name.startswith(prefix) and "-" in name:
            pid = name[len(prefix):].split("-")[0]
            if pid.isdigit() and not Path(f"/proc/{pid}").exists():
                _ip("netns", "del", name, check=False)


class Boards:
    """A main board and ``cameras`` camera boards as network namespaces (see the module's docstring).

    ``prefix``, ``net`` and ``roles`` name another star of namespaces: a fleet is
    ``Boards(3, FLEET_PREFIX, FLEET_NET, ("base", "robot"))``, the base in the middle."""

    def __init__(self, cameras: int = 2, prefix: str = PREFIX, net: str = NET,
                 roles: tuple[str, str] = ("main", "cam")) -> None:
        if not 1 <= cameras <= 200:
            raise ValueError(f"boards: 1 to 200 camera boards, got {cameras}")
        self.net = net
        tag = f"{prefix}{os.getpid()}"
        self.main = f"{tag}-{roles[0]}"
        self.cams = [f"{tag}-{roles[1]}{i}" for i in range(1, cameras + 1)]
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []
        remove_stale(prefix)
        atexit.register(self.close)
        try:
            for ns in [self.main, *self.cams]:
                _ip("netns", "add", ns)
                self._made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
            for i, ns in enumerate(self.cams, 1):
                _ip("link", "add", self.main_dev(i), "netns", self.main, "type", "veth", "peer", "name",
                    self.dev(i), "netns", ns)
                _ip("-n", self.main, "addr", "add", f"{self.main_addr(i)}/24", "dev", self.main_dev(i))
                _ip("-n", ns, "addr", "add", f"{self.addr(i)}/24", "dev", self.dev(i))
                for where, dev in ((self.main, self.main_dev(i)), (ns, self.dev(i))):
                    # one MTU-sized packet per buffer, as a real 1500-byte Ethernet link carries them (veth would
                    # otherwise pass 64 kB TSO super-packets, and the counters would miss the per-packet headers)
                    _ip("-n", where, "link", "set", dev, "gso_max_segs", "1", "up")
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ the network
    @staticmethod
    def dev(i: int) -> str:
        """Camera board i's end of its link."""
        return f"ivmcam{i}"

    @staticmethod
    def main_dev(i: int) -> str:
        return f"ivmmain{i}"

    def addr(self, i: int) -> str:
        return f"{self.net}.{i}.2"

    def main_addr(self, i: int) -> str:
        return f"{self.net}.{i}.1"

    def limit(self, i: int, kbit: int) -> None:
        """Board i's sending rate limited to ``kbit`` kbit/s (tc's token bucket filter on its end of the link)."""
        subprocess.run([tool("tc") or "tc", "-n", self.cams[i - 1], "qdisc", "replace", "dev", self.dev(i), "root",
                        "tbf", "rate", f"{kbit}kbit", "burst", "32kbit", "latency", "400ms"], check=True,
                       capture_output=True, timeout=30)

    def link(self, i: int, up: bool) -> None:
        """Camera board i's cable in (up) or out (its end down: the main board's end loses its carrier)."""
        _ip("-n", self.cams[i - 1], "link", "set", self.dev(i), "up" if up else "down")

    def counters(self, i: int) -> tuple[int, int]:
        """(bytes sent, bytes received) by camera board i's end of its link, Ethernet headers included."""
        out = _ip("-n", self.cams[i - 1], "-s", "-j", "link", "show", "dev", self.dev(i)).stdout
        stats = json.loads(out)[0]["stats64"]
        return int(stats["tx"]["bytes"]), int(stats["rx"]["bytes"])

    # ------------------------------------------------------------------ processes
    def run_in(self, ns: str, args: list[str], log: Path | None = None, **kw: Any) -> subprocess.Popen:
        """A process in board ``ns`` (stderr and stdout to ``log`` unless given), stopped by ``close``."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("IVM_")}
        env.update(OMP_WAIT_POLICY="PASSIVE", PYTHONUNBUFFERED="1")
        if log is not None:
            fh = log.open("ab")
            kw.setdefault("stdout", fh)
            kw.setdefault("stderr", subprocess.STDOUT)
        kw.setdefault("stdin", subprocess.DEVNULL)
        p = subprocess.Popen([tool("ip") or "ip", "netns", "exec", ns, *args], env=env, cwd=ROOT, **kw)
        self.procs.append(p)
        return p

    def ivm(self, ns: str, args: list[str], log: Path | None = None, **kw: Any) -> subprocess.Popen:
        """``ivm ARGS`` in board ``ns``, this checkout's code."""
        return self.run_in(ns, [*COMMAND, *args], log, **kw)

    def close(self) -> None:
        """Stop every process started here, then remove the namespaces (idempotent)."""
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + 20
        for p in self.procs:
            try:
                p.wait(max(0.1, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        self.procs.clear()
        for ns in self._made:
            _ip("netns", "del", ns, check=False)
        self._made.clear()

    def __enter__(self) -> Boards:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def board_configs(boards: Boards, out: Path, cameras: dict[int, list[dict]], settings: dict | None = None,
                  memory_file: Path | None = None, results_dir: Path | None = None,
                  torch_threads: int = 1) -> tuple[Path, list[Path]]:
    """The robot's files (deploy/robot/) for these boards: the main board's, and one per camera board.

    Only what differs here is set: camera board i connects to ``tcp/10.203.i.1:7447``, its cameras
    are ``cameras[i]``, the memory file and results folder are under ``out``; ``settings`` are
    applied on both sides (they must match).  Each file is checked as ``ivm`` would load it."""
    from shared.config import load_deploy, read_config_file
    out.mkdir(parents=True, exist_ok=True)
    main = read_config_file(ROBOT_FILES / "main-board.yaml")
    main["memories"][0]["file"] = str(memory_file or out / "main.npz")
    main["scorer"]["results_dir"] = str(results_dir or out / "results")
    main["settings"].update(settings or {})
    main["torch_threads"] = torch_threads
    files = [out / "main-board.json"]
    files[0].write_text(json.dumps(main, indent=1))
    for i in range(1, len(boards.cams) + 1):
        cam = read_config_file(ROBOT_FILES / "camera-board.yaml")
        cam["zenoh"]["connect"] = [f"tcp/{boards.main_addr(i)}:{PORT}"]
        cam["cameras"] = cameras.get(i, [])
        cam["settings"].update(settings or {})
        cam["torch_threads"] = torch_threads
        files.append(out / f"camera-board-{i}.json")
        files[-1].write_text(json.dumps(cam, indent=1))
    for f in files:
        load_deploy(f, environ={})  # a bad override fails here, in one line
    return files[0], files[1:]


def observe(config: str) -> None:
    """Print what a client of the main board's router sees, one JSON line each, until killed."""
    import zenoh

    from shared.config import load_deploy
    from shared.keys import Keys
    from shared.transport import open_session, zenoh_config
    deploy = load_deploy(config, environ={})
    keys = Keys(deploy.robot, deploy.prefix)

    lock = threading.Lock()

    def emit(kind: str, body: dict) -> None:
        line = json.dumps({"t": time.time(), "kind": kind, **body}) + "\n"
        with lock:  # callbacks run on several Zenoh threads: one whole line at a time
            sys.stdout.write(line)
            sys.stdout.flush()

    def on_alive(s: zenoh.Sample) -> None:
        emit("alive", {"key": str(s.key_expr), "put": s.kind == zenoh.SampleKind.PUT})

    def on_json(kind: str):
        return lambda s: emit(kind, json.loads(s.payload.to_bytes()))

    z = deploy.zenoh.model_copy(update={"mode": "client"})
    for _ in range(60):  # the router may not listen yet
        try:
            session = open_session(zenoh_config(z, listen=[]), "observe")
            break
        except RuntimeError:
            time.sleep(0.5)
    else:
        raise RuntimeError(f"observe: no router at {', '.join(z.connect)} within 30 s")
    with session:
        subs = [session.liveliness().declare_subscriber(f"{keys.root}/alive/**", on_alive, history=True),
                session.declare_subscriber(keys.status("*"), on_json("status")),
                session.declare_subscriber(keys.score("*"), on_json("score"))]
        emit("ready", {})
        signal.sigwait({signal.SIGTERM, signal.SIGINT}) if hasattr(signal, "sigwait") else time.sleep(1e9)
        for s in subs:
            s.undeclare()


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "observe":
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
        observe(sys.argv[2])
    else:
        sys.exit("usage: python -m ivm.boards observe CONFIG")
