"""`Scene` (city frame) → `SceneFeatures`: every array the reference models consume, for one scene.

Two stages. `build_primitives` computes the compact scene-frame arrays that the cache stores
(padded tracks, local-frame angles, lane samples and attributes, lane graph); `assemble` turns
them into the reference tensors (``agents/*`` of `trajbench.features.actors`, ``lanes/*`` of
`trajbench.features.lanes`), cheaply, at load time and after augmentation, so the cache holds
about a quarter of the bytes of the assembled tensors. `build_features` does both. Both stages
carry ``lane_graph/*`` (`trajbench.features.lane_graph`) and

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

from trajbench.features.actors import (
    actor_primitives,
    assemble_actors,
    scene_frame,
    select_actors,
)
from trajbench.features.config import FeatureConfig
from trajbench.features.lane_graph import build_lane_graph, dilate
from trajbench.features.lanes import assemble_lanes, lane_primitives
from trajbench.scene import Scene, SceneError


@dataclass
class SceneFeatures:
    """One scene's feature arrays (numpy) and string metadata."""

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_agents(self) -> int:
        return len(self.arrays["agents/ctrs"])


def assemble(
    ac: dict[str, np.ndarray], config: FeatureConfig, sc: dict[str, np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """Reference tensors from primitives; `sc` (default `ac`) feeds the scene-centric inputs."""
    sc = ac if sc is None else sc
    out = assemble_actors(ac, sc, config)
    out.update(assemble_lanes(ac, sc, config))
    out.update({k: v for k, v in ac.items() if k.startswith("scene/")})
    if "lane_graph/suc" in ac:
        num_nodes = len(ac["lanes/lane_index"]) * config.nodes_per_segment
        out.update(dilate(ac["lane_graph/suc"], num_nodes, config.lane_graph_scales))
        out["lane_graph/left"] = ac["lane_graph/left"]
        out["lane_graph/right"] = ac["lane_graph/right"]
    return out


def build_features(scene: Scene, config: FeatureConfig | None = None) -> SceneFeatures:
    """Every reference tensor of `scene` in the layout of `config` (default: dataset preset)."""
    prims = build_primitives(scene, config)
    config = config or FeatureConfig.for_dataset(scene.meta.dataset)
    return SceneFeatures(meta=prims.meta, arrays=assemble(prims.arrays, config))


def build_primitives(scene: Scene, config: FeatureConfig | None = None) -> SceneFeatures:
    """The compact arrays of `scene` that the cache stores (see `assemble`).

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
    arrays = actor_primitives(scene, config, frame, selected)
    lane_arrays = lane_primitives(scene.map.lanes, config, frame)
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
