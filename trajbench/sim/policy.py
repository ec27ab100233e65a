"""Closed-loop policies: log replay (the environment check) and predict-and-commit.

A policy is called with the environment and returns one action per live agent (each agent's
local frame, `ClosedLoopEnv.city_to_action`); `reset` is called after every env reset.

`PredictAndCommitPolicy` wraps any predictor (`trajbench.forecast.Predictor`): every ``replan``
time steps it turns the simulated history into a `Scene` (`simulated_scene`), builds the features
of that scene (`trajbench.features.builder.build_features`), runs **one** forward for all agents
of the scene, converts the forecast to the city frame (`trajbench.forecast.forecast_to_city`),
takes each agent's most probable mode and commits its first ``replan`` positions.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import torch

from trajbench.data.batch import collate_scenes
from trajbench.features.builder import build_features
from trajbench.features.config import FeatureConfig
from trajbench.forecast import Predictor, forecast_to_city
from trajbench.scene import Scene, SceneMetadata, TrackCategory, Tracks
from trajbench.sim.env import ClosedLoopEnv


class Policy(Protocol):
    def reset(self, env: ClosedLoopEnv) -> None: ...

    def __call__(self, env: ClosedLoopEnv) -> dict[str, np.ndarray]: ...


def simulated_scene(env: ClosedLoopEnv) -> Scene:
    """The simulated state as a test-split `Scene` (city frame) whose last observed step is now.

    The window is the dataset's observation length ending at ``env.t``: agents carry their
    simulated positions (headings from `step_heading`, velocities by finite differences where
    the dataset has velocities), background tracks their log; tracks absent from the whole window
    are dropped, and scored tracks that are not agents become unscored.
    """
    scene, t = env.scene, env.t
    obs = scene.meta.observed_steps
    window = slice(t - obs + 1, t + 1)
    tr = scene.tracks
    valid = env.valid[:, window]
    keep = np.flatnonzero(valid.any(axis=1))
    positions = np.where(valid[..., None], env.positions[:, window], 0.0)
    headings = velocities = None
    if tr.headings is not None:
        headings = np.where(valid, env.headings[:, window], 0.0)[keep]
    if tr.velocities is not None:
        vel = tr.velocities.astype(np.float64).copy()
        idx, start = env.controlled, env.start
        dt = np.diff(scene.timestamps)
        if t > start:
            steps = np.arange(start + 1, t + 1)
            vel[idx[:, None], steps] = (env.positions[idx][:, steps] - env.positions[idx][
                :, steps - 1]) / dt[steps - 1][None, :, None]
        velocities = np.where(valid[..., None], vel[:, window], 0.0)[keep]
    cats = tr.categories.copy()
    agent = np.zeros(len(tr), dtype=bool)
    agent[env.controlled] = True
    cats[~agent & (cats >= TrackCategory.SCORED)] = TrackCategory.UNSCORED
    tracks = Tracks(
        ids=tuple(tr.ids[i] for i in keep),
        object_types=tuple(tr.object_types[i] for i in keep),
        categories=cats[keep],
        positions=positions[keep],
        valid=valid[keep],
        headings=headings,
        velocities=velocities,
        roles=None if tr.roles is None else tuple(tr.roles[i] for i in keep),
    )
    m = scene.meta
    meta = SceneMetadata(m.dataset, m.split, m.scenario_id, m.city, obs, 0, m.map_available,
                         m.source)
    return Scene(meta=meta, tracks=tracks, map=scene.map, timestamps=scene.timestamps[window])


class LogReplayPolicy:
    """Every agent follows its logged future exactly: the check that the environment is right."""

    def reset(self, env: ClosedLoopEnv) -> None:
        return None

    def __call__(self, env: ClosedLoopEnv) -> dict[str, np.ndarray]:
        s, t, last = env.config.action_steps, env.t, env.num_steps - 1
        steps = np.minimum(np.arange(t + 1, t + 1 + s), last)
        log = env.scene.tracks.positions
        return {a: env.city_to_action(a, log[env.controlled[env.agent_index[a]], steps])
                for a in env.agents}


class PredictAndCommitPolicy:
    """Forecast every `replan` steps from the simulated history, commit the top mode's start.

    Args:
        model: any predictor (evaluation mode is set here).
        replan: time steps committed per forecast (N, default 10); a multiple of the env's
            ``action_steps``, at most the predictor's horizon.
        device: where the forward runs: a `torch.device`, or a ``--device`` name (``auto``,
            ``cpu``, ``cuda``, ``cuda:N``; `trajbench.engine.distributed.pick_device`).
        feature_config: the feature layout (default: the dataset preset of the scene).

    ``forwards`` counts the model calls and ``fallbacks`` the agents the features dropped (they
    continue at constant velocity until the next forecast).
    """

    def __init__(self, model: Predictor, replan: int = 10, device: str | torch.device = "cpu",
                 feature_config: FeatureConfig | None = None) -> None:
        if replan < 1:
            raise ValueError(f"replan must be >= 1, got {replan}")
        if not isinstance(device, torch.device):
            from trajbench.engine.distributed import env_world, pick_device

            device = pick_device(device, env_world()[2])
        self.model = model.eval().to(device)
        self.replan = replan
        self.device = device
        self.feature_config = feature_config
        self.forwards = 0
        self.fallbacks = 0
        self._plan: dict[str, np.ndarray] = {}
        self._plan_start = -1

    def reset(self, env: ClosedLoopEnv) -> None:
        s = env.config.action_steps
        if self.replan % s:
            raise ValueError(f"replan ({self.replan}) must be a multiple of the env's "
                             f"action_steps ({s})")
        layout = getattr(self.model, "layout", None)
        data = "av1" if env.scene.meta.dataset == "av1" else "av2"
        if layout is not None and layout != data:
            raise ValueError(f"{env.scene.meta.source or env.scene.meta.scenario_id}: the "
                             f"predictor needs {layout} data, the scene is {data}")
        self._plan, self._plan_start = {}, -1

    def __call__(self, env: ClosedLoopEnv) -> dict[str, np.ndarray]:
        if self._plan_start < 0 or env.t - self._plan_start >= self.replan:
            self._forecast(env)
        s = env.config.action_steps
        k = env.t - self._plan_start
        return {a: env.city_to_action(a, self._plan[a][k: k + s]) for a in env.agents}

    def _forecast(self, env: ClosedLoopEnv) -> None:
        scene = simulated_scene(env)
        config = self.feature_config or FeatureConfig.for_dataset(scene.meta.dataset)
        features = build_features(scene, config)
        batch = collate_scenes([({**features.meta, "mirrored": False}, features.arrays)])
        with torch.no_grad():
            batch = batch.to(self.device)
            forecast = self.model(batch)
            city_t = forecast_to_city(forecast, batch)[0].double()  # [A, K, T, 2]
            a, k, t = city_t.shape[:3]
            both = torch.cat([city_t.reshape(a, k, 2 * t), forecast.probs[0].detach().double()
                              .reshape(a, k, 1)], dim=-1).cpu().numpy()  # one copy
            city, probs = both[..., :-1].reshape(a, k, t, 2), both[..., -1]  # [A, K, T, 2], [A, K]
        self.forwards += 1
        if city.shape[2] < self.replan:
            raise ValueError(f"the predictor forecasts {city.shape[2]} steps, fewer than the "
                             f"{self.replan} committed per replanning")
        rows = {track: r for r, track in enumerate(features.meta["agent_ids"])}
        self._plan = {}
        for agent in env.agents:
            if agent in rows:
                r = rows[agent]
                self._plan[agent] = city[r, int(np.argmax(probs[r])), : self.replan]
            else:
                self.fallbacks += 1
                self._plan[agent] = _constant_velocity(env, agent, self.replan)
        self._plan_start = env.t


def _constant_velocity(env: ClosedLoopEnv, agent: str, steps: int) -> np.ndarray:
    """``[steps, 2]`` city-frame positions continuing the agent's last displacement."""
    i = env.controlled[env.agent_index[agent]]
    last, prev = env.positions[i, env.t], env.positions[i, env.t - 1]
    return last + (last - prev) * np.arange(1, steps + 1)[:, None]
