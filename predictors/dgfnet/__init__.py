"""DGFNet (RA-L 2025) and its ablation rows."""

from . import registry  # noqa: F401  (registers the predictors)
from .config import DGFNetConfig
from .importer import from_reference_checkpoint, load_reference_state_dict
from .model import DGFNet

__all__ = [
    "DGFNet",
    "DGFNetConfig",
    "from_reference_checkpoint",
    "load_reference_state_dict",
]
