"""What ``ivm up`` does when its services start, die and finish: a pure policy, fed events, giving decisions.

No processes, no Zenoh, no clock here: the callers (``ivm/cli_procs.py``, ``ivm/cli_up.py``) poll the processes and
the Zenoh subscriptions and pass what they saw, with the time, as events:

- ``alive(t, names)``: the services whose liveliness token is up (while starting);
- ``exited(name, code, t, last_line)``: a service's process ended (``last_line``: the last line of its log);
- ``tick(t)``: time passed.

Each returns a list of decisions (:class:`Started`, :class:`StartFailed`, :class:`Backoff`,
:class:`Restart`, :class:`GiveUp`, :class:`Done`) with the line to print, and the caller acts on them.

:class:`Supervisor` is ``ivm up``'s policy: a service that exits (any code, 0 included: a service is meant
to run until stopped) is restarted after a back-off of 0.5 s, doubling per restart in the last
:data:`RESTART_WINDOW` seconds, at most 30 s, at most ``max_restarts`` times in that window; one more
death stops everything. :class:`FleetPolicy` is ``ivm up --fleet``'s: no restarts (each robot is an
``ivm up`` that restarts its own services), a non-zero exit stops everything, robots that exited 0 are done.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from shared.wire import CameraStatus

from .camstate import CameraWatch

RESTART_WINDOW = 60.0  # ivm up restarts a service at most --max-restarts times within this many seconds
FIRST_BACKOFF = 0.5  # seconds before the first restart; doubled for each restart in the window
MAX_BACKOFF = 30.0
QUIET_DONE = 30.0  # every camera finished this long ago: done, even if a last frame's score never came


@dataclass(frozen=True)
class Started:
    """Every service is alive, ``elapsed`` seconds after the start."""

    elapsed: float


@dataclass(frozen=True)
class StartFailed:
    """A service died, or not all were alive in time, while starting: stop everything (the message is the error)."""

    message: str


@dataclass(frozen=True)
class Backoff:
    """``service`` exited; restart it at time ``at`` (the message goes to stderr)."""

    service: str
    at: float
    message: str


@dataclass(frozen=True)
class Restart:
    """Start ``service`` again now (the message goes to stderr once it is started)."""

    service: str
    message: str


@dataclass(frozen=True)
class GiveUp:
    """``service`` exited once too often (or at all, in a fleet): stop everything and exit 1 (message: stderr)."""

    service: str
    code: int
    message: str


@dataclass(frozen=True)
class Done:
    """The run is complete: stop everything and exit 0 (``message``, if any, goes to stdout)."""

    message: str | None = None


Decision = Started | StartFailed | Backoff | Restart | GiveUp | Done


class Policy(Protocol):
    """What the process loop feeds: :class:`Supervisor` (``ivm up``) or :class:`FleetPolicy` (``--fleet``)."""

    def handled(self, service: str) -> bool: ...

    def exited(self, service: str, code: int, t: float, last_line: str = "") -> list[Decision]: ...

    def tick(self, t: float, alive: Iterable[str] = ()) -> list[Decision]: ...


@dataclass
class CameraProgress:
    """How far each camera got: its last status and the frames scored, as the Zenoh callbacks see them.

    A camera is complete when its encoder said ``finished`` and its last frame (``last_seq``) was scored.
    ``said`` gives the line ``ivm up`` prints when a camera's condition changes (``ivm.camstate``).
    """

    cameras: Sequence[str]
    states: dict[str, tuple[str, int]] = field(default_factory=dict)  # camera -> (state, last_seq)
    scored: dict[str, int] = field(default_factory=dict)  # camera -> the highest seq scored
    counts: dict[str, int] = field(default_factory=dict)  # camera -> frames scored
    quiet_since: float | None = None  # when every camera was first seen finished (in a row)
    watch: CameraWatch = field(default_factory=CameraWatch)

    def status(self, camera: str, state: str, last_seq: int) -> None:
        self.states[camera] = (state, last_seq)

    def said(self, status: CameraStatus, t: float) -> str | None:
        """Record a camera's status; the line to print (``ivm up: camera ...``) when its condition changed."""
        self.status(status.camera, status.state, status.last_seq)
        line = self.watch.update(status, t)
        return None if line is None else f"ivm up: {line}"

    def score(self, camera: str, seq: int) -> None:
        self.scored[camera] = max(self.scored.get(camera, -1), seq)
        self.counts[camera] = self.counts.get(camera, 0) + 1

    def finished(self, camera: str) -> bool:
        return camera in self.states and self.states[camera][0] == "finished"

    def done(self, t: float) -> bool:
        """Every camera finished and scored to its last frame, or finished :data:`QUIET_DONE` s ago."""
        scored = all(self.finished(c) and self.scored.get(c, -1) >= self.states[c][1] for c in self.cameras)
        self.quiet_since = (self.quiet_since or t) if all(self.finished(c) for c in self.cameras) else None
        return scored or bool(self.quiet_since and t - self.quiet_since > QUIET_DONE)

    def summary(self) -> str:
        return ("ivm up: every camera finished and was scored: "
                + ", ".join(f"{c} {self.counts.get(c, 0)} frames" for c in self.cameras))


_TRACE_AT = re.compile(r'^\s*File "([^"]+)", line (\d+)')
_ERROR = re.compile(r"^([A-Za-z_][\w.]*(Error|Exception|Interrupt|Exit)|[A-Za-z_][\w.]*Warning)\b:?\s*(.*)$")


def failure_line(log_text: str) -> str:
    """Why a service ended, in one line, from its log: its own ``ivm NAME: error: ...`` line when it wrote one,
    else a traceback's exception with where it was raised (``KeyError: 'x' (at services/x.py:12)``), else the
    log's last line.

    >>> failure_line('Traceback (most recent call last):\\n  File "/a/ivm/x.py", line 3, in f\\n    g()\\n'
    ...              "KeyError: 'k'")
    "KeyError: 'k' (at ivm/x.py:3)"
    """
    lines = [x.rstrip() for x in log_text.strip().splitlines() if x.strip()]
    own = [x for x in lines if ": error: " in x and " ivm " in f" {x}"]
    if own:
        return own[-1][own[-1].index("ivm "):]
    if "Traceback (most recent call last):" in lines:
        tail = lines[len(lines) - 1 - lines[::-1].index("Traceback (most recent call last):"):]
        where = [m for m in map(_TRACE_AT.match, tail) if m]
        error = next((x.strip() for x in reversed(tail) if _ERROR.match(x.strip())), tail[-1].strip())
        if where:
            path = where[-1].group(1)
            cut = max(path.rfind(root) for root in ("/ivm/", "/services/", "/shared/"))
            path = path[cut + 1:] if cut >= 0 else path  # from the project's root, where it is in the project
            return f"{error} (at {path}:{where[-1].group(2)})"
        return error
    return lines[-1] if lines else "(its log is empty)"


class Supervisor:
    """``ivm up``'s policy over its services (names in start order), from the start to the end of the run.

    ``progress``: with ``--exit-when-done`` and cameras, the run is :class:`Done` when it says so;
    ``log_dir``: where the services' logs are, named in the messages.
    """

    def __init__(self, services: Sequence[str], *, t0: float, max_restarts: int, start_timeout: float,
                 log_dir: str, progress: CameraProgress | None = None, window: float = RESTART_WINDOW) -> None:
        self.services = list(services)
        self.t0 = t0
        self.max_restarts = max_restarts
        self.start_timeout = start_timeout
        self.log_dir = log_dir
        self.progress = progress
        self.window = window
        self.starting = True
        self.restarts: dict[str, list[float]] = {}  # when each service was restarted
        self.due: dict[str, float] = {}  # a dead service's restart time

    def handled(self, service: str) -> bool:
        """Whether this service's exit was seen already (its restart is due): its process is not reported again."""
        return service in self.due

    def alive(self, t: float, names: Collection[str]) -> list[Decision]:
        """While starting: the services with a liveliness token up now."""
        if self.starting and all(n in names for n in self.services):
            self.starting = False
            return [Started(t - self.t0)]
        return []

    def exited(self, service: str, code: int, t: float, last_line: str = "") -> list[Decision]:
        if self.starting:
            return [StartFailed(f"{service} exited with code {code} while starting: {last_line}")]
        if service in self.due:
            return []
        recent = [r for r in self.restarts.get(service, []) if t - r < self.window]
        if len(recent) >= self.max_restarts:
            return [GiveUp(service, code, f"ivm up: {service} exited with code {code} (see {self.log_dir}); "
                           + (f"{len(recent)} restarts in {self.window:.0f}s already; " if recent else "")
                           + "stopping")]
        wait = min(MAX_BACKOFF, FIRST_BACKOFF * 2 ** len(recent))
        self.due[service] = t + wait
        return [Backoff(service, t + wait,
                        f"ivm up: {service} exited with code {code} (see {self.log_dir}/{service}.log); restarting "
                        f"it in {wait:.1f}s (restart {len(recent) + 1} of at most {self.max_restarts} in "
                        f"{self.window:.0f}s)")]

    def tick(self, t: float, alive: Iterable[str] = ()) -> list[Decision]:
        """Time ``t``: while starting, a timeout (``alive``: the services up, to name the missing ones);
        then the restarts due and the end of the run."""
        if self.starting:
            if t - self.t0 > self.start_timeout:
                up = set(alive)
                missing = [n for n in self.services if n not in up]
                return [StartFailed(f"{', '.join(missing)} not alive after {self.start_timeout:.0f}s "
                                    f"(see {self.log_dir})")]
            return []
        out: list[Decision] = []
        for service, at in list(self.due.items()):
            if t >= at:
                self.restarts.setdefault(service, []).append(t)
                del self.due[service]
                out.append(Restart(service, f"ivm up: {service} restarted"))
        if self.progress is not None and self.progress.done(t):
            out.append(Done(self.progress.summary()))
        return out


class FleetPolicy:
    """``ivm up --fleet``'s policy over its ``ivm up`` processes: the base and the robots.

    A non-zero exit stops everything; with ``exit_when_done``, every robot that exited 0 ends the run.
    """

    def __init__(self, robots: Sequence[str], *, exit_when_done: bool, log_dir: str) -> None:
        self.robots = list(robots)
        self.exit_when_done = exit_when_done
        self.log_dir = log_dir
        self.finished: set[str] = set()  # exited with code 0

    def handled(self, service: str) -> bool:
        return service in self.finished

    def exited(self, service: str, code: int, t: float, last_line: str = "") -> list[Decision]:
        if code != 0:
            return [GiveUp(service, code, f"ivm up --fleet: {service} exited with code {code} (see {self.log_dir})")]
        self.finished.add(service)
        return []

    def tick(self, t: float, alive: Iterable[str] = ()) -> list[Decision]:
        if self.exit_when_done and all(r in self.finished for r in self.robots):
            return [Done()]
        return []
