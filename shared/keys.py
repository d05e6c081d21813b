"""Zenoh key expressions of ivm, all under ``<prefix>/<robot>/`` (default ``ivm/robot``).

Example::

    >>> k = Keys("rover1")
    >>> k.features("front")
    'ivm/rover1/camera/front/features'
    >>> k.memory("main", "state")
    'ivm/rover1/memory/main/state'
    >>> k.camera_of("ivm/rover1/camera/front/features")
    'front'
"""

from __future__ import annotations

import re

# a name is one key chunk: no '/', no wildcard or selector characters, no spaces
NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")

CAMERA_TOPICS = ("features", "raw", "score", "event", "status", "image", "preview")
MEMORY_OPS = ("read", "write", "step", "learn", "state", "snapshot", "restore", "reset", "rates", "recent", "last",
              "feedback", "merge")
SCORER_QUERIES = ("top", "window", "interesting")


def check_name(value: str, what: str = "name") -> str:
    """A robot, camera, memory or service name usable as one key chunk (and as a file name: not ``.`` or ``..``);
    else ValueError."""
    if not isinstance(value, str) or not NAME_RE.match(value) or value in (".", ".."):
        raise ValueError(f"{what} {value!r}: use letters, digits, '_', '-' or '.' only, not '.' or '..' alone (it "
                         "becomes a key chunk)")
    return value


class Keys:
    """Every key expression ivm publishes, subscribes to or queries.

    * ``camera/<cam>/features``: encoder -> memory, one tensor per frame (framed, see wire.py)
    * ``camera/<cam>/raw``: memory -> scorer, the frame's raw interestingness (JSON)
    * ``camera/<cam>/score`` and ``.../event``: scorer -> anyone (JSON)
    * ``camera/<cam>/status``: encoder's camera state: open, dropped, finished (JSON)
    * ``camera/<cam>/preview``: encoder -> web view, a small JPEG of some frames (framed, at most a few Hz)
    * ``memory/<name>/<op>``: queryables of the memory service (``MEMORY_OPS``)
    * ``memory/<name>/last/<cam>``: where one camera's stream stands (a camera board may ask for its own only)
    * ``scorer/<cam>/{top,window}``: queryables of the scorer service
    * ``alive/<service>/<id>``: liveliness tokens
    * ``uplink/event``: a fleet robot -> its base station, one interesting event per query (framed),
      answered by the base's acknowledgement (JSON)
    * ``fleet/<robot>/event`` and ``fleet/<robot>/events``: the base station's keys (under the base's
      own root): each event stored, as published; the stored events, as a queryable
    """

    def __init__(self, robot: str = "robot", prefix: str = "ivm") -> None:
        for part in prefix.split("/"):
            check_name(part, "key prefix part")
        self.robot = check_name(robot, "robot")
        self.prefix = prefix
        self.root = f"{prefix}/{robot}"

    def camera(self, cam: str, topic: str) -> str:
        if topic not in CAMERA_TOPICS:
            raise ValueError(f"camera topic {topic!r}: one of {', '.join(CAMERA_TOPICS)}")
        return f"{self.root}/camera/{cam}/{topic}"

    def features(self, cam: str = "*") -> str:
        return self.camera(cam, "features")

    def raw(self, cam: str = "*") -> str:
        return self.camera(cam, "raw")

    def score(self, cam: str = "*") -> str:
        return self.camera(cam, "score")

    def event(self, cam: str = "*") -> str:
        return self.camera(cam, "event")

    def status(self, cam: str = "*") -> str:
        return self.camera(cam, "status")

    def image(self, cam: str = "*") -> str:
        return self.camera(cam, "image")

    def preview(self, cam: str = "*") -> str:
        return self.camera(cam, "preview")

    def memory(self, name: str = "*", op: str = "*") -> str:
        if op != "*" and op not in MEMORY_OPS:
            raise ValueError(f"memory operation {op!r}: one of {', '.join(MEMORY_OPS)}")
        return f"{self.root}/memory/{name}/{op}"

    def scorer(self, cam: str = "*", what: str = "*") -> str:
        if what != "*" and what not in SCORER_QUERIES:
            raise ValueError(f"scorer query {what!r}: one of {', '.join(SCORER_QUERIES)}")
        return f"{self.root}/scorer/{cam}/{what}"

    def last(self, name: str = "*", cam: str = "*") -> str:
        """``memory/<name>/last/<cam>``: the memory's last frame of one camera's stream."""
        return f"{self.memory(name, 'last')}/{cam}"

    def last_of(self, key: str) -> tuple[str, str] | None:
        """(memory name, camera) of a ``memory/<name>/last/<cam>`` key; None for any other key."""
        parts = self._chunks(key, "memory")
        return (parts[0], parts[2]) if len(parts) == 3 and parts[1] == "last" else None

    def alive(self, service: str = "*", ident: str = "*") -> str:
        return f"{self.root}/alive/{service}/{ident}"

    def uplink(self) -> str:
        """Where this robot sends its events (the base answers)."""
        return f"{self.root}/uplink/event"

    def uplink_any(self) -> str:
        """What the base serves: every robot's ``uplink/event``."""
        return f"{self.prefix}/*/uplink/event"

    def robot_of(self, key: str) -> str:
        """The robot chunk of any ``<prefix>/<robot>/...`` key."""
        head = f"{self.prefix}/"
        if not str(key).startswith(head):
            raise ValueError(f"key {key}: not under {head}")
        return check_name(str(key)[len(head):].split("/")[0], "robot")

    def fleet(self, robot: str = "*", what: str = "event") -> str:
        """The base station's ``fleet/<robot>/{event,events}`` (this Keys being the base's)."""
        if what not in ("event", "events"):
            raise ValueError(f"fleet key {what!r}: event or events")
        return f"{self.root}/fleet/{robot}/{what}"

    def _chunks(self, key: str, section: str) -> list[str]:
        head = f"{self.root}/{section}/"
        if not str(key).startswith(head):
            raise ValueError(f"key {key}: not under {head}")
        return str(key)[len(head):].split("/")

    def camera_of(self, key: str) -> str:
        """The camera name in a ``camera/<cam>/<topic>`` key."""
        return self._chunks(key, "camera")[0]

    def memory_op_of(self, key: str) -> tuple[str, str]:
        """(memory name, operation) of a ``memory/<name>/<op>`` key."""
        parts = self._chunks(key, "memory")
        if len(parts) != 2:
            raise ValueError(f"key {key}: expected {self.root}/memory/<name>/<op>")
        return parts[0], parts[1]

    def alive_of(self, key: str) -> tuple[str, str]:
        """(service, id) of a liveliness token key."""
        parts = self._chunks(key, "alive")
        return parts[0], "/".join(parts[1:])
