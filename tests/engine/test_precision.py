"""Precisions (`trajbench.precision`): hardware detection, ``auto``, the slow-bf16 warning, run
ids (fp32 ids unchanged, bf16 ids their own) and a 1-epoch bf16 train + eval end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import train_args

from trajbench import precision as P
from trajbench.cli import main
from trajbench.engine import evaluate
from trajbench.engine.api import evaluation_id, resolve_train
from trajbench.engine.requests import EvalRequest, TrainRequest
from trajbench.engine.runs import RunSpec, hashed_fields, read_config, run_hash, spec_diff
from trajbench.io import stable_digest

SAPPHIRE_RAPIDS = ("model name\t: Intel(R) Xeon(R) Platinum 8480+\n"
                   "flags\t\t: fpu sse2 avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n")
EPYC_ZEN2 = ("model name\t: AMD EPYC 7B12 64-Core Processor\n"
             "flags\t\t: fpu sse2 avx2 fma\n")
#: bf16 hardware (AVX512-BF16) without AMX: bf16 runs, but does not pay (`CpuInfo.bf16_pays`)
EPYC_ZEN4 = ("model name\t: AMD EPYC\n"
             "flags\t\t: fpu sse2 avx2 avx512f avx512_vnni avx512_bf16\n")
#: a spec built by hand (no data needed); its fp32 id was computed with the trajbench before
#: precisions existed (``git show 81a883d:trajbench/engine/runs.py``)
SPEC = dict(predictor="dgfnet", predictor_config={"d_embed": 16, "tau": 5.0}, dataset="av1",
            root="/data/av1", options={"map_dir": "/maps", "map_radius": 30}, layout="av1",
            feature_config={"layout": "av1"}, data={"train": "abc", "val": "def"}, seed=0,
            epochs=1, batch_size=2, lr={"milestones": [0.0], "values": [1e-3]})
FP32_ID_BEFORE_PRECISIONS = "bd04a5ec9bdb2d33"


@pytest.fixture
def no_bf16_cpu(monkeypatch):
    """This process sees an AVX2-only CPU (and no warning printed yet)."""
    monkeypatch.setattr(P, "cpu_info", lambda: P.parse_cpuinfo(EPYC_ZEN2, "AVX2"))
    monkeypatch.setattr(P, "_warned", set())


@pytest.fixture
def bf16_cpu(monkeypatch):
    monkeypatch.setattr(P, "cpu_info", lambda: P.parse_cpuinfo(SAPPHIRE_RAPIDS, "AVX512"))


def test_cpu_detection_needs_a_bf16_flag_and_avx512_kernels():
    spr = P.parse_cpuinfo(SAPPHIRE_RAPIDS, "AVX512")
    assert spr.model == "Intel(R) Xeon(R) Platinum 8480+" and spr.bf16
    assert {"avx512_bf16", "amx_bf16", "amx_tile"} <= set(spr.flags)
    assert not P.parse_cpuinfo(EPYC_ZEN2, "AVX2").bf16
    assert not P.parse_cpuinfo(SAPPHIRE_RAPIDS, "AVX2").bf16  # torch's kernels capped at AVX2
    assert not P.parse_cpuinfo("", "AVX512").bf16  # no /proc/cpuinfo: no claim
    assert spr.bf16_pays
    zen4 = P.parse_cpuinfo(EPYC_ZEN4, "AVX512")
    assert zen4.bf16 and not zen4.bf16_pays  # AVX512-BF16 without AMX
    here = P.cpu_info()
    assert here.capability == torch.backends.cpu.get_cpu_capability()
    written = json.loads(json.dumps(here.to_dict()))
    assert written["bf16"] == here.bf16 and written["bf16_pays"] == here.bf16_pays


def test_auto_resolves_to_what_the_hardware_has(bf16_cpu, monkeypatch, capsys):
    assert P.resolve("auto", "cpu") == "bf16"
    assert P.resolve("fp32", "cpu") == "fp32" and P.resolve("bf16", "cpu") == "bf16"
    monkeypatch.setattr(P, "cpu_info", lambda: P.parse_cpuinfo(EPYC_ZEN2, "AVX2"))
    assert P.resolve("auto", "cpu") == "fp32"
    monkeypatch.setattr(P, "cpu_info", lambda: P.parse_cpuinfo(EPYC_ZEN4, "AVX512"))
    monkeypatch.setattr(P, "_warned", set())
    assert P.resolve("auto", "cpu") == "fp32"  # bf16 hardware, but it does not pay
    assert P.resolve("bf16", "cpu") == "bf16"
    assert capsys.readouterr().err == ""  # bf16 hardware: no slow-bf16 warning
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        P.resolve("fp16", "cpu")


def test_auto_on_this_machine_follows_its_cpu():
    if torch.cuda.is_available():
        pytest.skip("auto resolves for CUDA here")
    assert P.resolve("auto", "auto") == ("bf16" if P.cpu_info().bf16_pays else "fp32")


def test_bf16_without_bf16_hardware_warns_once_and_runs(no_bf16_cpu, capsys):
    assert P.resolve("bf16", "cpu") == "bf16"
    assert P.resolve("bf16", "cpu") == "bf16"
    assert P.resolve("auto", "cpu") == "fp32"
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("warning: --precision bf16 on hardware without bf16")
    assert "AMD EPYC 7B12" in lines[0] and "12x slower" in lines[0]


def test_fp32_keeps_the_run_id_and_bf16_gets_its_own():
    fp32 = RunSpec(**SPEC)
    assert fp32.precision == "fp32" and "precision" not in hashed_fields(fp32)
    assert run_hash(fp32) == FP32_ID_BEFORE_PRECISIONS
    written_before = {k: v for k, v in fp32.to_dict().items() if k != "precision"}
    assert run_hash(RunSpec.from_dict(written_before)) == FP32_ID_BEFORE_PRECISIONS
    bf16 = RunSpec(**SPEC, precision="bf16")
    assert hashed_fields(bf16)["precision"] == "bf16"
    assert run_hash(bf16) != run_hash(fp32)
    assert spec_diff(fp32, bf16) == ["precision"]
    assert evaluation_id("cv", {}, {}, "d", 0, "val") == stable_digest(
        {"predictor": "cv", "config": {}, "feature_config": {}, "data": "d", "seed": 0,
         "split": "val"})
    assert evaluation_id("cv", {}, {}, "d", 0, "val", "bf16") != \
        evaluation_id("cv", {}, {}, "d", 0, "val")


def _request(root: Path, precision: str, out: Path) -> TrainRequest:
    return TrainRequest(predictor="dgfnet", dataset="av1", root=root, seed=0, out=out,
                        options={"map_dir": str(root / "map_files"), "map_radius": 30},
                        overrides={"d_embed": 16, "d_actor": 16, "d_lane": 16, "d_rpe": 16,
                                   "d_decoder_first": 16, "d_decoder_final": 32},
                        epochs=1, batch_size=2, precision=precision, device="cpu")


def test_auto_is_resolved_before_the_run_id(synthetic_av1_root, tmp_path, bf16_cpu,
                                            monkeypatch):
    ids = {p: run_hash(resolve_train(_request(synthetic_av1_root, p, tmp_path), 1))
           for p in ("fp32", "bf16", "auto")}
    assert ids["auto"] == ids["bf16"] != ids["fp32"]
    monkeypatch.setattr(P, "cpu_info", lambda: P.parse_cpuinfo(EPYC_ZEN2, "AVX2"))
    auto = resolve_train(_request(synthetic_av1_root, "auto", tmp_path), 1)
    assert auto.precision == "fp32" and run_hash(auto) == ids["fp32"]


def test_one_bf16_epoch_trains_and_evaluates(synthetic_av1_root, tmp_path):
    run = tmp_path / "bf16"
    args = train_args(synthetic_av1_root, tmp_path, "bf16", epochs=1)
    assert main([*args, "--precision", "bf16"]) == 0
    config = read_config(run)
    assert config is not None and config["spec"]["precision"] == "bf16"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["precision"] == "bf16" and metrics["best_epoch"] == 0
    assert all(v == v for v in metrics["best"].values())  # finite (no NaN) validation metrics
    fp32_spec = RunSpec.from_dict({**config["spec"], "precision": "fp32"})
    assert config["run_id"] == run_hash(RunSpec.from_dict(config["spec"])) != run_hash(fp32_spec)

    result = evaluate(EvalRequest(out=tmp_path / "eval", run=run, precision="bf16",
                                  progress=False))
    assert result.metrics is not None
    provenance = result.metrics.provenance
    assert provenance["extra"]["precision"] == "bf16"
    assert provenance["extra"]["train_precision"] == "bf16"
    written = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert written["provenance"]["extra"]["precision"] == "bf16"
    fp32 = evaluate(EvalRequest(out=tmp_path / "eval32", run=run, progress=False))
    assert fp32.metrics is not None
    assert fp32.metrics.provenance["extra"]["precision"] == "fp32"


def test_a_table_planned_in_bf16_gets_its_own_jobs_and_the_scale_names_its_file(
        synthetic_av1_root, tmp_path, bf16_cpu):
    from trajbench.experiments.jobs import DataSource, plan
    from trajbench.experiments.reproduce import ReproduceSetup, _precision_note
    from trajbench.experiments.specs import SCALES, load_table

    source = DataSource("synthetic", synthetic_av1_root, {"map_radius": 30.0})
    spec, scale = load_table("ablation"), SCALES["smoke"]
    fp32 = plan(spec, source, scale, tmp_path, device="cpu")
    assert [j.id for j in plan(spec, source, scale, tmp_path, precision="fp32")] == \
        [j.id for j in fp32]
    bf16 = plan(spec, source, scale, tmp_path, precision="bf16", device="cpu")
    assert not {j.id for j in bf16} & {j.id for j in fp32}
    for job in bf16:
        assert job.evaluation.precision == "bf16" and job.precision == "bf16"
        assert job.training is None or job.training.precision == "bf16"
        if job.training is not None:  # the folder name holds the id of what runs
            assert job.id == run_hash(resolve_train(job.training, 1))
    # auto is carried as asked; the ids are those of what it resolves to on the target (here
    # the patched bf16 CPU)
    auto = plan(spec, source, scale, tmp_path, precision="auto", device="cpu")
    assert [j.id for j in auto] == [j.id for j in bf16]
    assert all(j.evaluation.precision == "auto" and j.precision == "bf16" for j in auto)
    assert all(j.training is None or j.training.precision == "auto" for j in auto)
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        plan(spec, source, scale, tmp_path, precision="fp16")
    # smoke's own precision is auto: bf16 on this (patched) CPU, under the plain file name; a
    # precision other than the scale's gets its own file
    assert ReproduceSetup().planned_precision == "bf16"
    assert ReproduceSetup().requested_precision == "auto"
    assert ReproduceSetup().stem("ablation") == "ablation-synthetic-smoke"
    assert ReproduceSetup(precision="bf16").stem("ablation") == "ablation-synthetic-smoke"
    assert ReproduceSetup(precision="fp32").stem("ablation") == "ablation-synthetic-smoke-fp32"
    assert ReproduceSetup(precision="tf32").stem("ablation") == "ablation-synthetic-smoke-tf32"
    assert ReproduceSetup(precision="auto").planned_precision == "bf16"  # the patched CPU
    paper = ReproduceSetup(scale=SCALES["paper"])
    assert paper.planned_precision == "fp32" and paper.stem("ablation") == \
        "ablation-synthetic-paper"
    assert ReproduceSetup(scale=SCALES["paper"], precision="bf16").stem("ablation") == \
        "ablation-synthetic-paper-bf16"
    assert ReproduceSetup(scale=SCALES["paper"], precision="tf32").stem("ablation") == \
        "ablation-synthetic-paper-tf32"
    assert _precision_note("fp32") == "fp32" and _precision_note("bf16").startswith("bf16 (")
    assert _precision_note("tf32").startswith("tf32 (TF32 matmuls")


# ----------------------------------------------------------------------------- CUDA, TF32


@pytest.fixture
def fake_gpu(monkeypatch):
    """``fake_gpu(capability)``: this process sees one CUDA device of that compute capability
    (only queried, never computed on)."""
    def install(capability: tuple[int, int], count: int = 1) -> None:
        monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
        monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: capability)
        monkeypatch.setattr(torch.cuda, "is_bf16_supported",
                            lambda including_emulation=True: capability >= (8, 0))
        monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Fake GPU")
        monkeypatch.setattr(P, "_warned", set())
    return install


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 0)


def test_the_precision_names():
    assert P.PRECISIONS == ("fp32", "tf32", "bf16", "auto")
    assert P.CONCRETE == ("fp32", "tf32", "bf16")


def test_auto_on_cuda_is_bf16_from_ampere_on(fake_gpu, no_bf16_cpu, capsys):
    for capability, expected in (((7, 0), "fp32"), ((7, 5), "fp32"), ((8, 0), "bf16"),
                                 ((8, 6), "bf16"), ((9, 0), "bf16")):
        fake_gpu(capability)
        assert P.resolve("auto", "cuda") == expected, capability
        assert P.resolve("auto", "cuda:0") == expected, capability
        assert P.resolve("auto", "auto") == expected, capability  # auto device: CUDA here
        assert P.resolve("auto", "cpu") == "fp32"  # the CPU rule is unchanged
    fake_gpu((7, 0))
    assert P.resolve("bf16", "cuda") == "bf16"
    assert "warning: --precision bf16 on hardware without bf16 (Fake GPU, compute " \
        "capability 7.0)" in capsys.readouterr().err


def test_tf32_is_kept_everywhere_and_notes_where_it_is_fp32(fake_gpu, no_gpu, capsys,
                                                             monkeypatch):
    monkeypatch.setattr(P, "_warned", set())
    assert P.resolve("tf32", "cpu") == "tf32"
    assert P.resolve("tf32", "cpu") == "tf32"
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "tf32 on cpu runs exactly the fp32 arithmetic" in err
    assert P.resolve("tf32", "cpu", warn=False) == "tf32"
    fake_gpu((8, 0))
    assert P.resolve("tf32", "cuda") == "tf32" and capsys.readouterr().err == ""
    fake_gpu((7, 0))
    assert P.resolve("tf32", "cuda") == "tf32"
    assert "on a GPU older than Ampere" in capsys.readouterr().err


def test_resolve_for_target(fake_gpu, no_gpu, bf16_cpu):
    # a CUDA target this host does not have: auto is assumed bf16, and the assumption is said
    assert P.resolve_for_target("auto", "cuda") == "bf16"
    assert P.resolve_for_target("auto", "cuda:3") == "bf16"
    note = P.target_assumption("auto", "cuda")
    assert note is not None and note.startswith("--device cuda is planned on a host without") \
        and "taken as bf16" in note
    for precision in ("fp32", "tf32", "bf16"):
        assert P.resolve_for_target(precision, "cuda") == precision
        assert P.target_assumption(precision, "cuda") is None
    assert P.resolve_for_target("auto", "cpu") == "bf16"  # the (patched) AMX CPU: resolve
    assert P.target_assumption("auto", "auto") is None  # auto is this host's device
    fake_gpu((7, 5))  # where the device is present, it decides
    assert P.resolve_for_target("auto", "cuda") == "fp32"
    assert P.target_assumption("auto", "cuda") is None
    assert P.resolve_for_target("auto", "cuda:1") == "bf16"  # one GPU here: cuda:1 is not
    with pytest.raises(ValueError, match="unknown precision 'fp16'"):
        P.resolve_for_target("fp16", "cuda")


def _flags() -> tuple[bool, bool, str]:
    return (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32,
            torch.get_float32_matmul_precision())


@pytest.fixture
def tf32_flags_restored():
    """The process's TF32 flags as they were, whatever a test does with them."""
    before = (torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32)
    yield before
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def test_autocast_switches_tf32_on_cuda_only_and_restores_it(tf32_flags_restored):
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = False, True
    before = _flags()
    with P.autocast("tf32", torch.device("cuda", 0)):
        assert _flags()[:2] == (True, True)
    assert _flags() == before
    with P.autocast("fp32", "cuda"):  # strict: cuDNN's TF32 default is switched off too
        assert _flags()[:2] == (False, False)
    assert _flags() == before
    with pytest.raises(RuntimeError, match="inside"), P.autocast("tf32", "cuda:1"):
        raise RuntimeError("inside")
    assert _flags() == before  # restored on an exception too
    # the CPU: nothing at all is touched (not even the float32 matmul precision)
    torch.backends.cuda.matmul.allow_tf32 = True
    before = _flags()
    for precision in ("fp32", "tf32"):
        context = P.autocast(precision, "cpu")
        assert type(context).__name__ == "nullcontext"
        with context:
            assert _flags() == before
    with P.tf32_flags("bf16", "cuda"), P.tf32_flags("tf32", "cpu"):
        assert _flags() == before
    with pytest.raises(ValueError, match="not a concrete precision: 'auto'"):
        P.autocast("auto", "cpu")


def test_tf32_flags_follow_the_newer_api_when_the_process_uses_it(tf32_flags_restored):
    matmul, conv = torch.backends.cuda.matmul, torch.backends.cudnn.conv
    if not hasattr(matmul, "fp32_precision"):
        pytest.skip("this torch has the legacy allow_tf32 flags only")
    saved = (matmul.fp32_precision, conv.fp32_precision)
    try:
        matmul.fp32_precision, conv.fp32_precision = "ieee", "tf32"
        with P.tf32_flags("tf32", "cuda"):
            assert (matmul.fp32_precision, conv.fp32_precision) == ("tf32", "tf32")
        assert (matmul.fp32_precision, conv.fp32_precision) == ("ieee", "tf32")
        matmul.fp32_precision = "tf32"  # a mix: torch refuses to read the legacy flags now
        with pytest.raises(RuntimeError):
            _ = matmul.allow_tf32
        with P.tf32_flags("fp32", "cuda"):
            assert (matmul.fp32_precision, conv.fp32_precision) == ("ieee", "ieee")
        assert (matmul.fp32_precision, conv.fp32_precision) == ("tf32", "tf32")
    finally:
        matmul.fp32_precision, conv.fp32_precision = saved


def test_tf32_gets_its_own_run_id_and_evaluation_id():
    fp32, tf32, bf16 = (RunSpec(**SPEC, precision=p) for p in ("fp32", "tf32", "bf16"))
    assert "precision" not in hashed_fields(fp32)
    assert hashed_fields(tf32)["precision"] == "tf32"
    assert len({run_hash(fp32), run_hash(tf32), run_hash(bf16)}) == 3
    assert run_hash(fp32) == FP32_ID_BEFORE_PRECISIONS
    assert evaluation_id("cv", {}, {}, "d", 0, "val", "tf32") not in {
        evaluation_id("cv", {}, {}, "d", 0, "val"), evaluation_id("cv", {}, {}, "d", 0, "val",
                                                                  "bf16")}


def test_a_cuda_table_planned_on_a_cpu_host(synthetic_av1_root, tmp_path, no_gpu, no_bf16_cpu):
    """``--device cuda`` planned without CUDA: the jobs carry cuda and auto; the ids assume an
    Ampere GPU (bf16), unlike the same table planned for this CPU (fp32)."""
    from trajbench.experiments.jobs import DataSource, plan
    from trajbench.experiments.reproduce import ReproduceSetup
    from trajbench.experiments.specs import SCALES, load_table

    source = DataSource("synthetic", synthetic_av1_root, {"map_radius": 30.0})
    spec, scale = load_table("tau"), SCALES["smoke"]
    cuda = plan(spec, source, scale, tmp_path, precision="auto", device="cuda", workers=2)
    here = plan(spec, source, scale, tmp_path, precision="auto", device="auto")
    bf16 = plan(spec, source, scale, tmp_path, precision="bf16", device="cpu")
    assert [j.id for j in cuda] == [j.id for j in bf16] != [j.id for j in here]
    assert {j.precision for j in cuda} == {"bf16"} and {j.precision for j in here} == {"fp32"}
    for job in cuda:
        requests = [job.evaluation] + ([job.training] if job.training else [])
        assert all((r.device, r.precision, r.workers) == ("cuda", "auto", 2) for r in requests)
        # where it runs (this CPU), the job resolves auto for itself: fp32
        if job.training is not None:
            assert resolve_train(job.training, 1).precision == "fp32"
    setup = ReproduceSetup(device="cuda")
    assert setup.planned_precision == "bf16" and setup.stem("tau") == "tau-synthetic-smoke"
    assert setup.assumption == P.target_assumption("auto", "cuda")
    assert ReproduceSetup(device="cuda", precision="fp32").assumption is None
    assert ReproduceSetup().assumption is None
