"""Scoring and ensembling faults, one test per case: a store of another split, a missing or an
extra scenario, a scored track without a prediction, NaN trajectories, infinite probabilities, a
root with fewer scenarios than the store, a NaN store in an ensemble, ``--drop-non-finite`` and
a store of the test split (no futures to score against).

Every refusal is one ``error:`` line with exit code 2 that names the first ids and the counts;
every accepted fault is scored by the official convention and said so in the printed summary,
with strict JSON (no NaN / Infinity tokens). The stores are built at test time from the ground
truth of the 19 real AV2 val samples (``av2_gt``): the truth plus noise, every scored track.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from stores import noisy_store

from trajbench.cli import main
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.scene import TrackCategory

TAIL = " (--allow-partial scores the scenarios both hold and lists the rest)"


def _strict(text: str):
    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")

    return json.loads(text, parse_constant=refuse)


def _with(store: PredictionStore, trajs=None, sids=None, prov=None) -> PredictionStore:
    return PredictionStore(store.scenario_ids if sids is None else sids, store.track_ids,
                           store.categories, store.trajs if trajs is None else trajs,
                           store.probs, store.provenance if prov is None else prov)


@pytest.fixture(scope="module")
def scoring_store(av2_gt) -> PredictionStore:
    """The scored tracks of the 19 val samples: truth plus drift and noise (seed 4)."""
    return noisy_store(av2_gt, seed=4)


@pytest.fixture
def scoring_run(av2_root, capsys):
    """``run(args...) -> (exit code, stdout, stderr)`` of ``trajbench score`` on the samples."""

    def run(*args: str, root: Path | None = None) -> tuple[int, str, str]:
        code = main(["score", "--dataset", "av2", "--root", str(root or av2_root),
                     "--no-progress", *args])
        out, err = capsys.readouterr()
        return code, out, err

    return run


def test_wrong_split(scoring_store, scoring_run, av2_root, tmp_path):
    path = scoring_store.write(tmp_path / "val.parquet")
    code, out, err = scoring_run("--predictions", str(path), "--split", "test")
    assert (code, out) == (2, "")
    assert err == (f"error: {path} holds predictions for split 'val' (its provenance), not "
                   f"'test': score it with --split val, or --allow-partial to score the "
                   f"scenarios both hold\n")
    ids = scoring_store.scenarios()
    code, out, err = scoring_run("--predictions", str(path), "--split", "test", "--allow-partial")
    assert (code, out) == (2, "")
    assert err == (f"error: none of the 19 scenario(s) of {path} ({ids[0]}, {ids[1]}, {ids[2]}, "
                   f"...) is a scenario of {av2_root / 'test'} (1 scenario(s)): wrong --split "
                   f"or --root?\n")


def test_missing_scenario(scoring_store, scoring_run, av2_root, tmp_path):
    gone = scoring_store.scenarios()[7]
    path = scoring_store.take(scoring_store.scenario_ids != gone).write(tmp_path / "18.parquet")
    code, out, err = scoring_run("--predictions", str(path))
    assert (code, out) == (2, "")
    assert err == (f"error: {path} does not cover {av2_root / 'val'}: 1 of the split's 19 "
                   f"scenario(s) have no prediction ({gone}){TAIL}\n")
    dest = tmp_path / "18.json"
    code, out, err = scoring_run("--predictions", str(path), "--allow-partial", "--json",
                                 str(dest))
    assert (code, err) == (0, "")
    assert out.splitlines()[-1] == (
        f"note: partial score (--allow-partial): 18 scenario(s) scored; 1 of the split's 19 "
        f"scenario(s) have no prediction ({gone}) (all ids under 'coverage' in --json)")
    result = _strict(dest.read_text())
    assert result["metrics"]["n"] == 18 and result["coverage"]["missing_scenarios"] == [gone]


def test_extra_scenario(scoring_store, scoring_run, av2_root, tmp_path):
    first = scoring_store.select(scenario_ids=scoring_store.scenarios()[:1])
    fake = "ffffffff-0000-4000-8000-000000000000"
    extra = PredictionStore.concat([scoring_store, _with(first, sids=np.full(len(first), fake))])
    path = extra.write(tmp_path / "20.parquet")
    code, out, err = scoring_run("--predictions", str(path))
    assert (code, out) == (2, "")
    assert err == (f"error: {path} does not cover {av2_root / 'val'}: 1 of its 20 scenario(s) "
                   f"are not in the split ({fake}){TAIL}\n")
    code, out, err = scoring_run("--predictions", str(path), "--allow-partial")
    assert (code, err) == (0, "")
    assert '"n": 19' in out and out.splitlines()[-1] == (
        f"note: partial score (--allow-partial): 19 scenario(s) scored; 1 of its 20 scenario(s) "
        f"are not in the split ({fake}) (all ids under 'coverage' in --json)")


def test_missing_scored_track(scoring_store, scoring_run, av2_root, tmp_path):
    rows = np.flatnonzero(scoring_store.categories == TrackCategory.SCORED)
    r = int(rows[3])
    sid, tid = scoring_store.scenario_ids[r], scoring_store.track_ids[r]
    path = scoring_store.take(np.arange(len(scoring_store)) != r).write(tmp_path / "t.parquet")
    code, out, err = scoring_run("--predictions", str(path), "--protocol", "av2_multi")
    assert (code, out) == (2, "")
    assert err == (f"error: {path} does not cover {av2_root / 'val'}: 1 scored track(s) have no "
                   f"prediction (scenario {sid} track {tid}){TAIL}\n")
    code, out, _ = scoring_run("--predictions", str(path), "--protocol", "av2_multi",
                               "--allow-partial")
    assert code == 0 and '"n": 18' in out  # av2_multi drops the incomplete scenario
    assert out.splitlines()[-1] == (
        f"note: partial score (--allow-partial): 18 scenario(s) scored; 1 scored track(s) have no "
        f"prediction (scenario {sid} track {tid}) (all ids under 'coverage' in --json)")
    # single-agent protocols score the focal track: a missing SCORED track is not scored there
    assert scoring_run("--predictions", str(path))[0] == 0
    focal = int(np.flatnonzero(scoring_store.categories == TrackCategory.FOCAL)[2])
    no_focal = scoring_store.take(np.arange(len(scoring_store)) != focal)
    path = no_focal.write(tmp_path / "f.parquet")
    code, out, err = scoring_run("--predictions", str(path))
    assert (code, out) == (2, "")
    assert err == (f"error: {path} does not cover {av2_root / 'val'}: 1 focal track(s) have no "
                   f"prediction (scenario {scoring_store.scenario_ids[focal]} track "
                   f"{scoring_store.track_ids[focal]}){TAIL}\n")


def test_nan_track(scoring_store, scoring_run, tmp_path):
    focal = np.flatnonzero(scoring_store.categories == TrackCategory.FOCAL)
    trajs = scoring_store.trajs.copy()
    trajs[focal[5]] = np.nan  # every mode of one focal track
    trajs[focal[6], :, 30] = np.nan  # one step of every mode of another
    path = _with(scoring_store, trajs=trajs).write(tmp_path / "nan.parquet")
    dest = tmp_path / "nan.json"
    code, out, err = scoring_run("--predictions", str(path), "--json", str(dest))
    assert (code, err) == (0, "")
    result = _strict(dest.read_text())
    counts = result["non_finite_tracks"]
    assert counts["min_fde_k6"] == 1 and counts["min_ade_k6"] == 2 and counts["miss_k6"] == 0
    assert result["metrics"]["min_fde_k6"] is None and result["metrics"]["min_ade_k6"] is None
    assert result["metrics"]["n"] == 19 and result["metrics"]["miss_k6"] is not None
    assert "min_fde_k6" in result["non_finite_values"]["inf"]["/metrics"]
    head = out[out.index("{"):out.index("\n}") + 2]
    assert _strict(head)["min_fde_k6"] is None
    ids = [f"scenario {scoring_store.scenario_ids[r]} track {scoring_store.track_ids[r]}"
           for r in focal[5:7]]
    infinite = ", ".join(f"{k} {v}" for k, v in counts.items() if v)
    assert out.splitlines()[-1] == (
        f"note: 2 scored track(s) have non-finite predictions ({ids[0]}, {ids[1]}); by the "
        f"official convention a non-finite mode never wins and a track without a finite kept "
        f"mode gets infinite errors (and a miss); infinite per metric (non_finite_tracks): "
        f"{infinite}; those means are infinite, null in the JSON")


def _inf_probs(store: PredictionStore, row: int, path: Path) -> Path:
    """`store` written with an infinite probability in `row` (as a foreign tool might)."""
    probs = store.probs.copy()
    probs[row, 2] = np.inf
    table = store.to_arrow("float64")
    col = pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1)), store.num_modes)
    pq.write_table(table.set_column(table.schema.get_field_index("probs"), "probs", col), path)
    return path


def test_inf_probabilities(scoring_store, scoring_run, tmp_path, capsys):
    r = 11
    path = _inf_probs(scoring_store, r, tmp_path / "inf.parquet")
    want = np.round(scoring_store.probs[r], 6).tolist()
    want[2] = float("inf")
    message = (f"error: {path}: corrupt prediction store (probs must be finite and >= 0: 1 "
               f"row(s) are not, e.g. scenario {scoring_store.scenario_ids[r]}, track "
               f"{scoring_store.track_ids[r]}: {want})\n")
    assert scoring_run("--predictions", str(path)) == (2, "", message)
    good = scoring_store.write(tmp_path / "good.parquet")
    out = tmp_path / "ens.parquet"
    assert main(["ensemble", "--predictions", str(good), str(path), "--out", str(out)]) == 2
    assert capsys.readouterr() == ("", message) and not out.exists()


def test_fewer_scenario_root(scoring_store, scoring_run, av2_root, tmp_path):
    root = tmp_path / "ten"
    (root / "val").mkdir(parents=True)
    for scenario in sorted((av2_root / "val").iterdir())[:10]:
        (root / "val" / scenario.name).symlink_to(scenario.resolve(), target_is_directory=True)
    path = scoring_store.write(tmp_path / "19.parquet")
    extra = scoring_store.scenarios()[10:]
    code, out, err = scoring_run("--predictions", str(path), root=root)
    assert (code, out) == (2, "")
    assert err == (f"error: {path} does not cover {root / 'val'}: 9 of its 19 scenario(s) are "
                   f"not in the split ({extra[0]}, {extra[1]}, {extra[2]}, ...){TAIL}\n")
    dest = tmp_path / "ten.json"
    code, out, err = scoring_run("--predictions", str(path), "--allow-partial", "--json",
                                 str(dest), root=root)
    assert (code, err) == (0, "") and '"n": 10' in out
    assert _strict(dest.read_text())["coverage"]["extra_scenarios"] == extra.tolist()


def _nan_step(store: PredictionStore, row: int) -> PredictionStore:
    trajs = store.trajs.copy()
    trajs[row, 3, 20] = np.nan  # a middle step: endpoint k-means alone would carry it on
    return _with(store, trajs=trajs, prov=Provenance("av2", "val", "broken", run_id="b"))


def test_nan_store_in_ensemble(scoring_store, av2_gt, tmp_path, capsys):
    r = 23
    good = scoring_store.write(tmp_path / "good.parquet")
    bad = _nan_step(noisy_store(av2_gt, seed=5), r).write(tmp_path / "bad.parquet")
    out = tmp_path / "ens.parquet"
    assert main(["ensemble", "--predictions", str(good), str(bad), "--out", str(out)]) == 2
    assert capsys.readouterr() == ("", (
        f"error: {bad}: scenario {scoring_store.scenario_ids[r]}, track "
        f"{scoring_store.track_ids[r]}: non-finite trajectory (mode 3, step 20) (1 track(s) of "
        f"this store); refusing to ensemble it (--drop-non-finite / drop_non_finite=True leaves "
        f"such candidates out)\n"))
    assert not out.exists()


def test_drop_non_finite(scoring_store, scoring_run, av2_gt, tmp_path, capsys):
    good = scoring_store.write(tmp_path / "good.parquet")
    bad = _nan_step(noisy_store(av2_gt, seed=5), 23).write(tmp_path / "bad.parquet")
    inf = _inf_probs(noisy_store(av2_gt, seed=6), 40, tmp_path / "inf.parquet")
    out = tmp_path / "ens.parquet"
    argv = ["ensemble", "--predictions", str(good), str(bad), str(inf), "--out", str(out),
            "--drop-non-finite", "--no-progress"]
    assert main(argv) == 0
    assert capsys.readouterr() == (
        f"ensemble of 3 stores ({len(scoring_store)} tracks; dropped 2 non-finite candidate "
        f"set(s) (12 modes) in 2 track(s)): {out}\n", "")
    merged = PredictionStore.read(out)
    assert np.isfinite(merged.trajs).all() and np.isfinite(merged.probs).all()
    assert merged.provenance.extra["dropped_non_finite"] == {
        "candidates": 2, "modes": 12, "tracks": 2, "scenarios": 2, "by_member": [0, 1, 1]}
    assert [m["extra"].get("non_finite_probs_rows") for m in
            merged.provenance.extra["members"]] == [None, None, 1]
    code, printed, err = scoring_run("--predictions", str(out))
    assert (code, err) == (0, "") and "note:" not in printed and '"n": 19' in printed


def test_split_without_futures(scoring_run, av2_root, tmp_path):
    from trajbench.datasets.argoverse2 import Av2Adapter

    adapter = Av2Adapter()
    (file,) = adapter.scenario_files(av2_root, "test")
    meta = adapter.load(file, "test").meta
    store = PredictionStore(np.array([meta.scenario_id]), np.array(["x"]),
                            np.array([TrackCategory.FOCAL], np.int8), np.zeros((1, 6, 60, 2)),
                            np.full((1, 6), 1 / 6), Provenance("av2", "test", "zeros"))
    path = store.write(tmp_path / "test.parquet")
    assert scoring_run("--predictions", str(path)) == (2, "", (
        f"error: {meta.source or meta.scenario_id}: scenario {meta.scenario_id} of split 'test' "
        f"has no future steps (a test split?); ground truth needs a split with futures (train / "
        f"val)\n"))
