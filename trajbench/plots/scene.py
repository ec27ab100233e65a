"""Scene plots: one scenario's map, tracks and ground truth with the K predicted trajectories of
one or more prediction stores side by side, all in the city frame (no transforms).

Each panel shows the drivable area (AV2 polygons, or AV1's raster sampled on the view window),
pedestrian crossings, lane boundaries (when the map has them) and centerlines, every track's
observed history (the focal agent in red), the ground-truth future of the plotted tracks (when
the split has futures) and one store's predictions: K trajectories per plotted track with
endpoint markers whose area grows with the mode's probability (normalised per track). The
panels share one square view window centred on the focal agent's last observed position.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.colors import ListedColormap
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from trajbench.adapter import DatasetAdapter, ScenarioNotFoundError
from trajbench.evaluation.ground_truth import category_mask, scene_ground_truth
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.metrics import displacement_metrics
from trajbench.plots._canvas import new_figure, save_png
from trajbench.scene import ObjectType, Scene, TrackCategory

#: smallest / largest automatic half width of the view window (m)
MIN_RADIUS, MAX_RADIUS, MARGIN = 30.0, 200.0, 10.0
#: panels per figure row
MAX_COLUMNS = 3
_STATIC = {ObjectType.STATIC, ObjectType.BACKGROUND, ObjectType.CONSTRUCTION,
           ObjectType.RIDERLESS_BICYCLE}
_COLORS = {"focal_hist": "#d62728", "scored_hist": "#1f77b4", "other_hist": "#7f8fa6",
           "truth": "#2ca02c", "focal_pred": "#ff7f0e", "pred": "#17becf"}


# --- data ----------------------------------------------------------------------------------


def load_scenario(adapter: DatasetAdapter, root: str | Path, split: str, scenario_id: str,
                  progress: bool = True) -> Scene:
    """The `Scene` of `scenario_id` in `split` under `root`: ``adapter.find`` then ``load``.

    Raises `ScenarioNotFoundError` (a ``KeyError``) naming the scenario, the dataset, the root
    and the split when no file holds it (or the file named after it holds another scenario), and
    `SceneError` when its file is unusable. `progress` is accepted for compatibility; the
    built-in adapters find the file by its name.
    """
    path = adapter.find(Path(root), split, scenario_id)
    scene = adapter.load(path, split)
    if scene.meta.scenario_id != scenario_id:
        raise ScenarioNotFoundError(f"scenario {scenario_id!r} not found in dataset "
                                    f"{adapter.name or type(adapter).__name__}: {path}, named "
                                    f"after it, holds scenario {scene.meta.scenario_id!r}")
    return scene


def oracle_store(scene: Scene, tracks: str = "scored") -> PredictionStore:
    """A K = 1 store holding the ground-truth future of `scene`'s tracks (``"focal"``,
    ``"scored"`` or ``"all"``; ``[R, 1, T_future, 2]`` city frame, probability 1), predictor
    ``"ground truth"``. Raises ``ValueError`` for a scene without future steps."""
    gt = scene_ground_truth(scene, tracks)
    meta = scene.meta
    future = np.where(gt.valid[..., None], gt.future, np.nan)
    return PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, future[:, None],
                           np.ones((len(gt), 1)), Provenance(meta.dataset, meta.split,
                                                             "ground truth"))


class _Panel:
    """One store's rows of the scene: ``trajs [R, K, T, 2]``, ``probs [R, K]``, scene track
    index per row, and the focal metrics (None without ground truth)."""

    def __init__(self, scene: Scene, store: PredictionStore, label: str, tracks: str) -> None:
        meta = scene.meta
        rows = np.flatnonzero(store.scenario_ids == meta.scenario_id)
        if len(rows) == 0:
            raise ScenarioNotFoundError(
                f"scenario {meta.scenario_id!r} is not in the prediction store of "
                f"{label!r} ({len(store.scenarios())} scenarios, e.g. "
                f"{store.scenarios()[:3].tolist()})")
        if meta.future_steps and store.num_steps != meta.future_steps:
            raise ValueError(f"store {label!r} predicts {store.num_steps} steps but scenario "
                             f"{meta.scenario_id} ({meta.source}) has {meta.future_steps} future "
                             f"steps")
        index = {tid: i for i, tid in enumerate(scene.tracks.ids)}
        unknown = [t for t in store.track_ids[rows] if t not in index]
        if unknown:
            raise ValueError(f"store {label!r}: scenario {meta.scenario_id} has no track(s) "
                             f"{unknown[:5]} ({meta.source})")
        rows = rows[category_mask(store.categories[rows], tracks)]
        self.label = label
        self.trajs = np.asarray(store.trajs[rows], dtype=np.float64)
        self.probs = np.asarray(store.probs[rows], dtype=np.float64)
        self.tracks = np.array([index[t] for t in store.track_ids[rows]], dtype=np.int64)
        self.metrics = _focal_metrics(scene, self)

    @property
    def num_modes(self) -> int:
        return self.trajs.shape[1]

    def focal_rows(self, focal: int) -> np.ndarray:
        return np.flatnonzero(self.tracks == focal)


def _focal_metrics(scene: Scene, panel: _Panel) -> dict[str, float] | None:
    """minADE / minFDE / brier-minFDE of the focal track at K (the metric core), or None."""
    meta = scene.meta
    rows = panel.focal_rows(scene.focal_index)
    if not meta.future_steps or len(rows) != 1:
        return None
    obs, f = meta.observed_steps, scene.focal_index
    try:
        out = displacement_metrics(
            torch.from_numpy(panel.trajs[rows]),
            torch.from_numpy(scene.tracks.positions[f:f + 1, obs:].astype(np.float64)),
            torch.from_numpy(panel.probs[rows]), k=panel.num_modes,
            valid=torch.from_numpy(scene.tracks.valid[f:f + 1, obs:]),
            renormalize=meta.dataset == "av1")
    except ValueError:  # e.g. probabilities above 1 under the AV2 convention
        return None
    return {name: float(v[0]) for name, v in out.items()}


# --- view window ---------------------------------------------------------------------------


def _window(scene: Scene, panels: Sequence[_Panel], selected: np.ndarray,
            radius: float | None) -> tuple[np.ndarray, float]:
    """Centre ``[2]`` (the focal agent's last observed position) and half width (m): fits the
    focal track, its predictions and the recent and future positions of the `selected` tracks
    (``[N]`` bool), within [`MIN_RADIUS`, `MAX_RADIUS`]."""
    t, f, obs = scene.tracks, scene.focal_index, scene.meta.observed_steps
    centre = t.positions[f, obs - 1].astype(np.float64)
    if radius is not None:
        if not radius > 0:
            raise ValueError(f"radius must be > 0, got {radius}")
        return centre, float(radius)
    pts = [t.positions[f][t.valid[f]]]
    for i in np.flatnonzero(selected):  # the other plotted tracks: observed and true future
        keep = t.valid[i].copy()
        keep[:obs] &= np.arange(obs) >= obs - 10  # only their recent history
        pts.append(t.positions[i][keep])
    for p in panels:
        pts.append(p.trajs[p.focal_rows(f)].reshape(-1, 2))
    allpts = np.concatenate(pts)
    allpts = allpts[np.all(np.isfinite(allpts), axis=1)]
    reach = float(np.abs(allpts - centre).max()) if len(allpts) else 0.0
    return centre, float(np.clip(reach + MARGIN, MIN_RADIUS, MAX_RADIUS))


def _raster_image(scene: Scene, centre: np.ndarray, half: float) -> np.ndarray | None:
    """AV1 drivable raster sampled on the window: ``[N, N]`` bool, row 0 at the bottom."""
    raster = scene.map.raster
    if raster is None:
        return None
    n = int(min(600, max(100, 2 * half / 0.5)))
    step = 2 * half / n
    xs = centre[0] - half + step * (np.arange(n) + 0.5)
    ys = centre[1] - half + step * (np.arange(n) + 0.5)
    gx, gy = np.meshgrid(xs, ys)
    return raster.is_drivable(np.stack([gx.ravel(), gy.ravel()], axis=1)).reshape(n, n)


# --- drawing -------------------------------------------------------------------------------


def _draw_map(ax, scene: Scene, centre: np.ndarray, half: float, image: np.ndarray | None
              ) -> None:
    m = scene.map
    extent = (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)
    if image is not None:
        ax.imshow(image, origin="lower", extent=extent, cmap=ListedColormap(["white", "#e9e9e9"]),
                  vmin=0, vmax=1, interpolation="nearest", zorder=0)
    if m.drivable_areas:
        ax.add_collection(PatchCollection(
            [Polygon(a.polygon[:, :2], closed=True) for a in m.drivable_areas],
            facecolor="#e9e9e9", edgecolor="#cfcfcf", linewidth=0.5, zorder=0))
    if m.crossings:
        ax.add_collection(PatchCollection(
            [Polygon(np.concatenate([c.edge1[:, :2], c.edge2[::-1, :2]]), closed=True)
             for c in m.crossings],
            facecolor="#d9d2e9", edgecolor="none", alpha=0.7, zorder=1))
    bounds = [b[:, :2] for lane in m.lanes for b in (lane.left_boundary, lane.right_boundary)
              if b is not None]
    if bounds:
        ax.add_collection(LineCollection(bounds, colors="#8c8c8c", linewidths=0.7, zorder=2))
    centres = [lane.centerline[:, :2] for lane in m.lanes]
    if centres:
        ax.add_collection(LineCollection(
            centres, colors="#b5b5b5" if bounds else "#9a9a9a", linewidths=0.6,
            linestyles=(0, (4, 3)), zorder=2))


def _masked(points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.where(valid[:, None], points, np.nan)


def _draw_tracks(ax, scene: Scene, selected: np.ndarray) -> None:
    t, obs, f = scene.tracks, scene.meta.observed_steps, scene.focal_index
    has_future = scene.meta.future_steps > 0
    for i in range(len(t)):
        hist_valid = t.valid[i, :obs]
        if not hist_valid.any():
            continue
        last = t.positions[i, np.flatnonzero(hist_valid)[-1]]
        cat = int(t.categories[i])
        if i == f:
            color, lw, z = _COLORS["focal_hist"], 2.2, 7
        elif cat == TrackCategory.SCORED:
            color, lw, z = _COLORS["scored_hist"], 1.4, 4
        else:
            color, lw, z = _COLORS["other_hist"], 0.9, 3
        if t.object_types[i] in _STATIC and i != f:
            ax.plot(*last, marker="s", ms=2.5, color="#a0a0a0", zorder=3)
            continue
        ax.plot(*_masked(t.positions[i, :obs], hist_valid).T, color=color, lw=lw, zorder=z,
                solid_capstyle="round")
        ax.plot(*last, marker="o", ms=5 if i == f else 3, color=color, zorder=z,
                markeredgecolor="black" if i == f else "none", markeredgewidth=0.6)
        if has_future and selected[i]:
            fut = _masked(t.positions[i, obs - 1:], t.valid[i, obs - 1:])
            ax.plot(*fut.T, color=_COLORS["truth"], lw=2.0 if i == f else 1.2, ls="--",
                    zorder=z + 0.5)


def _draw_predictions(ax, panel: _Panel, focal: int) -> None:
    for r in range(len(panel.trajs)):
        is_focal = panel.tracks[r] == focal
        color = _COLORS["focal_pred"] if is_focal else _COLORS["pred"]
        p = panel.probs[r]
        share = p / p.sum() if p.sum() > 0 else np.full(len(p), 1.0 / len(p))
        ends = []
        for k in range(panel.num_modes):
            traj = panel.trajs[r, k]
            ok = np.all(np.isfinite(traj), axis=1)
            if not ok.any():
                continue
            ax.plot(*_masked(traj, ok).T, color=color, lw=1.3 if is_focal else 0.8,
                    alpha=0.85 if is_focal else 0.6, zorder=6 if is_focal else 5)
            ends.append((*traj[np.flatnonzero(ok)[-1]], share[k]))
        if ends:
            e = np.asarray(ends)
            ax.scatter(e[:, 0], e[:, 1], s=(12 if is_focal else 6) + 220 * e[:, 2],
                       color=color, edgecolors="black", linewidths=0.5, alpha=0.9,
                       zorder=6.5 if is_focal else 5.5)


def _legend(fig, has_future: bool, has_others: bool, cols: int) -> None:
    handles = [Line2D([], [], color=_COLORS["focal_hist"], lw=2.2, label="focal history"),
               Line2D([], [], color=_COLORS["scored_hist"], lw=1.4, label="scored history"),
               Line2D([], [], color=_COLORS["other_hist"], lw=0.9, label="other history")]
    if has_future:
        handles.append(Line2D([], [], color=_COLORS["truth"], lw=1.5, ls="--",
                              label="ground truth"))
    handles.append(Line2D([], [], color=_COLORS["focal_pred"], lw=1.3, marker="o", ms=5,
                          markeredgecolor="black", label="focal prediction (size: prob.)"))
    if has_others:
        handles.append(Line2D([], [], color=_COLORS["pred"], lw=0.8, marker="o", ms=3,
                              markeredgecolor="black", label="other prediction"))
    fig.legend(handles=handles, fontsize=7, loc="lower center", frameon=False,
               ncol=min(len(handles), 3 * cols))


def _title(panel: _Panel) -> str:
    if panel.metrics is None:
        return f"{panel.label} (K={panel.num_modes})"
    k = panel.num_modes
    m = panel.metrics
    return (f"{panel.label} (K={k})\nfocal minADE {m['min_ade']:.2f} m, "
            f"minFDE {m['min_fde']:.2f} m, brier-minFDE {m['brier_min_fde']:.2f}")


def plot_scene(
    scene: Scene,
    stores: Sequence[PredictionStore],
    out: str | Path,
    labels: Sequence[str] | None = None,
    tracks: str = "scored",
    radius: float | None = None,
    dpi: int = 120,
) -> Path:
    """One panel per store (side by side, shared window) of `scene` with its predictions.

    Args:
        stores: prediction stores (city frame) holding `scene`'s scenario.
        labels: panel titles (default: each store's ``provenance.predictor``).
        tracks: whose predictions and ground truth are drawn: ``"focal"``, ``"scored"`` (FOCAL
            and SCORED) or ``"all"`` tracks; every track's history is drawn.
        radius: half width of the view window (m); default: fits the focal agent's history,
            future and predictions (30-200 m).

    Raises `ScenarioNotFoundError` (a ``KeyError``) when a store lacks the scenario and
    ``ValueError`` when a store's horizon or track ids do not fit the scene (both naming the
    store and the scenario).
    """
    if not stores:
        raise ValueError("plot_scene needs at least one prediction store")
    names = list(labels) if labels is not None else [s.provenance.predictor for s in stores]
    if len(names) != len(stores):
        raise ValueError(f"{len(names)} labels for {len(stores)} stores")
    panels = [_Panel(scene, s, name, tracks) for s, name in zip(stores, names, strict=True)]
    selected = category_mask(scene.tracks.categories, tracks)
    centre, half = _window(scene, panels, selected, radius)
    image = _raster_image(scene, centre, half)
    cols = min(len(panels), MAX_COLUMNS)
    rows = math.ceil(len(panels) / cols)
    fig = new_figure(5.0 * cols, 5.3 * rows + (0.8 if cols == 1 else 0.5), dpi)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False).ravel())
    for i, ax in enumerate(axes):
        if i >= len(panels):
            ax.set_axis_off()
            continue
        _draw_map(ax, scene, centre, half, image)
        _draw_tracks(ax, scene, selected)
        _draw_predictions(ax, panels[i], scene.focal_index)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_aspect("equal")
        ax.set_title(_title(panels[i]), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("x (m, city frame)", fontsize=7)
        if i % cols == 0:
            ax.set_ylabel("y (m, city frame)", fontsize=7)
    meta = scene.meta
    sep = "\n" if cols == 1 else " "
    fig.suptitle(f"{meta.dataset} {meta.split} scenario{sep}{meta.scenario_id} ({meta.city})",
                 fontsize=10)
    others = any((p.tracks != scene.focal_index).any() for p in panels)
    _legend(fig, scene.meta.future_steps > 0, others, cols)
    fig.tight_layout(rect=(0, (0.75 if cols == 1 else 0.45) / fig.get_figheight(), 1, 1))
    return save_png(fig, out)
