"""DGFNet training dynamics against the reference test vectors (issue 13).

``../shared/fixtures/dgfnet-reference`` holds, besides the forward-pass vectors that
``test_dgfnet_parity.py`` checks, the reference's float64 gradients of its total loss w.r.t. every
parameter (``grads.pt``, stored as float32) and a 30-step Adam loss trajectory (``adam.pt``). Both
are reproduced here in float64 (model, weights, inputs, and ``torch.set_default_dtype`` as the
reference needed), eval mode (no dropout), on the fixture batch converted by
`padded_batch_from_reference`.

Tolerances (measured on CPU, float64; see the constants below):

* gradients: ours rounded-to-float32 equals the stored value for 99.99 % of the 4,458,022
  entries; after allowing the half-ulp of the float32 storage, the largest residual is 3.9e-16 of
  the tensor's largest entry (asserted: 1e-13). The plain error relative to the tensor's largest
  entry is 5.6e-8, i.e. the float32 storage rounding (asserted: 2^-24 ~ 6.0e-8).
  ``trajectory_decoder_final.cls.6.bias`` has a true gradient of zero: ~1e-18 on both sides,
  compared absolutely (asserted: 1e-15).
* Adam: the total loss, ``reg_loss`` and ``reg_loss_final`` within 5.2e-16 relative at every
  one of the 31 points (asserted: 1e-13). The max-margin ``cls_loss`` is a small hinge term
  whose relative error is amplified where it nearly vanishes: 9.2e-15 of its largest value
  (asserted: 1e-13), 6.3e-14 pointwise at its smallest non-zero point, 0.0042 at step 14
  (asserted: 1e-12); the 16 points where it is exactly zero in the reference are exactly zero in
  ours (asserted: 1e-15 absolute). Run with one thread; with two, the worst numbers are 3.4e-16
  (total) and 5.2e-15 (``cls_loss`` pointwise).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch
from dgfnet_reference import padded_batch_from_reference

from trajbench.predictors.dgfnet import DGFNet, load_reference_state_dict
from trajbench.predictors.dgfnet.importer import map_reference_key

FIXTURES = Path(__file__).resolve().parents[2].parent / "shared" / "fixtures" / "dgfnet-reference"

ZERO_GRAD_PARAM = "trajectory_decoder_final.cls.6.bias"
KEY_BIAS_SUFFIX = ".multiheadattention.key.bias"
GRAD_RESIDUAL_TOL = 1e-13  # beyond float32 storage rounding, relative to the tensor's max
GRAD_STORAGE_TOL = 2.0**-24  # plain error relative to the tensor's max (float32 storage)
ZERO_GRAD_ATOL = 1e-15
ADAM_RTOL = 1e-13  # pointwise relative; for cls_loss relative to its largest value
ADAM_CLS_POINTWISE_RTOL = 1e-12
ADAM_ZERO_ATOL = 1e-15
DEFAULT_DTYPE = torch.get_default_dtype()  # what the fixtures must restore
LOSS_TERMS = {
    "loss": "losses",
    "reg_loss": "reg_loss",
    "reg_loss_final": "reg_loss_final",
    "cls_loss": "cls_loss",
}


def _load(name: str):
    return torch.load(FIXTURES / name, weights_only=True)


@contextmanager
def _float64_single_thread() -> Iterator[None]:
    """Default dtype float64 (as the reference needed) and one intra-op thread; both restored.

    One thread because the runs are small: on a busy 2-core machine two OpenMP threads made the
    Adam run ~10x slower (spinning), one thread keeps it at ~25 s.
    """
    old_dtype, old_threads = torch.get_default_dtype(), torch.get_num_threads()
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_default_dtype(old_dtype)
        torch.set_num_threads(old_threads)


def _to_float64(value):
    if isinstance(value, list | tuple):
        return [_to_float64(v) for v in value]
    return value.double() if value.is_floating_point() else value


@pytest.fixture(scope="module")
def fixture_files() -> dict:
    if not FIXTURES.parent.is_dir():
        pytest.skip(f"reference fixtures folder not found at {FIXTURES.parent}")
    return {name: _load(f"{name}.pt") for name in ("weights", "inputs", "grads", "adam")}


def _float64_model_and_batch(files: dict):
    """Our DGFNet with the reference weights, eval mode, and the fixture batch, all float64.
    Call under `_float64_single_thread`."""
    model = DGFNet()
    ignored = load_reference_state_dict(model, {k: v.double() for k, v in files["weights"].items()})
    assert ignored == []
    model.eval()
    assert all(p.dtype == torch.float64 for p in model.parameters())
    inputs = {k: _to_float64(v) for k, v in files["inputs"].items()}
    batch = padded_batch_from_reference(inputs)
    assert batch["rpe"].dtype == torch.float64
    return model, batch


@pytest.fixture(scope="module")
def float64_gradients(fixture_files) -> dict:
    """Reference name → (our parameter name, our float64 gradient or None), from one backward
    pass of our total loss in float64 / eval mode; the default dtype is restored afterwards."""
    with _float64_single_thread():
        model, batch = _float64_model_and_batch(fixture_files)
        loss = model.loss(model(batch), batch)["loss"]
        loss.backward()
    ours = dict(model.named_parameters())
    # the importer maps reference → ours (`map_reference_key`); invert it over the reference keys
    to_ref = {map_reference_key(k.removeprefix("module.")): k for k in fixture_files["weights"]}
    assert len(to_ref) == len(fixture_files["weights"]), "the key mapping must be one-to-one"
    assert set(to_ref) == set(ours), "every parameter of ours must have a reference name"
    return {to_ref[name]: (name, p.grad) for name, p in ours.items()}


def test_default_dtype_restored_after_reference_fixture(float64_gradients):
    assert torch.get_default_dtype() == DEFAULT_DTYPE


def test_gradient_keys_cover_reference(float64_gradients, fixture_files):
    ref_grads, weights = fixture_files["grads"], fixture_files["weights"]
    assert len(ref_grads) == 652
    key_biases = set(weights) - set(ref_grads)
    assert len(key_biases) == 18
    assert all(k.endswith(KEY_BIAS_SUFFIX) for k in key_biases)
    assert set(ref_grads) <= set(weights)
    # every reference gradient has a counterpart gradient of ours
    assert set(ref_grads) == set(float64_gradients) - key_biases
    missing = [k for k in ref_grads if float64_gradients[k][1] is None]
    assert missing == []


def test_key_projection_biases_have_no_gradient_parity(float64_gradients, fixture_files):
    key_biases = set(fixture_files["weights"]) - set(fixture_files["grads"])
    assert {k for k in float64_gradients if k.endswith(KEY_BIAS_SUFFIX)} == key_biases
    for ref_name in sorted(key_biases):
        ours_name, grad = float64_gradients[ref_name]
        assert ours_name.endswith(".key.bias")
        assert grad is None or torch.count_nonzero(grad) == 0, ref_name


def test_zero_true_gradient_matches_reference_absolutely(float64_gradients, fixture_files):
    ref = fixture_files["grads"][ZERO_GRAD_PARAM].double()
    ours = float64_gradients[ZERO_GRAD_PARAM][1]
    assert ours is not None
    assert ref.abs().max() <= ZERO_GRAD_ATOL
    assert (ours - ref).abs().max() <= ZERO_GRAD_ATOL


def test_float64_gradients_match_reference(float64_gradients, fixture_files):
    inf = torch.tensor(float("inf"), dtype=torch.float32)
    worst_plain, worst_residual, failures = 0.0, 0.0, []
    for ref_name, ref32 in fixture_files["grads"].items():
        if ref_name == ZERO_GRAD_PARAM:
            continue
        ours = float64_gradients[ref_name][1]
        assert ours is not None and ours.shape == ref32.shape, ref_name
        scale = float(ref32.abs().max())
        assert scale > 0, ref_name
        err = (ours - ref32.double()).abs()
        # the reference's float64 gradient lies within half a float32 ulp of the stored value
        half_ulp = 0.5 * (torch.nextafter(ref32.abs(), inf) - ref32.abs()).double()
        plain = float(err.max()) / scale
        residual = float((err - half_ulp).clamp_min(0).max()) / scale
        worst_plain, worst_residual = max(worst_plain, plain), max(worst_residual, residual)
        if plain > GRAD_STORAGE_TOL or residual > GRAD_RESIDUAL_TOL:
            failures.append((ref_name, plain, residual))
    assert failures == [], (
        f"{len(failures)} gradients differ (name, error/max, residual beyond float32 storage/max):"
        f" {sorted(failures, key=lambda f: -f[2])[:5]}"
    )
    assert worst_plain <= GRAD_STORAGE_TOL and worst_residual <= GRAD_RESIDUAL_TOL


def test_adam_trajectory_matches_reference(fixture_files):
    adam = fixture_files["adam"]
    assert adam["steps"] == 30 and adam["dtype"] == "float64"
    assert adam["mode"].startswith("eval")
    history: dict[str, list[float]] = {term: [] for term in LOSS_TERMS}
    threads_before = torch.get_num_threads()  # other tests may have changed it: compare to now
    with _float64_single_thread():
        model, batch = _float64_model_and_batch(fixture_files)
        opt = torch.optim.Adam(
            model.parameters(), lr=adam["lr"], betas=(0.9, 0.999), eps=1e-8, weight_decay=0
        )
        for step in range(adam["steps"] + 1):  # the loss before each step and after the last
            opt.zero_grad(set_to_none=True)
            losses = model.loss(model(batch), batch)
            for term in LOSS_TERMS:
                history[term].append(losses[term].item())
            if step < adam["steps"]:
                losses["loss"].backward()
                opt.step()
    assert torch.get_default_dtype() == DEFAULT_DTYPE
    assert torch.get_num_threads() == threads_before
    for term, ref_key in LOSS_TERMS.items():
        ref = adam[ref_key]
        ours = torch.tensor(history[term], dtype=torch.float64)
        assert ours.shape == ref.shape == (31,)
        zero = ref == 0
        assert (ours[zero].abs() <= ADAM_ZERO_ATOL).all(), (term, ours[zero])
        err = (ours - ref).abs()
        rel = err[~zero] / ref[~zero].abs()
        if term == "cls_loss":
            assert err.max() <= ADAM_RTOL * ref.abs().max(), (term, float(err.max()))
            assert rel.max() <= ADAM_CLS_POINTWISE_RTOL, (term, float(rel.max()))
        else:
            assert not zero.any(), term
            assert rel.max() <= ADAM_RTOL, (term, float(rel.max()), int(rel.argmax()))
