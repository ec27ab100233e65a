"""Predict-and-commit: one batched forward per replanning, the top mode's first N steps committed,
and the simulated scene it forecasts from."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench.data.batch import collate_scenes
from trajbench.features.builder import build_features
from trajbench.forecast import forecast_to_city
from trajbench.predictors.constant_velocity import ConstantVelocity
from trajbench.registry import PREDICTORS
from trajbench.scene import TrackCategory
from trajbench.sim.env import ClosedLoopEnv, SimConfig
from trajbench.sim.policy import LogReplayPolicy, PredictAndCommitPolicy, simulated_scene
from trajbench.sim.rollout import run_episode


class Skewed(torch.nn.Module):
    """A predictor wrapper whose most probable mode is the last one (to test mode selection)."""

    layout = None

    def __init__(self, inner) -> None:
        super().__init__()
        self.inner = inner

    def forward(self, batch):
        out = self.inner(batch)
        probs = torch.zeros_like(out.probs)
        probs[..., -1] = 1.0
        out.probs = probs
        return out


class Av1Only(ConstantVelocity):
    layout = "av1"


def _counting(model) -> list[int]:
    calls: list[int] = []
    model.register_forward_hook(lambda *_: calls.append(1))
    return calls


def test_commits_the_top_mode_of_the_offline_forecast(av2_scene):
    model = Skewed(PREDICTORS.get("constant_velocity").build())
    policy = PredictAndCommitPolicy(model, replan=10)
    env = ClosedLoopEnv(av2_scene)
    env.reset()
    policy.reset(env)
    for _ in range(10):
        env.step(policy(env))
    # the same forecast made offline from the original scene's features
    feats = build_features(av2_scene)
    batch = collate_scenes([({**feats.meta, "mirrored": False}, feats.arrays)])
    with torch.no_grad():
        forecast = model(batch)
    city = forecast_to_city(forecast, batch)[0].numpy()
    rows = {t: r for r, t in enumerate(feats.meta["agent_ids"])}
    for agent in env.possible_agents:
        i = env.controlled[env.agent_index[agent]]
        expected = city[rows[agent], -1, :10]  # the last mode: the most probable one here
        np.testing.assert_allclose(env.positions[i, 50:60], expected, atol=1e-3)
        assert not np.allclose(expected, city[rows[agent], 0, :10], atol=1e-2)
    assert policy.forwards == 1


def test_one_forward_per_replanning_for_all_agents(av2_scene):
    model = PREDICTORS.get("constant_velocity").build()
    calls = _counting(model)
    rollout = run_episode(av2_scene, PredictAndCommitPolicy(model, replan=10))
    assert len(rollout.controlled) == 4 and len(calls) == 6 == rollout.replans  # 60 / 10
    assert np.all(np.isfinite(rollout.positions[rollout.controlled]))
    calls.clear()
    rollout = run_episode(av2_scene, PredictAndCommitPolicy(model, replan=20),
                          SimConfig(action_steps=5))
    assert len(calls) == 3 == rollout.replans


def test_simulated_scene_is_the_log_at_the_start_and_follows_the_simulation(av2_scene):
    env = ClosedLoopEnv(av2_scene)
    scene = simulated_scene(env)
    assert scene.meta.observed_steps == 50 and scene.meta.future_steps == 0
    sim, log = build_features(scene).arrays, build_features(av2_scene).arrays
    for key in ("agents/history", "agents/ctrs", "agents/vecs", "lanes/ctrs"):
        np.testing.assert_allclose(sim[key], log[key], atol=1e-4, err_msg=key)
    policy = LogReplayPolicy()
    for _ in range(7):
        actions = policy(env)
        actions[env.possible_agents[0]] = np.array([[1.0, 0.5]])
        env.step(actions)
    scene = simulated_scene(env)
    np.testing.assert_array_equal(scene.timestamps, av2_scene.timestamps[7:57])
    focal = av2_scene.focal_index
    np.testing.assert_allclose(scene.tracks.positions[scene.focal_index],
                               env.positions[focal, 7:57])
    dt = np.diff(av2_scene.timestamps)[55]
    np.testing.assert_allclose(scene.tracks.velocities[scene.focal_index, -1],
                               (env.positions[focal, 56] - env.positions[focal, 55]) / dt)
    present = {av2_scene.tracks.ids[i] for i in np.flatnonzero(av2_scene.tracks.valid[:, 7:57]
                                                                .any(axis=1))}
    assert set(scene.tracks.ids) == present
    only_focal = ClosedLoopEnv(av2_scene, SimConfig(controlled="focal"))
    cats = simulated_scene(only_focal).tracks.categories
    assert (cats == TrackCategory.FOCAL).sum() == 1 and (cats == TrackCategory.SCORED).sum() == 0


def test_bad_policy_settings_are_refused(av2_scene):
    env = ClosedLoopEnv(av2_scene, SimConfig(action_steps=3))
    with pytest.raises(ValueError, match="multiple of the env's action_steps"):
        PredictAndCommitPolicy(PREDICTORS.get("constant_velocity").build(), 10).reset(env)
    short = PREDICTORS.get("constant_velocity").build(future_steps=5)
    with pytest.raises(ValueError, match="forecasts 5 steps, fewer than the 10"):
        run_episode(av2_scene, PredictAndCommitPolicy(short, replan=10))
    av1_model = Av1Only()
    with pytest.raises(ValueError, match="needs av1 data, the scene is av2"):
        PredictAndCommitPolicy(av1_model).reset(ClosedLoopEnv(av2_scene))
    with pytest.raises(ValueError, match="replan must be >= 1"):
        PredictAndCommitPolicy(av1_model, replan=0)
