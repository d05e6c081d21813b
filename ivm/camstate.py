"""A camera's state in words, for the people watching (``ivm up``, ``ivm watch``, the web page): pure.

The encoder's status (``shared.wire.CameraStatus``) says ``open``, ``dropped`` or ``finished`` with a
message; an operator wants to know whether the camera streams, why it does not, and when it ends:

- ``streaming``: frames come (``open``);
- ``starting``: not opened yet; ``waiting``: a pushed source (a Zenoh key, a ROS 2 topic) has sent nothing yet;
- ``retrying``: it cannot be opened or read, ``reason`` says why (the reader tries again with back-off);
- ``ended``: a file or a limited camera came to its end.

:class:`CameraWatch` turns a camera's statuses into the lines to print: the first failure (and each new
reason, not each retry of the same one), the recovery, the end.

Example::

    >>> from shared.wire import CameraStatus
    >>> w = CameraWatch()
    >>> w.update(CameraStatus(camera="front", state="dropped", message="source x: no such file; retrying in 0.5s"),
    ...          now=0.0)
    'camera front: not streaming: source x: no such file (retrying)'
    >>> w.update(CameraStatus(camera="front", state="dropped", message="source x: no such file; retrying in 1.0s"),
    ...          now=1.0) is None
    True
    >>> w.update(CameraStatus(camera="front", state="open"), now=4.0)
    'camera front: streaming again (after 2 failed tries, 4 s)'
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from shared.wire import CameraStatus

NOT_OPENED = "not opened yet"  # the encoder's status of a camera before its first try
_RETRY = re.compile(r";?\s*retrying in [0-9.]+\s*s$")


def condition(state: str, message: str = "") -> tuple[str, str]:
    """(streaming | starting | waiting | retrying | ended, the reason in words) of an encoder's state and message."""
    if state == "open":
        return "streaming", ""
    if state == "finished":
        return "ended", message
    if not message or message == NOT_OPENED:
        return "starting", ""
    if message.startswith("waiting for"):
        return "waiting", message
    return "retrying", _RETRY.sub("", message).strip()


@dataclass
class _Seen:
    word: str = ""
    reason: str = ""
    failures: int = 0
    since: float | None = None  # when it first failed, in a row


@dataclass
class CameraWatch:
    """Each camera's last condition; ``update`` gives the line to print when it changed (else None)."""

    cameras: dict[str, _Seen] = field(default_factory=dict)

    def update(self, status: CameraStatus, now: float) -> str | None:
        word, reason = condition(status.state, status.message)
        seen = self.cameras.setdefault(status.camera, _Seen())
        before, seen.word = seen.word, word
        name = f"camera {status.camera}"
        if word == "retrying":
            seen.failures += 1
            if seen.since is None:
                seen.since = now
            if before == "retrying" and reason == seen.reason:
                return None  # the same failure tried again: said already
            seen.reason = reason
            return f"{name}: not streaming: {reason} (retrying)"
        failures, since = seen.failures, seen.since
        seen.failures, seen.since, seen.reason = 0, None, reason
        if word == "streaming":
            if before != "retrying":
                return None
            took = now - (now if since is None else since)
            return f"{name}: streaming again (after {failures} failed tries, {took:.0f} s)"
        if word == before:
            return None
        if word == "ended":
            return f"{name}: ended" + (f" ({reason})" if reason else "")
        if word == "waiting":
            return f"{name}: {reason}"
        return None
