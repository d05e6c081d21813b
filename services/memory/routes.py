"""Where the memory service sends a query on ``<root>/memory/**``: a pure function of the key (no Zenoh).

The service (``service.py``) answers each :class:`Route` with one method of the same name:

* ``camera`` - ``memory/<name|*>/last/<cam>``: where one camera's stream stands (what a camera
  board may ask, for its own cameras), answered at once;
* ``positions`` - ``memory/<name|*>/last``: every stream's position (an encoder (re)connecting), at once;
* ``every`` - ``memory/*/state`` or ``memory/*/recent``: a look at every memory served here, at once;
* ``merge`` - ``memory/<name>/merge``: the peer's snapshot is fetched on a thread of its own, then the
  memory's worker merges it;
* ``worker`` - any other operation of ``node.OPERATIONS`` on a memory served here: queued for its worker;
* ``elsewhere`` - a configured memory that another memory service serves: no answer from this one.

Anything else raises ValueError with the one line to answer (an unknown memory, an unknown operation,
``*`` with an operation that must name one memory).

Example::

    >>> from shared.keys import Keys
    >>> route_query(Keys("r"), "ivm/r/memory/main/step", served=["main"], configured=["main"])
    Route(kind='worker', memory='main', op='step', camera='')
"""

from __future__ import annotations

from typing import Literal, NamedTuple

from shared.keys import Keys, check_name

from .node import OPERATIONS

EVERY = ("state", "recent")  # what ``memory/*/<op>`` may ask


class Route(NamedTuple):
    """How one query is answered: ``kind`` (see the module's docstring), the memory named (or ``*``), the
    operation, and the camera of a ``last/<cam>`` query."""

    kind: Literal["camera", "positions", "every", "merge", "worker", "elsewhere"]
    memory: str
    op: str
    camera: str = ""


def route_query(keys: Keys, key: str, served: list[str], configured: list[str]) -> Route:
    """The route of a query on ``key`` to a service holding the memories ``served`` of the ``configured`` ones."""
    one = keys.last_of(key)
    if one is not None:
        return Route("camera", one[0], "last", check_name(one[1], "camera"))
    name, op = keys.memory_op_of(key)
    if op == "last" and (name == "*" or name in served):
        return Route("positions", name, op)
    if name == "*":
        if op not in EVERY:
            raise ValueError(f"memory '*': name one memory for {op}")
        return Route("every", name, op)
    if name in served:
        if op not in OPERATIONS:
            raise ValueError(f"unknown memory operation {op!r} (one of {', '.join(OPERATIONS)}, last)")
        return Route("merge" if op == "merge" else "worker", name, op)
    if name not in configured:
        raise ValueError(f"no memory named {name!r} (configured: {', '.join(configured)})")
    return Route("elsewhere", name, op)
