"""The agent-centric fusion transformer with edge updates (section 2.2.4), batched.

The reference runs every sample alone on its N_i unpadded tokens. Here a padded batch of
``N = A + L`` token slots runs at once:

* per-pair tensors (edges, memories) are kept **flat over the real (query, key) pairs only**
  (``[P, d]``, P = sum_i N_i^2), so padded slots cost no pair work and cannot touch real ones;
* the memory projection over ``[E_ji; x_i; x_j]`` is split exactly into
  ``W_e E_ji + (W_q x_i + b) + W_k x_j`` (no 384-wide concatenation);
* attention over the N memories of each query folds the key and value projections onto the
  query side (``q . W_k m = (W_k^T q) . m``, ``sum a W_v m = W_v sum a m``), so the ``[N, N, d]``
  memories are never projected to keys and values; padded keys get ``-inf`` scores.

* scenes are packed (real tokens first) and fused in a few **size classes** (`size_buckets`:
  token counts within 15 % of each other share one padded grid), so the attention grid holds
  few padded pairs; the number of classes depends on the spread of scene sizes, not on the
  batch size.

The key bias of the attention is never applied (a per-query constant cannot change a softmax
over keys), which is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class PairIndex:
    """Real (query i, key j) pairs of a padded token batch ``[B, N]``.

    ``grid`` indexes the flattened query-major grid ``[B, N(query), N(key)]``; ``query`` and
    ``key`` index the flattened tokens ``[B * N]``.
    """

    valid: torch.Tensor
    grid: torch.Tensor
    query: torch.Tensor
    key: torch.Tensor
    _scratch: torch.Tensor | None = None

    def scatter(self, values: torch.Tensor) -> torch.Tensor:
        """Pair rows ``[P, d]`` into the zero-padded query-major grid ``[B, N, N, d]``.

        Without autograd the grid is allocated and zeroed once and reused by every layer (only
        real pairs are ever written, so padded cells stay zero); with autograd each call gets a
        fresh grid, since backward needs every layer's.
        """
        b, n = self.valid.shape
        d = values.shape[-1]
        if torch.is_grad_enabled():
            grid = values.new_zeros(b * n * n, d).index_copy_(0, self.grid, values)
        else:
            if self._scratch is None or self._scratch.shape[-1] != d:
                self._scratch = values.new_zeros(b * n * n, d)
            grid = self._scratch.index_copy_(0, self.grid, values)
        return grid.view(b, n, n, d)

    @classmethod
    def from_mask(cls, valid: torch.Tensor) -> PairIndex:
        b, n = valid.shape
        pairs = valid[:, :, None] & valid[:, None, :]
        grid = pairs.reshape(-1).nonzero().squeeze(1)
        query = grid // n
        key = (grid // (n * n)) * n + grid % n
        return cls(valid, grid, query, key)


def size_buckets(counts: torch.Tensor, ratio: float) -> list[torch.Tensor]:
    """Sample indices grouped into size classes: sorted by ``counts [B]``, a new class starts
    when a count exceeds ``ratio`` x the smallest of the current class. The number of classes
    depends on the spread of scene sizes (about log(max / min) / log(ratio)), not on B."""
    order = torch.argsort(counts, stable=True)
    sizes = counts[order].tolist()
    groups, start = [], 0
    for i in range(1, len(sizes) + 1):
        if i == len(sizes) or sizes[i] > ratio * max(sizes[start], 1):
            groups.append(order[start:i])
            start = i
    return groups


def _linear_norm_relu(c_in: int, c_out: int) -> nn.Sequential:
    # in-place ReLU on the LayerNorm output is autograd-safe (LayerNorm's backward does not need
    # its output) and saves one [pairs, d] allocation per block
    return nn.Sequential(nn.Linear(c_in, c_out), nn.LayerNorm(c_out), nn.ReLU(inplace=True))


class MemoryAttention(nn.Module):
    """Each token (a length-1 query) attends over its own N memories ``[B, N, N, d]``.

    Parameters are named like ``torch.nn.MultiheadAttention`` (``in_proj_weight``,
    ``in_proj_bias``, ``out_proj``) so that reference weights import unchanged.
    """

    def __init__(self, d: int = 128, n_head: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.n_head = n_head
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d, d))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d))
        self.out_proj = nn.Linear(d, d)
        self.dropout = nn.Dropout(dropout)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(
        self, x: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor:
        b, n, d = x.shape
        h = self.n_head
        dh = d // h
        w_q, w_k, w_v = self.in_proj_weight.chunk(3, dim=0)
        b_q, _, b_v = self.in_proj_bias.chunk(3, dim=0)
        q = F.linear(x, w_q, b_q).view(b, n, h, dh) * dh**-0.5
        q_mem = torch.einsum("bnhe,hec->bnhc", q, w_k.view(h, dh, d))  # [B, N, H, d]
        scores = torch.matmul(q_mem, memory.transpose(-1, -2))  # [B, N, H, N_key]
        scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        probs = self.dropout(torch.softmax(scores, dim=-1))
        context = torch.matmul(probs, memory)  # [B, N, H, d]
        out = torch.einsum("bnhc,hec->bnhe", context, w_v.view(h, dh, d))
        if self.training and self.dropout.p > 0:
            out = out + b_v.view(h, dh) * probs.sum(dim=-1, keepdim=True)
        else:
            out = out + b_v.view(h, dh)
        return self.out_proj(out.reshape(b, n, d))


class FusionLayer(nn.Module):
    """One symmetric fusion layer: memories from (edge, query, key), optional edge update,
    attention of every token over its memories, then a 2x-wide feed-forward block."""

    def __init__(
        self, d: int = 128, n_head: int = 8, dropout: float = 0.1, update_edge: bool = True
    ) -> None:
        super().__init__()
        self.update_edge = update_edge
        self.proj_memory = _linear_norm_relu(3 * d, d)
        if update_edge:
            self.proj_edge = _linear_norm_relu(d, d)
            self.norm_edge = nn.LayerNorm(d)
        self.multihead_attn = MemoryAttention(d, n_head, dropout)
        self.linear1 = nn.Linear(d, 2 * d)
        self.linear2 = nn.Linear(2 * d, d)
        self.norm2 = nn.LayerNorm(d)
        self.norm3 = nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)

    def forward(
        self, x: torch.Tensor, edge: torch.Tensor, pairs: PairIndex
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, d = x.shape
        lin = self.proj_memory[0]
        w_e, w_q, w_k = lin.weight.split(d, dim=1)
        flat = x.reshape(b * n, d)
        node_q = F.linear(flat, w_q, lin.bias)
        node_k = F.linear(flat, w_k)
        # W_e E_ji + (W_q x_i + b) + W_k x_j, accumulated in place on the [P, d] product
        memory = torch.mm(edge, w_e.t())
        memory += node_q.index_select(0, pairs.query)
        memory += node_k.index_select(0, pairs.key)
        memory = self.proj_memory[2](self.proj_memory[1](memory))  # [P, d]
        if self.update_edge:
            edge = self.norm_edge(edge + self.proj_edge(memory))
        attn = self.multihead_attn(x, pairs.scatter(memory), pairs.valid)
        x = self.norm2(x + self.dropout2(attn))
        ff = self.linear2(self.dropout(F.relu(self.linear1(x))))
        x = self.norm3(x + self.dropout3(ff))
        return x, edge


class SymmetricFusion(nn.Module):
    """The stack of fusion layers; the first ``n_edge_update`` update the edges."""

    def __init__(
        self,
        n_layer: int = 4,
        n_edge_update: int = 3,
        d: int = 128,
        n_head: int = 8,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.fusion = nn.ModuleList(
            FusionLayer(d, n_head, dropout, update_edge=i < n_edge_update) for i in range(n_layer)
        )

    def forward(self, x: torch.Tensor, edge: torch.Tensor, pairs: PairIndex) -> torch.Tensor:
        for layer in self.fusion:
            x, edge = layer(x, edge, pairs)
        return x


class FusionNet(nn.Module):
    """Projects actors, lanes and the RPE, then fuses all tokens of each scene.

    Args (forward): ``actors [B, A, d]``, ``lanes [B, L, d]``, masks ``[B, A]`` / ``[B, L]``,
    ``rpe [B, 5, A + L, A + L]`` (entry ``[c, key, query]``). Returns the actor tokens
    ``[B, A, d]`` (padded slots hold unspecified finite values).
    """

    def __init__(
        self,
        d: int = 128,
        d_rpe_in: int = 5,
        n_layer: int = 4,
        n_edge_update: int = 3,
        n_head: int = 8,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.proj_actor = _linear_norm_relu(d, d)
        self.proj_lane = _linear_norm_relu(d, d)
        self.proj_rpe_scene = _linear_norm_relu(d_rpe_in, d)
        self.fuse_scene = SymmetricFusion(n_layer, n_edge_update, d, n_head, dropout)
        #: scenes whose token counts lie within this ratio share one fusion bucket
        self.bucket_ratio = 1.15

    def forward(
        self,
        actors: torch.Tensor,
        lanes: torch.Tensor,
        agent_mask: torch.Tensor,
        lane_mask: torch.Tensor,
        rpe: torch.Tensor,
    ) -> torch.Tensor:
        a = actors.shape[1]
        valid = torch.cat([agent_mask, lane_mask], dim=1)
        tokens = torch.cat([self.proj_actor(actors), self.proj_lane(lanes)], dim=1)
        tokens = torch.where(valid[..., None], tokens, torch.zeros((), dtype=tokens.dtype))
        b, n, d = tokens.shape
        c = rpe.shape[1]
        # Pack each scene's real tokens first (order kept), so that a bucket of scenes can be
        # cut to its own largest token count: the N x N attention grid then wastes far fewer
        # padded pairs than one grid sized for the largest scene of the whole batch.
        order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)  # [B, N]
        packed = tokens.gather(1, order[..., None].expand(b, n, d))
        packed_valid = valid.gather(1, order)
        packed_rpe = rpe.gather(2, order[:, None, :, None].expand(b, c, n, n))
        packed_rpe = packed_rpe.gather(3, order[:, None, None, :].expand(b, c, n, n))
        counts = valid.sum(dim=1)
        fused = packed.new_zeros(b, n, d)
        for idx in size_buckets(counts, self.bucket_ratio):  # a few size classes, not samples
            m = int(counts[idx].max())
            v = packed_valid[idx, :m]
            pairs = PairIndex.from_mask(v)
            # rpe[b, c, key, query] -> query-major rows [b, query, key, c], real pairs only
            rows = packed_rpe[idx][:, :, :m, :m].permute(0, 3, 2, 1).reshape(-1, c)
            edge = self.proj_rpe_scene(rows.index_select(0, pairs.grid).to(tokens.dtype))
            fused[idx, :m] = self.fuse_scene(packed[idx, :m], edge, pairs)
        out = torch.zeros_like(fused).scatter(1, order[..., None].expand(b, n, d), fused)
        return out[:, :a]
