"""Splitting a command's cases over the processes `torchrun` starts.

    torchrun --nproc_per_node 2 -m drnwm.cli eval --checkpoint CKPT --data DIR --out OUT

`ranks()` is this process's place in the run: rank 0 of 1 without torchrun (nothing is set up and
the command runs as a plain process), else the process group torchrun describes (RANK, WORLD_SIZE,
LOCAL_RANK), joined once per process (gloo on CPU, nccl when the device is CUDA). Each rank takes a
contiguous block of the cases (`Ranks.shard`), and sends what it computed to rank 0
(`Ranks.gather`), which alone writes the output folder, prints and draws.

What travels between ranks is pickled Python objects (per-case rows, per-case metric values, the
Inception features, uint8 frames) through a gloo group: even next to nccl, these small exchanges
need no GPU copies.

Torch threads: a rank uses cores // world_size threads (the cores this process may run on), so N
ranks share the machine instead of each taking every core. Results are bit-identical to one process
at the same threads per process; a different thread count can change float rounding in the
reductions of convolutions and matmuls.
"""

from __future__ import annotations

import atexit
import os
import pickle
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import torch
import torch.distributed as dist


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask: `taskset` narrows it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity masks on this platform
        return os.cpu_count() or 1


@dataclass(frozen=True)
class Ranks:
    """This process's rank among `world_size` processes (1 without torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    group: Any = None  # the gloo group objects travel through (None: the default group)

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes outputs, prints and draws."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    def shard(self, n: int) -> slice:
        """This rank's block of n items: contiguous, in order, sizes differing by at most one (the
        first ranks take the extra ones, so rank 0 holds the first items whenever n >= 1)."""
        base, extra = divmod(n, self.world_size)
        start = self.rank * base + min(self.rank, extra)
        return slice(start, start + base + (self.rank < extra))

    def gather(self, obj: Any) -> list | None:
        """Every rank's `obj`, in rank order, on rank 0; None on the other ranks."""
        if not self.distributed:
            return [obj]
        out = [None] * self.world_size if self.main else None
        dist.gather_object(obj, out, dst=0, group=self.group)
        return out

    def broadcast(self, obj: Any) -> Any:
        """Rank 0's `obj` on every rank (the others' argument is ignored)."""
        if not self.distributed:
            return obj
        box = [obj if self.main else None]
        dist.broadcast_object_list(box, src=0, group=self.group)
        return box[0]

    def on_main(self, fn: Callable[[], Any]) -> Any:
        """Run `fn` on rank 0 only (claiming the output folder, say) and make its failure every
        rank's: the others would otherwise wait for rank 0 at the next exchange. -> fn's value on
        rank 0, None on the other ranks."""
        if not self.distributed:
            return fn()
        value, error = None, None
        if self.main:
            try:
                value = fn()
            except Exception as e:  # noqa: BLE001 - re-raised below, on every rank
                error = e
        error = self.broadcast(_picklable(error))
        if error is not None:
            raise error
        return value


def _picklable(error: Exception | None) -> Exception | None:
    """`error` as it can travel to the other ranks."""
    if error is None:
        return None
    try:
        pickle.dumps(error)
        return error
    except Exception:  # noqa: BLE001 - an exception holding an unpicklable object: keep its message
        return RuntimeError(f"rank 0: {type(error).__name__}: {error}")


_RANKS: Ranks | None = None


def ranks(device: str | torch.device = "cpu") -> Ranks:
    """This process's `Ranks`, set up on the first call (later calls return the same): under
    torchrun it joins the process group (nccl when `device` is CUDA, with a gloo group for the
    objects; else gloo), selects cuda:LOCAL_RANK as the current CUDA device and sets the torch
    threads to cores // world_size. Without torchrun it changes nothing."""
    global _RANKS
    if _RANKS is not None:
        return _RANKS
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        _RANKS = Ranks()
        return _RANKS
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = torch.device(device).type == "cuda"
    if use_cuda:
        torch.cuda.set_device(local_rank)  # "cuda" then means this rank's GPU
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
        atexit.register(dist.destroy_process_group)
    group = dist.new_group(backend="gloo") if dist.get_backend() != "gloo" else None
    torch.set_num_threads(max(1, available_cores() // world_size))
    _RANKS = Ranks(rank, world_size, local_rank, group)
    return _RANKS


def concat_blocks(blocks: Sequence[list | None]) -> list:
    """The gathered per-rank lists (None: a rank without items) as one list, in rank order."""
    return [x for block in blocks if block for x in block]
