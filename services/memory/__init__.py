"""The visual memory (paper Sec. 3): `VisualMemory` and its helpers (no Zenoh; `service.py` is the Zenoh service)."""

from .errors import MemoryInputError
from .memory import ReadResult, StepResult, VisualMemory, interest_score, novelty_map, sharpen

__all__ = ["MemoryInputError", "ReadResult", "StepResult", "VisualMemory", "interest_score", "novelty_map",
           "sharpen"]
