"""Single-agent metrics: parity with av2's per-track functions and hand-computed AV1 rules.

Parity runs in float64 (so that a 1e-9 tolerance means "same formula", not float32 noise) on
1,200 random agents per configuration, with FDE ties (duplicated modes, equal endpoints with
different ADE) and degenerate probabilities (uniform, pairs of equal values, one-hot, zeros, all
zero). The reference ranks the modes with numpy's stable argsort, takes the first minimum of
av2's compute_fde and reads av2's compute_ade / compute_is_missed_prediction / compute_brier_fde /
compute_brier_ade at that mode; p-minFDE / p-MR follow the AV1 formulas.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from av2.datasets.motion_forecasting.eval import metrics as av2m

import trajbench.metrics as tm
from trajbench.metrics import PROB_KEYS, displacement_metrics

N_CASES = 1200


def random_cases(n: int, k: int = 6, t: int = 30, seed: int = 0):
    rng = np.random.default_rng(seed)
    gt = np.cumsum(rng.normal(scale=0.5, size=(n, t, 2)), axis=1)
    noise = rng.normal(size=(n, k, t, 2)) * rng.uniform(0.02, 0.35, size=(n, 1, 1, 1))
    pred = gt[:, None] + np.cumsum(noise, axis=2)
    tie = rng.random(n) < 0.3  # same endpoint as mode 1, different ADE
    pred[tie, 4] = pred[tie, 1]
    pred[tie, 4, : t // 2] += 0.5
    dup = rng.random(n) < 0.2  # an exact duplicate of mode 0
    pred[dup, 5] = pred[dup, 0]
    prob = rng.dirichlet(np.ones(k), size=n)
    kind = rng.integers(0, 6, size=n)
    prob[kind == 1] = 1.0 / k
    onehot = np.flatnonzero(kind == 2)
    prob[onehot] = 0.0
    prob[onehot, rng.integers(0, k, size=len(onehot))] = 1.0
    zeros = kind == 3
    prob[zeros] *= rng.random((zeros.sum(), k)) < 0.5
    pairs = np.flatnonzero(kind == 4)
    vals = rng.dirichlet(np.ones(k // 2), size=len(pairs)).repeat(2, axis=1) / 2
    prob[pairs] = np.take_along_axis(
        vals, rng.permuted(np.tile(np.arange(k), (len(pairs), 1)), axis=1), 1
    )
    prob[kind == 5] = 0.0
    return pred, gt, prob


def reference(pred, gt, prob, k, renormalize, thr=2.0) -> dict[str, np.ndarray]:
    rows: dict[str, list[float]] = {}
    for i in range(len(pred)):
        if prob is None:
            order = np.arange(min(k, pred.shape[1]))
        else:
            order = np.argsort(-prob[i], kind="stable")[:k]
        traj = pred[i][order]
        fde = av2m.compute_fde(traj, gt[i])
        ade = av2m.compute_ade(traj, gt[i])
        b = int(np.argmin(fde))
        row = {
            "min_fde": fde[b],
            "min_ade": ade[b],
            "min_ade_independent": ade.min(),
            "miss": float(av2m.compute_is_missed_prediction(traj, gt[i], thr)[b]),
        }
        if prob is not None:
            p = prob[i][order]
            with np.errstate(invalid="ignore", divide="ignore"):
                row["brier_min_fde"] = av2m.compute_brier_fde(traj, gt[i], p, renormalize)[b]
                row["brier_min_ade"] = av2m.compute_brier_ade(traj, gt[i], p, renormalize)[b]
                pn = p / p.sum() if renormalize else p
                penalty = min(-np.log(pn[b]), -np.log(0.05))
            row["p_min_fde"] = fde[b] + penalty
            row["p_min_ade"] = ade[b] + penalty
            row["p_miss"] = 1.0 if fde[b] > thr else 1.0 - pn[b]
        for key, value in row.items():
            rows.setdefault(key, []).append(float(value))
    return {key: np.array(v) for key, v in rows.items()}


@pytest.fixture(scope="module")
def cases():
    return random_cases(N_CASES)


@pytest.mark.parametrize(
    ("k", "with_prob", "renormalize"),
    [
        (6, True, True),
        (6, True, False),
        (1, True, True),
        (3, True, True),
        (3, True, False),
        (6, False, True),
        (1, False, True),
    ],
)
def test_parity_with_av2(cases, k: int, with_prob: bool, renormalize: bool) -> None:
    pred, gt, prob = cases
    prob = prob if with_prob else None
    ref = reference(pred, gt, prob, k, renormalize)
    ours = displacement_metrics(
        torch.from_numpy(pred),
        torch.from_numpy(gt),
        None if prob is None else torch.from_numpy(prob),
        k,
        renormalize=renormalize,
    )
    assert set(ours) == set(ref)
    for key, value in ref.items():
        assert ours[key].dtype == torch.float64
        np.testing.assert_allclose(
            ours[key].numpy(), value, rtol=0, atol=1e-9, equal_nan=True, err_msg=key
        )


def test_cases_cover_ties(cases) -> None:
    """The random cases really contain tied best FDEs with different ADE / probability."""
    pred, gt, prob = cases
    fde = np.linalg.norm(pred[:, :, -1] - gt[:, None, -1], axis=-1)
    tied = (fde == fde.min(axis=1, keepdims=True)).sum(axis=1) > 1
    assert tied.sum() > 100
    assert (prob == 0).all(axis=1).sum() > 50 and ((prob == 1).any(axis=1)).sum() > 50


def test_single_functions_match_the_dict(cases) -> None:
    pred, gt, prob = (torch.from_numpy(a[:200]) for a in cases)
    both = displacement_metrics(pred, gt, prob, k=(6, 1))
    for k in (6, 1):
        one = displacement_metrics(pred, gt, prob, k=k)
        for key, value in one.items():
            torch.testing.assert_close(both[f"{key}_k{k}"], value, rtol=0, atol=0, equal_nan=True)
        fns = {
            "min_ade": tm.min_ade,
            "min_fde": tm.min_fde,
            "miss": tm.miss_rate,
            "min_ade_independent": tm.min_ade_independent,
            "brier_min_fde": tm.brier_min_fde,
            "brier_min_ade": tm.brier_min_ade,
            "p_min_fde": tm.p_min_fde,
            "p_min_ade": tm.p_min_ade,
            "p_miss": tm.p_miss_rate,
        }
        for key, fn in fns.items():
            torch.testing.assert_close(
                fn(pred, gt, prob, k), one[key], rtol=0, atol=0, equal_nan=True
            )
    no_prob = displacement_metrics(pred, gt)
    assert not set(PROB_KEYS) & set(no_prob)
    with pytest.raises(ValueError, match="probabilities"):
        tm.brier_min_fde(pred, gt)


# ---- hand-computed AV1 rules (T = 2, gt at the origin) -------------------------------------


def _t(rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float64)


GT0 = torch.zeros(1, 2, 2, dtype=torch.float64)


def test_top_k_prune_renormalise_and_min_ade_of_min_fde_mode() -> None:
    mode0 = [[0.1, 0], [0.1, 0]]  # the best, but pruned (lowest probability)
    mode1 = [[0, 0], [3, 0]]  # FDE 3, ADE 1.5
    mode2 = [[0, 4], [1, 0]]  # FDE 1, ADE 2.5
    pred = _t([[mode0, mode1, mode2]])
    prob = _t([[0.2, 0.5, 0.3]])
    m = displacement_metrics(pred, GT0, prob, k=2)
    p_star = 0.3 / 0.8
    assert m["min_fde"].item() == 1.0
    assert m["min_ade"].item() == 2.5  # ADE of the min-FDE mode ...
    assert m["min_ade_independent"].item() == 1.5  # ... not the smallest ADE
    assert m["miss"].item() == 0.0
    assert m["brier_min_fde"].item() == pytest.approx(1.0 + (1 - p_star) ** 2, abs=1e-15)
    assert m["brier_min_ade"].item() == pytest.approx(2.5 + (1 - p_star) ** 2, abs=1e-15)
    assert m["p_min_fde"].item() == pytest.approx(1.0 - math.log(p_star), abs=1e-15)
    assert m["p_miss"].item() == pytest.approx(1 - p_star, abs=1e-15)
    raw = displacement_metrics(pred, GT0, prob, k=2, renormalize=False)
    assert raw["brier_min_fde"].item() == pytest.approx(1.49, abs=1e-15)
    assert displacement_metrics(pred, GT0, prob, k=3)["min_fde"].item() == pytest.approx(0.1)


def test_stable_ties_keep_the_earlier_mode() -> None:
    mode0 = [[0, 0], [2.5, 0]]  # kept (ties with mode 1, earlier index)
    mode1 = [[0, 0], [0, 0]]  # perfect, but dropped by the tie rule
    mode2 = [[0, 0], [3, 0]]  # the most probable
    pred = _t([[mode0, mode1, mode2]])
    prob = _t([[0.3, 0.3, 0.4]])
    m = displacement_metrics(pred, GT0, prob, k=2)
    assert m["min_fde"].item() == 2.5
    assert m["miss"].item() == 1.0 and m["p_miss"].item() == 1.0
    assert m["brier_min_fde"].item() == pytest.approx(2.5 + (4 / 7) ** 2, abs=1e-15)


def test_strict_first_minimum_in_ranked_order() -> None:
    mode0 = [[1, 0], [1, 0]]  # FDE 1, ADE 1
    mode1 = [[5, 0], [0, 1]]  # FDE 1, ADE 3
    pred = _t([[mode0, mode1]])
    prob = _t([[0.2, 0.8]])
    ranked = displacement_metrics(pred, GT0, prob, k=2)
    assert ranked["min_ade"].item() == 3.0  # mode 1 is first in probability order
    assert ranked["brier_min_fde"].item() == pytest.approx(1.0 + 0.2**2, abs=1e-15)
    assert displacement_metrics(pred, GT0, None, k=2)["min_ade"].item() == 1.0  # given order


def test_log_penalty_clipped_at_005() -> None:
    pred = _t([[[[0, 0], [1, 0]], [[0, 0], [9, 0]], [[0, 0], [9, 0]]]])
    for p0, penalty in [(0.01, -math.log(0.05)), (0.0, -math.log(0.05)), (0.5, math.log(2))]:
        prob = _t([[p0, 0.5, 0.5 - p0]])
        m = displacement_metrics(pred, GT0, prob, k=3, renormalize=False)
        assert m["p_min_fde"].item() == pytest.approx(1.0 + penalty, abs=1e-15)
        assert m["p_min_ade"].item() == pytest.approx(0.5 + penalty, abs=1e-15)
        assert m["brier_min_fde"].item() == pytest.approx(1.0 + (1 - p0) ** 2, abs=1e-15)


def test_k1_is_the_most_probable_mode() -> None:
    pred = _t([[[[0, 0], [0.5, 0]], [[0, 0], [3, 0]], [[0, 0], [2, 0]]]])
    prob = _t([[0.1, 0.7, 0.2]])
    m = displacement_metrics(pred, GT0, prob, k=1)
    assert m["min_fde"].item() == 3.0 and m["miss"].item() == 1.0
    # p* renormalises to 1: brier and p-minFDE equal minFDE
    assert m["brier_min_fde"].item() == 3.0 and m["p_min_fde"].item() == 3.0
    assert tm.min_fde(pred, GT0, None, k=1).item() == 0.5  # no probabilities: the first mode
    assert tm.brier_min_fde(pred, GT0, prob, 1, renormalize=False).item() == pytest.approx(3.09)


def test_miss_threshold_is_strict_and_configurable() -> None:
    pred = _t([[[[0, 0], [2, 0]]]])
    assert tm.miss_rate(pred, GT0).item() == 0.0  # FDE == 2.0 is not a miss
    assert tm.miss_rate(pred, GT0, miss_threshold=1.5).item() == 1.0


def test_last_valid_step_and_agents_without_ground_truth() -> None:
    pred = _t([[[[1, 0], [2, 0], [9, 9]]], [[[1, 0], [2, 0], [3, 0]]]])
    gt = torch.zeros(2, 3, 2, dtype=torch.float64)
    valid = torch.tensor([[True, True, False], [False, False, False]])
    m = displacement_metrics(pred, gt, _t([[1.0], [1.0]]), k=6, valid=valid)
    assert m["min_fde"][0].item() == 2.0 and m["min_ade"][0].item() == 1.5
    for key, value in m.items():
        assert math.isnan(value[1].item()), key  # excluded from every reduction


def test_fewer_modes_than_k_and_dtype() -> None:
    pred = torch.zeros(3, 2, 5, 2)
    gt = torch.ones(3, 5, 2)
    m = displacement_metrics(pred, gt, torch.full((3, 2), 0.5), k=6)
    assert m["min_fde"].dtype == torch.float32
    torch.testing.assert_close(m["min_fde"], torch.full((3,), math.sqrt(2)))
    torch.testing.assert_close(m["brier_min_fde"], torch.full((3,), math.sqrt(2) + 0.25))


def test_broken_modes_never_win_and_broken_agents_count_as_misses():
    gt = torch.zeros(3, 4, 2, dtype=torch.float64)
    pred = torch.zeros(3, 2, 4, 2, dtype=torch.float64)
    pred[:, 0] = float("nan")  # mode 0 broken for every agent
    pred[0, 1, :, 0] = 1.0  # agent 0: mode 1 is 1 m off everywhere
    pred[1, 1] = float("nan")  # agent 1: every mode broken
    valid = torch.ones(3, 4, dtype=torch.bool)
    valid[2] = False  # agent 2: no ground truth
    prob = torch.tensor([[0.9, 0.1]] * 3, dtype=torch.float64)
    out = displacement_metrics(pred, gt, prob, k=2, valid=valid)
    # agent 0: the official strict "<" skips the NaN mode -> mode 1 wins (p* = 0.1)
    assert out["min_fde"][0].item() == 1.0 and out["miss"][0].item() == 0.0
    assert out["brier_min_fde"][0].item() == pytest.approx(1.0 + 0.81)
    # agent 1: minFDE = inf and a miss, like the official loop (not silently dropped)
    assert out["min_fde"][1].item() == float("inf") and out["miss"][1].item() == 1.0
    # agent 2: nothing to evaluate
    assert torch.isnan(out["min_fde"][2]) and torch.isnan(out["miss"][2])
