"""Numeric precision of training and inference: ``fp32`` (the default), ``tf32``, ``bf16`` or
``auto``.

Layer 0: no engine or CLI imports, and torch is imported inside the functions only, so that the
request types (and the CLI that builds them) can name the precisions without importing torch.

* ``fp32`` is strict IEEE float32: on CUDA, TF32 is switched **off** for cuBLAS matmuls and
  cuDNN convolutions (cuDNN's own default is on); on a CPU nothing is touched at all.
* ``tf32``: TF32 tensor-core matmuls and cuDNN convolutions on CUDA (Ampere or newer; 10-bit
  mantissa inputs, fp32 accumulation), fp32 everywhere else. On a CPU it is exactly fp32: no
  flag is set (in particular not ``torch.set_float32_matmul_precision``, which can switch
  oneDNN's CPU matmuls to bf16). It keeps its name and its own run id on every device, so that
  a request's id never depends on the machine that runs it.
* ``bf16``: bfloat16 autocast with fp32 weights (below); TF32 flags are left as they are.

* `resolve` turns a requested precision into the one that runs: ``auto`` is ``bf16`` where bf16
  pays (a CUDA device of compute capability 8.0 or newer, Ampere on; a CPU with AMX-BF16 whose
  torch kernels run at AVX512, see `CpuInfo.bf16_pays`), else ``fp32``. AVX512-BF16 alone is
  bf16 hardware but not enough: on an AMD EPYC with avx512_bf16 and no AMX (issue 13) a DGFNet
  training step on the 16 reference scene sizes ran only 1.15x faster in bf16 and one on the
  smoke table's scenes (about 60 tokens) 0.9x, so ``auto`` stays fp32 there while ``bf16`` runs
  without a warning. ``bf16`` where the hardware lacks it prints one warning line (it runs, but
  much slower) and stays ``bf16``.
* `resolve_for_target` is `resolve` for a machine that may not be this one (a table planned
  here, run on a GPU node): where the target device is present it is `resolve`; for a CUDA
  target on a host without that device, ``auto`` is taken to be ``bf16`` (the GPU is assumed
  to be Ampere or newer) and `target_assumption` says so in words. Requests keep the asked
  precision; the engine resolves it again where the job runs, and records what ran.
* `autocast` is the context the forward passes run in: on a CPU nothing at all for ``fp32`` and
  ``tf32`` (so the fp32 path is bit-identical to code that knows nothing of precisions); on
  CUDA `tf32_flags` for ``fp32`` (TF32 off) and ``tf32`` (TF32 on), restoring the previous
  flags on exit; ``torch.autocast`` with bfloat16 for ``bf16``. Autocast casts per op, so the
  weights, their gradients and Adam's state stay fp32 (fp32 master weights); no GradScaler,
  bf16 has fp32's exponent range. The TF32 flags are process-wide (the autograd engine's
  backward threads read them too), so the engine also holds `tf32_flags` around a whole run
  (`trajbench.engine.api`): the backward pass and the losses, outside `autocast`, run in the
  same matmul precision as the forward.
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
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch

#: what a request may ask for; `resolve` gives one of `CONCRETE`
PRECISIONS = ("fp32", "tf32", "bf16", "auto")
CONCRETE = ("fp32", "tf32", "bf16")
#: the CUDA compute capability from which ``auto`` is bf16 (Ampere: native bf16 and TF32)
AMPERE = (8, 0)
#: what ``auto`` is taken to be for a CUDA target that this host does not have
ASSUMED_CUDA_AUTO = "bf16"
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


def machine_description() -> str:
    """This machine in words: CPU (model, torch capability, bf16 flags), torch threads and the
    GPUs (results headers, and each training epoch's log)."""
    import torch

    text = f"{cpu_info().describe()}; {torch.get_num_threads()} torch threads"
    if torch.cuda.is_available():
        text += f", {torch.cuda.device_count()} x {torch.cuda.get_device_name(0)}"
    return text


def device_type(device: str | torch.device) -> str:
    """``"cuda"`` / ``"cpu"`` / ... of a device or device name (``auto``: CUDA if available)."""
    import torch

    if str(device) == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(device).type


def _cuda_index(device: str | torch.device) -> int | None:
    import torch

    return None if str(device) == "auto" else torch.device(device).index


def cuda_present(device: str | torch.device) -> bool:
    """Whether this process can use the CUDA device `device` (its index below the count)."""
    import torch

    if device_type(device) != "cuda" or not torch.cuda.is_available():
        return False
    index = _cuda_index(device)
    return index is None or index < torch.cuda.device_count()


def cuda_capability(device: str | torch.device) -> tuple[int, int]:
    """The compute capability of the CUDA device `device` (the current one without index)."""
    import torch

    major, minor = torch.cuda.get_device_capability(_cuda_index(device))
    return int(major), int(minor)


def hardware_bf16(device: str | torch.device) -> tuple[bool, bool, str]:
    """Whether `device` has bf16 in hardware, whether bf16 pays there (what ``auto`` follows:
    compute capability 8.0 or newer on CUDA, `CpuInfo.bf16_pays` on a CPU), and the device in
    words (for messages)."""
    import torch

    kind = device_type(device)
    if kind == "cuda":
        if not cuda_present(device):
            return False, False, "CUDA (not available)"
        capability = cuda_capability(device)
        ampere = capability >= AMPERE
        try:
            native = torch.cuda.is_bf16_supported(including_emulation=False)
        except TypeError:  # torch without the keyword
            native = torch.cuda.is_bf16_supported()
        what = (f"{torch.cuda.get_device_name(_cuda_index(device))}, compute capability "
                f"{capability[0]}.{capability[1]}")
        return bool(native) or ampere, ampere, what
    if kind == "cpu":
        info = cpu_info()
        return info.bf16, info.bf16_pays, info.describe()
    return False, False, kind


def _check(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; use one of {', '.join(PRECISIONS)}")


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        print(message, file=sys.stderr, flush=True)


def resolve(precision: str, device: str | torch.device = "auto", *, warn: bool = True) -> str:
    """The precision that runs on `device`: ``fp32``, ``tf32`` and ``bf16`` themselves; ``auto``
    ``bf16`` where `hardware_bf16` says bf16 pays (CUDA of compute capability >= 8.0, a CPU with
    AMX-BF16), else ``fp32``.

    ``bf16`` on hardware without bf16 prints one warning line to stderr (once per process and
    device) and is kept; ``tf32`` on a CPU or a pre-Ampere GPU prints one note (it is fp32
    arithmetic there) and is kept. Raises ValueError for another name."""
    _check(precision)
    if precision == "fp32":
        return "fp32"
    if precision == "tf32":
        if warn:
            _tf32_note(device)
        return "tf32"
    has_bf16, pays, what = hardware_bf16(device)
    if precision == "auto":
        return "bf16" if pays else "fp32"
    if not has_bf16 and warn:
        _warn_once(f"warning: --precision bf16 on hardware without bf16 ({what}): {SLOW_BF16}")
    return "bf16"


def _tf32_note(device: str | torch.device) -> None:
    kind = device_type(device)
    if kind == "cuda" and cuda_present(device) and cuda_capability(device) >= AMPERE:
        return
    where = "a GPU older than Ampere" if kind == "cuda" and cuda_present(device) else kind
    _warn_once(f"note: --precision tf32 on {where} runs exactly the fp32 arithmetic (TF32 is a "
               "CUDA feature of Ampere and newer); the run keeps tf32's own run id")


def resolve_for_target(precision: str, device: str | torch.device) -> str:
    """The precision a job asked to run in `precision` on `device` is expected to run in, as
    known where it is planned: `resolve` (without warnings) where this host has `device`; for
    a CUDA target this host lacks, ``auto`` is `ASSUMED_CUDA_AUTO` (an Ampere or newer GPU is
    assumed; `target_assumption` says so) and the other names are themselves."""
    _check(precision)
    if precision != "auto":
        return precision
    if device_type(device) == "cuda" and not cuda_present(device):
        return ASSUMED_CUDA_AUTO
    return resolve(precision, device, warn=False)


def target_assumption(precision: str, device: str | torch.device) -> str | None:
    """The assumption `resolve_for_target` makes for `precision` on `device`, in words (None
    when it makes none: the device is here, or the precision is explicit)."""
    _check(precision)
    if precision != "auto" or device_type(device) != "cuda" or cuda_present(device):
        return None
    return (f"--device {device} is planned on a host without that CUDA device: precision auto "
            f"is taken as {ASSUMED_CUDA_AUTO} (a GPU of compute capability 8.0 or newer) for "
            "the run ids; each job resolves auto again where it runs, and the table header "
            "states the precision that ran")


@contextlib.contextmanager
def tf32_flags(precision: str, device: str | torch.device) -> Iterator[None]:
    """For the duration: on CUDA, TF32 for cuBLAS matmuls and cuDNN convolutions on (``tf32``)
    or off (``fp32``), the previous flags restored on exit; nothing for ``bf16`` or on a CPU.

    The legacy ``allow_tf32`` flags are used (torch 2.4 to 2.13 all have them); a process that
    set the newer ``fp32_precision`` API instead gets that API switched and restored, since
    torch refuses to read the legacy flags after a mix."""
    if precision not in ("fp32", "tf32") or device_type(device) != "cuda":
        yield
        return
    import torch

    matmul = torch.backends.cuda.matmul
    cudnn: Any = torch.backends.cudnn  # its ``conv`` namespace is missing from the stubs
    on = precision == "tf32"
    try:
        saved: tuple[Any, Any] = (matmul.allow_tf32, cudnn.allow_tf32)
        legacy = True
    except RuntimeError:  # the fp32_precision API was used in this process
        saved, legacy = (matmul.fp32_precision, cudnn.conv.fp32_precision), False
    try:
        if legacy:
            matmul.allow_tf32, cudnn.allow_tf32 = on, on
        else:
            value = "tf32" if on else "ieee"
            matmul.fp32_precision, cudnn.conv.fp32_precision = value, value
        yield
    finally:
        if legacy:
            matmul.allow_tf32, cudnn.allow_tf32 = saved
        else:
            matmul.fp32_precision, cudnn.conv.fp32_precision = saved


def autocast(precision: str, device: str | torch.device) -> contextlib.AbstractContextManager:
    """The context the forward passes of `precision` (concrete) run in on `device`: nothing on
    a CPU for ``fp32`` / ``tf32``; `tf32_flags` on CUDA for them (TF32 off for fp32, on for
    tf32); ``torch.autocast(device type, torch.bfloat16)`` for bf16."""
    if precision in ("fp32", "tf32"):
        if device_type(device) != "cuda":
            return contextlib.nullcontext()
        return tf32_flags(precision, device)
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
