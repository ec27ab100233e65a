"""The agent-centric fusion transformer with edge updates (section 2.2.4), batched.

The reference runs every sample alone on its N_i unpadded tokens, materialising the
``[N, N, 384]`` concatenation ``[E_ji; x_i; x_j]`` in every layer. Here:

* scenes are packed (real tokens first) and fused in a few **size classes** (`size_classes`:
  token counts within ``bucket_ratio`` of each other share one padded ``[S, m, m, d]`` pair grid,
  about 7 % padded pairs on the benchmark scenes); the number of classes depends on the spread
  of scene sizes, not on the batch size;
* the memory projection over ``[E_ji; x_i; x_j]`` is split exactly into
  ``W_e E_ji + (W_q x_i + b) + W_k x_j``: one ``d x d`` product per pair plus two per-token terms
  broadcast over the grid (no 384-wide concatenation, no gathers);
* attention over the m memories of each query folds the key and value projections onto the
  query side (``q . W_k m = (W_k^T q) . m``, ``sum a W_v m = W_v sum a m``), so the memories are
  never projected to keys and values; padded keys get ``-inf`` scores;
* all per-pair work (memory, edge update, attention) runs on **query tiles** of about
  ``tile_rows`` pairs (`query_tiles`), so each tile's ``[S, c, m, d]`` tensors stay in the CPU
  cache instead of streaming the whole grid through memory once per elementwise op. Edges live
  as a list of tiles from layer to layer. The loop is over fixed-size blocks of work (like the
  blocking of a matrix product), not over samples. On CUDA the default is one tile per size
  class (`default_tile_rows`), where small tiles would only be launch-bound kernels;
* every shape is known on the host: the token counts per scene are read back once (or given by
  the caller), and size classes are cut from one on-device argsort, so a forward pass makes no
  other host synchronisation.

``tile_rows`` and ``bucket_ratio`` (config fields of the same names) change how the work is
blocked, not the function: outputs and gradients agree to float rounding for any values.

Padded pairs hold finite values (padded RPE entries and tokens are zeroed) and are never read by
real ones: a pair only touches itself in the edge update, and padded keys have zero attention
weight, so forward values and gradients of real tokens are exact. The key bias of the attention
is never applied (a per-query constant cannot change a softmax over keys), which is exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

#: Pairs per tile on a CPU: [tile_rows, 128] fp32 is 4 MiB, which keeps a tile's working set in
#: cache. On CUDA the default is one tile per size class (`default_tile_rows`): there the tiles
#: would only multiply small, launch-bound kernels.
TILE_ROWS = 8192
#: scenes whose token counts lie within this ratio share one size class
BUCKET_RATIO = 1.15


def default_tile_rows(device: torch.device) -> int:
    """Pairs per query tile on `device`: `TILE_ROWS` on a CPU, 0 (one tile per class) else."""
    return TILE_ROWS if device.type == "cpu" else 0


def size_classes(counts: Sequence[int], ratio: float) -> list[tuple[int, int, int]]:
    """Size classes of scenes with token counts `counts` (host ints, ``[B]``): in the stable
    ascending order of the counts, a new class starts when a count exceeds ``ratio`` x the
    smallest of the current class. Returns ``(start, stop, largest count)`` per class, positions
    in that order (``torch.argsort(counts, stable=True)`` gives the same order on any device).
    The number of classes depends on the spread of scene sizes (about log(max / min) /
    log(ratio)), not on B."""
    order = sorted(range(len(counts)), key=counts.__getitem__)  # stable, as torch's argsort
    sizes = [int(counts[i]) for i in order]
    classes, start = [], 0
    for i in range(1, len(sizes) + 1):
        if i == len(sizes) or sizes[i] > ratio * max(sizes[start], 1):
            classes.append((start, i, sizes[i - 1]))
            start = i
    return classes


def key_bias(valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Additive attention key bias ``[S, m]``: 0 for real keys, ``-inf`` for padded ones, on
    `valid`'s device."""
    return torch.zeros(valid.shape, dtype=dtype, device=valid.device).masked_fill_(
        ~valid, float("-inf"))


def query_tiles(n_scene: int, n_token: int, tile_rows: int = TILE_ROWS) -> list[slice]:
    """Query ranges of a ``[n_scene, n_token (query), n_token (key)]`` pair grid, each covering
    about ``tile_rows`` pairs (at least one query); ``tile_rows <= 0``: one tile."""
    if tile_rows <= 0:
        return [slice(0, n_token)]
    step = max(1, tile_rows // max(1, n_scene * n_token))
    return [slice(q, min(q + step, n_token)) for q in range(0, n_token, step)]


def _linear_norm_relu(c_in: int, c_out: int) -> nn.Sequential:
    # in-place ReLU on the LayerNorm output is autograd-safe (LayerNorm's backward does not need
    # its output) and saves one pair-sized allocation per block
    return nn.Sequential(nn.Linear(c_in, c_out), nn.LayerNorm(c_out), nn.ReLU(inplace=True))


class MemoryAttention(nn.Module):
    """Each token (a length-1 query) attends over its own m memories.

    Used in three steps so that the memories can be visited tile by tile: `query_memory` (per
    token), `attend` (per query tile, over ``[S, c, m, d]`` memories) and `project` (per token).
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

    def query_memory(self, x: torch.Tensor) -> torch.Tensor:
        """``x [S, m, d]`` → per-head queries mapped into memory space ``[S, m, H, d]``."""
        s, m, d = x.shape
        h = self.n_head
        dh = d // h
        w_q, w_k, _ = self.in_proj_weight.chunk(3, dim=0)
        b_q = self.in_proj_bias[:d]
        q = F.linear(x, w_q, b_q).view(s, m, h, dh) * dh**-0.5
        return torch.einsum("smhe,hec->smhc", q, w_k.view(h, dh, d))

    def attend(
        self, q_mem: torch.Tensor, memory: torch.Tensor, key_bias: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One query tile: ``q_mem [S, c, H, d]``, ``memory [S, c, m, d]``, additive
        ``key_bias [S, 1, 1, m]`` (0 or -inf) → memory-space context ``[S, c, H, d]`` and, when
        dropout is active, the kept attention mass ``[S, c, H, 1]`` (else None)."""
        scores = torch.matmul(q_mem, memory.transpose(-1, -2)) + key_bias  # [S, c, H, m]
        probs = self.dropout(torch.softmax(scores, dim=-1))
        mass = probs.sum(dim=-1, keepdim=True) if self.training and self.dropout.p > 0 else None
        return torch.matmul(probs, memory), mass

    def project(self, context: torch.Tensor, mass: torch.Tensor | None) -> torch.Tensor:
        """Memory-space context ``[S, m, H, d]`` → attention output ``[S, m, d]``."""
        s, m, h, d = context.shape
        dh = d // h
        w_v = self.in_proj_weight[2 * d :]
        b_v = self.in_proj_bias[2 * d :].view(h, dh)
        out = torch.einsum("smhc,hec->smhe", context, w_v.view(h, dh, d))
        out = out + (b_v if mass is None else b_v * mass)
        return self.out_proj(out.reshape(s, m, d))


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
        #: recompute each tile's pair work in backward instead of keeping its activations
        self.checkpoint_tiles = False

    def forward(
        self,
        x: torch.Tensor,
        edges: list[torch.Tensor],
        key_bias: torch.Tensor,
        tiles: list[slice],
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """``x [S, m, d]`` tokens; ``edges`` one ``[S, c, m, d]`` tensor per query tile (entry
        ``[s, query, key]``); ``key_bias [S, 1, 1, m]``. Returns the new tokens and edges."""
        d = x.shape[-1]
        lin = cast(nn.Linear, self.proj_memory[0])  # Linear(3d → d) of `_linear_norm_relu`
        w_e, w_q, w_k = lin.weight.split(d, dim=1)
        node_q = F.linear(x, w_q, lin.bias)[:, :, None]  # [S, m, 1, d]
        node_k = F.linear(x, w_k)[:, None]  # [S, 1, m, d]
        attn = self.multihead_attn
        q_mem = attn.query_memory(x)
        contexts, masses, new_edges = [], [], []
        recompute = self.checkpoint_tiles and torch.is_grad_enabled()
        for tile, edge in zip(tiles, edges, strict=True):
            args = (edge, node_q[:, tile], node_k, q_mem[:, tile], key_bias, w_e)
            if recompute:
                new_edge, context, mass = checkpoint(self._tile, *args, use_reentrant=False)
            else:
                new_edge, context, mass = self._tile(*args)
            new_edges.append(new_edge)
            contexts.append(context)
            masses.append(mass)
        mass = None if masses[0] is None else torch.cat(masses, dim=1)
        out = attn.project(torch.cat(contexts, dim=1), mass)
        x = self.norm2(x + self.dropout2(out))
        ff = self.linear2(self.dropout(F.relu(self.linear1(x))))
        x = self.norm3(x + self.dropout3(ff))
        return x, new_edges

    def _tile(
        self,
        edge: torch.Tensor,
        node_q: torch.Tensor,
        node_k: torch.Tensor,
        q_mem: torch.Tensor,
        key_bias: torch.Tensor,
        w_e: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Pair work of one query tile: ``edge [S, c, m, d]``, ``node_q [S, c, 1, d]``,
        ``node_k [S, 1, m, d]``, ``q_mem [S, c, H, d]`` → (updated edge or the same edge,
        context ``[S, c, H, d]``, attention mass or None)."""
        # W_e E_ji + (W_q x_i + b) + W_k x_j, accumulated in place on the product
        memory = torch.matmul(edge, w_e.t())
        memory += node_q
        memory += node_k
        memory = self.proj_memory[2](self.proj_memory[1](memory))
        if self.update_edge:
            edge = self.norm_edge(edge + self.proj_edge(memory))
        context, mass = self.multihead_attn.attend(q_mem, memory, key_bias)
        return edge, context, mass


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

    def forward(
        self,
        x: torch.Tensor,
        edges: list[torch.Tensor],
        key_bias: torch.Tensor,
        tiles: list[slice],
    ) -> torch.Tensor:
        for layer in self.fusion:
            x, edges = layer(x, edges, key_bias, tiles)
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
        #: scenes whose token counts lie within this ratio share one fusion size class
        self.bucket_ratio = BUCKET_RATIO
        #: pairs per query tile (`query_tiles`); None: `default_tile_rows` of the device
        self.tile_rows: int | None = None

    def forward(
        self,
        actors: torch.Tensor,
        lanes: torch.Tensor,
        agent_mask: torch.Tensor,
        lane_mask: torch.Tensor,
        rpe: torch.Tensor,
        token_counts: Sequence[int] | None = None,
    ) -> torch.Tensor:
        """`token_counts`: real tokens (agents + lanes) per scene as host ints, when the caller
        knows them; else they are read back here (one host sync)."""
        a = actors.shape[1]
        valid = torch.cat([agent_mask, lane_mask], dim=1)
        tokens = torch.cat([self.proj_actor(actors), self.proj_lane(lanes)], dim=1)
        tokens = torch.where(valid[..., None], tokens, 0.0)
        b, n, d = tokens.shape
        c = rpe.shape[1]
        # Pack each scene's real tokens first (order kept), so that a class of scenes can be
        # cut to its own largest token count.
        order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)  # [B, N]
        packed = tokens.gather(1, order[..., None].expand(b, n, d))
        packed_valid = valid.gather(1, order)
        counts = valid.sum(dim=1)
        host_counts = list(token_counts) if token_counts is not None else counts.tolist()
        by_size = torch.argsort(counts, stable=True)  # the order `size_classes` uses
        tile_rows = self.tile_rows if self.tile_rows is not None else default_tile_rows(
            tokens.device)
        fused = packed.new_zeros(b, n, d)
        # a few size classes, not samples; every shape here is known on the host (no syncs)
        for start, stop, m in size_classes(host_counts, self.bucket_ratio):
            idx = by_size[start:stop]
            v = packed_valid[idx, :m]  # [S, m]
            o = order[idx, :m]
            s = stop - start
            # rpe[b, c, key, query] -> query-major grid [S, query, key, c] of this class
            grid = rpe[idx].gather(2, o[:, None, :, None].expand(s, c, m, rpe.shape[3]))
            grid = grid.gather(3, o[:, None, None, :].expand(s, c, m, m)).permute(0, 3, 2, 1)
            pair = v[:, :, None, None] & v[:, None, :, None]
            grid = torch.where(pair, grid.to(tokens.dtype), 0.0)
            tiles = query_tiles(s, m, tile_rows)
            edges = [self.proj_rpe_scene(grid[:, t]) for t in tiles]
            bias = key_bias(v, tokens.dtype)[:, None, None]
            fused[idx, :m] = self.fuse_scene(packed[idx, :m], edges, bias, tiles)
        out = torch.zeros_like(fused).scatter(1, order[..., None].expand(b, n, d), fused)
        return out[:, :a]
