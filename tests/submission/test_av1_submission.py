"""AV1 EvalAI h5: exact layout read back with h5py, the opt-in DGFNet edit, local scores."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from trajbench.datasets.argoverse1 import Av1Adapter
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.evaluation.scoring import score_store
from trajbench.evaluation.store import PredictionStore
from trajbench.scene import TrackCategory
from trajbench.submission import (
    SubmissionError,
    dgfnet_prob_edit,
    expected_tracks,
    read_av1,
    submission_to_store,
    write_submission,
)


@pytest.fixture(scope="module")
def av1_root(shared_data: Path) -> Path:
    root = shared_data / "av1"
    if not (root / "sample" / "data").is_dir():
        pytest.skip(f"AV1 samples not found under {root}")
    return root


@pytest.fixture(scope="module")
def av1_gt(av1_root):
    gt, failures = load_ground_truth(Av1Adapter(), av1_root, "sample", tracks="focal",
                                     progress=False)
    assert failures == [] and len(gt) == 120
    return gt


def _focal_order(store: PredictionStore) -> np.ndarray:
    rows = np.flatnonzero(store.categories == TrackCategory.FOCAL)
    return rows[np.argsort([int(s) for s in store.scenario_ids[rows]], kind="stable")]


def test_h5_layout_is_exact(av1_root, av1_gt, noisy, tmp_path):
    store = noisy(av1_gt, seed=3, dataset="av1", split="sample")
    expected = expected_tracks(Av1Adapter(), av1_root, "sample", progress=False)
    out = tmp_path / "sub.h5"
    report = write_submission(store, out, "av1", expected=expected)
    assert (report.num_scenarios, report.num_tracks) == (120, 120)
    with h5py.File(out, "r") as f:
        assert list(f) == ["argoverse_forecasting"]
        ds = f["argoverse_forecasting"]
        assert ds.compression == "gzip" and ds.compression_opts == 9
        assert ds.dtype == np.float64 and ds.shape == (120 * 6 * 30, 4)
        data = ds[()]
    rows = _focal_order(store)
    want = np.empty((120, 6, 30, 4))
    want[..., 0] = np.array([int(s) for s in store.scenario_ids[rows]])[:, None, None]
    want[..., 1:3] = store.trajs[rows].astype(np.float32)
    want[..., 3] = store.probs[rows][:, :, None]
    np.testing.assert_array_equal(data, want.reshape(-1, 4))
    assert data[0, 0] == 1 and data[30 * 6, 0] == 2  # ascending integer ids: 1, 2, ... 101
    assert np.abs(data[:, 1:3] - store.trajs[rows].reshape(-1, 2)).max() < 1e-3
    back = read_av1(out)
    assert sorted(back) == sorted(int(s) for s in expected.scenarios())
    trajs, probs = back[101]
    r = rows[[int(s) for s in store.scenario_ids[rows]].index(101)]
    np.testing.assert_array_equal(probs, store.probs[r])
    np.testing.assert_array_equal(trajs, store.trajs[r].astype(np.float32))


def test_local_scores_of_the_h5(av1_root, av1_gt, noisy, tmp_path):
    store = noisy(av1_gt, seed=4, dataset="av1", split="sample")
    out = tmp_path / "sub.h5"
    write_submission(store, out, "av1")
    back = submission_to_store(out, "av1", "sample", root=av1_root, progress=False)
    np.testing.assert_array_equal(back.track_ids, av1_gt.track_ids)
    ours = score_store(store, av1_gt, protocol="av1")["metrics"]
    theirs = score_store(back, av1_gt, protocol="av1")["metrics"]
    assert theirs.keys() == ours.keys()
    for key, value in ours.items():  # coordinates went through float32
        assert theirs[key] == pytest.approx(value, abs=2e-3), key
    np.testing.assert_array_equal(back.trajs, store.trajs.astype(np.float32))
    np.testing.assert_array_equal(back.probs, store.probs)


def test_dgfnet_prob_edit_rules():
    np.testing.assert_allclose(dgfnet_prob_edit(np.array([.5, .2, .12, .08, .06, .04])),
                               [1, 0, 0, 0, 0, 0])  # 0.68 > 0.6
    np.testing.assert_allclose(dgfnet_prob_edit(np.array([.3, .25, .2, .15, .05, .05])),
                               [.4, .25, .2, .15, 0, 0])  # rule 1 only
    np.testing.assert_allclose(dgfnet_prob_edit(np.array([.05, .3, .25, .2, .15, .05])),
                               [.05, .3, .25, .2, .15, 0])  # slot 0's own mass is lost
    np.testing.assert_allclose(dgfnet_prob_edit(np.array([.4, .12, .11, .13, .12, .12])),
                               [.4, .12, .11, .13, .12, .12])  # nothing applies
    np.testing.assert_allclose(dgfnet_prob_edit(np.array([.42, .21, .2, .11, .03, .03])),
                               [.59, .21, .2, 0, 0, 0])  # 0.48 > .45: + p3 -> 0.59 <= 0.6
    with pytest.raises(ValueError, match="6 modes"):
        dgfnet_prob_edit(np.ones(5) / 5)


def test_prob_edit_is_opt_in(tmp_path):
    root = tmp_path / "raw"
    generate("av1", root, 4, seed=5, split="val", progress=False)
    gt, _ = load_ground_truth(SyntheticAdapter(), root, "val", tracks="focal", progress=False)
    rng = np.random.default_rng(0)
    trajs = gt.future[:, None] + rng.normal(size=(len(gt), 6, 30, 2))
    probs = rng.dirichlet(np.ones(6), len(gt))
    from trajbench.evaluation.store import Provenance

    store = PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, trajs, probs,
                            Provenance("synthetic", "val", "random"))
    plain, edited = tmp_path / "plain.h5", tmp_path / "edited.h5"
    write_submission(store, plain, "av1")
    report = write_submission(store, edited, "av1", prob_edit=True)
    assert any("DGFNet" in n for n in report.notes)
    for seq, (_, p) in read_av1(plain).items():
        r = int(np.flatnonzero(store.scenario_ids == str(seq))[0])
        np.testing.assert_array_equal(p, store.probs[r])
        np.testing.assert_array_equal(read_av1(edited)[seq][1], dgfnet_prob_edit(store.probs[r]))


def test_av1_refusals(av1_gt, noisy, tmp_path):
    store = noisy(av1_gt, seed=6, dataset="av1", split="sample")
    sixty = PredictionStore(store.scenario_ids, store.track_ids, store.categories,
                            np.concatenate([store.trajs, store.trajs], axis=2), store.probs,
                            store.provenance)
    with pytest.raises(SubmissionError, match="60 future steps, the av1 challenge scores 30"):
        write_submission(sixty, tmp_path / "x.h5", "av1")
    named = PredictionStore(np.char.add("seq", store.scenario_ids), store.track_ids,
                            store.categories, store.trajs, store.probs, store.provenance)
    with pytest.raises(SubmissionError, match="scenario seq1: AV1 sequence ids must be integers"):
        write_submission(named, tmp_path / "x.h5", "av1")
    with pytest.raises(ValueError, match="multi-world"):
        write_submission(store, tmp_path / "x.h5", "av1", multi_world=True)
    with pytest.raises(ValueError, match=r"must be named \*\.h5"):
        write_submission(store, tmp_path / "x.parquet", "av1")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.parquet").exists()
