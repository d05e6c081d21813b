"""Files written whole or not at all: a temporary file beside the target, fsync, then rename.

Example::

    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> atomic_write(p, lambda tmp: tmp.write_text("done")) == p
    True
    >>> p.read_text()
    'done'
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _umask() -> int:
    """This process's umask, read without changing it (os.umask sets it: a race with other threads' files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022


def atomic_write(path: str | os.PathLike, write: Callable[[Path], object], private: bool = False) -> Path:
    """Call ``write(tmp)`` on a temporary file in ``path``'s folder, fsync it, then rename it over ``path``.

    A crash leaves the old file (or none) and at worst a ``.NAME.*`` temporary, never a half-written file.
    The file is readable as any file the user writes (0666 less the umask; the temporary is 0600 until then),
    or the user's alone with ``private`` (passwords, keys)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        write(Path(tmp))
        if not private:
            os.chmod(tmp, 0o666 & ~_umask())
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes, private: bool = False) -> Path:
    """Write bytes to ``path`` atomically (see ``atomic_write``)."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), private)
