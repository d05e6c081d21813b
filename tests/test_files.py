"""Files written whole: readable as any file the user writes (the umask's), private where asked."""

from __future__ import annotations

import os
import stat

import pytest

from shared.files import atomic_write, atomic_write_bytes


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_an_output_file_takes_the_umask_and_a_private_one_is_the_users_alone(tmp_path, umask):
    old = os.umask(umask)
    try:
        out = atomic_write(tmp_path / "results.txt", lambda p: p.write_text("0 1.0\n"))
        png = atomic_write_bytes(tmp_path / "timeline.png", b"\x89PNG")
        secret = atomic_write_bytes(tmp_path / "users.json", b"{}", private=True)
    finally:
        os.umask(old)
    for path in (out, png):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, (path, oct(path.stat().st_mode))
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    assert out.read_text() == "0 1.0\n" and sorted(p.name for p in tmp_path.iterdir()) == [
        "results.txt", "timeline.png", "users.json"]  # no temporary left beside them
