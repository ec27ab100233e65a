"""DGFNet (RA-L 2025) and its ablation rows."""

from .config import DGFNetConfig
from .importer import from_reference_checkpoint, load_reference_state_dict
from .model import DGFNet
from .registry import ROWS

__all__ = [
    "DGFNet",
    "DGFNetConfig",
    "ROWS",
    "from_reference_checkpoint",
    "load_reference_state_dict",
]
