"""The small predictors the engine, robustness, device and CLI tests train: DGFNet with the
reference structure (every switch and layer kind) at width 16, one layer per stack, and a
narrow LaneGCN; a run on a few synthetic scenes takes seconds."""

from __future__ import annotations

import torch

from trajbench.registry import PREDICTORS

SMALL_DGFNET = {"d_actor": 16, "d_lane": 16, "d_rpe": 16, "d_embed": 16, "d_decoder_first": 16,
                "d_decoder_final": 32, "n_interact": 1, "n_scene_layer": 1,
                "n_edge_update_layers": 1}
#: small widths of LaneGCN (the device suite)
SMALL_LANEGCN = {"n_actor": 32, "n_map": 32, "n_fuse_blocks": 1}


def small_config(name: str) -> dict:
    """The config overrides that make predictor `name` small (none for unknown kinds)."""
    fields = PREDICTORS.get(name).config
    names = set(getattr(fields, "__dataclass_fields__", {}))
    for small in (SMALL_DGFNET, SMALL_LANEGCN):
        if set(small) <= names:
            return dict(small)
    return {}


def build_small(name: str, seed: int = 0) -> torch.nn.Module:
    """Predictor `name` with `small_config`, seeded, in train mode."""
    torch.manual_seed(seed)
    entry = PREDICTORS.get(name)
    overrides = small_config(name)
    model = entry.build(entry.config(**overrides)) if overrides else entry.build()
    return model.train()
