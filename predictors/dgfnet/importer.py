"""Import state dicts saved by the reference DGFNet implementation.

Our module tree uses the reference's attribute names, so the key mapping is the identity for the
full model (no renames). `load_reference_state_dict` is nonetheless strict in both directions:
every reference key must land on a parameter or buffer of ours with the same shape, or be in the
deliberately ignored set (keys of modules that an ablation row does not have, when
``allow_missing_modules`` is set), and every tensor of ours must be filled.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .config import DGFNetConfig
from .model import DGFNet

#: reference key → our key; empty because the module trees are named identically.
RENAMES: dict[str, str] = {}


def map_reference_key(key: str) -> str:
    """Our name for a reference state-dict key (prefix renames from `RENAMES`)."""
    for old, new in RENAMES.items():
        if key == old or key.startswith(old + "."):
            return new + key[len(old) :]
    return key


def load_reference_state_dict(
    model: nn.Module, state_dict: Mapping[str, torch.Tensor], allow_missing_modules: bool = False
) -> list[str]:
    """Copy reference tensors into `model`; returns the reference keys that were ignored.

    Raises ``KeyError`` / ``ValueError`` on an unexpected key, a shape mismatch or a tensor of
    ours left unfilled. With ``allow_missing_modules`` (ablation rows), reference keys whose
    top-level module the model lacks are ignored and returned.
    """
    state_dict = {k.removeprefix("module."): v for k, v in state_dict.items()}
    ours = model.state_dict()
    top_level = {name for name, _ in model.named_children()}
    mapped: dict[str, torch.Tensor] = {}
    ignored: list[str] = []
    for key, value in state_dict.items():
        new = map_reference_key(key)
        if new not in ours:
            if allow_missing_modules and new.split(".", 1)[0] not in top_level:
                ignored.append(key)
                continue
            raise KeyError(f"reference key {key!r} has no counterpart ({new!r})")
        if tuple(ours[new].shape) != tuple(value.shape):
            raise ValueError(f"{key}: shape {tuple(value.shape)} != ours {tuple(ours[new].shape)}")
        mapped[new] = value
    missing = sorted(set(ours) - set(mapped))
    if missing:
        raise ValueError(f"{len(missing)} tensors of ours not in the reference: {missing[:5]}")
    model.load_state_dict(mapped, strict=True)
    return ignored


def from_reference_checkpoint(
    path: str | Path, config: DGFNetConfig | None = None, **model_kwargs: Any
) -> DGFNet:
    """Build a `DGFNet` (default config) and load a reference checkpoint or state dict file.

    Accepts a bare state dict or a dict holding it under ``state_dict`` / ``model_state_dict``;
    a ``module.`` prefix (checkpoints saved from ``nn.DataParallel``) is stripped.
    """
    obj = torch.load(Path(path), map_location="cpu", weights_only=True)
    for name in ("state_dict", "model_state_dict"):
        if isinstance(obj, Mapping) and name in obj and isinstance(obj[name], Mapping):
            obj = obj[name]
            break
    if obj and all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    model = DGFNet(config or DGFNetConfig(), **model_kwargs)
    load_reference_state_dict(model, obj)
    return model
