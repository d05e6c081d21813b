"""Scorer core: online ranking, AUC-OP and ROC AUC (no Zenoh; `service.py` is the Zenoh service)."""

from .aucop import auc_op, online_precision_curves
from .ranking import Ranked, StreamRanker, moving_average
from .roc import roc_auc

__all__ = ["Ranked", "StreamRanker", "auc_op", "moving_average", "online_precision_curves", "roc_auc"]
