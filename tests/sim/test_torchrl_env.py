"""The torchrl path: rollouts as TensorDicts, masks and per-agent termination."""

from __future__ import annotations

import numpy as np
import torch

from trajbench.registry import PREDICTORS
from trajbench.sim.env import ClosedLoopEnv, SimConfig
from trajbench.sim.policy import LogReplayPolicy, PredictAndCommitPolicy
from trajbench.sim.torchrl_env import collect_rollout, make_torchrl_env


class CrashAgent(LogReplayPolicy):
    """Log replay, except that agent `k` jumps onto background track `onto` at time `when`."""

    def __init__(self, k: int, onto: int, when: int) -> None:
        self.k, self.onto, self.when = k, onto, when

    def __call__(self, env):
        actions = super().__call__(env)
        agent = env.possible_agents[self.k]
        if agent in actions and env.t + 1 == self.when:
            point = env.scene.tracks.positions[self.onto, self.when]
            actions[agent] = env.city_to_action(agent, point[None])
        return actions


def test_log_replay_rollout_as_tensordict(av2_scene):
    env = ClosedLoopEnv(av2_scene)
    td = collect_rollout(env, LogReplayPolicy())
    assert td.batch_size == torch.Size([60])
    assert td["agents", "observation"].shape == (60, 4, 10, 2)
    assert td["agents", "action"].shape == (60, 4, 1, 2)
    assert td["next", "agents", "reward"].abs().max() < 1e-5  # float32 actions: ~1e-8 m off
    mask = td["next", "agents", "mask"]  # live agents after each step
    assert mask[:-1].all() and not mask[-1].any()  # everyone truncates at the horizon
    done = td["next", "done"][:, 0]
    assert done[-1] and not done[:-1].any()
    assert td["next", "agents", "truncated"][-1].all()
    assert not td["next", "agents", "terminated"].any()
    n = len(av2_scene.tracks)
    state = td["next", "state"]
    np.testing.assert_allclose(state[-1, av2_scene.focal_index, :2].numpy(),
                               av2_scene.tracks.positions[av2_scene.focal_index, -1] - env.origin,
                               atol=1e-3)
    assert state.shape[-2] == n + 10 * len(av2_scene.map.lanes)
    np.testing.assert_allclose(td["next", "agents", "info", "time_step"][:, 0].numpy(),
                               np.arange(50, 110))


def test_per_agent_termination_keeps_the_others_running(av2_scene):
    tr = av2_scene.tracks
    config = SimConfig(terminate_on_collision=True)
    env = ClosedLoopEnv(av2_scene, config)
    background = [i for i in range(len(tr)) if i not in env.controlled
                  and tr.valid[i, 55] and tr.object_types[i] == "vehicle"]
    td = collect_rollout(env, CrashAgent(k=1, onto=background[0], when=55))
    assert td.batch_size == torch.Size([60])  # the episode does not stop at the crash
    mask = td["next", "agents", "mask"]  # [60, 4]
    crash_step = 55 - 50  # index of the env step that reached time step 55
    assert mask[:crash_step, 1].all() and not mask[crash_step:, 1].any()
    assert mask[:-1][:, [0, 2, 3]].all() and not mask[-1].any()
    terminated = td["next", "agents", "terminated"][:, :, 0]
    assert terminated[crash_step, 1] and terminated[:, [0, 2, 3]].sum() == 0
    assert td["next", "agents", "info", "collision"][crash_step, 1] == 1.0
    assert td["next", "done"][-1] and not td["next", "done"][:-1].any()
    crashed = env.controlled[1]
    np.testing.assert_allclose(env.positions[crashed, 56:], env.positions[crashed, 55][None]
                               .repeat(54, 0))  # a terminated agent stands still


def test_random_and_predictor_rollouts(av1_scene):
    td = collect_rollout(ClosedLoopEnv(av1_scene), None, max_steps=5)
    assert td.batch_size == torch.Size([5]) and torch.isfinite(td["agents", "action"]).all()
    env = ClosedLoopEnv(av1_scene)
    policy = PredictAndCommitPolicy(PREDICTORS.get("constant_velocity").build(), replan=10)
    td = collect_rollout(env, policy)
    assert td.batch_size == torch.Size([30]) and policy.forwards == 3
    wrapped = make_torchrl_env(ClosedLoopEnv(av1_scene))
    assert list(wrapped.group_map) == ["agents"] and wrapped.use_mask
    assert wrapped.done_on_any is False
