"""Data parallelism on torch.distributed for every stage of train.py, started by ``torchrun``.

Not a paper section: the paper's runtime spreads rollouts and updates over many GPUs, and this is
that idea on torch's own engine. ``torchrun --nproc_per_node=K train.py ...`` starts K processes
(ranks); each runs the whole pipeline on its share of the work:

- supervised training (SFT, world model): DistributedDataParallel. Every rank draws the same
  minibatch indices and trains on its slice of them, so the effective batch and learning rate are
  one process's; the validation batches are split over the ranks and their losses summed, so every
  rank selects the same checkpoint.
- RL (Alg. 1): a rank rolls out a contiguous block of the B groups. A group never spans ranks, so
  the group advantages need no communication. Every rank draws the random numbers of all B * G
  members in the same order and keeps its own rows, so a member's noise does not depend on the
  number of ranks: K ranks give one process's metrics and parameters, to float tolerance. The
  action head's FPO gradients are summed over the ranks.
- episodes (demonstrations, play data, the policy's executions, evaluation) are split by seed and
  gathered in seed order.
- only rank 0 writes files or prints.

Plain ``python train.py`` is a world of one: nothing here touches torch.distributed then.
"""
from __future__ import annotations

import os
import sys

import torch
import torch.distributed as dist


def _launched() -> bool:
    return int(os.environ.get("WORLD_SIZE", "1")) > 1  # torchrun's description of the process group


def device(name: str) -> torch.device | None:
    """The device of ``--device``: ``auto`` is CUDA when available, else the CPU; under torchrun a
    CUDA process takes its local rank's GPU. None when this machine lacks the device."""
    try:
        dev = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if name == "auto" else name)
    except RuntimeError:
        return None
    if dev.type == "cuda" and _launched():
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    ok = dev.type == "cpu" or (dev.type == "cuda" and (dev.index or 0) < torch.cuda.device_count())
    return dev if ok else None


def init(device: torch.device) -> None:
    """Join the process group that torchrun describes: gloo on the CPU, nccl on CUDA (``device``
    from ``device()``). Ranks above 0 print nothing. Without torchrun: nothing."""
    if not _launched() or dist.is_initialized():
        return
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if dist.get_rank() > 0:
        sys.stdout = open(os.devnull, "w")


def close() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def rank() -> int:
    return dist.get_rank() if dist.is_initialized() else 0


def world() -> int:
    return dist.get_world_size() if dist.is_initialized() else 1


def is_main() -> bool:
    return rank() == 0


def share(n: int) -> range:
    """This rank's contiguous block of ``range(n)``; the blocks of ranks 0, 1, ... follow each other."""
    return range(n * rank() // world(), n * (rank() + 1) // world())


def barrier() -> None:
    """Wait for every rank (e.g. until rank 0 has written a file that all of them read)."""
    if world() > 1:
        dist.barrier()


def gather(items: list) -> list:
    """Every rank's list, concatenated in rank order: a split made with ``share`` comes back whole."""
    if world() == 1:
        return list(items)
    parts = [None] * world()
    dist.all_gather_object(parts, list(items))
    return [x for part in parts for x in part]


def cat(t: torch.Tensor) -> torch.Tensor:
    """Every rank's tensor, concatenated along dim 0 in rank order (sizes may differ)."""
    return t if world() == 1 else torch.cat([p.to(t.device) for p in gather([t.detach().cpu()])])


def total(t: torch.Tensor) -> torch.Tensor:
    """The sum over ranks of a tensor (a copy)."""
    t = t.detach().clone()
    if world() > 1:
        dist.all_reduce(t)
    return t


def sum_gradients(params) -> None:
    """Sum the gradients of ``params`` over ranks in one collective; a rank that computed none
    (no rows of a minibatch) adds zeros."""
    if world() == 1:
        return
    params = list(params)
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat)
    for p, g in zip(params, flat.split([p.numel() for p in params])):
        p.grad.copy_(g.view_as(p))


class _Loss(torch.nn.Module):
    """DistributedDataParallel wraps a module; our training losses are functions of a minibatch."""

    def __init__(self, model: torch.nn.Module, loss):
        super().__init__()
        self.model, self.loss = model, loss

    def forward(self, *args):
        return self.loss(*args)


def data_parallel(model: torch.nn.Module, loss):
    """``loss`` (a function of ``model``'s parameters) under DistributedDataParallel: calling the
    result computes it, and its backward averages the gradients over ranks. A world of one gets
    ``loss`` itself."""
    if world() == 1:
        return loss
    dev = next(model.parameters()).device
    return torch.nn.parallel.DistributedDataParallel(_Loss(model, loss), device_ids=None if dev.type == "cpu"
                                                     else [dev.index])
