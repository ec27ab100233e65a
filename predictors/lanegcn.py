"""LaneGCN (Liang et al., ECCV 2020) on padded trajbench batches (AV1 layout).

Data flow: ActorNet (`trajbench.predictors.modules.ActorEncoder`, shared with DGFNet) on each
actor's history; MapNet (node MLPs + 4 LaneConv blocks) on the lane nodes; A2M (actors → nodes),
M2M (4 more LaneConv blocks), M2A (nodes → actors), A2A (actors ↔ actors), each interaction a
stack of two distance-limited pair blocks (`PairAttention`); PredNet: 6 per-mode residual-MLP
regressors plus a classifier that sees each mode's endpoint.

Frames. Like the original, the model works in the scene frame: node centres/vectors are moved
from the lane-local frame into the scene frame (``p = local @ R(u).T + a``), the actor input is
the scene-frame displacement sequence ``[dx, dy, flag]`` derived from ``agents/history``
(AV1: agent-local ``x, y, flag``) by rotating with ``agents/vecs``, and the regressors output
scene-frame offsets from the actor's last position. These are rotated into each agent's local
frame for the `Forecast`.

Batching. Real actors and lane nodes of all samples are flattened into one set (padded slots are
dropped before any layer); lane-graph edges and interaction pairs are remapped into that set, so
every aggregation is one ``index_add_`` and no padded slot can reach a real output. Rows are
selected by index tensors built on the device (`_rows`), never by boolean indexing: the real
actors, nodes, edges and pairs are counted first and read back together, the one host sync of a
forward pass. The loss leaves padded agents out by mask (no host sync) and keeps its batch-wide
counts apart (`LaneGCN.loss_terms`, a `RatioLoss`) for DDP's global normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from trajbench.forecast import Forecast, Predictor
from trajbench.losses import (
    RatioLoss,
    last_valid_step,
    max_margin_sum,
    smooth_l1_sum,
    winner_take_all,
)
from trajbench.precision import at_least_fp32
from trajbench.predictors.modules import ActorEncoder, group_norm
from trajbench.registry import PREDICTORS

RELATIONS_LR = ("left", "right")

#: lane-graph edges of all relations: (destination node rows ``[E]``, source rows ``[E]`` into the
#: ``[N * (1 + R)]`` table of per-relation projections, see `LaneConvBlock.weights`)
Graph = tuple[torch.Tensor, torch.Tensor]
#: interaction pairs: (query rows ``[P]``, context rows ``[P]``, scene-frame ``p_q - p_c [P, 2]``)
Pairs = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class LaneGCNConfig:
    """Sizes, interaction radii and loss weights of the original LaneGCN config.

    The loss is LaneGCN's: ``cls_coef`` x max-margin on the raw mode scores (winner within
    ``cls_th``, modes more than ``cls_ignore`` farther, margin ``margin``) + ``reg_coef`` x
    smooth-L1 of the winning mode, both in scene-frame orientation.
    """

    in_actor: int = 3
    t_obs: int = 20
    t_fut: int = 30
    num_modes: int = 6
    n_actor: int = 128
    n_map: int = 128
    n_fpn_scale: int = 3
    num_groups: int = 1
    num_scales: int = 6
    n_fuse_blocks: int = 4
    n_att_layers: int = 2
    n_lane_meta: int = 4
    actor2map_dist: float = 7.0
    map2actor_dist: float = 6.0
    actor2actor_dist: float = 100.0
    reg_coef: float = 1.0
    cls_coef: float = 1.0
    cls_th: float = 2.0
    cls_ignore: float = 0.2
    margin: float = 0.2


def _lin_gn(c_in: int, c_out: int, ng: int, act: bool = True) -> nn.Sequential:
    """Bias-free linear → GroupNorm (→ ReLU): LaneGCN's normalised linear unit."""
    layers: list[nn.Module] = [nn.Linear(c_in, c_out, bias=False), group_norm(c_out, ng)]
    if act:
        layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def _pos_mlp(c: int, ng: int) -> nn.Sequential:
    """2-d offset → c: linear (bias) → ReLU → normalised linear."""
    return nn.Sequential(nn.Linear(2, c), nn.ReLU(), _lin_gn(c, c, ng))


class LinearRes(nn.Module):
    """Two bias-free linears with GroupNorm and an identity shortcut (``n → n``)."""

    def __init__(self, n: int, ng: int) -> None:
        super().__init__()
        self.linear1 = nn.Linear(n, n, bias=False)
        self.linear2 = nn.Linear(n, n, bias=False)
        self.norm1 = group_norm(n, ng)
        self.norm2 = group_norm(n, ng)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.norm1(self.linear1(x)))
        return F.relu(self.norm2(self.linear2(out)) + x)


class LaneConvBlock(nn.Module):
    """One LaneConv: ``x W_ctr + Σ_r A_r x W_r`` → GN → ReLU → normalised linear, residual, ReLU.

    The relations are predecessor/successor at every dilation and left/right. All relation
    projections are one matrix product; edges gather their projected rows (see `LaneConvStack`).
    """

    def __init__(self, n: int, num_scales: int, ng: int) -> None:
        super().__init__()
        self.ctr = nn.Linear(n, n, bias=False)
        self.pre = nn.ModuleList(nn.Linear(n, n, bias=False) for _ in range(num_scales))
        self.suc = nn.ModuleList(nn.Linear(n, n, bias=False) for _ in range(num_scales))
        self.left = nn.Linear(n, n, bias=False)
        self.right = nn.Linear(n, n, bias=False)
        self.norm = group_norm(n, ng)
        self.ctr2 = _lin_gn(n, n, ng, act=False)

    def weights(self) -> torch.Tensor:
        """``[(1 + R) * n, n]``: ctr, pre_0.., suc_0.., left, right (the edge relation ids)."""
        mods = [self.ctr, *self.pre, *self.suc, self.left, self.right]
        return torch.cat([m.weight for m in mods], dim=0)

    def forward(self, x: torch.Tensor, dst: torch.Tensor, src_rows: torch.Tensor) -> torch.Tensor:
        n_nodes, n = x.shape
        proj = F.linear(x, self.weights()).view(n_nodes, -1, n)  # [N, 1 + R, n]
        out = proj[:, 0].index_add(0, dst, proj.reshape(-1, n)[src_rows])
        out = self.ctr2(F.relu(self.norm(out)))
        return F.relu(out + x)


class LaneConvStack(nn.Module):
    """A chain of `LaneConvBlock` over one edge list (MapNet's fuse and M2M)."""

    def __init__(self, n: int, num_scales: int, n_blocks: int, ng: int) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(LaneConvBlock(n, num_scales, ng) for _ in range(n_blocks))

    def forward(self, x: torch.Tensor, graph: Graph) -> torch.Tensor:
        for block in self.blocks:
            x = block(x, *graph)
        return x


class MapNet(nn.Module):
    """Lane nodes: ReLU(MLP(centre) + MLP(vector)) → LaneConv stack."""

    def __init__(self, n: int, num_scales: int, n_blocks: int, ng: int) -> None:
        super().__init__()
        self.input = nn.Sequential(nn.Linear(2, n), nn.ReLU(), _lin_gn(n, n, ng, act=False))
        self.seg = nn.Sequential(nn.Linear(2, n), nn.ReLU(), _lin_gn(n, n, ng, act=False))
        self.fuse = LaneConvStack(n, num_scales, n_blocks, ng)

    def forward(self, ctrs: torch.Tensor, vecs: torch.Tensor, graph: Graph) -> torch.Tensor:
        return self.fuse(F.relu(self.input(ctrs) + self.seg(vecs)), graph)


class PairAttention(nn.Module):
    """LaneGCN's distance-limited context block for query rows ``x`` and context rows ``ctx``.

    For every pair (i, j): ``h_ij = W2 ReLU(GN(W1 [pos(p_i - p_j); query(x_i); ctx_j]))``; the
    query becomes ``ReLU(GN(W_agt x_i + Σ_j h_ij))`` → normalised linear → residual → ReLU.
    ``W1`` is applied in three column blocks so that the query and context parts are projected
    once per row rather than once per pair (the same function).
    """

    def __init__(self, n_q: int, n_ctx: int, ng: int) -> None:
        super().__init__()
        self.n_ctx = n_ctx
        self.dist = _pos_mlp(n_ctx, ng)
        self.query = _lin_gn(n_q, n_ctx, ng)
        self.ctx = nn.Sequential(_lin_gn(3 * n_ctx, n_q, ng), nn.Linear(n_q, n_q, bias=False))
        self.agt = nn.Linear(n_q, n_q, bias=False)
        self.norm = group_norm(n_q, ng)
        self.linear = _lin_gn(n_q, n_q, ng, act=False)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor, pairs: Pairs) -> torch.Tensor:
        qi, ci, rel = pairs
        out = self.agt(x)
        if qi.numel():
            first, norm, relu = cast(nn.Sequential, self.ctx[0])  # `_lin_gn`: Linear, GN, ReLU
            w_d, w_q, w_c = cast(nn.Linear, first).weight.split(self.n_ctx, dim=1)
            h = (
                F.linear(self.dist(rel), w_d)
                + F.linear(self.query(x), w_q)[qi]
                + F.linear(ctx, w_c)[ci]
            )
            out = out.index_add(0, qi, self.ctx[1](relu(norm(h))))
        return F.relu(self.linear(F.relu(self.norm(out))) + x)


class A2M(nn.Module):
    """Actors → lane nodes: node features + lane flags (turn ×2, control, intersection)."""

    def __init__(self, n_map: int, n_actor: int, n_meta: int, n_layers: int, ng: int) -> None:
        super().__init__()
        self.meta = _lin_gn(n_map + n_meta, n_map, ng)
        self.att = nn.ModuleList(PairAttention(n_map, n_actor, ng) for _ in range(n_layers))

    def forward(
        self, nodes: torch.Tensor, meta: torch.Tensor, actors: torch.Tensor, pairs: Pairs
    ) -> torch.Tensor:
        x = self.meta(torch.cat([nodes, meta], dim=-1))
        for att in self.att:
            x = att(x, actors, pairs)
        return x


class AttStack(nn.Module):
    """M2A (fixed context) or A2A (``self_context``: the context is the current query)."""

    def __init__(self, n_q: int, n_ctx: int, n_layers: int, ng: int, self_context: bool) -> None:
        super().__init__()
        self.self_context = self_context
        self.att = nn.ModuleList(PairAttention(n_q, n_ctx, ng) for _ in range(n_layers))

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None, pairs: Pairs) -> torch.Tensor:
        for att in self.att:
            x = att(x, x if self.self_context else ctx, pairs)
        return x


class PredNet(nn.Module):
    """Per-mode residual-MLP regressors (scene-frame offsets) and the endpoint-aware scorer."""

    def __init__(self, n: int, num_modes: int, t_fut: int, ng: int) -> None:
        super().__init__()
        self.t_fut = t_fut
        self.pred = nn.ModuleList(
            nn.Sequential(LinearRes(n, ng), nn.Linear(n, 2 * t_fut)) for _ in range(num_modes)
        )
        self.dest_dist = _pos_mlp(n, ng)
        self.dest_agt = _lin_gn(2 * n, n, ng)
        self.cls = nn.Sequential(LinearRes(n, ng), nn.Linear(n, 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        reg = torch.stack([p(x) for p in self.pred], dim=1).view(len(x), -1, self.t_fut, 2)
        k = reg.shape[1]
        # original: agent centre minus detached endpoint (both absolute) = -endpoint offset
        dist = self.dest_dist(-reg[:, :, -1].detach().reshape(-1, 2))
        feats = self.dest_agt(torch.cat([dist, x.repeat_interleave(k, dim=0)], dim=-1))
        return reg, self.cls(feats).view(len(x), k)


def _rotate(
    xy: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, inverse: bool = False
) -> torch.Tensor:
    """``xy @ R(θ).T`` (local → scene orientation), or ``xy @ R(θ)`` when `inverse`."""
    if inverse:
        sin = -sin
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([x * cos - y * sin, x * sin + y * cos], dim=-1)


def _unit(vecs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    norm = vecs.norm(dim=-1).clamp_min(1e-12)
    return vecs[..., 0] / norm, vecs[..., 1] / norm


def _remap(mask: torch.Tensor) -> torch.Tensor:
    """Flat padded index → row in the compacted set of ``mask``'s true slots (-1 elsewhere)."""
    flat = mask.reshape(-1)
    return torch.where(flat, torch.cumsum(flat.long(), 0) - 1, -1)


def _rows(mask: torch.Tensor, n: int) -> torch.Tensor:
    """Flat indices ``[n]`` of ``mask``'s true entries in row-major order (what ``x[mask]`` and
    ``nonzero`` select), with `n` (their number) known on the host: no host sync."""
    cum = torch.cumsum(mask.reshape(-1).long(), 0)  # the k-th true entry: first cum >= k
    return torch.searchsorted(cum, torch.arange(1, n + 1, device=mask.device))


def _take(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Rows `rows` (flat indices, `_rows`) of padded ``x [B, S, ...]``: ``[n, ...]``."""
    return x.flatten(0, 1).index_select(0, rows)


def _scatter(x: torch.Tensor, rows: torch.Tensor, b: int, s: int) -> torch.Tensor:
    """Rows ``x [n, ...]`` into zero-padded ``[B, S, ...]`` at flat indices `rows`."""
    out = x.new_zeros((b * s,) + x.shape[1:])
    return out.index_copy(0, rows, x).view((b, s) + x.shape[1:])


def _near(
    q_pos: torch.Tensor,
    q_mask: torch.Tensor,
    c_pos: torch.Tensor,
    c_mask: torch.Tensor,
    radius: float,
) -> torch.Tensor:
    """``[B, Q, C]`` bool: same-sample real pairs within `radius` (positions ``[B, Q, 2]`` /
    ``[B, C, 2]`` in the scene frame, masks ``[B, Q]`` / ``[B, C]``)."""
    d = torch.cdist(q_pos, c_pos, compute_mode="donot_use_mm_for_euclid_dist")
    return (d <= radius) & q_mask[:, :, None] & c_mask[:, None, :]


def _pairs(
    near: torch.Tensor,
    n: int,
    q_pos: torch.Tensor,
    c_pos: torch.Tensor,
    q_map: torch.Tensor,
    c_map: torch.Tensor,
) -> Pairs:
    """``(query rows, context rows, p_q - p_c)`` of the `n` pairs of ``near [B, Q, C]`` (`_near`),
    in row-major order.

    ``q_pos [B, Q, 2]`` / ``c_pos [B, C, 2]`` scene-frame positions; ``q_map`` / ``c_map`` map
    flat padded slots to compacted rows (`_remap`).
    """
    q, c = near.shape[1:]
    flat = _rows(near, n)
    qf = flat // c  # flat query slot b * Q + i
    cf = flat // (q * c) * c + flat % c  # flat context slot b * C + j
    rel = _take(q_pos, qf) - _take(c_pos, cf)
    return q_map[qf], c_map[cf], rel


class LaneGCN(Predictor):
    """LaneGCN: ActorNet, MapNet, A2M, M2M, M2A, A2A, PredNet; ``K = 6`` for every agent."""

    config_class = LaneGCNConfig
    layout = "av1"
    consumes = (
        "agents/history",
        "agents/ctrs",
        "agents/vecs",
        "agents/mask",
        "lanes/features",
        "lanes/ctrs",
        "lanes/vecs",
        "lanes/mask",
        "lane_graph",
    )

    def __init__(self, config: LaneGCNConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or LaneGCNConfig()
        ng, na, nm = cfg.num_groups, cfg.n_actor, cfg.n_map
        self.relations = (
            *(f"pre_{i}" for i in range(cfg.num_scales)),
            *(f"suc_{i}" for i in range(cfg.num_scales)),
            *RELATIONS_LR,
        )
        self.actor_net = ActorEncoder(cfg.in_actor, na, cfg.n_fpn_scale, ng)
        self.map_net = MapNet(nm, cfg.num_scales, cfg.n_fuse_blocks, ng)
        self.a2m = A2M(nm, na, cfg.n_lane_meta, cfg.n_att_layers, ng)
        self.m2m = LaneConvStack(nm, cfg.num_scales, cfg.n_fuse_blocks, ng)
        self.m2a = AttStack(na, nm, cfg.n_att_layers, ng, self_context=False)
        self.a2a = AttStack(na, na, cfg.n_att_layers, ng, self_context=True)
        self.pred_net = PredNet(na, cfg.num_modes, cfg.t_fut, ng)

    @staticmethod
    def actor_input(history: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        """``[N, 3, T]`` agent-local ``x, y, flag`` → scene-frame ``dx, dy, flag`` (original).

        Only the trailing run of observed steps is kept (earlier steps become zeros, flag 0, as
        in the original); the first displacement of the run is zero.
        """
        flag = history[:, 2]
        run = flag.flip(-1).cumprod(-1).flip(-1)  # 1 on the observed run ending at the last step
        pos = _rotate(history[:, :2].transpose(1, 2), cos[:, None], sin[:, None])  # [N, T, 2]
        both = (run[:, 1:] * run[:, :-1])[..., None]
        disp = torch.cat([torch.zeros_like(pos[:, :1]), (pos[:, 1:] - pos[:, :-1]) * both], 1)
        return torch.cat([disp.transpose(1, 2), run[:, None]], dim=1)

    def _edges(self, batch: TensorDict, nodes_per_sample: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Edges of all relations, padded: ``([M, 3], [M] bool)``, rows ``(u, v, relation id)``
        with ``u``, ``v`` flat padded node slots, and whether the edge is real."""
        table, real = [], []
        for r, rel in enumerate(self.relations, start=1):
            edges = batch["lane_graph", rel]  # [B, E, 2]
            base = torch.arange(len(edges), device=edges.device)[:, None] * nodes_per_sample
            ids = torch.full_like(edges[..., :1], r)
            table.append(torch.cat([edges + base[..., None], ids], dim=-1).flatten(0, 1))
            real.append(batch["lane_graph", f"{rel}_mask"].bool().flatten())
        return torch.cat(table), torch.cat(real)

    def _graph(self, table: torch.Tensor, rows: torch.Tensor, node_map: torch.Tensor) -> Graph:
        """Real edges `rows` of `table` (`_edges`) as (destination rows, rows into the
        ``[N * (1 + R)]`` table of per-relation projections)."""
        u, v, r = table.index_select(0, rows).unbind(-1)
        return node_map[u], node_map[v] * (1 + len(self.relations)) + r

    def forward(self, batch: TensorDict) -> Forecast:
        cfg = self.config
        agents, lanes = batch["agents"], batch["lanes"]
        a_mask = agents["mask"].bool()
        b, a = a_mask.shape
        a_ctrs = agents["ctrs"]

        feats = lanes["features"]  # [B, L, P, C] lane-local
        p = feats.shape[2]
        lc, ls = _unit(lanes["vecs"])
        lc, ls = lc[:, :, None], ls[:, :, None]
        n_pos = (_rotate(feats[..., :2], lc, ls) + lanes["ctrs"][:, :, None]).flatten(1, 2)
        n_vec = _rotate(feats[..., 2:4], lc, ls).flatten(1, 2)
        n_meta = feats[..., 4 : 4 + cfg.n_lane_meta].flatten(1, 2)
        n_mask = lanes["mask"].bool()[:, :, None].expand(-1, -1, p).flatten(1, 2)
        edges, e_mask = self._edges(batch, n_mask.shape[1])
        near = (
            _near(n_pos, n_mask, a_ctrs, a_mask, cfg.actor2map_dist),  # A2M: nodes ← actors
            _near(a_ctrs, a_mask, n_pos, n_mask, cfg.map2actor_dist),  # M2A: actors ← nodes
            _near(a_ctrs, a_mask, a_ctrs, a_mask, cfg.actor2actor_dist),  # A2A
        )
        # the one host sync of a forward pass: every other size follows from these counts
        counts = torch.stack([m.sum() for m in (a_mask, n_mask, e_mask, *near)]).tolist()
        n_actors, n_nodes, n_edges, *n_pairs = counts
        a_rows, n_rows = _rows(a_mask, n_actors), _rows(n_mask, n_nodes)
        n_map, a_map = _remap(n_mask), _remap(a_mask)
        graph = self._graph(edges, _rows(e_mask, n_edges), n_map)

        cos, sin = _unit(_take(agents["vecs"], a_rows))
        actors = self.actor_net(self.actor_input(_take(agents["history"], a_rows), cos, sin))
        nodes = self.map_net(_take(n_pos, n_rows), _take(n_vec, n_rows), graph)
        pairs = _pairs(near[0], n_pairs[0], n_pos, a_ctrs, n_map, a_map)
        nodes = self.a2m(nodes, _take(n_meta, n_rows), actors, pairs)
        nodes = self.m2m(nodes, graph)
        pairs = _pairs(near[1], n_pairs[1], a_ctrs, n_pos, a_map, n_map)
        actors = self.m2a(actors, nodes, pairs)
        pairs = _pairs(near[2], n_pairs[2], a_ctrs, a_ctrs, a_map, a_map)
        actors = self.a2a(actors, None, pairs)

        reg, scores = self.pred_net(actors)
        scores, order = scores.sort(dim=1, descending=True)
        reg = reg.gather(1, order[:, :, None, None].expand_as(reg))
        local = _rotate(reg, cos[:, None, None], sin[:, None, None], inverse=True)
        trajs = _scatter(local, a_rows, b, a)
        logits = _scatter(scores, a_rows, b, a)
        # softmax over modes in fp32 under bf16 autocast (CPU autocast would run it in bf16);
        # a no-op in fp32. Padded slots: uniform
        probs = torch.softmax(at_least_fp32(logits), dim=-1)
        return Forecast(trajs=trajs, probs=probs, extras={"scores": logits})

    def loss(self, forecast: Forecast, batch: TensorDict) -> dict[str, torch.Tensor]:
        """LaneGCN's loss over the real agents with any valid future step (config docstring)."""
        return self.loss_terms(forecast, batch).combine()

    def loss_terms(self, forecast: Forecast, batch: TensorDict) -> RatioLoss:
        """`loss` as numerators and batch-wide counts (`lanegcn_loss_terms`), over the agents
        of the padded batch flattened to ``[B * A]`` rows, padded rows left out by mask (no host
        sync). Both terms in scene-frame orientation."""
        mask = batch["agents", "mask"].bool().flatten()
        cos, sin = _unit(batch["agents", "vecs"].flatten(0, 1))
        valid = batch["agents", "future_mask"].flatten(0, 1).bool()
        # the loss in fp32 when the forward ran under bf16 autocast (no-ops for fp32 / fp64)
        trajs, scores = at_least_fp32(forecast.trajs), at_least_fp32(forecast.extras["scores"])
        traj = _rotate(trajs.flatten(0, 1), cos[:, None, None], sin[:, None, None])
        future = batch["agents", "future"].flatten(0, 1).to(traj.dtype)
        gt = _rotate(future, cos[:, None], sin[:, None])
        return lanegcn_loss_terms(scores.flatten(0, 1), traj, gt, valid, self.config, rows=mask)


def lanegcn_loss_terms(
    scores: torch.Tensor,
    trajs: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    config: LaneGCNConfig,
    rows: torch.Tensor | None = None,
) -> RatioLoss:
    """`lanegcn_loss` as a `RatioLoss`: terms ``reg_loss`` (smooth-L1 sum / valid steps) and
    ``cls_loss`` (hinge sum / violating terms), weighted.

    ``rows [N]`` bool: the rows that are agents (default: all); they, and agents with no valid
    step, are left out by masks, never by indexing (no host sync; zero gradients there).
    """
    last, usable = last_valid_step(valid)
    keep = usable if rows is None else usable & rows.bool()
    best, dist = winner_take_all(trajs, gt, last)
    reg = smooth_l1_sum(trajs, best, gt, valid & keep[:, None])
    cls = max_margin_sum(
        scores, dist, best, config.cls_th, config.cls_ignore, config.margin, rows=keep
    )
    return RatioLoss((("reg_loss", config.reg_coef, *reg), ("cls_loss", config.cls_coef, *cls)))


def lanegcn_loss(
    scores: torch.Tensor,
    trajs: torch.Tensor,
    gt: torch.Tensor,
    valid: torch.Tensor,
    config: LaneGCNConfig,
) -> dict[str, torch.Tensor]:
    """Max-margin on raw scores ``[N, K]`` + smooth-L1 of ``[N, K, T, 2]`` vs ``gt [N, T, 2]``
    (``valid [N, T]``); agents with no valid step are skipped."""
    return lanegcn_loss_terms(scores, trajs, gt, valid, config).combine()


@PREDICTORS.register("lanegcn", config=LaneGCNConfig)
def lanegcn(config: LaneGCNConfig) -> LaneGCN:
    """LaneGCN (ECCV 2020): lane-graph convolutions with actor-map fusion (A2M, M2M, M2A, A2A)."""
    return LaneGCN(config)
