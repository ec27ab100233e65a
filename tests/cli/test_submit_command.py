"""``trajbench submit`` and ``trajbench score --submission`` end to end on the real AV2 samples."""

from __future__ import annotations

import json

import numpy as np
import pytest
from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

from trajbench.cli import main
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.evaluation.scoring import score_store
from trajbench.evaluation.store import PredictionStore, Provenance

#: av2 0.3.6's from_parquet uses a pandas keyword that pandas 3 deprecates
pytestmark = pytest.mark.filterwarnings("ignore:The inplace keyword")


@pytest.fixture(scope="module")
def val(av2_root):
    gt, _ = load_ground_truth(Av2Adapter(), av2_root, "val", tracks="scored", progress=False)
    rng = np.random.default_rng(7)
    trajs = gt.future[:, None] + rng.normal(size=(len(gt), 6, 60, 2)).cumsum(2) * 0.5
    store = PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, trajs,
                            rng.dirichlet(np.ones(6), len(gt)), Provenance("av2", "val", "noisy"))
    return gt, store


def test_submit_then_score_submission(av2_root, val, tmp_path, capsys):
    gt, store = val
    store.write(tmp_path / "run" / "predictions.parquet")
    for multi, protocol in ((False, "av2"), (True, "av2_multi")):
        out = tmp_path / f"sub-{multi}.parquet"
        argv = ["submit", "--predictions", str(tmp_path / "run"), "--format", "av2", "--out",
                str(out), "--root", str(av2_root), "--no-progress"]
        assert main(argv + (["--multi-world"] if multi else [])) == 0
        assert f"wrote {out}: av2 {'multi-world' if multi else 'single-agent'}" in \
            capsys.readouterr().out
        assert len(ChallengeSubmission.from_parquet(out).predictions) == 19
        result = tmp_path / f"score-{multi}.json"
        assert main(["score", "--submission", str(out), "--dataset", "av2",
                     "--root", str(av2_root), "--split", "val", "--json", str(result),
                     "--no-progress"]) == 0
        printed = capsys.readouterr().out
        scored = json.loads(result.read_text())
        assert scored["protocol"] == protocol and f'"protocol": "{protocol}"' in printed
        written = PredictionStore.read(tmp_path / "run" / "predictions.parquet")  # float32
        want = score_store(written, gt, protocol=protocol)["metrics"]
        assert scored["metrics"] == pytest.approx(want, abs=1e-12)  # what the file holds


def test_refusals_name_scenario_and_track(av2_root, val, tmp_path, capsys):
    gt, store = val
    sid = store.scenarios()[0]
    partial = store.take(store.scenario_ids != sid)
    partial.write(tmp_path / "partial.parquet")
    out = tmp_path / "sub.parquet"
    assert main(["submit", "--predictions", str(tmp_path / "partial.parquet"), "--format",
                 "av2", "--out", str(out), "--root", str(av2_root), "--no-progress"]) == 2
    err = capsys.readouterr().err
    focal = gt.track_ids[(gt.scenario_ids == sid) & (gt.categories == 3)][0]
    assert f"scenario {sid}, track {focal}: scenario has no prediction" in err
    assert not out.exists()
    # without --root the store alone is fine; scoring the file then finds the gap
    assert main(["submit", "--predictions", str(tmp_path / "partial.parquet"), "--format",
                 "av2", "--out", str(out)]) == 0
    argv = ["score", "--submission", str(out), "--dataset", "av2", "--root",
            str(av2_root), "--split", "val", "--no-progress"]
    capsys.readouterr()
    assert main(argv) == 2
    assert capsys.readouterr().err == (
        f"error: {out} does not cover {av2_root / 'val'}: 1 of the split's 19 scenario(s) have "
        f"no prediction ({sid}) (--allow-partial scores the scenarios both hold and lists the "
        f"rest)\n")
    assert main(argv + ["--partial"]) == 0  # the deprecated alias of --allow-partial
    captured = capsys.readouterr()
    assert '"n": 18' in captured.out and "note: partial score (--allow-partial)" in captured.out
    assert captured.err == "warning: --partial is deprecated; use --allow-partial\n"


#: the keys of a score that must not depend on whether a store or its submission was scored
SAME = ("protocol", "num_scenarios", "num_tracks", "k", "metrics", "breakdowns", "omitted",
        "non_finite_tracks", "missing", "per_scenario", "coverage", "ground_truth_failures")


def _both(capsys, tmp_path, store_file, sub_file, root, *extra):
    """``score --predictions`` and ``score --submission`` of the same content: (exit code,
    stderr with the source path replaced, result JSON or None) of each."""
    out = []
    for flag, path in (("--predictions", store_file), ("--submission", sub_file)):
        dest = tmp_path / f"{path.stem}{flag}.json"
        dest.unlink(missing_ok=True)
        code = main(["score", flag, str(path), "--dataset", "av2", "--root", str(root),
                     "--split", "val", "--no-progress", "--json", str(dest), *extra])
        err = capsys.readouterr().err.replace(str(path), "SOURCE")
        out.append((code, err, json.loads(dest.read_text()) if dest.exists() else None))
    return out


@pytest.fixture(scope="module")
def fewer_root(av2_root, tmp_path_factory):
    """A root whose val split holds only the first 10 of the 19 sample scenarios (links)."""
    root = tmp_path_factory.mktemp("fewer")
    (root / "val").mkdir()
    for scenario in sorted((av2_root / "val").iterdir())[:10]:
        (root / "val" / scenario.name).symlink_to(scenario.resolve(), target_is_directory=True)
    return root


def test_store_and_submission_scores_agree(av2_root, fewer_root, val, tmp_path, capsys):
    gt, store = val
    ids = store.scenarios()
    scored = np.flatnonzero(store.categories == 2)[0]
    cases = {  # name: (store, submit --multi-world, score arguments, root)
        "complete": (store, False, [], av2_root),
        "complete-multi": (store, True, ["--protocol", "av2_multi"], av2_root),
        "missing-scenario": (store.take(store.scenario_ids != ids[4]), False, [], av2_root),
        "missing-scored-track": (store.take(np.arange(len(store)) != scored), True,
                                 ["--protocol", "av2_multi"], av2_root),
        "extra-scenarios": (store, False, [], fewer_root),
    }
    for name, (content, multi, extra, root) in cases.items():
        store_file = content.write(tmp_path / f"{name}.parquet")
        sub_file = tmp_path / f"{name}-sub.parquet"
        assert main(["submit", "--predictions", str(store_file), "--format", "av2", "--out",
                     str(sub_file)] + (["--multi-world"] if multi else [])) == 0, name
        capsys.readouterr()
        strict = _both(capsys, tmp_path, store_file, sub_file, root, *extra)
        partial = _both(capsys, tmp_path, store_file, sub_file, root, "--allow-partial", *extra)
        (code, _, by_store), (code2, _, by_file) = partial
        assert code == code2 == 0, name
        assert {k: by_store[k] for k in SAME} == {k: by_file[k] for k in SAME}, name
        if name.startswith("complete"):
            assert strict[0][0] == strict[1][0] == 0 and by_store["coverage"]["complete"], name
            assert strict[0][2]["metrics"] == strict[1][2]["metrics"] == by_store["metrics"]
        else:  # the same refusal, word for word
            assert strict[0][:2] == strict[1][:2] and strict[0][0] == 2, (name, strict)
            assert strict[0][1].startswith("error: SOURCE does not cover "), name
            assert not by_store["coverage"]["complete"], name
    assert partial[0][2]["coverage"]["extra_scenarios"] == ids[10:].tolist()
    assert partial[1][2]["submission"]["extra_scenarios"] == ids[10:].tolist()
