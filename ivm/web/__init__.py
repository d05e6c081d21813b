"""``ivm web``: the live web view. ``state.py`` and ``overlay.py`` are pure; ``service.py`` does the I/O."""
