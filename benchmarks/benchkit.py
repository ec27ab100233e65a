"""Helpers of the pytest-benchmark suite (``conftest.py``, ``test_bench_predictors.py``).

`hardware` records what a timing means: CPU model, torch's CPU capability, the avx2 / avx512f /
avx512_bf16 / amx_bf16 flags, and whether bf16 has hardware support (avx512_bf16 or amx_bf16,
and torch running its AVX-512 kernels); elsewhere bf16 is emulated and not worth timing.

Inputs. DGFNet-family predictors get the padded random batches of ``dgfnet_speed.py`` (its 16
reference scene sizes for batch 16, the 15x123 scene for batch 1). Every other predictor
(LaneGCN needs lane graphs, constant_velocity ``agents/past``) gets batches built by the real
pipeline from 16 synthetic AV1 scenes (generate, preprocess, `SceneDataset`, `collate_scenes`);
batch 1 is the scene closest in size to 15x123.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

HERE = Path(__file__).resolve().parent
# dgfnet_speed.py (scene sizes) lives here, the batch maker it uses in tests/support
for folder in (HERE, HERE.parent / "tests" / "support"):
    if str(folder) not in sys.path:
        sys.path.insert(0, str(folder))

from dgfnet_speed import SIZE_B1, SIZES_B16  # noqa: E402
from dgfnet_synthetic import random_batch  # noqa: E402

from trajbench.precision import cpu_info  # noqa: E402

FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16")
BF16_FLAGS = ("avx512_bf16", "amx_bf16")
PIPELINE_SCENES = 16
PIPELINE_SEED = 0


@dataclass(frozen=True)
class Hardware:
    cpu_model: str
    #: ``torch.backends.cpu.get_cpu_capability()``: the kernels ATen dispatches to
    capability: str
    flags: dict[str, bool]
    bf16: bool
    #: why bf16 is (not) benchmarked here
    bf16_reason: str
    #: whether ``--precision auto`` picks bf16 here (`trajbench.precision.CpuInfo.bf16_pays`)
    bf16_pays: bool

    def info(self, threads: int) -> dict[str, Any]:
        return {
            "cpu_model": self.cpu_model,
            "torch_cpu_capability": self.capability,
            "cpu_flags": self.flags,
            "bf16_hardware": self.bf16,
            "bf16_pays": self.bf16_pays,
            "torch": torch.__version__,
            "threads": threads,
        }

    def summary(self) -> str:
        flags = " ".join(f for f, on in self.flags.items() if on) or "none"
        return (f"{self.cpu_model}; torch {torch.__version__} capability {self.capability}; "
                f"flags {flags}; bf16: {'yes' if self.bf16 else 'no'} ({self.bf16_reason})")


@functools.cache
def hardware() -> Hardware:
    """The machine as `trajbench.precision.cpu_info` reads it, with why bf16 is (not) timed."""
    cpu = cpu_info()
    capability = cpu.capability
    present = {f: f in cpu.flags for f in FLAGS}
    bf16_flags = [f for f in BF16_FLAGS if present[f]]
    if not cpu.flags:
        bf16, reason = False, "no /proc/cpuinfo flags: cannot tell whether the CPU has bf16"
    elif not bf16_flags:
        bf16, reason = False, "CPU has neither avx512_bf16 nor amx_bf16 (bf16 would be emulated)"
    elif not cpu.bf16:
        bf16, reason = False, f"torch CPU capability {capability}: no AVX-512 kernels for bf16"
    else:
        bf16, reason = True, f"{', '.join(bf16_flags)}, torch capability {capability}"
    return Hardware(cpu.model, capability, present, bf16, reason, cpu.bf16_pays)


@dataclass(frozen=True)
class BenchBatch:
    batch: TensorDict
    #: how it was built, for extra_info
    source: str
    #: (actors, lane segments) per scene
    sizes: list[tuple[int, int]]


def scene_sizes(batch: TensorDict) -> list[tuple[int, int]]:
    agents, lanes = batch["agents", "mask"].sum(1), batch["lanes", "mask"].sum(1)
    return [(int(a), int(n)) for a, n in zip(agents, lanes, strict=True)]


def dgfnet_batch(config: Any, batch_size: int) -> BenchBatch:
    """``dgfnet_speed.py``'s batch 1 or batch 16 for a DGFNet `config` (same seeds)."""
    sizes = {1: SIZE_B1, 16: SIZES_B16}[batch_size]
    batch = random_batch(sizes, config=config, seed=0 if batch_size == 1 else 1)
    return BenchBatch(batch, "random_batch (dgfnet_speed.py scene sizes)", list(sizes))


def pipeline_batches(work: Path) -> dict[int, BenchBatch]:
    """Batch 1 and batch 16 of synthetic AV1 scenes featurised by the real pipeline in `work`."""
    from trajbench.data.batch import SceneDataset, collate_scenes
    from trajbench.data.preprocess import preprocess
    from trajbench.datasets.synthetic import generate
    from trajbench.datasets.synthetic_source import SyntheticAdapter

    generate("av1", work / "data", PIPELINE_SCENES, seed=PIPELINE_SEED, split="val",
             progress=False)
    report = preprocess(SyntheticAdapter(), work / "data", "val", work / "cache", progress=False)
    ds = SceneDataset(report.cache_dir)
    samples = [ds[i] for i in range(len(ds))]
    b16 = collate_scenes(samples)
    sizes = scene_sizes(b16)
    (ta, tl), = SIZE_B1
    pick = min(range(len(sizes)), key=lambda i: abs(sizes[i][0] - ta) + abs(sizes[i][1] - tl))
    source = f"pipeline: synthetic av1, {PIPELINE_SCENES} scenes, seed {PIPELINE_SEED}"
    b1 = collate_scenes([samples[pick]])
    return {
        1: BenchBatch(b1, f"{source}, scene {pick} (closest to {ta}x{tl})", scene_sizes(b1)),
        16: BenchBatch(b16, source, sizes),
    }
