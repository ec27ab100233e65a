"""`Scene` (city frame) → `SceneFeatures`: every array the reference models consume, for one scene.

``SceneFeatures.arrays`` holds the ``agents/*`` (`trajbench.features.actors`), ``lanes/*``
(`trajbench.features.lanes`) and ``lane_graph/*`` (`trajbench.features.lane_graph`) arrays plus

* ``scene/origin [2]`` float64 and ``scene/rot [2, 2]`` float64: the scene frame in the city
  frame (``p_scene = (p_city - origin) @ rot``).

``SceneFeatures.meta`` holds the strings: dataset, split, scenario id, city, source file, the kept
agents' track ids and the parent lane id of every segment. The RPE is not stored: the collate
computes it from ``agents/ctrs|vecs`` and ``lanes/ctrs|vecs`` (`trajbench.features.rpe`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trajbench.features.actors import build_actor_arrays, scene_frame, select_actors
from trajbench.features.config import FeatureConfig
from trajbench.features.lane_graph import build_lane_graph
from trajbench.features.lanes import build_lane_arrays
from trajbench.scene import Scene, SceneError


@dataclass
class SceneFeatures:
    """One scene's feature arrays (numpy) and string metadata."""

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return len(self.arrays["agents/ctrs"])

    @property
    def num_lanes(self) -> int:
        return len(self.arrays["lanes/ctrs"])


def build_features(scene: Scene, config: FeatureConfig | None = None) -> SceneFeatures:
    """Build every feature of `scene` in the layout of `config` (default: the dataset's preset).

    Raises `SceneError` (naming the scene's source) if the scene does not fit the layout's
    time grid.
    """
    config = config or FeatureConfig.for_dataset(scene.meta.dataset)
    meta = scene.meta
    if meta.observed_steps != config.observed_steps:
        raise SceneError(meta.source or meta.scenario_id,
                         f"scene has {meta.observed_steps} observed steps, the {config.layout} "
                         f"layout needs {config.observed_steps}")
    if meta.future_steps not in (0, config.future_steps):
        raise SceneError(meta.source or meta.scenario_id,
                         f"scene has {meta.future_steps} future steps, the {config.layout} "
                         f"layout needs {config.future_steps} (or 0 for test)")
    frame = scene_frame(scene, config)
    selected = select_actors(scene, config)
    arrays = build_actor_arrays(scene, config, frame, selected)
    lane_arrays = build_lane_arrays(scene.map.lanes, config, frame)
    arrays.update(lane_arrays)
    if config.lane_graph:
        arrays.update(build_lane_graph(scene.map.lanes, lane_arrays, config))
    arrays["scene/origin"] = frame.origin.astype(np.float64)
    arrays["scene/rot"] = frame.rot.astype(np.float64)
    lane_ids = [scene.map.lanes[i].id for i in lane_arrays["lanes/lane_index"]]
    return SceneFeatures(
        meta={
            "dataset": meta.dataset,
            "split": meta.split,
            "scenario_id": meta.scenario_id,
            "city": meta.city,
            "source": meta.source,
            "layout": config.layout,
            "map_available": meta.map_available,
            "agent_ids": [scene.tracks.ids[i] for i in selected],
            "segment_lane_ids": lane_ids,
        },
        arrays=arrays,
    )
