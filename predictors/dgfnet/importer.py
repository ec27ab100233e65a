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
from typing import TYPE_CHECKING

import torch
from torch import nn

if TYPE_CHECKING:
    from tensordict import TensorDict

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


def from_reference_checkpoint(path: str | Path, config=None, **model_kwargs):
    """Build a `DGFNet` (default config) and load a reference checkpoint or state dict file.

    Accepts a bare state dict or a dict holding it under ``state_dict`` / ``model_state_dict``;
    a ``module.`` prefix (checkpoints saved from ``nn.DataParallel``) is stripped.
    """
    from .config import DGFNetConfig
    from .model import DGFNet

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


def padded_batch_from_reference(inputs: Mapping) -> TensorDict:
    """Convert a reference flat batch (``ACTORS``, ``ACTOR_IDCS``, ``RPE`` lists, ...) into our
    padded `TensorDict` layout (``agents/*``, ``lanes/*``, ``rpe [B, 5, A + L, A + L]``).

    Each scene's actors and lanes go to slots ``0..A_i-1`` / ``0..L_i-1``; its RPE ``[5, N_i, N_i]``
    goes to grid rows/columns ``[0..A_i-1, A + 0..L_i-1]``. Actor 0 of a scene is marked focal
    (category 3). ``TRAJS_FUT`` / ``PAD_FUT`` become ``agents/future`` / ``agents/future_mask``.
    """
    from tensordict import TensorDict

    actor_idcs = [torch.as_tensor(i) for i in inputs["ACTOR_IDCS"]]
    lane_idcs = [torch.as_tensor(i) for i in inputs["LANE_IDCS"]]
    b = len(actor_idcs)
    a_cnt = torch.tensor([len(i) for i in actor_idcs])
    l_cnt = torch.tensor([len(i) for i in lane_idcs])
    a_max, l_max = int(a_cnt.max()), int(l_cnt.max())
    agent_mask = torch.arange(a_max)[None] < a_cnt[:, None]
    lane_mask = torch.arange(l_max)[None] < l_cnt[:, None]
    a_rows, l_rows = torch.cat(actor_idcs), torch.cat(lane_idcs)

    def scatter(flat: torch.Tensor, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        out = flat.new_zeros(mask.shape + flat.shape[1:])
        out[mask] = flat[rows]
        return out

    agents = {
        "history": scatter(inputs["ACTORS"], a_rows, agent_mask),
        "history_sc": scatter(inputs["ACTORS_SC"], a_rows, agent_mask),
        "mask": agent_mask,
        "category": torch.where(torch.arange(a_max)[None] == 0, 3, 1)
        .expand(b, a_max)
        .to(torch.int8)
        .clone(),
    }
    if "TRAJS_FUT" in inputs:
        fut = torch.cat(list(inputs["TRAJS_FUT"]))
        pad = torch.cat(list(inputs["PAD_FUT"]))
        agents["future"] = scatter(fut, torch.arange(len(fut)), agent_mask)
        agents["future_mask"] = scatter(pad, torch.arange(len(pad)), agent_mask).bool()
    lanes = {
        "features": scatter(inputs["LANES"], l_rows, lane_mask),
        "features_sc": scatter(inputs["LANES_SC"], l_rows, lane_mask),
        "mask": lane_mask,
    }
    n = a_max + l_max
    rpe_list = list(inputs["RPE"])
    rpe = rpe_list[0].new_zeros(b, rpe_list[0].shape[0], n, n)
    token_valid = torch.cat([agent_mask, lane_mask], dim=1)  # [B, N] slots in token order
    pair = token_valid[:, :, None] & token_valid[:, None, :]
    values = torch.cat([r.permute(1, 2, 0).reshape(-1, r.shape[0]) for r in rpe_list])
    grid = rpe.permute(0, 2, 3, 1).clone()
    grid[pair] = values
    rpe = grid.permute(0, 3, 1, 2).contiguous()
    return TensorDict({"agents": agents, "lanes": lanes, "rpe": rpe}, batch_size=[b])
