"""The visual memory (paper Sec. 3): `VisualMemory` and its helpers (no Zenoh; `service.py` is the Zenoh service)."""

from .memory import MemoryError_, ReadResult, StepResult, VisualMemory, interest_score, novelty_map, sharpen

__all__ = ["MemoryError_", "ReadResult", "StepResult", "VisualMemory", "interest_score", "novelty_map",
           "sharpen"]
