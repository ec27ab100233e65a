"""Numeric precision of training and inference: ``fp32`` (the default), ``bf16`` or ``auto``.

Layer 0: no engine or CLI imports, and torch is imported inside the functions only, so that the
request types (and the CLI that builds them) can name the precisions without importing torch.

* `resolve` turns a requested precision into the one that runs: ``auto`` is ``bf16`` where bf16
  pays (a CUDA device with native bf16; a CPU with AMX-BF16 whose torch kernels run at AVX512,
  see `CpuInfo.bf16_pays`), else ``fp32``. AVX512-BF16 alone is bf16 hardware but not enough:
  on an AMD EPYC with avx512_bf16 and no AMX (issue 13) a DGFNet training step on the 16
  reference scene sizes ran only 1.15x faster in bf16 and one on the smoke table's scenes
  (about 60 tokens) 0.9x, so ``auto`` stays fp32 there while ``bf16`` runs without a warning.
  ``bf16`` where the hardware lacks it prints one warning line (it runs, but much slower) and
  stays ``bf16``.
* `autocast` is the context the forward passes run in: nothing at all for ``fp32`` (so the fp32
  path is bit-identical to code that knows nothing of precisions), ``torch.autocast`` with
  bfloat16 for ``bf16``. Autocast casts per op, so the weights, their gradients and Adam's
  state stay fp32 (fp32 master weights); no GradScaler, bf16 has fp32's exponent range.
* `upcast` / `at_least_fp32`: bf16 / fp16 tensors (alone or inside a `Forecast` or a nested
  container) as fp32; fp32 and fp64 tensors are returned as they are (the same object).
* `cpu_info`: the CPU model, torch's CPU capability and the SIMD / bf16 flags of
  ``/proc/cpuinfo`` (what the benchmark reports).

What stays fp32 under ``bf16``, and why (each place says so in a comment):

* the **softmax over modes** (DGFNet's final decoder, LaneGCN): its logits are upcast first.
  CUDA's autocast already runs softmax in fp32, CPU's runs it in bf16, whose 8-bit mantissa
  would quantise the probabilities that the max-margin loss (margin 0.2) and brier-minFDE use;
* the **losses**: the engine computes them outside the autocast region on upcast outputs, and
  the predictors' ``loss`` methods upcast their inputs too (winner-take-all argmins and sums of
  smooth-L1 terms over thousands of steps);
* the **difficulty masker's threshold comparison** (DGFNet): the endpoint spread is computed
  from fp32 endpoints; in bf16 a spread near tau = 5 m is resolved to 0.03 m only, enough to flip
  decisions;
* **normalisation statistics** need no cast: CUDA's autocast runs ``layer_norm`` and
  ``group_norm`` in fp32, and on the CPU (where autocast runs them with bf16 inputs and outputs)
  the bf16 kernels accumulate mean and variance in fp32; measured on torch 2.13: bf16 LayerNorm
  and GroupNorm of inputs with mean 100 and std 1 differ from the fp32 result by the rounding
  of the output to bf16 only (max 0.008 and 0.010, the bf16 step at those values).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import platform
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

#: what a request may ask for; `resolve` gives one of `CONCRETE`
PRECISIONS = ("fp32", "bf16", "auto")
CONCRETE = ("fp32", "bf16")
#: ``/proc/cpuinfo`` flags that mean bf16 arithmetic in hardware (x86)
BF16_FLAGS = ("amx_bf16", "avx512_bf16")
#: the flag with which bf16 pays on a CPU (matrix tiles: a large bf16 matmul ~7x fp32)
FAST_BF16_FLAG = "amx_bf16"
#: flags reported by `cpu_info` (whichever of these the CPU has)
REPORTED_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "avx512_fp16",
                  "amx_tile", "amx_bf16", "amx_int8", "bf16", "sve", "sve2")
#: torch CPU capabilities whose kernels use the bf16 instructions (AVX512 and above)
BF16_CAPABILITIES = ("AVX512",)
SLOW_BF16 = ("it runs, but much slower than fp32 (an AVX2-only AMD EPYC measured 12x slower "
             "per training step); --precision auto picks fp32 here")

_warned: set[str] = set()


@dataclass(frozen=True)
class CpuInfo:
    """The CPU as far as bf16 is concerned: ``model`` (``/proc/cpuinfo`` model name, else
    `platform.processor`), ``capability`` (`torch.backends.cpu.get_cpu_capability`: the SIMD
    level torch's own kernels run at) and ``flags`` (those of `REPORTED_FLAGS` it has)."""

    model: str
    capability: str
    flags: tuple[str, ...]

    @property
    def bf16(self) -> bool:
        """bf16 hardware: an AMX-BF16 or AVX512-BF16 flag, and torch's kernels at AVX512."""
        return (any(f in self.flags for f in BF16_FLAGS)
                and self.capability.upper().startswith(BF16_CAPABILITIES))

    @property
    def bf16_pays(self) -> bool:
        """bf16 hardware that makes training faster: AMX-BF16 (what ``auto`` picks bf16 for)."""
        return self.bf16 and FAST_BF16_FLAG in self.flags

    def describe(self) -> str:
        bf16 = [f for f in BF16_FLAGS if f in self.flags]
        return (f"{self.model}; torch capability {self.capability}; "
                + (f"flags {', '.join(bf16)}" if bf16 else "no amx_bf16 / avx512_bf16 flag"))

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model, "capability": self.capability, "flags": list(self.flags),
                "bf16": self.bf16, "bf16_pays": self.bf16_pays}


def parse_cpuinfo(text: str, capability: str) -> CpuInfo:
    """`CpuInfo` from the text of ``/proc/cpuinfo`` (its first processor) and a capability."""
    model, flags = "", set[str]()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key in ("model name", "hardware", "cpu model") and not model:
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return CpuInfo(model or platform.processor() or platform.machine(), capability,
                   tuple(f for f in REPORTED_FLAGS if f in flags))


@functools.cache
def cpu_info() -> CpuInfo:
    """This machine's `CpuInfo` (read once per process)."""
    import torch

    capability = str(torch.backends.cpu.get_cpu_capability())
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: no flags, so no bf16 claimed
        text = ""
    return parse_cpuinfo(text, capability)


def device_type(device: str | torch.device) -> str:
    """``"cuda"`` / ``"cpu"`` / ... of a device or device name (``auto``: CUDA if available)."""
    import torch

    if str(device) == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device).type


def hardware_bf16(device: str | torch.device) -> tuple[bool, bool, str]:
    """Whether `device` has bf16 in hardware, whether bf16 pays there (what ``auto`` follows:
    native on CUDA, `CpuInfo.bf16_pays` on a CPU), and the device in words (for messages)."""
    import torch

    kind = device_type(device)
    if kind == "cuda":
        if not torch.cuda.is_available():
            return False, False, "CUDA (not available)"
        try:
            native = torch.cuda.is_bf16_supported(including_emulation=False)
        except TypeError:  # torch without the keyword
            native = torch.cuda.is_bf16_supported()
        return bool(native), bool(native), torch.cuda.get_device_name()
    if kind == "cpu":
        info = cpu_info()
        return info.bf16, info.bf16_pays, info.describe()
    return False, False, kind


def resolve(precision: str, device: str | torch.device = "auto", *, warn: bool = True) -> str:
    """The precision that runs on `device`: `precision` itself for ``fp32`` / ``bf16``, for
    ``auto`` ``bf16`` where `hardware_bf16` says bf16 pays, else ``fp32``.

    ``bf16`` on hardware without bf16 prints one warning line to stderr (once per process and
    device) and is kept. Raises ValueError for another name."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; use one of {', '.join(PRECISIONS)}")
    if precision == "fp32":
        return "fp32"
    has_bf16, pays, what = hardware_bf16(device)
    if precision == "auto":
        return "bf16" if pays else "fp32"
    if not has_bf16 and warn:
        message = f"warning: --precision bf16 on hardware without bf16 ({what}): {SLOW_BF16}"
        if message not in _warned:
            _warned.add(message)
            print(message, file=sys.stderr, flush=True)
    return "bf16"


def autocast(precision: str, device: str | torch.device) -> contextlib.AbstractContextManager:
    """The context the forward passes of `precision` (``fp32`` / ``bf16``) run in on `device`:
    nothing for fp32, ``torch.autocast(device type, torch.bfloat16)`` for bf16."""
    if precision == "fp32":
        return contextlib.nullcontext()
    if precision != "bf16":
        raise ValueError(f"not a concrete precision: {precision!r} (resolve it first)")
    import torch

    return torch.autocast(device_type=device_type(device), dtype=torch.bfloat16)


def at_least_fp32(tensor: torch.Tensor) -> torch.Tensor:
    """`tensor` as fp32 when it is a bf16 / fp16 tensor, else `tensor` itself (no copy: fp32
    and fp64 arithmetic is unchanged)."""
    if tensor.is_floating_point() and tensor.element_size() < 4:
        return tensor.float()
    return tensor


def upcast(value: Any) -> Any:
    """`value` with every bf16 / fp16 tensor as fp32: a tensor, a dataclass (a `Forecast`:
    rebuilt with `dataclasses.replace`), a dict, list or tuple of them; anything else as is."""
    import torch

    if isinstance(value, torch.Tensor):
        return at_least_fp32(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        changes = {f.name: upcast(getattr(value, f.name)) for f in dataclasses.fields(value)
                   if f.init}
        return dataclasses.replace(value, **changes)
    if isinstance(value, dict):
        return {k: upcast(v) for k, v in value.items()}
    if isinstance(value, list | tuple) and not hasattr(value, "_fields"):
        return type(value)(_iter_upcast(value))
    return value


def _iter_upcast(values: Iterable[Any]) -> list[Any]:
    return [upcast(v) for v in values]
