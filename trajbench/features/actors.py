"""Actor selection and actor tensors (sections 1.1, 1.2 and 1.5; AV2 scene-centric: Appendix C).

`actor_primitives` computes the compact arrays the cache stores; `assemble_actors` turns them into
the reference tensors (float32 unless noted; ``A`` kept actors, ``T_h`` history steps after
cropping, ``T_o``/``T_f`` observed/future steps):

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
from scipy.spatial import cKDTree

from trajbench.features.config import FeatureConfig
from trajbench.features.frames import (
    SceneFrame,
    agent_frames,
    displacement_heading,
    nearest_neighbour_pad,
    rotate_vectors,
    to_agent_frames,
)
from trajbench.geometry import rotation_matrix, to_frame, wrap_angle
from trajbench.scene import ObjectType, Scene, SceneError, TrackCategory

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

    AV1 (section 1.1): AGENT, AV, then the others by track id, dropping any not observed at the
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
        rest.sort(key=lambda i: rank.get(TrackCategory(int(cats[i])), 3))
    else:  # the reference walks np.unique(TRACK_ID): sorted track ids
        rest.sort(key=lambda i: tracks.ids[i])
    order = np.array(head + rest, dtype=np.int64)
    keep = tracks.valid[order, t_o].copy()
    keep[: len(head)] = True
    if config.actor_radius is not None:
        dist = np.linalg.norm(tracks.positions[order, t_o] - tracks.positions[focal, t_o], axis=-1)
        keep &= (dist <= config.actor_radius) | (np.arange(len(order)) < len(head))
    if config.far_from_map is not None and scene.map.lanes:
        droppable = np.isin(cats[order], (TrackCategory.UNSCORED, TrackCategory.FRAGMENT))
        droppable[: len(head)] = False
        cand = np.flatnonzero(droppable & keep)
        if len(cand):
            keep[cand] &= ~_far_from_map(scene, order[cand], config.far_from_map,
                                         config.observed_steps)
    return order[keep]


def _far_from_map(scene: Scene, order: np.ndarray, threshold: float, first: int) -> np.ndarray:
    """Bool per ordered track: its first `first` valid states are all > threshold from the map.

    Nearest lane-centerline point by a KD-tree (memory linear in tracks and map points).
    """
    tracks = scene.tracks
    map_pts = np.concatenate([lane.centerline for lane in scene.map.lanes])  # [M, 2]
    valid = tracks.valid[order]
    use = valid & (np.cumsum(valid, axis=1) <= first)  # the first `first` stored states
    rows, steps = np.nonzero(use)
    dist, _ = cKDTree(map_pts).query(tracks.positions[order][rows, steps], k=1)
    nearest = np.full(len(order), np.inf)
    np.minimum.at(nearest, rows, dist)
    return nearest > threshold


def actor_primitives(
    scene: Scene, config: FeatureConfig, frame: SceneFrame, selected: np.ndarray
) -> dict[str, np.ndarray]:
    """The compact per-actor arrays the cache stores (nearest-neighbour padded).

    ``agents/local [A, T, 2]`` (agent-local positions, so that the model inputs keep float32
    precision), ``agents/ctrs [A, 2]`` and ``agents/theta [A]`` (local frames in the scene
    frame), ``agents/valid [A, T]``, ``agents/category``, ``agents/type``, ``agents/is_av`` and,
    for the AV2 layout when the scene has them, ``agents/heading [A, T]`` (agent-local) and
    ``agents/velocity [A, T_o, 2]`` (agent-local, zero padded). `assemble_actors` turns them into
    the reference tensors.
    """
    tracks = scene.tracks
    t_obs, t_o = config.observed_steps, config.observed_steps - 1
    valid = tracks.valid[selected]
    pos_sc = to_frame(nearest_neighbour_pad(tracks.positions[selected], valid), frame.origin,
                      frame.rot)  # [A, T, 2]
    headings = tracks.headings if config.layout == "av2" else None
    if headings is not None:
        head_sc = nearest_neighbour_pad(headings[selected], valid) - frame.theta
        thetas = head_sc[:, t_o]
    else:
        thetas = displacement_heading(pos_sc, t_o)
    ctrs, _, rots = agent_frames(pos_sc, thetas, t_o)
    out: dict[str, np.ndarray] = {}
    if headings is not None:
        if tracks.velocities is None:
            raise SceneError(scene.meta.source or scene.meta.scenario_id,
                             "the tracks have headings but no velocities")
        vel = np.where(valid[:, :t_obs, None], tracks.velocities[selected, :t_obs], 0.0)
        out["agents/heading"] = (head_sc - thetas[:, None]).astype(np.float32)
        out["agents/velocity"] = rotate_vectors(vel @ frame.rot, rots).astype(np.float32)
    av = av_index(scene)
    out.update({
        "agents/local": to_agent_frames(pos_sc, ctrs, rots).astype(np.float32),
        "agents/ctrs": ctrs.astype(np.float32),
        "agents/theta": thetas.astype(np.float32),
        "agents/valid": valid,
        "agents/category": tracks.categories[selected].astype(np.int8),
        "agents/type": np.array([TYPE_INDEX[tracks.object_types[i]] for i in selected],
                                dtype=np.int8),
        "agents/is_av": selected == (av if av is not None else -1),
    })
    return out


def _scene_frame(
    arrays: dict[str, np.ndarray],
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Scene-frame positions ``[A, T, 2]``, headings ``[A, T]`` and velocities ``[A, T_o, 2]``
    from local primitives (both None without ``agents/heading``)."""
    theta = arrays["agents/theta"].astype(np.float64)
    rots = rotation_matrix(theta)
    rots_t = np.swapaxes(rots, -1, -2)
    pos = rotate_vectors(arrays["agents/local"].astype(np.float64), rots_t)
    pos += arrays["agents/ctrs"].astype(np.float64)[:, None]
    if "agents/heading" not in arrays:
        return pos, None, None
    heading = arrays["agents/heading"].astype(np.float64) + theta[:, None]
    velocity = rotate_vectors(arrays["agents/velocity"].astype(np.float64), rots_t)
    return pos, heading, velocity


def _channels(xy, heading, velocity, type_bits, flag):
    """AV2 per-step layout: xy (2), cos/sin heading (2), velocity (2), 7 type bits, flag."""
    return np.concatenate([xy, np.cos(heading)[..., None], np.sin(heading)[..., None], velocity,
                           type_bits, flag[..., None]], axis=-1)


def assemble_actors(
    ac: dict[str, np.ndarray], sc: dict[str, np.ndarray], config: FeatureConfig
) -> dict[str, np.ndarray]:
    """Reference ``agents/*`` tensors (module table) from `actor_primitives`.

    `ac` feeds everything agent-centric (local frames, targets, centres); `sc` feeds the
    scene-centric inputs and targets. They are the same dict except under the reference
    mirror, which leaves the scene-centric side unmirrored.
    """
    t_obs, crop = config.observed_steps, config.crop_steps
    pos_local = ac["agents/local"].astype(np.float64)
    valid = ac["agents/valid"]
    thetas = ac["agents/theta"].astype(np.float64)
    vecs = np.stack([np.cos(thetas), np.sin(thetas)], axis=-1)
    flag = valid.astype(np.float64)
    types = ac["agents/type"]
    sc_pos, sc_head, sc_vel = _scene_frame(sc)
    out: dict[str, np.ndarray] = {
        "agents/past": pos_local[:, :t_obs],
        "agents/past_mask": valid[:, :t_obs],
        "agents/future": pos_local[:, t_obs:],
        "agents/future_sc": sc_pos[:, t_obs:],
        "agents/future_mask": valid[:, t_obs:],
        "agents/ctrs": ac["agents/ctrs"],
        "agents/vecs": vecs,
        "agents/category": ac["agents/category"],
        "agents/type": types,
        "agents/is_av": ac["agents/is_av"],
        "agents/yaw_loss_mask": np.isin(types, YAW_TYPES),
    }
    if config.layout == "av1":
        local = np.concatenate([pos_local[:, :t_obs], flag[:, :t_obs, None]], axis=-1)
        scene_c = np.concatenate([sc_pos[:, :t_obs], flag[:, :t_obs, None]], axis=-1)
    else:
        type_bits = np.eye(NUM_TYPES)[types][:, None] * flag[:, :t_obs, None]
        if "agents/heading" in ac:
            if sc_head is None or sc_vel is None:
                raise ValueError("agent-centric primitives have headings, scene-centric not")
            head_local = ac["agents/heading"].astype(np.float64)
            vel_local = ac["agents/velocity"].astype(np.float64)
            out["agents/future_heading"] = wrap_angle(head_local[:, t_obs:])
        else:  # no headings in the data (e.g. AV1 scenes in the AV2 layout): zeros
            head_local = sc_head = np.zeros(valid.shape)
            vel_local = sc_vel = np.zeros((len(valid), t_obs, 2))
        disp = np.zeros_like(pos_local[:, :t_obs])
        disp[:, 1:] = pos_local[:, 1:t_obs] - pos_local[:, : t_obs - 1]
        local = _channels(disp, head_local[:, :t_obs], vel_local, type_bits, flag[:, :t_obs])
        scene_c = _channels(sc_pos[:, :t_obs], sc_head[:, :t_obs], sc_vel, type_bits,
                            flag[:, :t_obs])
    out["agents/history"] = np.ascontiguousarray(local[:, crop:].transpose(0, 2, 1))
    out["agents/history_sc"] = np.ascontiguousarray(scene_c[:, crop:].transpose(0, 2, 1))
    return {k: (v.astype(np.float32) if v.dtype.kind == "f" else v) for k, v in out.items()}
