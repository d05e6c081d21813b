"""``python -m ivm`` is the ``ivm`` command."""

from .cli import main

raise SystemExit(main())
