"""The processes of ``ivm up`` (and ``ivm up --fleet``): started, stopped, watched until alive, then supervised.

No policy here: what to do when a process ends (restart it, give up, stop) is decided by
``ivm/supervisor.py``; this module polls the processes, tells the policy, and does what it says.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from .standby import Standby
from .supervisor import Decision, Done, GiveUp, Policy, Restart, Started, StartFailed, Supervisor, failure_line

if TYPE_CHECKING:
    from shared.transport import StopFlag

Procs = list[tuple[str, subprocess.Popen]]


def spawn(cmd: list[str], log_dir: Path, name: str) -> subprocess.Popen:
    """``cmd`` started in a session of its own, its output appended to ``log_dir/<name>.log``, no input."""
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
                procs[k] = (d.service, taken or spawn(cmd, log_dir, d.service))
                print(d.message + (" (in the standby process)" if taken else ""), file=sys.stderr, flush=True)
            elif isinstance(d, Done):
                return d
        if standby is not None:
            standby.tick(now)
    return None
