"""``torchrun`` with gloo, 2 CPU processes: completes, rank 0 writes, validation covers every
scenario once, and the run equals a single-process emulation of DDP (per-rank losses, averaged
gradients) step for step.

The 2-process run is *not* equal to a 1-process run with the same global batch: each rank's
loss is normalised by its own agents / valid steps (the DGFNet loss pools the batch), and DDP
averages the two gradients, while one process normalises over the whole batch. So the check
compares against the mean of the two per-rank losses on the same initial weights.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
from pathlib import Path

import torch
from conftest import python_cmd, train_args

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.engine.data import epoch_batches
from trajbench.engine.loop import seed_everything
from trajbench.engine.runs import RunSpec, build_predictor, load_checkpoint, read_config
from trajbench.engine.schedule import PolylineLR

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _emulate(spec: RunSpec, cache: Path) -> tuple[list[float], dict[str, torch.Tensor], set]:
    """Single-process DDP emulation: step losses (mean over ranks), the final weights and the
    names of the parameters whose gradient is only rounding noise (below 1e-7 at every step:
    e.g. the last classifier bias, which shifts all mode logits alike and so cannot change the
    softmax; Adam blows such noise up to steps of about lr, which no emulation can match)."""
    seed_everything(spec.seed)
    model = build_predictor(spec.predictor, spec.predictor_config)
    model.train()
    lr_at = PolylineLR(tuple(spec.lr["milestones"]), tuple(spec.lr["values"]))
    opt = torch.optim.Adam(model.parameters(), lr=lr_at(0))
    data = SceneDataset(cache, mirror_mode=spec.mirror, mirror_prob=spec.mirror_prob,
                        seed=spec.seed)
    world, losses = spec.world_size, []
    named = list(model.named_parameters())
    params = [p for _, p in named]
    peak = [0.0] * len(params)
    for epoch in range(spec.epochs):
        for group in opt.param_groups:
            group["lr"] = lr_at(epoch)
        data.set_epoch(epoch)
        shards = [epoch_batches(len(data), spec.batch_size, spec.seed, epoch, world, r)
                  for r in range(world)]
        for step in range(len(shards[0])):
            grads, step_loss = [None] * len(params), 0.0
            for r in range(world):
                batch = collate_scenes([data[i] for i in shards[r][step]])
                loss = model.loss(model(batch), batch)["loss"]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                step_loss += float(loss.detach()) / world
                for i, p in enumerate(params):
                    if p.grad is not None:
                        g = p.grad.detach().clone()
                        grads[i] = g if grads[i] is None else grads[i] + g
            for i, (p, g) in enumerate(zip(params, grads, strict=True)):
                p.grad = None if g is None else g / world
                if g is not None:
                    peak[i] = max(peak[i], float(p.grad.abs().max()))
            opt.step()
            losses.append(step_loss)
    noise = {name for (name, _), g in zip(named, peak, strict=True) if g < 1e-7}
    return losses, model.state_dict(), noise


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

    caches = list((workdir / "cache").glob("av1-train-*"))
    assert len(caches) == 1
    losses, weights, noise = _emulate(spec, caches[0])
    logged = [x["loss"] for x in lines if x["kind"] == "step"]
    torch.testing.assert_close(torch.tensor(logged), torch.tensor(losses), rtol=1e-5, atol=1e-6)
    trained = load_checkpoint(run_dir / "last.pt")["model"]
    assert len(noise) < 0.05 * len(weights), noise
    for key, value in weights.items():
        if key in noise:
            continue
        torch.testing.assert_close(trained[key], value, rtol=1e-4, atol=1e-5, msg=key)
