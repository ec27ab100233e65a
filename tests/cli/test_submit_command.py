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
        want = score_store(store, gt, protocol=protocol)["metrics"]
        assert scored["metrics"] == pytest.approx(want, abs=1e-12)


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
    assert f"scenario {sid}: scenario has no prediction" in capsys.readouterr().err
    assert main(argv + ["--partial"]) == 0
    assert '"n": 18' in capsys.readouterr().out
