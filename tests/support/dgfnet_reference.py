"""The reference DGFNet's flat batch converted into our padded layout (for the parity test).

The reference test vectors (``../shared/fixtures/dgfnet-reference/inputs.pt``) hold the authors'
flat batch: per-row tensors (``ACTORS``, ``LANES``, ...) with per-scene index lists
(``ACTOR_IDCS``, ``LANE_IDCS``) and one unpadded RPE per scene.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict


def padded_batch_from_reference(inputs: Mapping) -> TensorDict:
    """Convert a reference flat batch (``ACTORS``, ``ACTOR_IDCS``, ``RPE`` lists, ...) into our
    padded `TensorDict` layout (``agents/*``, ``lanes/*``, ``rpe [B, 5, A + L, A + L]``).

    Each scene's actors and lanes go to slots ``0..A_i-1`` / ``0..L_i-1``; its RPE ``[5, N_i, N_i]``
    goes to grid rows/columns ``[0..A_i-1, A + 0..L_i-1]``. Actor 0 of a scene is marked focal
    (category 3). ``TRAJS_FUT`` / ``PAD_FUT`` become ``agents/future`` / ``agents/future_mask``.
    """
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
