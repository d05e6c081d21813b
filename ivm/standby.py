"""A standby process for ``ivm up``: a service's imports done ahead, so a dead service restarts without them.

A service's process spends most of its start importing (``import torch`` alone takes 2-3 s on a 2-core
board) before it loads its memory file or opens its model.  ``ivm up`` keeps one process that has
done those imports and waits; when a service dies, the standby takes that service's command and
becomes it, and a new standby is started :data:`RESPAWN_DELAY` seconds later.  A standby imports at
idle priority (SCHED_IDLE, where this user may leave it again: root, or a nice limit that allows
it), so it takes no time from the services running beside it, even on cores they keep busy.

The standby is ``ivm standby``.  The protocol, on its stdin: one line of JSON ``{"argv": [...], "log": PATH}`` -- the
``ivm`` arguments of the service (``memory -c deploy.json``) and the log file its output is
appended to.  End of input (``ivm up`` gone) ends the standby.

Example::

    spare = Standby(run_dir); spare.ready_at = 0.0; spare.tick(time.monotonic())   # ivm up, all services up
    proc = spare.take([*COMMAND, "memory", "-c", "deploy.json"], run_dir / "memory.log",
                      time.monotonic())       # a Popen now running the memory service, or None
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from ivm import COMMAND

RESPAWN_DELAY = 10.0  # seconds after a standby is taken before the next starts: the restart has the cores first
# what the services import before they serve (the heavy part of a start); cheap ones come with them
PRELOAD = ("torch", "cv2", "services.memory.service", "services.encoder.service", "services.scorer.service",
           "openvino", "yaml", "ivm.services_cli")


def preload() -> None:
    """Import what the services need; a module that is not installed (openvino may not be) is skipped."""
    import importlib
    for name in PRELOAD:
        try:
            importlib.import_module(name)
        except ImportError:
            pass


def idle_allowed() -> bool:
    """Whether a process of this user may leave idle priority again (root, or a nice limit that permits it)."""
    import resource
    return hasattr(os, "SCHED_IDLE") and (os.geteuid() == 0 or resource.getrlimit(resource.RLIMIT_NICE)[0] >= 20)


def set_idle(pid: int | str, on: bool) -> bool:
    """Every thread of process ``pid`` ("self": this one) at idle priority (SCHED_IDLE: only the cycles nothing
    else wants) or back at normal priority; whether it was done."""
    if not idle_allowed():
        return False
    policy = os.SCHED_IDLE if on else os.SCHED_OTHER
    done: set[str] = set()
    try:
        for _ in range(10):  # again while threads appear: one started meanwhile by a thread not yet set is not
            tids = set(os.listdir(f"/proc/{pid}/task")) - done  # (the threads of the imports too, if any started)
            if not tids:
                return True
            for tid in tids:
                with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                    os.sched_setscheduler(int(tid), policy, os.sched_param(0))
            done |= tids
    except OSError:
        return False
    return True


def serve(prepare: Callable[[], Callable[[list[str]], int]], stdin=None) -> int:
    """The standby's life (``ivm standby``): preload, wait for one command, then run it as this process; its exit
    code.  ``prepare()``, called once the imports are done, gives what runs an ``ivm`` command line (the
    command line's ``main`` with its parser built).

    It preloads at idle priority, so that it takes no time from the services running beside it; a command that
    comes before the imports are done finishes them at normal priority (``ivm up`` lifts it)."""
    stdin = stdin or sys.stdin
    idle = set_idle("self", True)
    t0 = time.monotonic()
    preload()
    run = prepare()
    print(f"ivm standby: ready, pid {os.getpid()} (imports {time.monotonic() - t0:.1f}s"
          f"{' at idle priority' if idle else ''})", flush=True)
    line = stdin.readline()
    if idle and not set_idle("self", False):  # ivm up has lifted it already (it may come mid-preload)
        print("ivm standby: cannot leave idle priority; exiting (ivm up starts the service afresh)", file=sys.stderr)
        return 3
    if not line.strip():
        return 0  # ivm up ended before it needed us
    try:
        order = json.loads(line)
        argv, log = [str(a) for a in order["argv"]], str(order["log"])
    except (ValueError, KeyError, TypeError) as e:
        print(f"ivm standby: bad command line from ivm up ({e})", file=sys.stderr)
        return 2
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)  # from here on, this process is the service: its output goes to the service's log
    os.dup2(fd, 2)
    os.close(fd)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)  # as a service spawned directly: no input
    os.close(null)
    sys.argv = [sys.argv[0], *argv]
    return run(argv)


class Standby:
    """``ivm up``'s standby (see the module docstring): at most one process waiting.

    ``tick(t)`` starts one when it is due (``ready_at``); ``take`` hands the waiting one a service's command,
    and the next is due ``delay`` seconds later."""

    def __init__(self, log_dir: Path, delay: float = RESPAWN_DELAY) -> None:
        self.log_dir, self.delay = log_dir, delay
        self.proc: subprocess.Popen | None = None
        self.ready_at: float | None = None  # when to start the next standby (None: not wanted now)
        self.taken = 0  # services restarted in a standby

    def tick(self, t: float) -> None:
        if self.proc is None and self.ready_at is not None and t >= self.ready_at:
            with (self.log_dir / "standby.log").open("ab") as log:
                self.proc = subprocess.Popen([*COMMAND, "standby"], stdin=subprocess.PIPE,
                                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            self.ready_at = None

    def take(self, cmd: list[str], log: Path, t: float) -> subprocess.Popen | None:
        """The standby, now running ``cmd`` (``[*COMMAND, ARGS...]``) with its output appended to ``log``;
        None where there is none or it cannot (it died, or ``cmd`` is not an ``ivm`` command): start ``cmd``
        afresh then."""
        if cmd[:len(COMMAND)] != COMMAND:
            return None
        proc, self.proc = self.proc, None
        if self.ready_at is None:
            self.ready_at = t + self.delay
        if proc is None or proc.poll() is not None or proc.stdin is None:
            self._end(proc)
            return None
        try:
            proc.stdin.write((json.dumps({"argv": cmd[len(COMMAND):], "log": str(log)}) + "\n").encode())
            proc.stdin.close()
        except OSError:  # it died just now
            self._end(proc)
            return None
        set_idle(proc.pid, False)  # a service now, whether or not it has finished its imports (no-op if not idle)
        self.taken += 1
        return proc

    def stop(self) -> None:
        """End the waiting standby, if any (it holds nothing), and start no other."""
        self._end(self.proc)
        self.proc, self.ready_at = None, None

    @staticmethod
    def _end(proc: subprocess.Popen | None) -> None:
        if proc is not None and proc.poll() is None:
            proc.kill()
        if proc is not None:
            proc.wait()
