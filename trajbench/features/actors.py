"""Actor selection and actor tensors (sections 1.1, 1.2 and 1.5; AV2 scene-centric: Appendix C).

Output arrays (float32 unless noted; ``A`` kept actors, ``T_h`` history steps after cropping,
``T_o``/``T_f`` observed/future steps):

===========================  ======================  =============================================
key                          shape                   content / frame
===========================  ======================  =============================================
``agents/history``           ``[A, C, T_h]``         AV1: x, y, flag (agent-local positions);
                                                     AV2: dx, dy, cos h, sin h, vx, vy, 7 type
                                                     bits, flag (agent-local)
``agents/history_sc``        ``[A, C, T_h]``         AV1: x, y, flag; AV2: x, y, cos h, sin h, vx,
                                                     vy, 7 type bits, flag (scene frame)
``agents/past``              ``[A, T_o, 2]``         padded positions, agent-local
``agents/past_mask``         ``[A, T_o]`` bool       observed steps
``agents/future``            ``[A, T_f, 2]``         targets, agent-local
``agents/future_sc``         ``[A, T_f, 2]``         targets, scene frame
``agents/future_mask``       ``[A, T_f]`` bool       real future observations
``agents/future_heading``    ``[A, T_f]``            AV2 only: agent-local heading (rad)
``agents/ctrs``/``vecs``     ``[A, 2]``              local-frame origin and (cos, sin), scene frame
``agents/category``          ``[A]`` int8            `TrackCategory`
``agents/type``              ``[A]`` int8            7-way type index (0 vehicle ... 6 static-like)
``agents/is_av``             ``[A]`` bool            the ego vehicle
``agents/yaw_loss_mask``     ``[A]`` bool            type in {vehicle, motorcyclist, cyclist, bus}
===========================  ======================  =============================================
"""

from __future__ import annotations

import numpy as np

from trajbench.features.config import FeatureConfig
from trajbench.features.frames import (
    SceneFrame,
    agent_frames,
    displacement_heading,
    nearest_neighbour_pad,
    rotate_vectors,
    to_agent_frames,
)
from trajbench.geometry import to_frame, wrap_angle
from trajbench.scene import ObjectType, Scene, TrackCategory

#: SIMPL's 7-way object-type classes.
TYPE_INDEX = {
    ObjectType.VEHICLE: 0,
    ObjectType.PEDESTRIAN: 1,
    ObjectType.MOTORCYCLIST: 2,
    ObjectType.CYCLIST: 3,
    ObjectType.BUS: 4,
    ObjectType.UNKNOWN: 5,
    ObjectType.STATIC: 6,
    ObjectType.BACKGROUND: 6,
    ObjectType.CONSTRUCTION: 6,
    ObjectType.RIDERLESS_BICYCLE: 6,
}
NUM_TYPES = 7
YAW_TYPES = (0, 2, 3, 4)


def av_index(scene: Scene) -> int | None:
    """Index of the ego track (AV2 id "AV"; AV1 role "AV"), or None."""
    tracks = scene.tracks
    if tracks.roles is not None and "AV" in tracks.roles:
        return tracks.roles.index("AV")
    return tracks.ids.index("AV") if "AV" in tracks.ids else None


def scene_frame(scene: Scene, config: FeatureConfig) -> SceneFrame:
    """The scene frame of section 1.1 (AV1: displacement heading) or 1.5 (AV2: data heading)."""
    t_o = config.observed_steps - 1
    focal = scene.focal_index
    pos = scene.tracks.positions[focal]
    origin = pos[t_o].copy()
    if config.layout == "av1" or scene.tracks.headings is None:
        d = pos[t_o] - pos[0]
        theta = float(np.arctan2(d[1], d[0]))
    else:
        theta = float(scene.tracks.headings[focal, t_o])
    return SceneFrame(origin=origin, theta=theta)


def select_actors(scene: Scene, config: FeatureConfig) -> np.ndarray:
    """Track indices of the kept actors, in the reference order.

    AV1 (section 1.1): AGENT, AV, then the others in file order, dropping any not observed at the
    last observed step or farther than ``actor_radius`` from the AGENT there. AV2 (section 1.5):
    focal, AV, scored, unscored, fragments; drop tracks not observed at the last observed step,
    and unscored/fragment tracks whose first 50 states are all farther than ``far_from_map`` from
    every lane-centerline point (skipped when the scene has no lanes).
    """
    tracks, t_o = scene.tracks, config.observed_steps - 1
    focal, av = scene.focal_index, av_index(scene)
    cats = tracks.categories
    head = [focal] + ([av] if av is not None and av != focal else [])
    rest = [i for i in range(len(tracks)) if i not in head]
    if config.layout == "av2":
        rank = {TrackCategory.SCORED: 0, TrackCategory.UNSCORED: 1, TrackCategory.FRAGMENT: 2}
        rest.sort(key=lambda i: rank.get(TrackCategory(cats[i]), 3))
    order = np.array(head + rest, dtype=np.int64)
    keep = tracks.valid[order, t_o].copy()
    keep[: len(head)] = True
    if config.actor_radius is not None:
        dist = np.linalg.norm(tracks.positions[order, t_o] - tracks.positions[focal, t_o], axis=-1)
        keep &= (dist <= config.actor_radius) | (np.arange(len(order)) < len(head))
    if config.far_from_map is not None and scene.map.lanes:
        far = _far_from_map(scene, order, config.far_from_map, config.observed_steps)
        droppable = np.isin(cats[order], (TrackCategory.UNSCORED, TrackCategory.FRAGMENT))
        droppable[: len(head)] = False
        keep &= ~(far & droppable)
    return order[keep]


def _far_from_map(scene: Scene, order: np.ndarray, threshold: float, first: int) -> np.ndarray:
    """Bool per ordered track: its first `first` valid states are all > threshold from the map."""
    tracks = scene.tracks
    map_pts = np.concatenate([lane.centerline for lane in scene.map.lanes])  # [M, 2]
    valid = tracks.valid[order]
    rank = np.cumsum(valid, axis=1)  # 1-based rank of each valid state
    use = valid & (rank <= first)
    pts = tracks.positions[order]  # [N, T, 2]
    # squared distance of every used point to its nearest map point, in chunks of tracks
    near = np.full(valid.shape, np.inf)
    idx = np.argwhere(use)
    if len(idx):
        p = pts[idx[:, 0], idx[:, 1]]
        d2 = (p * p).sum(-1)[:, None] - 2 * p @ map_pts.T + (map_pts * map_pts).sum(-1)[None]
        near[idx[:, 0], idx[:, 1]] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return near.min(axis=1) > threshold


def build_actor_arrays(
    scene: Scene, config: FeatureConfig, frame: SceneFrame, selected: np.ndarray
) -> dict[str, np.ndarray]:
    """All ``agents/*`` arrays for the kept actors (see the module table)."""
    tracks = scene.tracks
    t_obs, t_o, crop = config.observed_steps, config.observed_steps - 1, config.crop_steps
    valid = tracks.valid[selected]
    pos_sc = to_frame(nearest_neighbour_pad(tracks.positions[selected], valid), frame.origin,
                      frame.rot)  # [A, T, 2]
    has_heading = config.layout == "av2" and tracks.headings is not None
    if has_heading:
        head_sc = nearest_neighbour_pad(tracks.headings[selected], valid) - frame.theta
        thetas = head_sc[:, t_o]
    else:
        thetas = displacement_heading(pos_sc, t_o)
    ctrs, vecs, rots = agent_frames(pos_sc, thetas, t_o)
    pos_local = to_agent_frames(pos_sc, ctrs, rots)
    flag = valid.astype(np.float32)

    types = np.array([TYPE_INDEX[tracks.object_types[i]] for i in selected], dtype=np.int8)
    av = av_index(scene)
    out: dict[str, np.ndarray] = {
        "agents/past": pos_local[:, :t_obs],
        "agents/past_mask": valid[:, :t_obs],
        "agents/future": pos_local[:, t_obs:],
        "agents/future_sc": pos_sc[:, t_obs:],
        "agents/future_mask": valid[:, t_obs:],
        "agents/ctrs": ctrs,
        "agents/vecs": vecs,
        "agents/category": tracks.categories[selected].astype(np.int8),
        "agents/type": types,
        "agents/is_av": selected == (av if av is not None else -1),
        "agents/yaw_loss_mask": np.isin(types, YAW_TYPES),
    }
    if config.layout == "av1":
        local = np.concatenate([pos_local[:, :t_obs], flag[:, :t_obs, None]], axis=-1)
        scene_c = np.concatenate([pos_sc[:, :t_obs], flag[:, :t_obs, None]], axis=-1)
    else:
        if has_heading:
            vel = np.where(valid[..., None], tracks.velocities[selected], 0.0)
            vel_sc = vel @ frame.rot
            head_local = head_sc - thetas[:, None]
        else:  # a scene without headings in the AV2 layout: derive nothing, leave zeros
            vel_sc = np.zeros_like(pos_sc)
            head_sc = np.zeros(valid.shape)
            head_local = head_sc
        vel_local = rotate_vectors(vel_sc, rots)
        type_bits = np.eye(NUM_TYPES, dtype=np.float32)[types][:, None] * flag[..., None]
        disp = np.zeros_like(pos_local[:, :t_obs])
        disp[:, 1:] = pos_local[:, 1:t_obs] - pos_local[:, : t_obs - 1]

        def layout(xy, heading, velocity):
            return np.concatenate(
                [xy, np.cos(heading)[..., None], np.sin(heading)[..., None], velocity,
                 type_bits[:, :t_obs], flag[:, :t_obs, None]], axis=-1)

        local = layout(disp, head_local[:, :t_obs], vel_local[:, :t_obs])
        scene_c = layout(pos_sc[:, :t_obs], head_sc[:, :t_obs], vel_sc[:, :t_obs])
        if has_heading:
            out["agents/future_heading"] = wrap_angle(head_local[:, t_obs:])
    out["agents/history"] = np.ascontiguousarray(local[:, crop:].transpose(0, 2, 1))
    out["agents/history_sc"] = np.ascontiguousarray(scene_c[:, crop:].transpose(0, 2, 1))
    return {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in out.items()}
