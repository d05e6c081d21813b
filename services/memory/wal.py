"""An append-only log of what changed a memory since its last snapshot (as Redis' AOF or etcd's WAL).

The memory file (the snapshot) records the log's *generation*; the log starts with the same
generation.  Each record is one operation that changes the memory (an online step of a
camera's frame, a write/step/learn query, a change of rates) as the bytes that came on the
wire, with its length and a CRC32, appended and fsync'ed before the operation's result is
reported to anyone.  At start the memory is the snapshot plus the log's records replayed in
order; a record cut short by a crash (or with a wrong CRC) ends the log there.

Compaction at each snapshot, crash-safe at every point:

1. a new log of a new generation, empty, is written beside the old one (a temporary);
2. the snapshot is saved atomically, recording the new generation;
3. the new log is renamed over the old one.

A crash before 2 leaves the old snapshot and the old log (replayed); after 2 the snapshot
names the new generation, so an old log still in place holds only records that are in the
snapshot already, and is discarded.

Example::

    >>> import tempfile, pathlib
    >>> log = WriteLog(pathlib.Path(tempfile.mkdtemp()) / "m.wal")
    >>> log.start("g1")
    >>> log.append([(b"F", b"frame 0"), (b"F", b"frame 1")])
    >>> [p for _, p in log.replay("g1")]
    [b'frame 0', b'frame 1']
    >>> list(log.replay("another generation"))
    []
"""

from __future__ import annotations

import os
import struct
import uuid
import zlib
from collections.abc import Iterator
from pathlib import Path

MAGIC = b"IVMWAL1\n"
_REC = struct.Struct("<cQI")  # kind, payload length, CRC32 of the payload
MAX_RECORD = 1 << 30


def new_generation() -> str:
    return uuid.uuid4().hex


class WriteLog:
    """The log file beside a memory file; ``append`` returns once the records are on disk."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.generation: str | None = None
        self.records = 0  # in the current generation
        self._fh = None

    def _header(self, generation: str) -> bytes:
        g = generation.encode()
        return MAGIC + struct.pack("<H", len(g)) + g

    def _write_new(self, path: Path, generation: str) -> None:
        with open(path, "wb") as fh:
            fh.write(self._header(generation))
            fh.flush()
            os.fsync(fh.fileno())

    def prepare(self, generation: str) -> Path:
        """Step 1 of compaction: the new, empty log as a temporary beside the current one."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{generation}.tmp")
        self._write_new(tmp, generation)
        return tmp

    def switch(self, tmp: Path, generation: str) -> None:
        """Step 3 of compaction: the prepared log replaces the current one."""
        self.close()
        os.replace(tmp, self.path)
        _fsync_dir(self.path.parent)
        self._open(generation, 0)

    def start(self, generation: str) -> None:
        """A new, empty log of this generation (no snapshot holds records of another one)."""
        self.switch(self.prepare(generation), generation)

    def _open(self, generation: str, records: int) -> None:
        self._fh = open(self.path, "ab")
        self.generation, self.records = generation, records

    def replay(self, generation: str) -> Iterator[tuple[bytes, bytes]]:
        """The records of this generation in order (nothing if the log is of another one or missing);
        a torn or corrupt tail is cut off the file.  Afterwards the log is open for appending."""
        self.close()
        good, count = 0, 0
        try:
            fh = open(self.path, "rb")
        except FileNotFoundError:
            return
        with fh:
            head = fh.read(len(MAGIC) + 2)
            if len(head) < len(MAGIC) + 2 or head[:len(MAGIC)] != MAGIC:
                return
            g = fh.read(struct.unpack("<H", head[len(MAGIC):])[0])
            if g.decode(errors="replace") != generation:
                return
            good = fh.tell()
            while True:
                rec = fh.read(_REC.size)
                if len(rec) < _REC.size:
                    break
                kind, n, crc = _REC.unpack(rec)
                if n > MAX_RECORD:
                    break
                payload = fh.read(n)
                if len(payload) < n or zlib.crc32(payload) != crc:
                    break
                good, count = fh.tell(), count + 1
                yield kind, payload
        if good and os.path.getsize(self.path) > good:
            with open(self.path, "rb+") as fh:  # the torn tail of a crash
                fh.truncate(good)
                os.fsync(fh.fileno())
        if good:
            self._open(generation, count)

    def append(self, records: list[tuple[bytes, bytes]]) -> None:
        """Append records (kind, payload) and fsync: on disk when this returns."""
        if self._fh is None:
            raise RuntimeError(f"write log {self.path}: not open")
        self._fh.write(b"".join(_REC.pack(k, len(p), zlib.crc32(p)) + p for k, p in records))
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.records += len(records)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
