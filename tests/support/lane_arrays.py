"""Lane tensors of hand-built lanes in one call, for unit tests."""

from __future__ import annotations

import numpy as np

from trajbench.features.config import FeatureConfig
from trajbench.features.frames import SceneFrame
from trajbench.features.lanes import assemble_lanes, lane_primitives
from trajbench.scene import LaneSegment


def build_lane_arrays(
    lanes: tuple[LaneSegment, ...], config: FeatureConfig, frame: SceneFrame
) -> dict[str, np.ndarray]:
    """The reference ``lanes/*`` tensors (`trajbench.features.lanes` table) of `lanes` in the
    scene frame `frame`, with no mirror (the primitives feed both views)."""
    prims = lane_primitives(lanes, config, frame)
    return assemble_lanes(prims, prims, config)
