"""``torchrun`` with gloo, 2 CPU processes: completes, rank 0 writes, validation covers every
scenario once, and the run is the same optimisation as one process on the same global batch
(``--batch-size`` is global and the loss is normalised over both ranks): the same run id, the
same logged loss at each of the 4 steps (rtol 1e-6; normalising per rank, as before, moved
step 1 by 1e-2) and, after the 4 steps, the same weights to 1e-6.

The weights hold to 1e-6 for all but a few elements: Adam's step ``m / sqrt(v)`` is about
``+-lr`` whatever the gradient's size, so an element whose gradient is near zero at some step
(summed in a different order on two ranks than in one process) may step the other way. Those
are at most 0.5 % of the elements, each within ``3 * sum(lr)`` (Adam's largest step).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
from pathlib import Path

import torch
from conftest import python_cmd, train_args

from trajbench.cli import main
from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.engine.data import epoch_batches
from trajbench.engine.loop import seed_everything
from trajbench.engine.runs import RunSpec, build_predictor, load_checkpoint, read_config

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _noise_only(spec: RunSpec, cache: Path) -> set[str]:
    """Names of the parameters whose gradient on the first batch is only rounding noise (below
    1e-7: e.g. the last classifier bias, which shifts all mode logits alike and so cannot change
    the softmax). Adam turns such noise into steps of about lr, different in every summation
    order, so no two runs can match them."""
    seed_everything(spec.seed)
    model = build_predictor(spec.predictor, spec.predictor_config)
    model.train()
    data = SceneDataset(cache, mirror_mode=spec.mirror, mirror_prob=spec.mirror_prob,
                        seed=spec.seed)
    data.set_epoch(0)
    batch = collate_scenes([data[i] for i in epoch_batches(len(data), spec.batch_size,
                                                             spec.seed, 0)[0]])
    model.loss(model(batch), batch)["loss"].backward()
    return {name for name, p in model.named_parameters()
            if p.grad is None or float(p.grad.abs().max()) < 1e-7}


def test_torchrun_two_processes(engine_data, workdir):
    run_dir = workdir / "ddp"
    args = train_args(engine_data, workdir, "ddp", epochs=2, batch=4,
                      extra=("--set", "dropout=0"))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = python_cmd("-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                     str(_free_port()), "-m", "trajbench", *args)
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.count("run ") == 1  # only rank 0 reports

    config = read_config(run_dir)
    spec = RunSpec.from_dict(config["spec"])
    assert spec.world_size == 2 and spec.batch_size == 4
    names = sorted(p.name for p in run_dir.iterdir())
    assert not [n for n in names if ".tmp-" in n]
    assert {"DONE", "best.pt", "last.pt", "metrics.json", "log.jsonl"} <= set(names)
    lines = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines if x["kind"] == "step"] == [0, 1, 2, 3]  # one writer
    assert [x["epoch"] for x in lines if x["kind"] == "epoch"] == [0, 1]
    scenarios = json.loads((run_dir / "val_last.json").read_text())
    assert sorted(scenarios) == ["1", "2", "3", "4"]  # every val scenario, exactly once
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["final"]["n"] == 4

    assert main(train_args(engine_data, workdir, "one", epochs=2, batch=4,
                           extra=("--set", "dropout=0"))) == 0
    one_config = read_config(workdir / "one")
    assert one_config["spec"]["world_size"] == 1
    assert one_config["run_id"] == config["run_id"]  # the world size is not in the id
    one_lines = [json.loads(x) for x in (workdir / "one" / "log.jsonl").read_text().splitlines()]
    logged = [x["loss"] for x in lines if x["kind"] == "step"]
    torch.testing.assert_close(torch.tensor(logged),
                               torch.tensor([x["loss"] for x in one_lines if x["kind"] == "step"]),
                               rtol=1e-6, atol=1e-6)

    caches = list((workdir / "cache").glob("av1-train-*"))
    assert len(caches) == 1
    noise = _noise_only(spec, caches[0])
    two = load_checkpoint(run_dir / "last.pt")["model"]
    one = load_checkpoint(workdir / "one" / "last.pt")["model"]
    assert len(noise) < 0.05 * len(one), noise
    bound = 3 * sum(x["lr"] for x in one_lines if x["kind"] == "step")
    flipped, total = 0, 0
    for key, value in one.items():
        if key in noise or not value.is_floating_point():
            continue
        gap = (two[key] - value).abs()
        assert float(gap.max()) <= bound, (key, float(gap.max()), bound)
        flipped += int((gap > 1e-6).sum())
        total += gap.numel()
    assert flipped <= 0.005 * total, f"{flipped} of {total} weights differ by more than 1e-6"
