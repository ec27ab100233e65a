"""`ClosedLoopEnv`: the PettingZoo contract, frames, horizon, background tracks and bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from trajbench.scene import SceneError, TrackCategory
from trajbench.sim.env import LANE_POINTS, ClosedLoopEnv, SimConfig
from trajbench.sim.policy import LogReplayPolicy


def _api_test(env: ClosedLoopEnv) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any contract warning of the test fails it
        parallel_api_test(env, num_cycles=200)


def test_parallel_api_on_real_av2(av2_scene, capsys):
    env = ClosedLoopEnv(av2_scene)
    _api_test(env)
    assert "Passed Parallel API test" in capsys.readouterr().out
    assert env.possible_agents[0] == av2_scene.focal_id and len(env.possible_agents) == 4


def test_parallel_api_on_synthetic_av1_with_segments(av1_scene, capsys):
    env = ClosedLoopEnv(av1_scene, SimConfig(action_steps=7, history_steps=20))
    _api_test(env)
    assert "Passed Parallel API test" in capsys.readouterr().out
    assert env.possible_agents == [av1_scene.focal_id]  # AV1: the AGENT alone
    assert env.action_space(env.possible_agents[0]).shape == (7, 2)
    assert env.observation_space(env.possible_agents[0]).shape == (20, 2)


def test_seed_test(av2_scene, av1_scene):
    parallel_seed_test(lambda: ClosedLoopEnv(av2_scene))
    parallel_seed_test(lambda: ClosedLoopEnv(av1_scene))
    a, b = ClosedLoopEnv(av2_scene), ClosedLoopEnv(av2_scene)
    a.reset(seed=3)
    b.reset(seed=3)
    for _ in range(5):
        acts = {x: a.action_space(x).sample() for x in a.agents}
        assert all(np.array_equal(acts[x], b.action_space(x).sample()) for x in b.agents)
        oa, ob = a.step(acts)[0], b.step(acts)[0]
        assert all(np.array_equal(oa[x], ob[x]) for x in oa)


def test_start_step_and_horizon(av2_scene, av1_scene):
    for scene, start, steps in ((av2_scene, 49, 60), (av1_scene, 19, 30)):
        env = ClosedLoopEnv(scene)
        assert env.start == env.t == start
        policy, n = LogReplayPolicy(), 0
        while env.agents:
            _, _, terms, truncs, _ = env.step(policy(env))
            n += 1
        assert n == steps and env.t == scene.num_steps - 1
        assert all(truncs.values()) and not any(terms.values())
    env = ClosedLoopEnv(av2_scene, SimConfig(action_steps=7))
    n = 0
    while env.agents:
        env.step(LogReplayPolicy()(env))
        n += 1
    assert n == 9 and env.t == 109  # ceil(60 / 7) env steps, the last one cut at the horizon


def test_agents_fixed_late_tracks_replay_as_background(av2_scene):
    env = ClosedLoopEnv(av2_scene)
    tr = av2_scene.tracks
    expected = {tr.ids[i] for i in np.flatnonzero(tr.categories >= TrackCategory.SCORED)}
    assert set(env.possible_agents) == expected
    late = np.flatnonzero(~tr.valid[:, env.start] & tr.valid[:, env.start + 1:].any(axis=1))
    assert len(late) > 0
    policy = LogReplayPolicy()
    seen_present = set()
    while env.agents:
        obs, *_ = env.step(policy(env))
        assert set(obs) <= expected and set(env.agents) <= expected
        state = env.state()
        present = np.flatnonzero(state[: len(tr), 2] == 1)
        seen_present |= set(present.tolist()) & set(late.tolist())
        np.testing.assert_allclose(state[present, :2], tr.positions[present, env.t] - env.origin,
                                   atol=1e-3)
    assert seen_present == set(late.tolist())  # every late track showed up, none joined
    assert env.possible_agents and not env.agents


def test_observation_and_action_share_the_local_frame(av2_scene):
    env = ClosedLoopEnv(av2_scene, SimConfig(history_steps=5))
    obs, infos = env.reset()
    focal = env.possible_agents[0]
    i = av2_scene.focal_index
    heading = av2_scene.tracks.headings[i, env.start]
    here = av2_scene.tracks.positions[i, env.start]
    assert obs[focal].shape == (5, 2) and obs[focal].dtype == np.float32
    np.testing.assert_allclose(obs[focal][-1], 0.0, atol=1e-6)
    c, s = np.cos(heading), np.sin(heading)
    past = av2_scene.tracks.positions[i, env.start - 4: env.start + 1] - here
    local = np.stack([past @ [c, s], past @ [-s, c]], axis=1)
    np.testing.assert_allclose(obs[focal], local, atol=1e-4)
    assert infos[focal] == {"collision": 0.0, "offroad": 0.0, "displacement": 0.0,
                            "time_step": 49.0}
    actions = LogReplayPolicy()(env)
    actions[focal] = np.array([[2.0, 0.0]])  # 2 m straight ahead
    _, rewards, _, _, infos = env.step(actions)
    np.testing.assert_allclose(env.positions[i, env.start + 1], here + 2.0 * np.array([c, s]))
    assert env.headings[i, env.start + 1] == pytest.approx(heading)
    log_step = av2_scene.tracks.positions[i, env.start + 1]
    dist = np.linalg.norm(here + 2.0 * np.array([c, s]) - log_step)
    assert rewards[focal] == pytest.approx(-dist) and infos[focal]["displacement"] == \
        pytest.approx(dist)
    others = [a for a in env.possible_agents if a != focal]
    assert all(abs(rewards[a]) < 1e-9 for a in others)


def test_state_holds_tracks_and_map(av2_scene):
    env = ClosedLoopEnv(av2_scene)
    state = env.state()
    n, lanes = len(av2_scene.tracks), len(av2_scene.map.lanes)
    assert state.shape == (n + lanes * LANE_POINTS, 3) == env.state_space.shape
    np.testing.assert_array_equal(state[:n, 2], av2_scene.tracks.valid[:, env.start])
    np.testing.assert_allclose(state[av2_scene.focal_index, :2], 0.0)  # the state-frame origin
    first = av2_scene.map.lanes[0].centerline
    np.testing.assert_allclose(state[n, :2], first[0] - env.origin, atol=1e-3)
    np.testing.assert_allclose(state[n + LANE_POINTS - 1, :2], first[-1] - env.origin, atol=1e-3)
    assert np.all(state[n:, 2] == 1)


def test_bad_actions_name_the_scenario_and_agent(av2_scene):
    env = ClosedLoopEnv(av2_scene)
    focal = env.possible_agents[0]
    good = LogReplayPolicy()(env)
    with pytest.raises(ValueError, match=f"{av2_scene.meta.scenario_id}.*{focal}.*not finite"):
        env.step({**good, focal: np.array([[np.nan, 0.0]])})
    with pytest.raises(ValueError, match=r"shape \(3,\), expected \(1, 2\)"):
        env.step({**good, focal: np.zeros(3)})
    with pytest.raises(ValueError, match=f"no action for live agent '{focal}'"):
        env.step({a: v for a, v in good.items() if a != focal})
    with pytest.raises(ValueError, match="unknown agents"):
        env.step({**good, "nobody": np.zeros((1, 2))})
    assert env.t == env.start  # nothing moved


def test_unusable_scenes_and_configs_are_refused(av2_root, av2_adapter, av2_scene):
    test_dir = next((av2_root / "test").iterdir())
    scene = av2_adapter.load(next(test_dir.glob("scenario_*.parquet")), "test")
    with pytest.raises(SceneError, match="no future steps"):
        ClosedLoopEnv(scene)
    with pytest.raises(ValueError, match="history_steps"):
        ClosedLoopEnv(av2_scene, SimConfig(history_steps=51))
    with pytest.raises(ValueError, match="controlled"):
        ClosedLoopEnv(av2_scene, SimConfig(controlled="everyone"))
    assert ClosedLoopEnv(av2_scene, SimConfig(controlled="focal")).possible_agents == [
        av2_scene.focal_id]
