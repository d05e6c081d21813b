"""The one error the memory raises for bad input: every module of the memory imports it from here."""


class MemoryInputError(ValueError):
    """Invalid input to the memory (wrong shape, non-finite values, corrupt file): its message is one line
    naming what was wrong."""
