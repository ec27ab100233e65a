"""`DGFNet`: the whole predictor on padded batches (section 2.1), with the ablation switches.

Data flow (full model): agent-centric actor/lane encoders → fusion transformer (Â); scene-centric
actor/lane encoders (X, M̂) → SC interaction (X̂); first-stage decoder on X̂ → difficulty masker →
future encoder (F̂); FFI: Â attends F̂, then M̂ (Ô); final decoder on ``[Ô; X̂]``.

Everything is batched over samples with masks: encoders run on the real rows only (gathered by
index, their number read back once per forward: the only host sync) and are scattered into
zero-padded ``[B, A, d]`` / ``[B, L, d]`` slots; attention masks exclude padded
keys; the fusion transformer works on size classes of packed scenes in cache-sized query tiles
(`trajbench.predictors.dgfnet.fusion`).
"""

from __future__ import annotations

from typing import cast

import torch
from tensordict import TensorDict
from torch import nn

from trajbench.forecast import Forecast, Predictor
from trajbench.losses import DGFNetLossConfig, RatioLoss, dgfnet_loss_terms
from trajbench.precision import at_least_fp32
from trajbench.predictors.modules import ActorEncoder

from .attention import QueryInteraction, SceneInteraction
from .config import DGFNetConfig
from .decoders import FinalDecoder, FutureEncoder, TrajectoryDecoder, difficulty_keep
from .encoders import MapEncoder
from .fusion import FusionLayer, FusionNet

FOCAL = 3


def real_rows(mask: torch.Tensor, n: int) -> torch.Tensor:
    """Flat indices ``[n]`` of the True entries of ``mask [B, S]`` in row-major order (what
    ``x[mask]`` selects), with `n` (their number) known on the host: no host sync."""
    return torch.argsort((~mask).flatten().to(torch.int8), stable=True)[:n]


def _encode_rows(encoder: nn.Module, x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """Run `encoder` on the real rows of ``x [B, S, ...]`` (flat indices `rows`, `real_rows`)
    and scatter them into zero-padded ``[B, S, d]``."""
    b, s = x.shape[:2]
    feats = encoder(x.flatten(0, 1)[rows])
    out = feats.new_zeros((b * s,) + feats.shape[1:])
    return out.index_copy(0, rows, feats).view((b, s) + feats.shape[1:])


def real_counts(agent_mask: torch.Tensor, lane_mask: torch.Tensor) -> tuple[list[int], list[int]]:
    """Real agents and lanes per scene as host ints: one host sync for both."""
    b = agent_mask.shape[0]
    counts = torch.cat([agent_mask.sum(dim=1), lane_mask.sum(dim=1)]).tolist()
    return counts[:b], counts[b:]


class DGFNet(Predictor):
    """DGFNet (RA-L 2025) and its ablation rows; agent-local ``K = 6`` forecasts for all agents."""

    config_class = DGFNetConfig

    @property
    def consumes(self) -> tuple[str, ...]:  # type: ignore[override]  # per instance
        """The batch keys this row reads: the agent branch's inputs and the RPE only with
        ``agent_branch``, the scene-centric ones only with ``scene_branch`` (a loader skips
        the RPE for Scene-Base)."""
        keys = ["agents/mask", "lanes/mask"]
        if self.config.agent_branch:
            keys += ["agents/history", "lanes/features", "rpe"]
        if self.config.scene_branch:
            keys += ["agents/history_sc", "lanes/features_sc"]
        return tuple(sorted(keys))

    @property
    def layout(self) -> str | None:  # type: ignore[override]  # per instance, base: ClassVar
        """``"av1"`` / ``"av2"`` from the config's input sizes (None for custom sizes: any)."""
        return self.config.layout

    def __init__(
        self, config: DGFNetConfig | None = None, loss_config: DGFNetLossConfig | None = None
    ) -> None:
        super().__init__()
        self.config = cfg = config or DGFNetConfig()
        self.loss_config = loss_config or DGFNetLossConfig(
            reg_coef=cfg.loss_reg_coef,
            cls_coef=cfg.loss_cls_coef,
            first_stage_coef=cfg.loss_first_stage_coef,
        )
        d = cfg.d_embed
        if cfg.agent_branch:
            self.actor_net_ac = ActorEncoder(cfg.in_actor, d, cfg.n_fpn_scale, cfg.num_groups)
            self.lane_net_ac = MapEncoder(cfg.in_lane, d)
            self.ac_am_fusion = FusionNet(
                d,
                cfg.d_rpe_in,
                cfg.n_scene_layer,
                cfg.n_edge_update_layers,
                cfg.n_scene_head,
                cfg.dropout,
            )
            self.ac_am_fusion.tile_rows = cfg.tile_rows
            self.ac_am_fusion.bucket_ratio = cfg.bucket_ratio
            for layer in self.ac_am_fusion.fuse_scene.fusion:
                cast(FusionLayer, layer).checkpoint_tiles = cfg.checkpoint_fusion
        if cfg.scene_branch:
            self.actor_net_sc = ActorEncoder(cfg.in_actor, d, cfg.n_fpn_scale, cfg.num_groups)
            self.lane_net_sc = MapEncoder(cfg.in_lane_sc, d)
            self.interaction_module_sc_am = SceneInteraction(
                cfg.n_interact, d, cfg.n_head, cfg.dropout
            )
        if cfg.first_stage:
            self.trajectory_decoder_fe = TrajectoryDecoder(
                cfg.d_decoder_first, cfg.num_modes, cfg.t_fut
            )
            self.rft_encoder = FutureEncoder(cfg.num_modes, cfg.t_fut, d)
        if cfg.ffi:
            self.interaction_module_af = QueryInteraction(
                cfg.n_interact, d, cfg.n_head, cfg.dropout
            )
            self.interaction_module_al = QueryInteraction(
                cfg.n_interact, d, cfg.n_head, cfg.dropout
            )
        self.trajectory_decoder_final = FinalDecoder(cfg.d_final, cfg.num_modes, cfg.t_fut)

    def forward(self, batch: TensorDict) -> Forecast:
        cfg = self.config
        agent_mask = batch["agents", "mask"].bool()
        lane_mask = batch["lanes", "mask"].bool()
        extras: dict[str, torch.Tensor] = {}
        # which of these exist depends on the config (validated in `DGFNetConfig.__post_init__`)
        agent_ac: torch.Tensor | None = None
        scene_agents: torch.Tensor | None = None
        lanes_sc: torch.Tensor | None = None
        future: torch.Tensor | None = None
        # the one host sync of a forward pass: every other shape follows from these counts
        n_agents, n_lanes = real_counts(agent_mask, lane_mask)
        agent_rows = real_rows(agent_mask, sum(n_agents))
        lane_rows = real_rows(lane_mask, sum(n_lanes))
        if cfg.agent_branch:
            actors = _encode_rows(self.actor_net_ac, batch["agents", "history"], agent_rows)
            lanes = _encode_rows(self.lane_net_ac, batch["lanes", "features"], lane_rows)
            tokens = [na + nl for na, nl in zip(n_agents, n_lanes, strict=True)]
            agent_ac = self.ac_am_fusion(actors, lanes, agent_mask, lane_mask, batch["rpe"],
                                         token_counts=tokens)
        if cfg.scene_branch:
            actors_sc = _encode_rows(self.actor_net_sc, batch["agents", "history_sc"],
                                     agent_rows)
            lanes_sc = _encode_rows(self.lane_net_sc, batch["lanes", "features_sc"], lane_rows)
            scene_agents = self.interaction_module_sc_am(actors_sc, lanes_sc, agent_mask, lane_mask)
        if cfg.first_stage:
            first = self.trajectory_decoder_fe(scene_agents)
            extras["first_stage"] = first
            keep = difficulty_keep(first, cfg.tau)
            extras["dm_keep"] = keep
            if cfg.dm:
                first = first * keep[:, :, None, None, None].to(first.dtype)
            future = self.rft_encoder(first)
        kind = cfg.final_input
        if kind == "agent":
            feat = agent_ac
        elif kind == "scene":
            feat = scene_agents
        elif kind == "agent+scene":
            assert agent_ac is not None and scene_agents is not None
            feat = torch.cat([agent_ac, scene_agents], dim=-1)
        elif kind == "agent+future":
            assert agent_ac is not None and future is not None
            feat = torch.cat([agent_ac, future], dim=-1)
        else:  # "ffi+scene"
            assert scene_agents is not None
            h = self.interaction_module_af(agent_ac, future, agent_mask, agent_mask)
            o = self.interaction_module_al(h, lanes_sc, agent_mask, lane_mask)
            feat = torch.cat([o, scene_agents], dim=-1)
        trajs, probs = self.trajectory_decoder_final(feat)
        return Forecast(trajs=trajs, probs=probs, extras=extras)

    def loss(self, forecast: Forecast, batch: TensorDict) -> dict[str, torch.Tensor]:
        """The reference loss (`trajbench.losses.dgfnet_loss`) over the real agents."""
        return self.loss_terms(forecast, batch).combine()

    def loss_terms(self, forecast: Forecast, batch: TensorDict) -> RatioLoss:
        """The reference loss as numerators and denominators (`trajbench.losses.RatioLoss`),
        over the real agents of the padded batch (flattened to ``[B * A, ...]`` rows, padded
        rows left out by mask: no host sync)."""
        mask = batch["agents", "mask"].bool().flatten()
        # the loss in fp32 when the forward ran under bf16 autocast (no-ops for fp32 / fp64)
        probs, trajs = at_least_fp32(forecast.probs), at_least_fp32(forecast.trajs)
        first = forecast.extras.get("first_stage")
        first = None if first is None else at_least_fp32(first).flatten(0, 1)
        return dgfnet_loss_terms(
            probs.flatten(0, 1),
            trajs.flatten(0, 1),
            first,
            batch["agents", "future"].flatten(0, 1).to(trajs.dtype),
            batch["agents", "future_mask"].flatten(0, 1).bool(),
            is_focal=batch["agents", "category"].flatten(0, 1) == FOCAL
            if ("agents", "category") in batch.keys(include_nested=True)
            else None,
            config=self.loss_config,
            rows=mask,
        )
