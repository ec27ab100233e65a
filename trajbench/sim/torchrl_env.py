"""The torchrl path: `ClosedLoopEnv` in `torchrl.envs.PettingZooWrapper`, rollouts as TensorDicts.

Wrapper options (torchrl 0.15) and why:

* ``group_map={"agents": possible_agents}``: all agents share one observation / action shape, so
  they stack into one group ``"agents"`` (the default would make one group per track id, since
  track ids do not follow torchrl's ``name_<int>`` convention).
* ``use_mask=True``: agents leave the live set at different times (per-agent termination); the
  wrapper then writes ``("agents", "mask")`` and keeps dead agents' entries (zeros, done) instead
  of raising.
* ``done_on_any=False``: the episode (root ``done``) ends when **every** agent is done, not at the
  first termination, which would cut the other agents' rollouts short.
* ``return_state=True``: the map and track state (`ClosedLoopEnv.state`) as ``"state"``.
* ``categorical_actions`` only concerns discrete actions; ours are continuous boxes.

Tensors: ``("agents", "observation") [M, H, 2]``, ``("agents", "action") [M, S, 2]`` (local
frames), ``("agents", "reward"|"done"|"terminated"|"truncated") [M, 1]``, ``("agents", "mask")
[M]``, ``("agents", "info", key) [M]``, ``"state" [N + L * P, 3]``; a rollout stacks them along a
leading time dimension.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from trajbench.sim.env import ClosedLoopEnv
from trajbench.sim.policy import Policy

GROUP = "agents"


def make_torchrl_env(env: ClosedLoopEnv, device: str | torch.device = "cpu"):
    """`env` wrapped as a torchrl ``PettingZooWrapper`` with the options of the module docstring.

    `device`: where the wrapper's TensorDicts live (the environment itself is NumPy); a
    ``--device`` name goes through `trajbench.engine.distributed.pick_device`."""
    from torchrl.envs import PettingZooWrapper

    if not isinstance(device, torch.device):
        from trajbench.engine.distributed import env_world, pick_device

        device = pick_device(device, env_world()[2])

    with warnings.catch_warnings():  # torchrl warns for any pettingzoo other than 1.24.3
        warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
        return PettingZooWrapper(env=env, group_map={GROUP: list(env.possible_agents)},
                                 use_mask=True, done_on_any=False, return_state=True,
                                 categorical_actions=True, device=device)


def as_torchrl_policy(policy: Policy, env: ClosedLoopEnv) -> Callable[[TensorDictBase],
                                                                       TensorDictBase]:
    """A TensorDict policy that asks a trajbench `Policy` for the actions of `env`'s live agents.

    Dead agents (masked out) get zero actions, which the environment ignores. `policy.reset` is
    called at the episode's first step (``env.t`` at the start step).
    """
    agents = list(env.possible_agents)
    shape = (len(agents), env.config.action_steps, 2)

    def act(td: TensorDictBase) -> TensorDictBase:
        if env.t == env.start:
            policy.reset(env)
        actions = policy(env) if env.agents else {}
        out = np.zeros(shape, dtype=np.float32)
        for k, agent in enumerate(agents):
            if agent in actions:
                out[k] = np.asarray(actions[agent], dtype=np.float32).reshape(shape[1:])
        td.set((GROUP, "action"), torch.from_numpy(out).to(td.device or "cpu"))
        return td

    return act


def collect_rollout(env: ClosedLoopEnv, policy: Policy | None = None,
                    max_steps: int | None = None) -> TensorDictBase:
    """One episode of `env` through torchrl, stacked over time (``[steps, ...]``).

    `policy` None samples random actions (torchrl's ``rand_action``). `max_steps` defaults to the
    number of env steps in the horizon; the rollout stops early when every agent is done.
    """
    wrapped = make_torchrl_env(env)
    horizon = -(-(env.num_steps - 1 - env.start) // env.config.action_steps)
    fn = as_torchrl_policy(policy, env) if policy is not None else None
    return wrapped.rollout(max_steps or horizon, policy=fn, break_when_any_done=True)
