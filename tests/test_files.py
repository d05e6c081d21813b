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


def test_a_module_left_in_the_working_directory_cannot_replace_an_import_of_ivms_processes(tmp_path):
    """ivm starts its processes as ``COMMAND`` (python -P): a ``pydantic.py`` where the user stands is not imported in
    place of the real package, as it is by a plain ``python -m ivm`` (the control: the same folder, the same call)."""
    import subprocess

    from ivm import COMMAND
    from tests.conftest import clean_env
    (tmp_path / "pydantic.py").write_text("raise SystemExit('the pydantic.py of the working directory was imported')\n")
    plain = subprocess.run([COMMAND[0], "-m", "ivm", "settings", "--markdown"], cwd=tmp_path, env=clean_env(),
                           capture_output=True, text=True, timeout=120)
    assert plain.returncode != 0 and "working directory was imported" in plain.stderr, plain.stderr[-300:]
    ours = subprocess.run([*COMMAND, "settings", "--markdown"], cwd=tmp_path, env=clean_env(), capture_output=True,
                          text=True, timeout=120)
    assert ours.returncode == 0 and "| `input_size` |" in ours.stdout, ours.stderr[-300:]
