"""The examples in the docstrings of the public modules run and print what they say."""

from __future__ import annotations

import doctest
import importlib
import subprocess
from pathlib import Path

import pytest

from tests.conftest import clean_env

ROOT = Path(__file__).resolve().parents[1]


def _modules_with_examples() -> list[str]:
    files = subprocess.run(["git", "ls-files", "services/*.py", "shared/*.py", "ivm/*.py"], cwd=ROOT,
                           capture_output=True, text=True, check=True, env=clean_env()).stdout.split()
    def runs(text: str) -> bool:  # examples that are not all marked to be skipped (slow ones say so)
        return any(">>>" in line and "+SKIP" not in line for line in text.splitlines())
    return sorted(f[:-3].replace("/", ".") for f in files if runs((ROOT / f).read_text()))


@pytest.mark.parametrize("name", _modules_with_examples())
def test_the_docstring_examples_run(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0, f"{name}: {result.failed} of {result.attempted} failed"
