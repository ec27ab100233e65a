"""AV2 submissions: av2's own ChallengeSubmission round trips, scores, validation errors."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from av2.datasets.motion_forecasting.eval.metrics import compute_brier_fde, compute_fde
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.evaluation.scoring import score_store
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.scene import TrackCategory
from trajbench.submission import (
    SubmissionError,
    break_ties,
    expected_tracks,
    submission_to_store,
    write_submission,
)

FOCAL = TrackCategory.FOCAL
#: av2 0.3.6's from_parquet uses a pandas keyword that pandas 3 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword")


def _store_from_challenge(sub: ChallengeSubmission, like: PredictionStore) -> PredictionStore:
    """A store of av2's reloaded object (categories looked up in `like`)."""
    cats = dict(zip(zip(like.scenario_ids, like.track_ids, strict=True), like.categories,
                    strict=True))
    rows = [(s, t, cats[(s, t)], traj, probs) for s, (probs, tracks) in sub.predictions.items()
            for t, traj in tracks.items()]
    return PredictionStore(*[np.array([r[i] for r in rows]) for i in range(3)],
                           np.stack([r[3] for r in rows]).astype(np.float64),
                           np.stack([r[4] for r in rows]).astype(np.float64),
                           Provenance("av2", "val", "reloaded"))


def _row(store: PredictionStore, sid: str, tid: str) -> int:
    return int(np.flatnonzero((store.scenario_ids == sid) & (store.track_ids == tid))[0])


def test_expected_tracks_match_the_scenes(av2_root, av2_val_expected):
    adapter = Av2Adapter()
    assert av2_val_expected.scenarios() == sorted(p.name for p in (av2_root / "val").iterdir())
    for path in adapter.scenario_files(av2_root, "val"):
        scene = adapter.load(path, "val")
        sid, t = scene.meta.scenario_id, scene.tracks
        scored = {i: int(c) for i, c in zip(t.ids, t.categories, strict=True) if c >= 2}
        assert av2_val_expected.tracks[sid] == scored
        assert list(av2_val_expected.tracks[sid]) == [i for i in t.ids if i in scored]
        assert av2_val_expected.focal[sid] == t.ids[list(t.categories).index(FOCAL)]


def test_single_agent_round_trip(av2_val_gt, av2_val_expected, noisy, tmp_path):
    store = noisy(av2_val_gt)
    out = tmp_path / "single.parquet"
    report = write_submission(store, out, "av2", expected=av2_val_expected)
    assert (report.num_scenarios, report.num_tracks, report.num_modes) == (19, 19, 6)
    sub = ChallengeSubmission.from_parquet(out)
    assert sorted(sub.predictions) == av2_val_expected.scenarios()
    briers = []
    for sid, (probs, tracks) in sub.predictions.items():
        focal = av2_val_expected.focal[sid]
        assert list(tracks) == [focal]
        r = _row(store, sid, focal)
        order = np.argsort(-store.probs[r], kind="stable")  # from_parquet: descending probability
        np.testing.assert_array_equal(probs, store.probs[r][order])
        np.testing.assert_array_equal(tracks[focal], store.trajs[r][order])
        gt = av2_val_gt.future[_row_gt(av2_val_gt, sid, focal)]
        best = int(np.argmin(compute_fde(tracks[focal], gt)))
        briers.append(compute_brier_fde(tracks[focal], gt, probs)[best])
    ours = score_store(store, av2_val_gt, protocol="av2")["metrics"]
    assert np.mean(briers) == pytest.approx(ours["brier_min_fde_k6"], abs=1e-12)
    for reloaded in (submission_to_store(out, "av2", "val"),
                     _store_from_challenge(sub, store)):
        assert score_store(reloaded, av2_val_gt, protocol="av2")["metrics"] == ours


def _row_gt(gt, sid: str, tid: str) -> int:
    return int(np.flatnonzero((gt.scenario_ids == sid) & (gt.track_ids == tid))[0])


def test_multi_world_round_trip(av2_root, av2_val_gt, av2_val_expected, noisy, tmp_path):
    store = noisy(av2_val_gt, seed=1)
    out = tmp_path / "multi.parquet"
    report = write_submission(store, out, "av2", multi_world=True, expected=av2_val_expected)
    total = sum(len(v) for v in av2_val_expected.tracks.values())
    assert (report.num_scenarios, report.num_tracks) == (19, total) and total > 19
    assert any("focal-track probabilities" in n for n in report.notes)
    sub = ChallengeSubmission.from_parquet(out)
    for sid, (probs, tracks) in sub.predictions.items():
        assert set(tracks) == set(av2_val_expected.tracks[sid])
        world_p = store.probs[_row(store, sid, av2_val_expected.focal[sid])]
        order = np.argsort(-world_p, kind="stable")
        np.testing.assert_array_equal(probs, world_p[order])
        for tid, traj in tracks.items():
            np.testing.assert_array_equal(traj, store.trajs[_row(store, sid, tid)][order])
    ours = score_store(store, av2_val_gt, protocol="av2_multi")["metrics"]
    back = submission_to_store(out, "av2", "val", root=av2_root, progress=False)
    assert set(back.categories.tolist()) == {int(TrackCategory.SCORED), int(FOCAL)}
    for reloaded in (back, _store_from_challenge(sub, store)):
        theirs = score_store(reloaded, av2_val_gt, protocol="av2_multi")["metrics"]
        assert theirs.keys() == ours.keys()
        for key, value in ours.items():
            assert theirs[key] == pytest.approx(value, abs=1e-12), key


def test_tied_world_probabilities(av2_val_gt, av2_val_expected, cv_val_store, tmp_path):
    """constant_velocity's prior has ties: noted, and --break-ties keeps the worlds paired."""
    store = cv_val_store
    assert len(np.unique(store.probs[0])) < 6
    out = tmp_path / "tied.parquet"
    notes = write_submission(store, out, "av2", multi_world=True,
                             expected=av2_val_expected).notes
    assert any("19 scenario(s) have tied world probabilities" in n for n in notes)
    ours = score_store(store, av2_val_gt, protocol="av2_multi")["metrics"]
    assert score_store(submission_to_store(out, "av2", "val"), av2_val_gt,
                       protocol="av2_multi")["metrics"] == ours  # file order: worlds intact
    fixed = tmp_path / "fixed.parquet"
    write_submission(store, fixed, "av2", multi_world=True, expected=av2_val_expected,
                     tie_break=True)
    sub = ChallengeSubmission.from_parquet(fixed)
    for sid, (probs, tracks) in sub.predictions.items():
        assert len(np.unique(probs)) == 6 and np.isclose(probs.sum(), 1.0)
        worlds = {tuple(_world_index(store, sid, tid, traj)) for tid, traj in tracks.items()}
        assert len(worlds) == 1, f"{sid}: tracks disagree on the world order {worlds}"
    theirs = score_store(_store_from_challenge(sub, store), av2_val_gt,
                         protocol="av2_multi")["metrics"]
    for key, value in ours.items():
        assert theirs[key] == pytest.approx(value, abs=1e-7), key


def _world_index(store, sid, tid, traj) -> list[int]:
    """The store mode of each reloaded world of one track."""
    modes = store.trajs[_row(store, sid, tid)]
    return [int(np.flatnonzero((modes == w).all(axis=(1, 2)))[0]) for w in traj]


def test_break_ties_keeps_order_and_sum():
    p = np.array([0.35, 0.15, 0.15, 0.15, 0.12, 0.08])
    q = break_ties(p)
    assert q.sum() == pytest.approx(1.0, abs=1e-15)
    assert np.all(np.diff(q[[0, 1, 2, 3, 4, 5]]) < 0)  # strictly decreasing: ties broken
    assert np.max(np.abs(q - p)) < 1e-8
    distinct = np.array([0.3, 0.25, 0.2, 0.1, 0.1 + 1e-3, 0.05 - 1e-3])
    assert break_ties(distinct) is distinct


def test_test_split_submission(av2_root, cv_test_store, tmp_path):
    expected = expected_tracks(Av2Adapter(), av2_root, "test", progress=False)
    (sid,) = expected.scenarios()
    for multi in (False, True):
        out = tmp_path / f"test-{multi}.parquet"
        write_submission(cv_test_store, out, "av2", multi_world=multi, expected=expected,
                         tie_break=True)
        sub = ChallengeSubmission.from_parquet(out)
        probs, tracks = sub.predictions[sid]
        assert list(sub.predictions) == [sid]
        want = set(expected.tracks[sid]) if multi else {expected.focal[sid]}
        assert set(tracks) == want
        assert all(t.shape == (6, 60, 2) and np.isfinite(t).all() for t in tracks.values())
        assert np.isclose(probs.sum(), 1.0)


# --- refusals ------------------------------------------------------------------------------


def _variant(store: PredictionStore, drop=None, trajs=None, probs=None) -> PredictionStore:
    keep = np.ones(len(store), bool) if drop is None else ~drop
    t = (store.trajs if trajs is None else trajs)[keep]
    p = (store.probs if probs is None else probs)[keep]
    return PredictionStore(store.scenario_ids[keep], store.track_ids[keep],
                           store.categories[keep], np.ascontiguousarray(t), p, store.provenance)


@pytest.fixture(scope="module")
def base(av2_val_gt, noisy):
    return noisy(av2_val_gt, seed=2)


def _refused(store, expected, tmp_path, multi=False, **kw) -> SubmissionError:
    out = tmp_path / "refused.parquet"
    with pytest.raises(SubmissionError) as info:
        write_submission(store, out, "av2", multi_world=multi, expected=expected, **kw)
    assert not out.exists()
    return info.value


def test_missing_scenario(base, av2_val_expected, tmp_path):
    sid = base.scenarios()[3]
    err = _refused(_variant(base, drop=base.scenario_ids == sid), av2_val_expected, tmp_path)
    assert f"scenario {sid}, track {av2_val_expected.focal[sid]}: scenario has no prediction" \
        in str(err)
    assert len(err.problems) == 1


def test_missing_scored_track(base, av2_val_expected, tmp_path):
    r = int(np.flatnonzero(base.categories == TrackCategory.SCORED)[0])
    sid, tid = base.scenario_ids[r], base.track_ids[r]
    store = _variant(base, drop=np.arange(len(base)) == r)
    err = _refused(store, av2_val_expected, tmp_path, multi=True)
    assert f"scenario {sid}, track {tid}: scored track has no prediction" in str(err)
    write_submission(store, tmp_path / "ok.parquet", "av2", expected=av2_val_expected)


def test_non_finite_coordinates(base, av2_val_expected, tmp_path):
    r = int(np.flatnonzero(base.categories == FOCAL)[5])
    trajs = base.trajs.copy()
    trajs[r, 2, 10, 1] = np.nan
    trajs[r, 4, 30, 0] = np.inf
    err = _refused(_variant(base, trajs=trajs), av2_val_expected, tmp_path)
    assert (f"scenario {base.scenario_ids[r]}, track {base.track_ids[r]}: non-finite "
            f"coordinates (first at mode 2, step 10)") in str(err)


def test_five_modes(base, av2_val_expected, tmp_path):
    p = base.probs[:, :5] / base.probs[:, :5].sum(1, keepdims=True)
    store = PredictionStore(base.scenario_ids, base.track_ids, base.categories,
                            np.ascontiguousarray(base.trajs[:, :5]), p, base.provenance)
    err = _refused(store, av2_val_expected, tmp_path)
    assert len(err.problems) == 19
    sid = base.scenarios()[0]
    assert (f"scenario {sid}, track {av2_val_expected.focal[sid]}: 5 modes, the av2 challenge "
            f"takes 6") in str(err)
    assert "... and 9 more" in str(err)


def test_59_steps(base, av2_val_expected, tmp_path):
    store = PredictionStore(base.scenario_ids, base.track_ids, base.categories,
                            np.ascontiguousarray(base.trajs[:, :, :59]), base.probs,
                            base.provenance)
    err = _refused(store, av2_val_expected, tmp_path, multi=True, max_shown=3)
    assert len(err.problems) == len(base)
    assert "59 future steps, the av2 challenge scores 60" in str(err)
    assert f"... and {len(base) - 3} more" in str(err)


def test_probabilities_not_summing_to_one(base, av2_val_expected, tmp_path):
    r = int(np.flatnonzero(base.categories == FOCAL)[7])
    probs = base.probs.copy()
    probs[r] *= 0.9
    err = _refused(_variant(base, probs=probs), av2_val_expected, tmp_path, multi=True)
    assert (f"scenario {base.scenario_ids[r]}, track {base.track_ids[r]}: world probabilities "
            f"(the focal track's) sum to 0.9, not 1") in str(err)
    other = int(np.flatnonzero(base.categories == TrackCategory.SCORED)[0])
    probs = base.probs.copy()
    probs[other] *= 0.9  # a non-focal track's own probabilities are not submitted
    write_submission(_variant(base, probs=probs), tmp_path / "ok.parquet", "av2",
                     multi_world=True, expected=av2_val_expected)
    probs = base.probs.copy()
    probs[r] += 0.5e-5 / 6  # within av2's np.isclose
    write_submission(_variant(base, probs=probs), tmp_path / "ok.parquet", "av2",
                     expected=av2_val_expected)


def test_all_problems_collected_and_extra_scenario(base, av2_val_expected, tmp_path):
    sid0, sid1 = base.scenarios()[:2]
    keep = base.scenario_ids != sid0
    renamed = np.where(base.scenario_ids == sid1, "not-a-scenario", base.scenario_ids)
    store = PredictionStore(renamed[keep], base.track_ids[keep], base.categories[keep],
                            base.trajs[keep], base.probs[keep], base.provenance)
    err = _refused(store, av2_val_expected, tmp_path)
    text = str(err)
    assert f"scenario {sid0}, track" in text and f"scenario {sid1}, track" in text
    assert "scenario not-a-scenario: not a scenario of the val split" in text
    assert len(err.problems) == 3


def test_store_checks_without_the_dataset(base, tmp_path):
    no_focal = base.scenarios()[4]
    drop = (base.scenario_ids == no_focal) & (base.categories == FOCAL)
    err = _refused(_variant(base, drop=drop), None, tmp_path)
    assert f"scenario {no_focal}: no FOCAL row in the store" in str(err)


# --- reading files that av2 would mis-read ----------------------------------------------------


def _frame(rows) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["scenario_id", "track_id", "probability",
                                       "predicted_trajectory_x", "predicted_trajectory_y"])


def test_reader_refuses_bad_files(tmp_path):
    z = np.zeros(60)
    bad_probs = [("s1", "a", p, z + i, z) for i, p in enumerate([0.7, 0.5, -0.2])]
    mismatch = [("s2", t, p, z, z) for t in ("a", "b")
                for p in ((0.6, 0.4) if t == "a" else (0.4, 0.6))]
    short = [("s3", "a", 1.0, np.zeros(59), np.zeros(59))]
    cases = {
        "neg.parquet": (bad_probs, "scenario s1: probabilities [0.7, 0.5, -0.2] are not a "
                                   "distribution"),
        "mismatch.parquet": (mismatch, "scenario s2, track b: probabilities [0.4, 0.6] differ"),
        "short.parquet": (short, "scenario s3, track a: trajectories must have 60 steps"),
    }
    for name, (rows, message) in cases.items():
        _frame(rows).to_parquet(tmp_path / name)
        with pytest.raises(SubmissionError, match=message.replace("[", r"\[").replace("]", r"\]")):
            submission_to_store(tmp_path / name, "av2", "val")


def test_local_scoring_of_a_partial_file(av2_root, base, tmp_path):
    from trajbench.evaluation.scoring import CoverageError
    from trajbench.submission.local import score_submission

    sid = base.scenarios()[5]
    part = base.take(base.scenario_ids != sid)
    out = tmp_path / "part.parquet"
    write_submission(part, out, "av2")  # no dataset: the store's rows as they are
    with pytest.raises(CoverageError, match=rf"1 of the split's 19 scenario\(s\) have no "
                                            rf"prediction \({sid}\)"):
        score_submission(out, "av2", av2_root, "val", progress=False)
    res = score_submission(out, "av2", av2_root, "val", allow_partial=True, progress=False)
    assert res["num_scenarios"] == 18 and res["submission"]["missing_scenarios"] == [sid]
    assert res["metrics"] == score_store(part, _truth(av2_root), "av2",
                                         allow_missing=True)["metrics"]
    with pytest.warns(DeprecationWarning, match="allow_partial"):
        old = score_submission(out, "av2", av2_root, "val", partial=True, progress=False)
    assert old["metrics"] == res["metrics"]


def _truth(root):
    from trajbench.evaluation.ground_truth import load_ground_truth

    return load_ground_truth(Av2Adapter(), root, "val", progress=False)[0]


@pytest.mark.parametrize("multi", [False, True])
def test_streamed_file_equals_av2s_own_writer(av2_val_gt, av2_val_expected, noisy, tmp_path,
                                              multi):
    """Chunks of 4 scenarios from a store file give the table av2's to_parquet writes."""
    import pyarrow.parquet as pq

    from trajbench.evaluation.store_files import StoreReader
    from trajbench.submission.av2 import challenge_predictions
    from trajbench.submission.check import plan_submission

    store = noisy(av2_val_gt, seed=3)
    path = store.write(tmp_path / "store.parquet")
    written = PredictionStore.read(path)  # the float32 values the file holds
    plan = plan_submission(written, "av2", multi, av2_val_expected)
    preds, _ = challenge_predictions(written, plan)
    ChallengeSubmission(predictions=preds).to_parquet(tmp_path / "theirs.parquet")
    ours = tmp_path / "ours.parquet"
    report = write_submission(StoreReader(path), ours, "av2", multi_world=multi,
                              expected=av2_val_expected, chunk_scenarios=4)
    assert report.num_scenarios == 19 and report.num_tracks == len(plan.rows)
    theirs_table = pq.read_table(tmp_path / "theirs.parquet")
    ours_table = pq.read_table(ours)
    assert ours_table.schema.remove_metadata() == theirs_table.schema.remove_metadata()
    assert ours_table.to_pydict() == theirs_table.to_pydict()  # same rows, same order
    a = ChallengeSubmission.from_parquet(ours).predictions
    b = ChallengeSubmission.from_parquet(tmp_path / "theirs.parquet").predictions
    assert a.keys() == b.keys()
    for sid in a:
        np.testing.assert_array_equal(a[sid][0], b[sid][0])
        for tid in a[sid][1]:
            np.testing.assert_array_equal(a[sid][1][tid], b[sid][1][tid])


def test_streamed_refusal_lists_problems_of_every_chunk(base, av2_val_expected, tmp_path):
    from trajbench.evaluation.store_files import StoreReader

    ids = base.scenarios()
    broken = base.take(~np.isin(base.scenario_ids, ids[[1, 17]]))  # one early, one late
    focal = np.flatnonzero(broken.categories == FOCAL)
    broken.trajs[focal[9], 0, 3] = np.nan
    path = broken.write(tmp_path / "s.parquet")
    out = tmp_path / "sub.parquet"
    with pytest.raises(SubmissionError) as info:
        write_submission(StoreReader(path), out, "av2", expected=av2_val_expected,
                         chunk_scenarios=3, source=str(path))
    text = str(info.value)
    assert "3 problem" in text and text.count("scenario has no prediction") == 2
    assert "non-finite coordinates" in text and not out.exists()


def test_chunked_reading_of_sorted_and_unsorted_files_scores_alike(av2_root, av2_val_gt,
                                                                   av2_val_expected, noisy,
                                                                   tmp_path, monkeypatch):
    """A trajbench file (sorted, read 3 scenarios at a time in batches of 50 rows) and av2's own
    writer's file of the same predictions in another scenario order (read whole, sorted) give
    the same local score, equal to the store's."""
    import trajbench.submission.av2_chunks as av2_chunks
    from trajbench.submission.av2 import challenge_predictions
    from trajbench.submission.check import plan_submission
    from trajbench.submission.local import score_submission
    from trajbench.submission.to_store import submission_store_file

    monkeypatch.setattr(av2_chunks, "READ_ROWS", 50)
    store = noisy(av2_val_gt, seed=4)
    ours = tmp_path / "ours.parquet"
    write_submission(store, ours, "av2", multi_world=True, expected=av2_val_expected)
    plan = plan_submission(store, "av2", True, av2_val_expected)
    preds, _ = challenge_predictions(store, plan)
    shuffled = dict(reversed(list(preds.items())))  # scenarios in descending order
    theirs = tmp_path / "theirs.parquet"
    ChallengeSubmission(predictions=shuffled).to_parquet(theirs)
    want = score_store(store, av2_val_gt, protocol="av2_multi")["metrics"]
    for path in (ours, theirs):
        got = score_submission(path, "av2", av2_root, "val", progress=False)
        assert got["protocol"] == "av2_multi" and got["metrics"] == pytest.approx(want,
                                                                                  abs=1e-12)
    known = set(av2_val_expected.tracks)
    a, tracks, several = submission_store_file(ours, "av2", "val", tmp_path / "a.parquet",
                                               Av2Adapter(), av2_root, known, False, 3)
    b, _, _ = submission_store_file(theirs, "av2", "val", tmp_path / "b.parquet", Av2Adapter(),
                                    av2_root, known, False, 1000)
    sa, sb = PredictionStore.read(a), PredictionStore.read(b)
    assert several and tracks == len(plan.rows) == len(sa)
    assert sa.keys().tolist() == sb.keys().tolist()
    assert sa.trajs.tobytes() == sb.trajs.tobytes() and sa.probs.tobytes() == sb.probs.tobytes()


def test_chunked_reading_names_a_bad_track(av2_val_gt, av2_val_expected, noisy, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from trajbench.submission.av2_chunks import av2_chunks

    store = noisy(av2_val_gt, seed=5)
    out = tmp_path / "multi.parquet"
    write_submission(store, out, "av2", multi_world=True, expected=av2_val_expected)
    table = pq.read_table(out)
    sids, tids = table.column("scenario_id").to_pylist(), table.column("track_id").to_pylist()
    r = next(i for i in range(6, len(sids)) if sids[i] == sids[i - 6] and tids[i] != tids[i - 6])
    probs = table.column("probability").to_numpy().copy()
    probs[r] += 0.01  # a world of a scenario's second track
    bad = tmp_path / "bad.parquet"
    pq.write_table(table.set_column(2, "probability", pa.array(probs)), bad)
    sid, tid = sids[r], tids[r]
    with pytest.raises(SubmissionError, match=rf"scenario {sid}, track {tid}: probabilities "
                                              rf".* differ from the scenario's"):
        list(av2_chunks(bad, 4))
