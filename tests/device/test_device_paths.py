"""Every registered predictor on a (virtual) CUDA device, through the engine's own code paths:
a training step (forward, loss, backward, Adam; `trajbench.engine.loop.train_step`), the
validation metrics (`validate`), `predict_store`, the ensemble of two stores and one closed-loop
policy step. Each fails on a host-created tensor meeting a device tensor and on ``.numpy()`` of
a device tensor (`virtual_device.DeviceViolation`), and asserts the host-sync budget: at most 4
per training step and 2 per evaluation batch, the syncs listed in the message.

The negative control puts back the crash the suite was written for (DGFNet's attention key
bias created on the host) and expects the suite's training step to fail.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from small_configs import build_small
from virtual_device import DeviceViolation, virtual_device

from trajbench.data.batch import collate_scenes
from trajbench.engine import data as engine_data
from trajbench.engine.distributed import DistInfo
from trajbench.engine.loop import train_step
from trajbench.engine.predict import predict_store
from trajbench.engine.validate import validate
from trajbench.evaluation.ensemble_stores import ensemble_stores
from trajbench.evaluation.store import Provenance
from trajbench.registry import DATASETS, PREDICTORS
from trajbench.sim.env import ClosedLoopEnv
from trajbench.sim.policy import PredictAndCommitPolicy

NAMES = PREDICTORS.names()
#: host syncs allowed per training step (forward + loss + backward + Adam + the logged values)
TRAIN_BUDGET = 4
#: host syncs allowed per evaluation batch (forward + the one copy of the results)
EVAL_BUDGET = 2


def _trainable(name: str) -> bool:
    return any(p.requires_grad for p in build_small(name).parameters())


TRAINABLE = [n for n in NAMES if _trainable(n)]


def _with_rpe(model) -> bool:
    return "rpe" in getattr(model, "consumes", ("rpe",))


def _batch(model, dataset, rows=(0, 1, 2)):
    return collate_scenes([dataset[i] for i in rows], with_rpe=_with_rpe(model))


def test_the_trainable_predictors_are_all_but_the_parameter_free_ones():
    assert set(NAMES) - set(TRAINABLE) == {"constant_velocity"}
    assert not list(build_small("constant_velocity").parameters())


@pytest.mark.parametrize("name", TRAINABLE)
def test_training_step(name, device_split):
    _, dataset = device_split
    model = build_small(name)
    before = {k: v.detach().clone() for k, v in model.state_dict().items()}
    with virtual_device() as mode:
        mode.tag(model)
        ctx = SimpleNamespace(model=model, ddp_model=model, precision="fp32",
                              optimizer=torch.optim.Adam(model.parameters(), lr=1e-3),
                              info=DistInfo(0, 1, 0, mode.device, False))
        batch = engine_data.to_device(_batch(model, dataset), mode.device)
        mode.reset()
        names, values = train_step(ctx, batch)
        terms = dict(zip(names, values.tolist(), strict=True))  # the loop's one read
        syncs = mode.report()
        assert len(mode.syncs) <= TRAIN_BUDGET, syncs
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        assert grads and all(mode.is_device(g) for g in grads)
        assert all(mode.is_device(p) for p in model.parameters())
    assert math.isfinite(terms["loss"]) and terms["loss"] > 0
    moved = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    assert moved, "the Adam step changed nothing"


@pytest.mark.parametrize("name", NAMES)
def test_validation(name, device_split):
    _, dataset = device_split
    model = build_small(name)
    batches = engine_data.val_batches(len(dataset), 2)
    with virtual_device() as mode:
        mode.tag(model)
        loader = engine_data.loader(dataset, batches, _with_rpe(model), 0, mode.device)
        mode.reset()
        result = validate(model, loader, DistInfo(0, 1, 0, mode.device, False))
        assert len(mode.syncs) <= EVAL_BUDGET * len(batches), mode.report()
    assert result.metrics["n"] == len(dataset) and len(result.scenarios) == len(dataset)
    assert all(math.isfinite(v) for s in result.scenarios.values() for v in s.values())


@pytest.mark.parametrize("name", NAMES)
def test_predict_and_ensemble(name, device_split):
    _, dataset = device_split
    stores = []
    with virtual_device() as mode:
        for seed in (0, 1):
            model = mode.tag(build_small(name, seed).eval())
            mode.reset()
            stores.append(predict_store(model, dataset, Provenance("synthetic", "val", name),
                                        batch_size=2, device=mode.device, progress=False,
                                        num_workers=0))
            assert len(mode.syncs) <= EVAL_BUDGET * 2, mode.report()
        ensembled = ensemble_stores(stores, k=6)
    assert len(ensembled.scenarios()) == len(dataset)
    for store in (*stores, ensembled):
        assert isinstance(store.trajs, np.ndarray) and np.isfinite(store.trajs).all()
        np.testing.assert_allclose(store.probs.sum(-1), 1.0, atol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_closed_loop_policy_step(name, device_split):
    root, _ = device_split
    adapter = DATASETS.get("synthetic").build()
    env = ClosedLoopEnv(adapter.load(adapter.scenario_files(root, "val")[0], "val"))
    env.reset(seed=0)
    with virtual_device() as mode:
        model = mode.tag(build_small(name).eval())
        policy = PredictAndCommitPolicy(model, replan=10, device=mode.device)
        policy.reset(env)
        mode.reset()
        actions = policy(env)
        assert len(mode.syncs) <= EVAL_BUDGET, mode.report()
    assert policy.forwards == 1 and set(actions) == set(env.agents)
    assert all(isinstance(a, np.ndarray) and np.isfinite(a).all() for a in actions.values())


def test_a_host_created_key_bias_fails_the_suite(monkeypatch, device_split):
    """Negative control: DGFNet's fusion key bias made on the host, as before the fix (a
    zeros tensor without the mask's device, masked with the device mask)."""
    from trajbench.predictors.dgfnet import fusion

    def host_key_bias(valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        return torch.zeros(valid.shape, dtype=dtype).masked_fill(~valid, float("-inf"))

    monkeypatch.setattr(fusion, "key_bias", host_key_bias)
    with pytest.raises(DeviceViolation, match="masked_fill"):
        test_training_step("dgfnet", device_split)
