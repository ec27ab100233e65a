"""`DGFNetConfig`: the reference sizes (DGF config) and the ablation switches (section 2.4)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, ClassVar

#: input and horizon sizes per feature layout: the reference AV1 model and the AV2 port of
#: Appendix C (`layout` matches on the input sizes; ``n_fpn_scale`` follows the history length)
LAYOUT_SIZES: dict[str, dict[str, int]] = {
    "av1": {"in_actor": 3, "in_lane": 10, "in_lane_sc": 8, "t_obs": 20, "t_fut": 30,
            "n_fpn_scale": 3},
    "av2": {"in_actor": 14, "in_lane": 16, "in_lane_sc": 14, "t_obs": 48, "t_fut": 60,
            "n_fpn_scale": 4},
}
_INPUT_SIZES = ("in_actor", "in_lane", "in_lane_sc", "t_obs", "t_fut")


@dataclass(frozen=True)
class DGFNetConfig:
    """Sizes of DGFNet and which of its parts are active.

    The defaults are the reference AV1 model (``DGFNet_cfg``); `av2` gives the Appendix C port.
    Switches (section 2.4): ``agent_branch`` (agent-centric encoders + fusion transformer),
    ``scene_branch`` (scene-centric encoders + SC interaction), ``dm`` (difficulty masker on the
    first-stage trajectories), ``ffi`` (future-feature interaction) and ``sff`` (final decoder
    fed by a concatenation of two 128-d streams). The first-stage decoder and the reliable
    future-trajectory encoder exist when ``dm`` or ``ffi`` is on.

    ``checkpoint_fusion``, ``tile_rows`` and ``bucket_ratio`` (`runtime_fields`) change how the
    work is done, not the function, so they stay out of the run id: a run resumes with them
    changed (e.g. ``--set checkpoint_fusion=true`` after an out-of-memory error).
    """

    #: fields that do not change the function (left out of the run id, `engine.runs`)
    runtime_fields: ClassVar[tuple[str, ...]] = ("checkpoint_fusion", "tile_rows",
                                                 "bucket_ratio")
    #: runtime fields that were hashed before they were runtime fields: hashed at their
    #: default, so that every run id made before stays the same
    hashed_at_default: ClassVar[tuple[str, ...]] = ("checkpoint_fusion",)

    # inputs
    in_actor: int = 3
    in_lane: int = 10
    in_lane_sc: int = 8
    t_obs: int = 20
    t_fut: int = 30
    num_modes: int = 6
    # encoders
    d_actor: int = 128
    n_fpn_scale: int = 3
    d_lane: int = 128
    num_groups: int = 1
    # fusion transformer (agent-centric)
    d_rpe_in: int = 5
    d_rpe: int = 128
    d_embed: int = 128
    n_scene_layer: int = 4
    n_edge_update_layers: int = 3
    n_scene_head: int = 8
    #: recompute the fusion transformer's per-pair activations in backward (about 65 % less
    #: saved-activation memory at batch 16, about 20 % slower; the function is unchanged)
    checkpoint_fusion: bool = False
    #: pairs per query tile of the fusion transformer (`fusion.query_tiles`); None: the device's
    #: default (8192 on a CPU, one tile per size class on CUDA); 0: one tile per class
    tile_rows: int | None = None
    #: scenes whose token counts lie within this ratio share one fusion size class
    bucket_ratio: float = 1.15
    # attention blocks (scene-centric interaction, FFI)
    n_interact: int = 3
    n_head: int = 8
    dropout: float = 0.1
    # decoders
    d_decoder_first: int = 128
    d_decoder_final: int = 256
    # switches
    agent_branch: bool = True
    scene_branch: bool = True
    dm: bool = True
    ffi: bool = True
    sff: bool = True
    tau: float = 5.0
    # loss weights (paper alpha / beta / lambda; `trajbench.losses.DGFNetLossConfig`), here so
    # that a table row or ``--set`` can sweep them like any other hyper-parameter
    loss_reg_coef: float = 0.7
    loss_cls_coef: float = 0.1
    loss_first_stage_coef: float = 0.2

    def __post_init__(self) -> None:
        if not (self.agent_branch or self.scene_branch):
            raise ValueError("at least one of agent_branch / scene_branch must be on")
        if (
            self.d_actor != self.d_embed
            or self.d_lane != self.d_embed
            or self.d_rpe != self.d_embed
        ):
            raise ValueError("d_actor, d_lane, d_rpe and d_embed must be equal")
        if self.first_stage and not self.scene_branch:
            raise ValueError("dm / ffi need the scene branch (the first stage decodes its output)")
        if (self.sff or self.ffi) and not (self.agent_branch and self.scene_branch):
            raise ValueError("sff / ffi need both branches")
        if self.ffi and not self.sff:
            raise ValueError("ffi needs sff (its output is concatenated with the scene stream)")
        if not self.sff and self.first_stage:
            raise ValueError("dm without sff is not one of the reference configurations")
        if self.sff and self.d_decoder_final != 2 * self.d_embed:
            raise ValueError("d_decoder_final must be 2 * d_embed (a concatenation of two streams)")
        if self.t_obs % (2 ** (self.n_fpn_scale - 1)):
            raise ValueError("t_obs must halve exactly n_fpn_scale - 1 times")
        if not 0 <= self.n_edge_update_layers <= self.n_scene_layer:
            raise ValueError("n_edge_update_layers must be within [0, n_scene_layer]")
        if self.tile_rows is not None and self.tile_rows < 0:
            raise ValueError("tile_rows must be >= 0 (0: one tile per size class) or null")
        if not self.bucket_ratio >= 1.0:
            raise ValueError("bucket_ratio must be >= 1")
        if not (self.tau > 0 and math.isfinite(self.tau)):
            raise ValueError(f"tau must be a positive distance in metres (the difficulty "
                             f"threshold), got {self.tau}")
        for name in ("loss_reg_coef", "loss_cls_coef", "loss_first_stage_coef"):
            value = getattr(self, name)
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite weight >= 0, got {value}")

    @property
    def first_stage(self) -> bool:
        """Whether the first-stage decoder and the future-trajectory encoder exist."""
        return self.dm or self.ffi

    @property
    def final_input(self) -> str:
        """What the final decoder consumes (section 2.4, last-but-one column)."""
        if not self.sff:
            return "agent" if self.agent_branch else "scene"
        if self.ffi:
            return "ffi+scene"
        if self.first_stage:
            return "agent+future"
        return "agent+scene"

    @property
    def d_final(self) -> int:
        """Width of the final decoder's input feature."""
        return self.d_decoder_final if self.sff else self.d_embed

    @property
    def layout(self) -> str | None:
        """The feature layout (``"av1"`` / ``"av2"``) of these input sizes; None if custom."""
        for name, sizes in LAYOUT_SIZES.items():
            if all(getattr(self, k) == sizes[k] for k in _INPUT_SIZES):
                return name
        return None

    @staticmethod
    def layout_sizes(layout: str) -> dict[str, int]:
        """The size fields that fit data of `layout` (empty if unknown): what an evaluation
        without a run applies (`trajbench.engine.api.horizon_overrides`)."""
        return dict(LAYOUT_SIZES.get(layout, {}))

    @staticmethod
    def layout_hint(layout: str) -> str:
        """The ``--set`` overrides that give DGFNet the sizes of `layout` (empty if unknown)."""
        sizes = LAYOUT_SIZES.get(layout)
        if sizes is None:
            return ""
        return " ".join(f"--set {k}={v}" for k, v in sizes.items())

    @classmethod
    def av2(cls, **overrides: Any) -> DGFNetConfig:
        """The AV2 sizes of Appendix C: 48 observed steps, 60 future, 4 FPN scales, 14/16/14."""
        return cls(**{**LAYOUT_SIZES["av2"], **overrides})

    def with_(self, **overrides: Any) -> DGFNetConfig:
        return replace(self, **overrides)
