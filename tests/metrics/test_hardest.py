"""Top-k % hardest subsets: sizes, ordering and tie-breaks, the report helper."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trajbench.metrics import hardest_order, hardest_subset_report, hardest_subsets, subset_size


def test_av1_val_subset_sizes() -> None:
    assert [subset_size(39_472, k) for k in (1, 2, 3, 4, 5)] == [395, 790, 1185, 1579, 1974]
    assert subset_size(100, 1) == 1 and subset_size(100, 0.5) == 1 and subset_size(1000, 0.1) == 1
    assert subset_size(7, 0) == 0 and subset_size(7, 100) == 7
    with pytest.raises(ValueError):
        subset_size(10, 101)


def test_descending_with_scene_id_tie_break() -> None:
    values = torch.tensor([1.0, 3.0, 2.0, 3.0, 3.0])
    ids_str = ["e", "d", "c", "b", "a"]
    assert hardest_order(values, ids_str).tolist() == [4, 3, 1, 2, 0]
    ids_int = [10, 9, 8, 100, 20]  # integer ids compare numerically: 9 < 20 < 100
    assert hardest_order(values, ids_int).tolist() == [1, 4, 3, 2, 0]
    with pytest.raises(ValueError, match="NaN"):
        hardest_order(torch.tensor([1.0, float("nan")]), ["a", "b"])


def test_nested_subsets() -> None:
    rng = np.random.default_rng(0)
    values = rng.gamma(2.0, 1.0, size=1000)
    ids = [f"s{i:04d}" for i in range(1000)]
    subsets = hardest_subsets(values, ids, (1, 2, 5))
    assert [len(v) for v in subsets.values()] == [10, 20, 50]
    assert subsets[2][:10].tolist() == subsets[1].tolist()
    assert values[subsets[5].numpy()].min() >= np.sort(values)[-50]


def test_report() -> None:
    selector = torch.tensor([5.0, 1.0, 4.0, 2.0])
    methods = {"lanegcn": selector, "ours": torch.tensor([2.5, 1.0, 4.0, 0.5])}
    rep = hardest_subset_report(selector, methods, ["a", "b", "c", "d"], (25, 50), "lanegcn")
    assert rep["sizes"] == {"top_25%": 1, "top_50%": 2}
    assert rep["mean"]["lanegcn"] == {"all": 3.0, "top_25%": 5.0, "top_50%": 4.5}
    assert rep["mean"]["ours"] == {"all": 2.0, "top_25%": 2.5, "top_50%": 3.25}
    assert rep["change_vs_reference"]["ours"]["top_25%"] == pytest.approx(-0.5)
    assert rep["change_vs_reference"]["lanegcn"]["all"] == 0.0
    with pytest.raises(ValueError, match="reference"):
        hardest_subset_report(selector, methods, ["a", "b", "c", "d"], (25,), "dgfnet")
