"""Closed-loop evaluation: a PettingZoo environment that replays a scene with some agents driven
by a policy, predict-and-commit policies around any predictor, a torchrl path and the metrics.

Modules: `env` (`ClosedLoopEnv`, `SimConfig`), `policy` (`PredictAndCommitPolicy`,
`LogReplayPolicy`, `simulated_scene`), `rollout` (`run_episode`, `closed_loop`), `metrics`
(`score_rollout`, `aggregate`), `safety` (collisions, off-road), `kinematics` (headings,
kinematics, Jensen-Shannon divergence), `torchrl_env` (`make_torchrl_env`, `collect_rollout`).
"""

from trajbench.sim.env import ClosedLoopEnv, SimConfig
from trajbench.sim.metrics import Rollout, aggregate, score_rollout
from trajbench.sim.policy import LogReplayPolicy, PredictAndCommitPolicy, simulated_scene
from trajbench.sim.rollout import closed_loop, run_episode

__all__ = [
    "ClosedLoopEnv",
    "LogReplayPolicy",
    "PredictAndCommitPolicy",
    "Rollout",
    "SimConfig",
    "aggregate",
    "closed_loop",
    "run_episode",
    "score_rollout",
    "simulated_scene",
]
