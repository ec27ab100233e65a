"""A virtual CUDA device on the CPU: finds what would crash or stall a GPU run, without a GPU.

`VirtualDevice` is a `torch.overrides.TorchFunctionMode`. Inside it, tensors that are *tagged*
("device tensors") behave as if they lived on ``cuda:0`` while their data stays on the CPU:

* tagging: `VirtualDevice.tag` marks a tensor, a `TensorDict` (every leaf) or a module (its
  parameters, buffers and, through a post-accumulate hook, their gradients); every output of an
  op with a device tensor among its inputs is a device tensor; so is every tensor created with
  ``device="cuda"`` (any CUDA device argument: factories, ``.to``, ``.cuda``, ``new_*``), which
  the mode runs with ``device="cpu"`` instead;
* device tensors answer ``.device`` with ``cuda:0`` and ``.is_cuda`` with True, so code that
  follows its inputs' device (``torch.zeros(..., device=x.device)``) creates device tensors, and
  code that does not (``torch.zeros(...)``) creates host tensors, exactly as on a real GPU;
* **violations** (`DeviceViolation`, raised at once with the place in our code): an op whose
  inputs mix device tensors and non-scalar host tensors (CUDA raises "Expected all tensors to be
  on the same device"; 0-dim host tensors are legal there, and are counted as ``scalar_copies``
  because each one is a host-to-device copy), and ``.numpy()`` / ``__array__`` of a device
  tensor (CUDA raises); host tensors as indices of a device tensor are legal and counted in
  ``index_copies``;
* **host synchronisations** (`syncs`, each with its op and the place in our code): reading a
  device tensor's values on the host (``item``, ``tolist``, ``bool`` / ``int`` / ``float``,
  ``.cpu()`` / ``.to("cpu")``, printing) and ops whose output size depends on device values
  (``nonzero``, boolean-mask indexing and assignment, ``masked_select``, ``unique``,
  ``bincount``, ``repeat_interleave`` without ``output_size``, the one-argument ``where``).

With ``real=True`` (a real CUDA device, ``TRAJBENCH_TEST_DEVICE=cuda``) nothing is tagged or
rewritten: device tensors are the ones whose real device is CUDA, violations are real errors,
and the same syncs are counted, so the suite runs unchanged on a GPU.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten, tree_map

VIRTUAL = torch.device("cuda", 0)
_TAG = "_trajbench_virtual_device"
_REPO = str(Path(__file__).resolve().parents[2])
_HERE = str(Path(__file__).resolve())
_TensorBase = torch._C.TensorBase

#: ops that read a device tensor's values on the host
_READS = {"item", "tolist", "__bool__", "__int__", "__float__", "__index__", "__complex__",
          "__repr__", "__str__", "__format__", "equal", "allclose"}
#: ops whose output size depends on device values
_DATA_DEPENDENT = {"nonzero", "argwhere", "masked_select", "unique", "unique_consecutive",
                   "bincount", "nonzero_static_fallback"}
#: ops that convert to numpy (a crash on CUDA)
_NUMPY = {"numpy", "__array__"}
#: ops that legally take host tensors as indices of a device tensor
_INDEXING = {"__getitem__", "__setitem__", "index_put_", "index_put"}
#: ops that legally move data between host and device
_TRANSFERS = {"to", "cuda", "cpu", "copy_", "pin_memory", "type_as", "new_tensor"}


class DeviceViolation(AssertionError):
    """Code that would crash on a CUDA device (mixed devices, numpy of a device tensor)."""


@dataclass(frozen=True)
class Event:
    """One sync or copy: the op and the innermost frame of our code that caused it."""

    op: str
    where: str

    def __str__(self) -> str:
        return f"{self.op} at {self.where}"


def _caller() -> str:
    """``path:line in function`` of the innermost frame in this repository (not this file)."""
    for frame in reversed(traceback.extract_stack()):
        name = frame.filename
        if name.startswith(_REPO) and name != _HERE and "/.venv/" not in name:
            return f"{os.path.relpath(name, _REPO)}:{frame.lineno} in {frame.name}"
    return "<outside the repository>"


def _is_cuda_arg(value: Any) -> bool:
    if isinstance(value, torch.device):
        return value.type == "cuda"
    if isinstance(value, str):
        return value.split(":")[0] == "cuda"
    return False


def _name(func: Callable) -> str:
    return getattr(func, "__name__", str(func))


class VirtualDevice(TorchFunctionMode):
    """The mode (module docstring). ``syncs``, ``scalar_copies`` and ``index_copies`` collect
    `Event` s; `reset` clears them."""

    def __init__(self, real: bool = False) -> None:
        super().__init__()
        self.real = real
        self.syncs: list[Event] = []
        self.scalar_copies: list[Event] = []
        self.index_copies: list[Event] = []
        self._hooks: list[Any] = []

    # ---- tagging ------------------------------------------------------------------------

    @property
    def device(self) -> torch.device:
        """Where the code under test should put things (``cuda:0``, virtual or real)."""
        return torch.device("cuda", torch.cuda.current_device()) if self.real else VIRTUAL

    def is_device(self, t: Any) -> bool:
        if not isinstance(t, torch.Tensor):
            return False
        if self.real:
            return bool(_TensorBase.is_cuda.__get__(t))
        return bool(getattr(t, _TAG, False))

    def tag(self, obj: Any) -> Any:
        """Mark `obj` (a tensor, a TensorDict, a module, or a container of them) as living on
        the device and return it; with ``real=True`` move it there instead."""
        if self.real:
            return obj.to(self.device)
        if isinstance(obj, torch.nn.Module):
            for p in obj.parameters():
                self._tag_tensor(p)
                if p.requires_grad:
                    self._hooks.append(p.register_post_accumulate_grad_hook(self._tag_grad))
            for b in obj.buffers():
                self._tag_tensor(b)
            return obj
        if hasattr(obj, "apply") and hasattr(obj, "batch_size"):  # a TensorDict
            for leaf in obj.values(include_nested=True, leaves_only=True):
                if isinstance(leaf, torch.Tensor):
                    self._tag_tensor(leaf)
            return obj
        tree_map(lambda t: self._tag_tensor(t) if isinstance(t, torch.Tensor) else t, obj)
        return obj

    def _tag_tensor(self, t: torch.Tensor) -> torch.Tensor:
        setattr(t, _TAG, True)
        return t

    def _tag_grad(self, p: torch.Tensor) -> None:
        if p.grad is not None:
            self._tag_tensor(p.grad)

    def reset(self) -> None:
        self.syncs.clear()
        self.scalar_copies.clear()
        self.index_copies.clear()

    def close(self) -> None:
        """Remove the gradient hooks of tagged modules."""
        for hook in self._hooks:
            hook.remove()
        self._hooks.clear()

    def report(self) -> str:
        """The syncs, one per line (for assertion messages)."""
        lines = [f"{len(self.syncs)} host sync(s):", *(f"  {e}" for e in self.syncs)]
        return "\n".join(lines)

    # ---- the mode -----------------------------------------------------------------------

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = dict(kwargs or {})
        name = _name(func)
        # a property getter (``Tensor.device.__get__``) has its descriptor as ``__self__``
        owner = getattr(func, "__self__", None) if name == "__get__" else None
        if not self.real:
            if owner is _TensorBase.device:
                return VIRTUAL if self.is_device(args[0]) else func(*args, **kwargs)
            if owner is _TensorBase.is_cuda:
                return True if self.is_device(args[0]) else func(*args, **kwargs)
            if owner is _TensorBase.is_cpu:
                return False if self.is_device(args[0]) else func(*args, **kwargs)
        if owner is not None:  # other properties: shape, grad, ... or a view (``.T``, ``.mT``)
            out = func(*args, **kwargs)
            if (not self.real and isinstance(out, torch.Tensor) and self.is_device(args[0])
                    and owner is not _TensorBase.grad):
                self._tag_tensor(out)
            return out
        flat, _ = tree_flatten((args, kwargs))
        tensors = [t for t in flat if isinstance(t, torch.Tensor)]
        on_device = [t for t in tensors if self.is_device(t)]
        if on_device:
            self._check(name, args, tensors, on_device)
        if self.real:
            return func(*args, **kwargs)
        to_device, to_host = self._targets(name, args, kwargs)
        if to_device:
            args, kwargs = self._to_cpu_args(args, kwargs)
        elif to_host and on_device:
            self.syncs.append(Event(f"{name} (device to host)", _caller()))
        out = func(*args, **kwargs)
        if to_device or (on_device and not to_host and name not in _READS | _NUMPY):
            out = self._tag_outputs(out, args)
        elif to_host and on_device:  # ``x.cpu()`` of a CPU tensor returns x itself: untag it
            out = tree_map(lambda t: t.clone() if self.is_device(t) else t, out)
        return out

    def _check(self, name: str, args: tuple, tensors: list[torch.Tensor],
               on_device: list[torch.Tensor]) -> None:
        host = [t for t in tensors if not self.is_device(t)]
        if name in _NUMPY:
            raise DeviceViolation(f"{name}() of a device tensor at {_caller()}")
        sizes_from_values = name in _DATA_DEPENDENT or (name == "where" and len(args) == 1) or (
            name == "repeat_interleave" and len(tensors) > 1)
        if name in _READS or sizes_from_values:
            self.syncs.append(Event(name, _caller()))
        if name in _INDEXING:
            index = args[1] if len(args) > 1 else None
            idx_flat, _ = tree_flatten(index)
            if any(isinstance(t, torch.Tensor) and t.dtype in (torch.bool, torch.uint8)
                   for t in idx_flat):
                self.syncs.append(Event(f"{name} with a boolean mask", _caller()))
            if any(isinstance(t, torch.Tensor) and not self.is_device(t) and t.dim() > 0
                   for t in idx_flat):
                self.index_copies.append(Event(name, _caller()))
            return
        if not host or name in _TRANSFERS:
            return
        big = [t for t in host if t.dim() > 0]
        if big:
            shapes = ", ".join(str(tuple(t.shape)) for t in big)
            raise DeviceViolation(f"{name}: host tensor(s) of shape {shapes} meet device "
                                  f"tensors at {_caller()}")
        self.scalar_copies.append(Event(name, _caller()))

    def _targets(self, name: str, args: tuple, kwargs: dict) -> tuple[bool, bool]:
        """(moves to the device, moves to the host) for the device arguments of this call."""
        candidates = [kwargs.get("device")]
        if name in ("to", "cuda", "new_tensor", "new_empty", "new_zeros", "new_ones",
                    "new_full", "type_as"):
            candidates += list(args[1:])
        if name == "cuda":
            return True, False
        if name == "cpu":
            return False, True
        if name == "pin_memory":
            return False, False
        for c in candidates:
            if _is_cuda_arg(c) or (isinstance(c, torch.Tensor) and name in ("to", "type_as")
                                   and self.is_device(c)):
                return True, False
        for c in candidates:
            if (isinstance(c, torch.device) and c.type == "cpu") or c == "cpu" or (
                    isinstance(c, torch.Tensor) and name in ("to", "type_as")
                    and not self.is_device(c)):
                return False, True
        return False, False

    def _to_cpu_args(self, args: tuple, kwargs: dict) -> tuple[tuple, dict]:
        if "device" in kwargs:
            kwargs["device"] = "cpu"
        args = tuple("cpu" if _is_cuda_arg(a) else a for a in args)
        return args, kwargs

    def _tag_outputs(self, out: Any, args: tuple) -> Any:
        inputs = {id(a) for a in args if isinstance(a, torch.Tensor) and not self.is_device(a)}

        def tag(t: Any) -> Any:
            if not isinstance(t, torch.Tensor):
                return t
            if id(t) in inputs:  # e.g. host.to("cuda") returned the host tensor itself
                t = t.clone()  # (the mode is not active inside its own handler)
            return self._tag_tensor(t)

        return tree_map(tag, out)


def test_device() -> str | None:
    """``TRAJBENCH_TEST_DEVICE`` (e.g. ``cuda``): run the device suite on that real device."""
    return os.environ.get("TRAJBENCH_TEST_DEVICE") or None


@contextmanager
def virtual_device() -> Iterator[VirtualDevice]:
    """A `VirtualDevice` (real when ``TRAJBENCH_TEST_DEVICE=cuda``), active inside the block."""
    mode = VirtualDevice(real=test_device() is not None)
    try:
        with mode:
            yield mode
    finally:
        mode.close()
