"""Feature configuration: which reference layout to build and its constants (section 1).

Two layouts exist: ``"av1"`` (DGFNet's AV1 pipeline, section 1.1-1.2) and ``"av2"`` (SIMPL's AV2
pipeline, section 1.5, plus the scene-centric inputs of Appendix C). `FeatureConfig.for_dataset`
picks the preset that matches a scene's dataset; every field can be overridden.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Literal

from trajbench.config_fields import check_fields
from trajbench.io import stable_digest

Layout = Literal["av1", "av2"]


@dataclass(frozen=True)
class FeatureConfig:
    """Constants of one feature layout.

    Attributes:
        layout: "av1" (x, y, flag over 20 steps; 10/8-channel lanes) or "av2" (14 channels over
            48 steps; 16/14-channel lanes).
        observed_steps: observation window (20 / 50); the last one defines every frame.
        future_steps: prediction horizon (30 / 60).
        segment_length: lane segments are split into ``max(floor(l / L), 1)`` equal parts (m).
        nodes_per_segment: nodes per lane segment (10).
        actor_radius: AV1 only: drop OTHERS farther than this from the focal agent at the last
            observed step (m); None disables.
        far_from_map: AV2 only: drop unscored/fragment tracks whose first 50 states are all
            farther than this from every lane-centerline point (m); None disables.
        crop_steps: leading observed steps dropped from the actor tensors (AV2: 2, so that
            48 halves three times in the 4-scale pyramid).
        lane_graph: also build LaneGCN's node-level lane graph.
        lane_graph_scales: dilations 1, 2, 4, ... ``2**(scales-1)`` of predecessor/successor.
        neighbor_max_distance / neighbor_max_angle: a node's left/right edge goes to the nearest
            node of the neighbouring lane only if it is within this distance (m) and heading
            difference (rad).
    """

    layout: Layout = "av2"
    observed_steps: int = 50
    future_steps: int = 60
    segment_length: float = 15.0
    nodes_per_segment: int = 10
    actor_radius: float | None = None
    far_from_map: float | None = 20.0
    crop_steps: int = 2
    lane_graph: bool = True
    lane_graph_scales: int = 6
    neighbor_max_distance: float = 6.0
    neighbor_max_angle: float = 0.7853981633974483

    @classmethod
    def av1(cls, **overrides) -> FeatureConfig:
        """DGFNet's AV1 constants (section 1.1)."""
        base = dict(layout="av1", observed_steps=20, future_steps=30, segment_length=10.0,
                    actor_radius=80.0, far_from_map=None, crop_steps=0)
        return cls(**{**base, **overrides})

    @classmethod
    def av2(cls, **overrides) -> FeatureConfig:
        """SIMPL's AV2 constants (section 1.5)."""
        return cls(**overrides)

    @classmethod
    def for_dataset(cls, dataset: str, **overrides) -> FeatureConfig:
        """The preset for a scene's ``meta.dataset`` ("av1" → AV1 layout, anything else → AV2).

        `overrides` are checked against the field types first (`ConfigValueError`)."""
        overrides = check_fields(cls, overrides, "--set", "the feature config")
        return cls.av1(**overrides) if dataset == "av1" else cls.av2(**overrides)

    @property
    def history_steps(self) -> int:
        """Time length of the actor tensors after cropping (20 / 48)."""
        return self.observed_steps - self.crop_steps

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Stable hash of every field (part of the cache version)."""
        return stable_digest(self.to_dict())
