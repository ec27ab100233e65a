"""Process-group set-up for ``torchrun`` (DDP) and the no-op single-process fallback.

``torchrun --nproc_per_node N -m trajbench train ...`` sets ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK``; `init_distributed` then joins the group (gloo on CPU, nccl on CUDA) and picks
``cuda:LOCAL_RANK`` when CUDA is used (`pick_device`: an explicit ``cuda:N`` is refused there).
Without those variables nothing is initialised and every helper here degrades to the
single-process behaviour.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from trajbench.engine.requests import check_device


@dataclass(frozen=True)
class DistInfo:
    """Where this process sits: ``rank`` of ``world_size`` (``local_rank`` on its node)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    initialized: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.initialized and self.world_size > 1


def env_world() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from the torchrun variables (``(0, 1, 0)`` without);
    a value that is not an integer is a ValueError naming the variable."""
    values = {}
    for name, default in (("WORLD_SIZE", "1"), ("RANK", "0")):
        values[name] = _env_int(name, default)
    values["LOCAL_RANK"] = _env_int("LOCAL_RANK", str(values["RANK"]))
    return values["RANK"], values["WORLD_SIZE"], values["LOCAL_RANK"]


def _env_int(name: str, default: str) -> int:
    text = os.environ.get(name, default)
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"environment variable {name}={text!r} is not an integer (torchrun "
                         "sets WORLD_SIZE, RANK and LOCAL_RANK)") from None


def pick_device(name: str | torch.device = "auto", local_rank: int = 0, *,
                world_size: int | None = None) -> torch.device:
    """The device that ``--device NAME`` means for the process of `local_rank` on its node.

    ``auto``: ``cuda:LOCAL_RANK`` when CUDA is available, else the CPU; ``cuda``:
    ``cuda:LOCAL_RANK`` (refused without CUDA); ``cuda:N``: that GPU (refused when N is not
    below the device count, and under torchrun, where every rank takes ``cuda:LOCAL_RANK``);
    ``cpu``. `world_size` defaults to the torchrun environment's. Every refusal is one
    ValueError line naming ``--device``."""
    text = check_device(str(name))
    if world_size is None:
        _, world_size, _ = env_world()
    if text == "cpu":
        return torch.device("cpu")
    available = torch.cuda.is_available()
    if text == "auto" and not available:
        return torch.device("cpu")
    if not available:
        raise ValueError(f"--device {text}, but CUDA is not available here (torch "
                         f"{torch.__version__}); use --device cpu or auto")
    count = torch.cuda.device_count()
    if text in ("auto", "cuda"):
        if local_rank >= count:
            raise ValueError(f"--device {text}: LOCAL_RANK {local_rank} needs cuda:{local_rank}, "
                             f"but {count} CUDA device(s) are visible; start at most {count} "
                             "processes per node")
        return torch.device("cuda", local_rank)
    index = int(text.partition(":")[2])
    if world_size > 1:
        raise ValueError(f"--device {text} under torchrun ({world_size} processes): each rank "
                         "takes cuda:LOCAL_RANK; pass --device cuda")
    if index >= count:
        raise ValueError(f"--device {text}: only {count} CUDA device(s) are visible "
                         f"(cuda:0 to cuda:{count - 1})")
    return torch.device("cuda", index)


def init_distributed(device: str | torch.device = "auto",
                     timeout_s: float = 6 * 3600) -> DistInfo:
    """Join the torchrun process group if there is one; always returns where to compute
    (`pick_device` of `device` for this process's ``LOCAL_RANK``).

    The long default timeout lets the other ranks wait at the barrier while rank 0
    preprocesses a large split.
    """
    rank, world, local = env_world()
    dev = pick_device(device, local, world_size=world)
    if world <= 1:
        return DistInfo(0, 1, 0, dev, False)
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        backend = "nccl" if dev.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s))
    return DistInfo(rank, world, local, dev, True)


def shutdown(info: DistInfo) -> None:
    if info.initialized and dist.is_initialized():
        dist.destroy_process_group()


def barrier(info: DistInfo) -> None:
    if info.distributed:
        if info.device.type == "cuda":
            dist.barrier(device_ids=[info.device.index])
        else:
            dist.barrier()


def broadcast_object(info: DistInfo, obj: Any) -> Any:
    """Rank 0's `obj` on every rank."""
    if not info.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_objects(info: DistInfo, obj: Any) -> list[Any]:
    """Every rank's `obj`, in rank order, on every rank."""
    if not info.distributed:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def mean_over_ranks(info: DistInfo, values: torch.Tensor) -> torch.Tensor:
    """Element-wise mean of a float tensor over the ranks (a copy; the input is untouched)."""
    values = values.detach().clone()
    if info.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
        values /= info.world_size
    return values


def sum_over_ranks(info: DistInfo, values: torch.Tensor) -> torch.Tensor:
    """Element-wise sum of a tensor over the ranks (a copy; the input is untouched)."""
    values = values.detach().clone()
    if info.distributed:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)
    return values


def wrap_model(model: torch.nn.Module, info: DistInfo) -> torch.nn.Module:
    """DDP around `model` when distributed, with ``find_unused_parameters=True`` (DGFNet has
    parameters that no forward uses: its attention key biases).

    DDP's ``static_graph`` mode would suit DGFNet (the unused set never changes) and save the
    graph traversal after each forward, but in a 2-rank gloo run on the CPU (torch 2.13) it
    changed the first optimiser step: the logged losses left the 1-process run's by 1e-4
    (relative) from step 1 on, while ``find_unused_parameters`` matches it to float rounding
    (`tests/engine/test_engine_ddp.py`). Correctness first: it is not used."""
    if not info.distributed:
        return model
    from torch.nn.parallel import DistributedDataParallel

    ids = [info.device.index] if info.device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)
