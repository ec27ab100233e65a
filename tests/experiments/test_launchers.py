"""Launchers: a two-row table through submitit's local executor (no SLURM needed), waiting and
not waiting, and a job that raises keeps its traceback in the run folder and the table."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from trajbench.experiments.launchers import LocalLauncher, SubmititLauncher, make_launcher
from trajbench.experiments.reproduce import ReproduceSetup, pending_requests, reproduce
from trajbench.experiments.specs import SCALES, Row, TableSpec
from trajbench.forecast import Forecast
from trajbench.registry import PREDICTORS

TINY = SCALES["smoke"].with_(epochs=1, batch_size=4, synthetic_train=8, synthetic_val=4,
                              precision="fp32")  # the same arithmetic on every CPU
TWO_ROWS = TableSpec(name="two_rows", title="Two rows", kind="rows", split="val",
                     metrics=("min_fde_k6", "min_ade_k6"),
                     rows=(Row("Constant velocity", "constant_velocity"),
                           Row("Agent-Base", "dgfnet_agent_base")))


def _setup(tmp_path: Path) -> ReproduceSetup:
    return ReproduceSetup(scale=TINY, workdir=tmp_path / "work", results=tmp_path / "res",
                          progress=False)


@pytest.mark.slow
def test_a_two_row_table_through_submitits_local_executor(tmp_path):
    setup = _setup(tmp_path)
    # --no-wait (with the debug executor, whose jobs only run when their result is asked for):
    # the rows are pending and name the submitted jobs; nothing ran
    launcher = SubmititLauncher(tmp_path / "work" / "submitit", cluster="debug", wait=False)
    result, _, _ = reproduce(TWO_ROWS, setup, launcher=launcher)
    assert [r.status.startswith("pending (submitted: job ") for r in result.rows] == [True, True]
    assert len(pending_requests(TWO_ROWS, setup)) == 3  # CV eval, Agent-Base train + eval
    with pytest.raises(ValueError, match="local executor stops its jobs"):
        reproduce(TWO_ROWS, setup, launcher=SubmititLauncher(tmp_path / "s", cluster="local",
                                                             wait=False))
    waiting = SubmititLauncher(tmp_path / "work" / "submitit", cluster="local",
                               options={"timeout_min": 20}, wait=True)
    result, md, js = reproduce(TWO_ROWS, setup, launcher=waiting)
    assert [r.status for r in result.rows] == ["done", "done"]
    assert pending_requests(TWO_ROWS, setup) == []
    # the same table in this process (aggregate only) reads the jobs the executor finished
    again, _, _ = reproduce(TWO_ROWS, setup, aggregate_only=True)
    for a, b in zip(result.rows, again.rows, strict=True):
        assert a.values == b.values and a.values["min_fde_k6"][0] > 0
    logs = list((tmp_path / "work" / "submitit").glob("*_log.out"))
    assert logs, "submitit wrote no job logs"
    assert json.loads(js.read_text())["rows"][1]["status"] == "done"


class _Exploding(torch.nn.Module):
    """A predictor with parameters whose forward raises (to test failure reports)."""

    consumes = ("actors",)

    def __init__(self) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch) -> Forecast:
        raise RuntimeError("boom in forward")

    def loss(self, forecast: Forecast, batch) -> dict[str, torch.Tensor]:
        raise AssertionError("never reached: forward raises first")


@pytest.fixture()
def exploding():
    name = "test_exploding_predictor"
    PREDICTORS.add(name, _Exploding, description="raises in forward")
    yield name
    PREDICTORS._entries.pop(name, None)


def test_a_failing_job_keeps_its_traceback(tmp_path, exploding):
    spec = TableSpec(name="fails", title="Fails", kind="rows", split="val",
                     metrics=("min_fde_k6",), rows=(Row("Exploding", exploding),
                                                    Row("Constant velocity",
                                                        "constant_velocity")))
    result, md, js = reproduce(spec, _setup(tmp_path), launcher=LocalLauncher())
    failed, cv = result.rows
    assert failed.status.startswith("failed: RuntimeError: boom in forward (traceback: ")
    assert failed.error is not None and "Traceback (most recent call last)" in failed.error
    assert "boom in forward" in failed.error and "_Exploding" not in failed.status
    log = Path(failed.status.rsplit("(traceback: ", 1)[1].rstrip(")"))
    assert log.name == "error.log" and "boom in forward" in log.read_text()
    assert "TrainRequest" in log.read_text()
    assert cv.status == "done"  # one failed job never stops the table
    row = json.loads(js.read_text())["rows"][0]
    assert "Traceback" in row["error"] and row["status"] == failed.status
    assert "failed: RuntimeError: boom in forward" in md.read_text()


def test_make_launcher_refuses_bad_names_and_options(tmp_path):
    with pytest.raises(ValueError, match="use local, plan or submitit"):
        make_launcher("slurmish", tmp_path)
    with pytest.raises(ValueError, match="submitit only"):
        make_launcher("local", tmp_path, {"partition": "gpu"})
    launcher = make_launcher("submitit", tmp_path, {"cluster": "local", "partition": "gpu",
                                                     "timeout_min": 5})
    assert isinstance(launcher, SubmititLauncher) and launcher.cluster == "local"
    assert launcher.executor().parameters.get("timeout_min") == 5
