"""Sequence numbers from the wire: the one rule by which a service takes a source's next number.

The memory (a camera's frames), the scorer (a camera's raw scores), the fleet's uplink (a camera's
scores) and the base station (a robot's uplink events) each keep the last number taken per source
and refuse what comes at or before it (a repeat).  A number far ahead of the last one is the danger:
taken, it would make every later real message of that source look like a repeat, so one forged
message would silence a camera or a robot.  :func:`judge_seq` refuses a jump beyond
:func:`max_jump`, and the caller counts it and keeps its last number.

**The bound grows with time**: ``SLACK + RATE * elapsed``, ``elapsed`` the seconds since the source's
last number was taken.  A source's numbers advance at most at its frame rate (frames a live camera
read while nobody listened, frames a memory dropped when it fell behind, frames between two
interesting ones), so a real jump is within ``RATE`` frames a second of the time that passed, however
long; ``SLACK`` covers the small jumps that come with no time between them (a file read with a
stride, a batch of recovered scores).  A fixed gap would have to be as large as the longest real
jump (a 30 fps camera counting through a day's outage of its memory: 2.6 million frames), and one
forged number that large silences that camera for a day; under this bound a forged number ahead of
a live stream silences it for at most about ``SLACK`` frames (half a minute at 30 fps).

A number at or before the last one is ``OLD``: each service keeps its own rule for it (the memory
and the base: a repeat, counted as a duplicate; the scorer: out of order; the uplink: not queued
again), as they had before this rule.  The first number of a source never seen is taken as it
comes (a camera board that has counted for days, a base that lost its store).

Example::

    >>> judge_seq(None, 10**15, 0.0).name, judge_seq(5, 6, 0.0).name, judge_seq(5, 5, 0.0).name
    ('FIRST', 'NEXT', 'OLD')
    >>> judge_seq(5, 10**15, 0.0).name, judge_seq(5, 5 + SLACK + 3000, 3.0).name
    ('TOO_FAR', 'NEXT')
"""

from __future__ import annotations

import enum
import math

SLACK = 1_000  # frames a number may jump with no time passed (a file read with a stride, a recovered batch)
RATE = 1_000.0  # frames a second a source's numbers may advance (cameras ivm serves run at 10-120 fps)


class Seq(enum.Enum):
    """What a message's number is to its source's last one."""

    FIRST = "first"  # no number of this source taken yet: taken
    NEXT = "next"  # after the last, within the bound: taken
    OLD = "old"  # at or before the last (a repeat, or a stream counting again): the service's own rule
    TOO_FAR = "too far"  # beyond the bound: refused and counted, the last number kept


def max_jump(elapsed: float, slack: int = SLACK, rate: float = RATE) -> int:
    """The most a number may jump ahead of the last one taken ``elapsed`` seconds ago (a negative or
    non-finite ``elapsed``, a clock stepped back, counts as none)."""
    if not math.isfinite(elapsed) or elapsed <= 0:
        return slack
    return slack + int(min(rate * elapsed, 2.0**62))


def judge_seq(last: int | None, seq: int, elapsed: float, slack: int = SLACK, rate: float = RATE) -> Seq:
    """The verdict on number ``seq`` of a source whose last number taken is ``last`` (None or negative: none yet),
    taken ``elapsed`` seconds ago."""
    if last is None or last < 0:
        return Seq.FIRST
    if seq <= last:
        return Seq.OLD
    if seq - last > max_jump(elapsed, slack, rate):
        return Seq.TOO_FAR
    return Seq.NEXT


def too_far(what: str, seq: int, last: int, elapsed: float) -> str:
    """The one line that says why number ``seq`` was refused."""
    return (f"{what}: number {seq} is {seq - last} after the last taken ({last}, {max(0.0, elapsed):.1f} s ago); "
            f"at most {max_jump(elapsed)} (refused, the stream goes on from {last})")
