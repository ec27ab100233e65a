"""Random but well-formed padded DGFNet batches for tests and benchmarks (no dataset needed).

Scenes of given (actors, lane segments) sizes: straight-ish actor tracks in their local frames,
10-point lane segments, token centres/headings in a 100 m scene, and the RPE computed from them
by `trajbench.features.rpe.relative_pose_encoding` on the padded token grid.

Used by ``tests/predictors/test_dgfnet.py`` (``tests/support`` is on pytest's pythonpath) and by
``benchmarks/dgfnet_speed.py`` (which puts ``tests/support`` on ``sys.path``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict

from trajbench.features.rpe import relative_pose_encoding
from trajbench.predictors.dgfnet.config import DGFNetConfig


def random_batch(
    sizes: Sequence[tuple[int, int]], config: DGFNetConfig | None = None, seed: int = 0
) -> TensorDict:
    """A padded batch with scenes of ``(actors, lanes)`` `sizes` (see `trajbench.data.batch`)."""
    cfg = config or DGFNetConfig()
    g = torch.Generator().manual_seed(seed)
    b = len(sizes)
    a_cnt = torch.tensor([s[0] for s in sizes])
    l_cnt = torch.tensor([s[1] for s in sizes])
    a, lanes_n = int(a_cnt.max()), int(l_cnt.max())
    agent_mask = torch.arange(a)[None] < a_cnt[:, None]
    lane_mask = torch.arange(lanes_n)[None] < l_cnt[:, None]
    t_obs, t_fut = cfg.t_obs, cfg.t_fut

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=g)

    speed = rand(b, a, 1).abs() * 5.0
    steps = torch.arange(-t_obs + 1, 1, dtype=torch.float32) * 0.1
    hist = torch.zeros(b, a, cfg.in_actor, t_obs)
    hist[:, :, 0] = speed * steps + 0.1 * rand(b, a, t_obs)
    hist[:, :, 1] = 0.1 * rand(b, a, t_obs)
    hist[:, :, cfg.in_actor - 1] = (torch.rand(b, a, t_obs, generator=g) > 0.1).float()
    if cfg.in_actor > 3:
        hist[:, :, 2 : cfg.in_actor - 1] = rand(b, a, cfg.in_actor - 3, t_obs)
    hist_sc = hist.clone()
    hist_sc[:, :, :2] = hist[:, :, :2] + 20.0 * rand(b, a, 2, 1)
    fut_steps = torch.arange(1, t_fut + 1, dtype=torch.float32) * 0.1
    future = torch.stack([speed * fut_steps, 0.3 * rand(b, a, t_fut).cumsum(-1) * 0.1], dim=-1)
    future_mask = torch.rand(b, a, t_fut, generator=g) > 0.05

    lane = torch.zeros(b, lanes_n, 10, cfg.in_lane)
    lane[..., 0] = torch.linspace(-7.0, 7.0, 10) + 0.1 * rand(b, lanes_n, 10)
    lane[..., 1] = 0.2 * rand(b, lanes_n, 10)
    lane[..., 2] = 1.5
    lane[..., 4:] = (torch.rand(b, lanes_n, 1, cfg.in_lane - 4, generator=g) > 0.7).float()
    lane_sc = torch.zeros(b, lanes_n, 10, cfg.in_lane_sc)
    lane_sc[..., :2] = 40.0 * rand(b, lanes_n, 1, 2) + lane[..., :2]
    lane_sc[..., 2:] = lane[..., 4 : 4 + cfg.in_lane_sc - 2]

    ctrs = torch.cat([20.0 * rand(b, a, 2), 40.0 * rand(b, lanes_n, 2)], dim=1)
    ang = torch.rand(b, a + lanes_n, generator=g) * 6.2832
    vecs = torch.stack([ang.cos(), ang.sin()], dim=-1)
    rpe = relative_pose_encoding(ctrs, vecs).to(torch.float32)
    category = torch.ones(b, a, dtype=torch.int8)
    category[:, 0] = 3
    zero = lambda t: t * torch.cat([agent_mask, lane_mask], 1)[:, :, None]  # noqa: E731
    ctrs, vecs = zero(ctrs), zero(vecs)
    return TensorDict(
        {
            "agents": {
                "history": hist * agent_mask[..., None, None],
                "history_sc": hist_sc * agent_mask[..., None, None],
                "mask": agent_mask,
                "future": future * agent_mask[..., None, None],
                "future_mask": future_mask & agent_mask[..., None],
                "category": category,
                "ctrs": ctrs[:, :a],
                "vecs": vecs[:, :a],
            },
            "lanes": {
                "features": lane * lane_mask[..., None, None],
                "features_sc": lane_sc * lane_mask[..., None, None],
                "mask": lane_mask,
            },
            "rpe": rpe,
        },
        batch_size=[b],
    )
