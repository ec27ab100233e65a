"""Multi-world metrics: parity with av2's compute_world_* functions, collisions, padding.

Parity in float64 on 1,200 random scenarios (up to 6 actor slots, random scored masks including
single-actor and empty scenarios, duplicated worlds for ties, actors packed close enough that
some predictions collide, degenerate world probabilities). The reference calls av2 on the scored
actors only: k* = first argmin of compute_world_fde, then compute_world_ade / compute_world_misses
/ compute_world_brier_fde / compute_world_collisions read at k*.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2m

from trajbench.metrics import world_collisions, world_metrics, world_probabilities

KEYS = ("avg_min_ade", "avg_min_fde", "actor_mr", "avg_brier_min_fde", "actor_collision_rate")


def random_worlds(s: int = 1200, a: int = 6, k: int = 6, t: int = 20, seed: int = 0):
    rng = np.random.default_rng(seed)
    start = rng.uniform(-4, 4, size=(s, a, 1, 2))
    gt = start + np.cumsum(rng.normal(scale=0.3, size=(s, a, t, 2)), axis=2)
    noise = rng.normal(size=(s, a, k, t, 2)) * rng.uniform(0.05, 0.4, size=(s, 1, 1, 1, 1))
    pred = gt[:, :, None] + np.cumsum(noise, axis=3)
    dup = rng.random(s) < 0.2
    pred[dup, :, 3] = pred[dup, :, 0]  # world 3 == world 0 for every actor: a tie
    scored = rng.random((s, a)) < 0.6
    scored[::50] = False  # empty scenarios
    scored[1::50] = False
    scored[1::50, 0] = True  # single-actor scenarios
    prob = rng.dirichlet(np.ones(k), size=s)
    kind = rng.integers(0, 4, size=s)
    prob[kind == 1] = 1.0 / k
    onehot = np.flatnonzero(kind == 2)
    prob[onehot] = 0.0
    prob[onehot, rng.integers(0, k, size=len(onehot))] = 1.0
    prob[kind == 3] *= rng.random(((kind == 3).sum(), k)) < 0.5
    return pred, gt, prob, scored


def av2_reference(pred, gt, prob, scored) -> dict[str, np.ndarray]:
    out = {key: np.full(len(pred), np.nan) for key in KEYS}
    out["best_world"] = np.zeros(len(pred), dtype=np.int64)
    for i in range(len(pred)):
        if not scored[i].any():
            continue
        fw, g = pred[i][scored[i]], gt[i][scored[i]]
        world_fde = av2m.compute_world_fde(fw, g)
        b = int(np.argmin(world_fde))
        out["best_world"][i] = b
        out["avg_min_fde"][i] = world_fde[b]
        out["avg_min_ade"][i] = av2m.compute_world_ade(fw, g)[b]
        out["actor_mr"][i] = av2m.compute_world_misses(fw, g)[:, b].mean()
        out["avg_brier_min_fde"][i] = av2m.compute_world_brier_fde(fw, g, prob[i])[b]
        out["actor_collision_rate"][i] = av2m.compute_world_collisions(fw)[:, b].mean()
    return out


@pytest.fixture(scope="module")
def worlds():
    return random_worlds()


def test_parity_with_av2(worlds) -> None:
    pred, gt, prob, scored = worlds
    ours = world_metrics(*(torch.from_numpy(x) for x in (pred, gt, prob, scored)))
    ref = av2_reference(pred, gt, prob, scored)
    for key in KEYS:
        assert ours[key].shape == (len(pred),) and ours[key].dtype == torch.float64
        np.testing.assert_allclose(
            ours[key].numpy(), ref[key], rtol=0, atol=1e-9, equal_nan=True, err_msg=key
        )
    np.testing.assert_array_equal(ours["best_world"].numpy(), ref["best_world"])
    np.testing.assert_array_equal(ours["num_scored"].numpy(), scored.sum(axis=1))
    rates = ref["actor_collision_rate"]
    assert np.nanmax(rates) > 0 and np.nanmin(rates) == 0  # both outcomes are exercised


def test_collisions_for_all_worlds_match_av2(worlds) -> None:
    pred, _, _, scored = (x[:300] for x in worlds)
    ours = world_collisions(torch.from_numpy(pred), torch.from_numpy(scored)).numpy()
    for i in range(len(pred)):
        assert not ours[i][~scored[i]].any()
        if scored[i].any():
            np.testing.assert_array_equal(
                ours[i][scored[i]], av2m.compute_world_collisions(pred[i][scored[i]])
            )


def test_collision_needs_the_same_step_and_a_scored_partner() -> None:
    t = 3
    a = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    b = torch.tensor([[2.0, 0.5], [5.0, 5.0], [0.0, 0.5]])  # crosses a's path at other steps
    c = a + torch.tensor([0.0, 0.9])  # within 0.9 m of a at every step
    pred = torch.stack([a, b, c])[None, :, None].expand(1, 3, 1, t, 2).clone()
    gt = pred[:, :, 0].clone()
    prob = torch.ones(1, 1)
    both = world_metrics(pred, gt, prob, torch.tensor([[True, True, False]]))
    assert both["actor_collision_rate"].item() == 0.0  # a and b never meet at the same step
    with_c = world_metrics(pred, gt, prob, torch.tensor([[True, True, True]]))
    assert with_c["actor_collision_rate"].item() == pytest.approx(2 / 3)  # a and c, not b
    far = pred.clone()
    far[0, 2] = (a + torch.tensor([0.0, 1.0]))[None]  # exactly 1.0 m apart: strict <
    apart = world_metrics(far, gt, prob, torch.ones(1, 3, dtype=torch.bool))
    assert apart["actor_collision_rate"].item() == 0.0


def test_padding_and_empty_scenarios() -> None:
    pred = torch.zeros(2, 3, 2, 4, 2, dtype=torch.float64)
    pred[0, :, 1] = 1.0  # world 1 is worse
    pred[0, 2] = float("nan")  # a padded slot full of NaN is ignored
    gt = torch.zeros(2, 3, 4, 2, dtype=torch.float64)
    scored = torch.tensor([[True, True, False], [False, False, False]])
    out = world_metrics(pred, gt, torch.tensor([[0.25, 0.75], [0.5, 0.5]]), scored)
    assert out["best_world"].tolist() == [0, 0]
    assert out["avg_min_fde"][0].item() == 0.0
    assert out["avg_brier_min_fde"][0].item() == 0.75**2
    assert out["actor_collision_rate"][0].item() == 1.0  # both actors sit at the origin
    assert all(math.isnan(out[key][1].item()) for key in KEYS)


def test_world_probabilities() -> None:
    agent = torch.tensor([[[0.2, 0.8], [0.6, 0.4], [9.0, 9.0]]])
    scored = torch.tensor([[True, True, False]])
    torch.testing.assert_close(world_probabilities(agent, scored), torch.tensor([[0.4, 0.6]]))
    torch.testing.assert_close(
        world_probabilities(agent, scored, torch.tensor([1])), torch.tensor([[0.6, 0.4]])
    )


def test_validation() -> None:
    pred = torch.zeros(1, 2, 3, 4, 2)
    with pytest.raises(ValueError, match="gt"):
        world_metrics(pred, torch.zeros(1, 2, 5, 2), torch.ones(1, 3) / 3, torch.ones(1, 2) > 0)
    with pytest.raises(ValueError, match="scored"):
        world_metrics(pred, torch.zeros(1, 2, 4, 2), torch.ones(1, 3) / 3, torch.ones(1, 2))
    with pytest.raises(ValueError, match="above 1"):
        world_metrics(pred, torch.zeros(1, 2, 4, 2), torch.ones(1, 3) * 2, torch.ones(1, 2) > 0)


def test_broken_worlds_never_win_and_actors_without_ground_truth_are_left_out():
    s, a, k, t = 1, 3, 2, 4
    pred = torch.zeros(s, a, k, t, 2, dtype=torch.float64)
    gt = torch.zeros(s, a, t, 2, dtype=torch.float64)
    pred[0, :, 1, :, 0] = 1.0  # world 1: every actor 1 m off
    pred[0, 1, 0] = float("nan")  # world 0 is broken for actor 1
    scored = torch.ones(s, a, dtype=torch.bool)
    valid = torch.ones(s, a, t, dtype=torch.bool)
    valid[0, 2] = False  # actor 2 has no ground truth: left out
    out = world_metrics(pred, gt, torch.tensor([[0.5, 0.5]], dtype=torch.float64), scored,
                        valid=valid)
    assert out["best_world"].tolist() == [1]
    assert out["avg_min_fde"].item() == 1.0 and out["num_scored"].item() == 2.0
    assert out["actor_mr"].item() == 0.0
