"""Probability checks at scoring (issue 23, item 4), one test per case.

AV2 (single-agent and multi-world) uses the probabilities as given, so a forecast whose
probabilities do not sum to 1 (within ``PROB_SUM_TOLERANCE``) is refused in one line naming the
first scenario and track, the number affected and ``--renormalize``; ``--renormalize`` divides
them by their sum and records it. AV1 renormalises the top-k by definition: there only all-zero
probabilities are refused. Valid stores score exactly as before. Stores are built at test time
from the ground truth of the 19 real AV2 val samples (``av2_gt``) and of the synthetic AV1 split
(``synth_root`` / ``synth_gt``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from stores import noisy_store

from trajbench.cli import main
from trajbench.evaluation.scoring import PROB_SUM_TOLERANCE, score_store
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.metrics import displacement_metrics
from trajbench.scene import TrackCategory

#: av2 0.3.6's from_parquet uses a pandas keyword that pandas 3 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword")

FIX = "--renormalize divides each forecast's probabilities by their sum"


def _with_probs(store: PredictionStore, probs: np.ndarray) -> PredictionStore:
    return PredictionStore(store.scenario_ids, store.track_ids, store.categories, store.trajs,
                           probs, store.provenance)


def _first_focal(gt) -> tuple[str, str]:
    r = int(np.flatnonzero(gt.categories == TrackCategory.FOCAL)[0])
    return str(gt.scenario_ids[r]), str(gt.track_ids[r])


@pytest.fixture(scope="module")
def store(av2_gt) -> PredictionStore:
    """Every scored track of the 19 AV2 val samples: truth plus drift and noise (seed 6)."""
    return noisy_store(av2_gt, seed=6)


@pytest.fixture
def score_cli(av2_root, capsys):
    """``run(args...) -> (exit code, stdout, stderr)`` of ``trajbench score`` on the samples."""

    def run(*args: str, dataset: str = "av2", root: Path | None = None) -> tuple[int, str, str]:
        code = main(["score", "--dataset", dataset, "--root", str(root or av2_root),
                     "--no-progress", *args])
        out, err = capsys.readouterr()
        return code, out, err

    return run


def test_all_ones_refused_in_one_line(store, av2_gt, score_cli, tmp_path):
    path = _with_probs(store, np.ones_like(store.probs)).write(tmp_path / "ones.parquet")
    sid, tid = _first_focal(av2_gt)
    code, out, err = score_cli("--predictions", str(path))
    assert (code, out) == (2, "")
    assert err == (f"error: scenario {sid}, track {tid}: the probabilities sum to 6 (av2 uses "
                   f"them as given: they must sum to 1 within {PROB_SUM_TOLERANCE:g}); 19 of 19 "
                   f"scored forecast(s) have invalid probabilities; {FIX}\n")
    assert "renormalize=True" not in err


def test_half_sums_refused(store, av2_gt):
    half = _with_probs(store, store.probs * 0.5)
    sid, tid = _first_focal(av2_gt)
    with pytest.raises(ValueError) as info:
        score_store(half, av2_gt, "av2")
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"scenario {sid}, track {tid}: the probabilities sum to 0.5 ")
    assert "19 of 19 scored forecast(s)" in msg and msg.endswith(FIX)
    # one bad forecast among good ones: counted as one
    probs = store.probs.copy()
    focal = np.flatnonzero(store.categories == TrackCategory.FOCAL)
    probs[focal[4]] *= 0.5
    with pytest.raises(ValueError, match=rf"scenario {store.scenario_ids[focal[4]]}, track "
                                         rf"{store.track_ids[focal[4]]}: .* 1 of 19 scored"):
        score_store(_with_probs(store, probs), av2_gt, "av2")


def test_within_tolerance_accepted(store, av2_gt):
    probs = store.probs * (1 + PROB_SUM_TOLERANCE / 2)
    res = score_store(_with_probs(store, probs), av2_gt, "av2")
    assert res["renormalized"] is False
    with pytest.raises(ValueError, match="sum to 1.002 "):
        score_store(_with_probs(store, store.probs * (1 + 2 * PROB_SUM_TOLERANCE)), av2_gt, "av2")


def test_five_times_too_large_names_the_cli_flag(store, av2_gt):
    with pytest.raises(ValueError) as info:
        score_store(_with_probs(store, store.probs * 5), av2_gt, "av2")
    assert "sum to 5 " in str(info.value) and str(info.value).endswith(FIX)
    assert "renormalize=True" not in str(info.value)


def test_score_renormalize_accepts_and_records(store, av2_gt, score_cli, tmp_path):
    good = store.write(tmp_path / "good.parquet")
    half = _with_probs(store, store.probs * 0.5).write(tmp_path / "half.parquet")
    code, out, err = score_cli("--predictions", str(good), "--json", str(tmp_path / "a.json"))
    assert (code, err) == (0, "")
    code, out, err = score_cli("--predictions", str(half), "--renormalize", "--json",
                               str(tmp_path / "b.json"))
    assert (code, err) == (0, "")
    assert ("note: --renormalize: each forecast's probabilities were divided by their sum "
            "before scoring") in out
    before = json.loads((tmp_path / "a.json").read_text())
    after = json.loads((tmp_path / "b.json").read_text())
    assert before["renormalized"] is False and after["renormalized"] is True
    assert "divided by their sum" in after["conventions"]["probabilities"]
    for key, value in before["metrics"].items():
        assert after["metrics"][key] == pytest.approx(value, rel=1e-12, abs=1e-12), key


def test_multi_world_probabilities_checked(store, av2_gt):
    half = _with_probs(store, store.probs * 0.5)
    sid, tid = _first_focal(av2_gt)
    with pytest.raises(ValueError) as info:
        score_store(half, av2_gt, "av2_multi")
    msg = str(info.value)
    assert msg.startswith(f"scenario {sid}, track {tid}: the world probabilities (the focal "
                          f"track's) sum to 0.5 ")
    assert "19 of 19 scored scenario(s)" in msg and msg.endswith(FIX)
    res = score_store(half, av2_gt, "av2_multi", renormalize=True)
    ref = score_store(store, av2_gt, "av2_multi")
    assert res["renormalized"] is True
    for key, value in ref["metrics"].items():
        assert res["metrics"][key] == pytest.approx(value, rel=1e-12, abs=1e-12), key


def test_av1_all_zero_refused(synth_root, synth_gt, score_cli, tmp_path):
    gt, _ = synth_gt
    focal = np.flatnonzero(gt.categories == TrackCategory.FOCAL)
    rng = np.random.default_rng(0)
    trajs = gt.future[focal][:, None] + rng.normal(size=(len(focal), 6, gt.num_steps, 2))
    zero = PredictionStore(gt.scenario_ids[focal], gt.track_ids[focal], gt.categories[focal],
                           trajs, np.zeros((len(focal), 6)), Provenance("synthetic", "val", "z"))
    path = zero.write(tmp_path / "zero.parquet")
    code, out, err = score_cli("--predictions", str(path), dataset="synthetic", root=synth_root)
    assert (code, out) == (2, "")
    assert err == (f"error: scenario {gt.scenario_ids[focal[0]]}, track {gt.track_ids[focal[0]]}"
                   f": the probabilities are all zero (av1 renormalises the top-k probabilities,"
                   f" which needs a positive sum); {len(focal)} of {len(focal)} scored "
                   f"forecast(s) have invalid probabilities; give every forecast a positive "
                   f"probability\n")
    # av1 renormalises: sums off 1 are its own convention, accepted (and --renormalize is a no-op)
    scaled = _with_probs(zero, rng.dirichlet(np.ones(6), len(focal)))
    res = score_store(_with_probs(scaled, scaled.probs * 5), gt, "av1")
    assert res["metrics"] == pytest.approx(score_store(scaled, gt, "av1")["metrics"], rel=1e-12)
    assert score_store(scaled, gt, "av1", renormalize=True)["metrics"] == \
        score_store(scaled, gt, "av1")["metrics"]


def test_valid_store_scores_exactly_as_before(store, av2_gt):
    focal = store.focal()
    rows = np.flatnonzero(av2_gt.categories == TrackCategory.FOCAL)
    for protocol in ("av1", "av2"):
        res = score_store(store, av2_gt, protocol, groups=())
        direct = displacement_metrics(torch.from_numpy(focal.trajs),
                                      torch.from_numpy(av2_gt.future[rows]),
                                      torch.from_numpy(focal.probs), k=(6, 1),
                                      renormalize=protocol == "av1")
        for name, values in direct.items():
            np.testing.assert_array_equal(res["per_scenario"][name], values.numpy())
        assert res["renormalized"] is False
        again = score_store(store, av2_gt, protocol, groups=(), renormalize=True)
        for key, value in res["metrics"].items():
            assert again["metrics"][key] == pytest.approx(value, rel=1e-12, abs=1e-15), key


def test_submit_renormalize(store, av2_root, tmp_path, capsys):
    src = _with_probs(store, store.probs * 0.5).write(tmp_path / "run" / "predictions.parquet")
    out = tmp_path / "sub.parquet"
    argv = ["submit", "--predictions", str(src), "--format", "av2", "--out", str(out),
            "--root", str(av2_root), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "sum to 0.5, not 1 (--renormalize divides them by their sum)" in err
    assert "renormalize=True" not in err and not out.exists()
    assert main(argv + ["--renormalize"]) == 0
    assert ("note: --renormalize: probabilities divided by their sum (19 vector(s) did not sum "
            "to 1)") in capsys.readouterr().out
    assert main(["score", "--submission", str(out), "--dataset", "av2", "--root", str(av2_root),
                 "--split", "val", "--no-progress"]) == 0
    capsys.readouterr()
