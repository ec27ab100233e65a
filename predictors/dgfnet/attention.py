"""Masked multi-head attention blocks (section 2.2.3) and the modules built from them.

* `Attention`: 8-head attention with an additive ``(1 - m) * -10000`` mask; the key projection is
  applied **without its bias** as in the reference (the bias parameter is kept so that reference
  state dicts import and the parameter count matches; it cannot change a softmax over keys).
* `AttentionBlock`: ``LN(q + Attn(q, kv))`` then ``LN(x + MLP(x))``.
* `SceneInteraction`: per layer LA, LL, AL, AA blocks (section 2.2.5).
* `QueryInteraction`: a stack of blocks where only the query is updated (FFI, section 2.2.8).

All work on padded ``[B, Q, d]`` / ``[B, K, d]`` tensors with boolean masks ``[B, Q]`` / ``[B, K]``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

MASK_VALUE = -10000.0


def pair_mask(q_mask: torch.Tensor, k_mask: torch.Tensor) -> torch.Tensor:
    """``[B, Q, K]`` float mask: 1 where both the query and the key are real."""
    return (q_mask[:, :, None] & k_mask[:, None, :]).to(torch.float32)


class Attention(nn.Module):
    """Multi-head attention with the reference's bias-free key projection and additive mask."""

    def __init__(self, d: int = 128, n_head: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.n_head = n_head
        self.query = nn.Linear(d, d)
        self.key = nn.Linear(d, d)  # bias kept for the state dict, never applied
        self.value = nn.Linear(d, d)
        self.last_projection = nn.Linear(d, d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        b, nq, d = q.shape
        nk = kv.shape[1]
        h = self.n_head
        dh = d // h
        query = self.query(q).view(b, nq, h, dh).transpose(1, 2)
        key = F.linear(kv, self.key.weight).view(b, nk, h, dh).transpose(1, 2)
        value = self.value(kv).view(b, nk, h, dh).transpose(1, 2)
        scores = torch.matmul(query / dh**0.5, key.transpose(-1, -2))  # [B, H, Q, K]
        scores = scores + ((1.0 - mask) * MASK_VALUE)[:, None]
        probs = self.dropout(torch.softmax(scores, dim=-1))
        context = torch.matmul(probs, value).transpose(1, 2).reshape(b, nq, d)
        return self.last_projection(context)


class FeedForward(nn.Module):
    """Linear → LayerNorm → ReLU → Linear."""

    def __init__(self, d: int = 128) -> None:
        super().__init__()
        self.layer1 = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d)
        self.layer2 = nn.Linear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer2(F.relu(self.norm(self.layer1(x))))


class AttentionBlock(nn.Module):
    """``x = LN(q + Attn(q, kv)); x = LN(x + MLP(x))`` (no dropout on the residuals)."""

    def __init__(self, d: int = 128, n_head: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.multiheadattention = Attention(d, n_head, dropout)
        self.ffn_layer = FeedForward(d)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)

    def forward(self, q: torch.Tensor, kv: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        x = self.norm1(q + self.multiheadattention(q, kv, mask))
        return self.norm2(x + self.ffn_layer(x))


def _stack(depth: int, d: int, n_head: int, dropout: float) -> nn.ModuleList:
    return nn.ModuleList(AttentionBlock(d, n_head, dropout) for _ in range(depth))


class SceneInteraction(nn.Module):
    """Scene-centric agent/lane interaction: per layer lanes←agents, lanes←lanes,
    agents←lanes (the just-updated lanes), agents←agents. Returns the updated agents."""

    def __init__(self, depth: int = 3, d: int = 128, n_head: int = 8, dropout: float = 0.1):
        super().__init__()
        self.LA = _stack(depth, d, n_head, dropout)
        self.LL = _stack(depth, d, n_head, dropout)
        self.AL = _stack(depth, d, n_head, dropout)
        self.AA = _stack(depth, d, n_head, dropout)

    def forward(
        self,
        agents: torch.Tensor,
        lanes: torch.Tensor,
        agent_mask: torch.Tensor,
        lane_mask: torch.Tensor,
    ) -> torch.Tensor:
        m_la = pair_mask(lane_mask, agent_mask)
        m_ll = pair_mask(lane_mask, lane_mask)
        m_al = pair_mask(agent_mask, lane_mask)
        m_aa = pair_mask(agent_mask, agent_mask)
        for la, ll, al, aa in zip(self.LA, self.LL, self.AL, self.AA, strict=True):
            lanes = la(lanes, agents, m_la)
            lanes = ll(lanes, lanes, m_ll)
            agents = al(agents, lanes, m_al)
            agents = aa(agents, agents, m_aa)
        return agents


class QueryInteraction(nn.Module):
    """A stack of attention blocks over a fixed key/value set; only the query is updated."""

    def __init__(self, depth: int = 3, d: int = 128, n_head: int = 8, dropout: float = 0.1):
        super().__init__()
        self.AL = _stack(depth, d, n_head, dropout)

    def forward(
        self, query: torch.Tensor, kv: torch.Tensor, q_mask: torch.Tensor, k_mask: torch.Tensor
    ) -> torch.Tensor:
        mask = pair_mask(q_mask, k_mask)
        for block in self.AL:
            query = block(query, kv, mask)
        return query
