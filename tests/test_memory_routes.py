"""The memory service's query routing, without Zenoh: the key of a query to its route
(``services/memory/routes.py``), and each operation to its handler on a real memory
(``services/memory/node.py``'s ``OPERATIONS``); an unknown operation is one clear line."""

from __future__ import annotations

import numpy as np
import pytest

from services.memory.errors import MemoryInputError
from services.memory.node import OPERATIONS, MemoryNode, answer
from services.memory.routes import Route, route_query
from shared.config import IvmConfig, MemorySettings
from shared.keys import Keys
from shared.wire import (
    MemoryReply,
    MemoryRequest,
    MemoryState,
    RatesRequest,
    RecentScores,
    ResetRequest,
    Snapshot,
    decode,
    encode,
    from_json,
    to_json,
)

KEYS = Keys("r1")
SERVED, CONFIGURED = ["main", "rear"], ["main", "rear", "other"]  # "other": served by another memory service


def route(tail: str) -> Route:
    return route_query(KEYS, f"ivm/r1/memory/{tail}", SERVED, CONFIGURED)


def test_each_kind_of_key_is_routed_to_its_handler():
    assert route("main/last/front") == Route("camera", "main", "last", "front")
    assert route("*/last/front") == Route("camera", "*", "last", "front")
    assert route("main/last") == Route("positions", "main", "last") and route("*/last").kind == "positions"
    assert route("*/state") == Route("every", "*", "state") and route("*/recent").kind == "every"
    assert route("rear/merge") == Route("merge", "rear", "merge")
    for op in OPERATIONS:
        if op != "merge":
            assert route(f"main/{op}") == Route("worker", "main", op)
    assert route("other/state") == Route("elsewhere", "other", "state")  # its own service answers
    assert route("other/last") == Route("elsewhere", "other", "last")


@pytest.mark.parametrize(("tail", "error"), [
    ("main/frobnicate", "unknown memory operation 'frobnicate' (one of read, write, step"),
    ("main/*", "unknown memory operation '*'"),
    ("nope/state", "no memory named 'nope' (configured: main, rear, other)"),
    ("*/reset", "memory '*': name one memory for reset"),
    ("main", "expected ivm/r1/memory/<name>/<op>"),
    ("main/last/..", "camera '..': use letters"),
])
def test_a_query_no_route_fits_is_one_clear_line(tail, error):
    with pytest.raises(ValueError) as e:
        route(tail)
    assert error in str(e.value) and "\n" not in str(e.value)


@pytest.fixture
def node() -> MemoryNode:
    return MemoryNode(MemorySettings(name="main"), IvmConfig(preset="paper", memory_size=10), 8, (2, 2),
                      backbone="b")


def frames(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n, 8, 2, 2), dtype=np.float32)


def test_each_operation_reaches_its_handler_on_a_real_memory(node):
    for op in ("read", "write", "step", "learn"):  # framed replies with the readings
        a = answer(node, op, encode(MemoryRequest(op=op, backbone="b"), frames(2)))
        reply, reading = decode(a.payload, MemoryReply)
        assert a.framed and reply.op == op and reply.memory == "main"
        assert (reading is None) == (op == "write") and not a.note
    assert node.memory.writes == 6  # write, step and learn wrote their two frames each; read wrote nothing
    st = from_json(answer(node, "state", b"").payload, MemoryState)
    assert (st.name, st.writes, st.n) == ("main", 6, 10)
    assert from_json(answer(node, "recent", b"").payload, RecentScores).memory == "main"
    snap = answer(node, "snapshot", b"")
    assert snap.framed and decode(snap.payload, Snapshot)[0].writes == 6
    a = answer(node, "rates", to_json(RatesRequest(read_rate=2.5)))
    assert from_json(a.payload, MemoryState).read_rate == 2.5 and "rates now 2.5/" in a.note
    a = answer(node, "reset", to_json(ResetRequest(seed=3)))
    assert from_json(a.payload, MemoryState).writes == 0 and a.note == "memory main reset"
    a = answer(node, "restore", snap.payload)
    assert from_json(a.payload, MemoryState).writes == 6 and "restored from a snapshot (6 writes)" in a.note
    # feedback and merge reach their handlers, which refuse them for a whole-frame memory (the paper preset)
    with pytest.raises(ValueError, match="only the local preset's patch memories take feedback"):
        answer(node, "feedback", b'{"kind": "feedback", "camera": "c", "seq": 0, "interesting": false}')
    with pytest.raises(MemoryInputError, match="whole-frame memory"):
        answer(node, "merge", b"{}", ("rover2", snap.payload))
    assert node.memory.writes == 6  # the refusals changed nothing


def test_an_unknown_operation_is_one_clear_line_and_changes_nothing(node):
    answer(node, "write", encode(MemoryRequest(op="write", backbone="b"), frames(1)))  # the same path, taken
    before = node.state()
    for op in ("frobnicate", "last", ""):  # ``last`` is the service's own, answered before any worker
        with pytest.raises(MemoryInputError) as e:
            answer(node, op, b"")
        assert str(e.value).startswith(f"unknown memory operation {op!r} (one of read, write")
    assert node.state() == before
