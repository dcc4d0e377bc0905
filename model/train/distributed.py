"""Data-parallel training under torchrun (DDP): the process group, the per-rank share of each batch, BatchNorm over
the global batch, and the cross-rank mean of the logged losses. `model.train.loop` calls these hooks; in one
process (no torchrun) every hook is the identity.

Launch (torchrun runs a module or a script; ``cli`` is the module of the ``freecloth`` entry point)::

    torchrun --standalone --nproc-per-node N -m cli train SUBJECT --preset paper

Backend: nccl when the run trains on CUDA (rank r on ``cuda:LOCAL_RANK``), gloo on CPU.

What a W-process run computes — the same as one process with the same global batch:
- Data: the epoch order and its batches of `batch_size` frames are those of one process (`model.train.schedule`);
  rank r takes frames ``batch[r::W]`` of every batch, so it reads only those frames' row groups. The last batch of
  an epoch joins the previous one when it is smaller than W (every rank needs a frame).
- BatchNorm: statistics over the *global* batch (`GlobalBatchNorm1d`, a drop-in `nn.BatchNorm1d` with the same
  state-dict keys), not per rank: the decoder normalises over all points of the batch and the part encoder's pooled
  layer over the frames, so per-rank statistics would change the function being trained (with one frame per rank the
  pooled layer could not train at all). torch's `nn.SyncBatchNorm` does the same on GPUs but refuses CPU tensors, so
  one small implementation (a differentiable all-reduce of sums) serves gloo and nccl.
- Gradients: DDP averages over ranks; each rank's loss (a per-frame mean over its frames) is scaled by
  ``b_r * W / B`` so the average is the global batch's gradient even when ranks hold unequal shares.
- Flips and condition sets: a step's draws are for the global batch; each rank takes its frames' share.
- Equal up to float32 rounding: from the same weights a step's loss matches one process to ~1e-5 relative (the sums
  run in another order); over many steps runs drift apart as much as one process does from itself with another
  torch thread count (tests/test_ddp.py, benchmarks/scale.py).
- Checkpoints and metrics: rank 0 writes them; the logged loss is the global batch's (a cross-rank mean). A run
  resumes under any number of processes; the checkpoint's world size only maps a position inside an epoch whose
  last batch another world size joins differently (`World.resume_batch`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from pipeline.errors import FreeclothError

__all__ = [
    "GlobalBatchNorm1d",
    "World",
    "current",
    "init_from_env",
    "launched_by_torchrun",
    "shutdown",
]


@dataclass(frozen=True)
class World:
    """This process's place in the run: rank, world size, local rank (its GPU on the node)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, metrics and the console output."""
        return self.rank == 0

    @property
    def share(self) -> slice:
        """This rank's positions in a global batch."""
        return slice(self.rank, None, self.size)

    def local_batches(self, batches: Sequence[Sequence[int]]) -> list[list[int]]:
        """Every global batch (frame indices) -> this rank's frames of it."""
        return [list(b)[self.share] for b in batches]

    def device(self, device: torch.device) -> torch.device:
        """cuda -> this rank's GPU (cuda:LOCAL_RANK); cpu stays."""
        if device.type == "cuda" and self.size > 1:
            torch.cuda.set_device(self.local_rank)
            return torch.device("cuda", self.local_rank)
        return device

    def loss_scale(self, local: int, global_: int) -> float:
        """Factor of a rank's per-frame-mean loss so that DDP's gradient average is the global batch's gradient."""
        return local * self.size / global_

    def mean(self, values: Mapping[str, float], local: int, global_: int) -> dict[str, float]:
        """Per-frame means over this rank's `local` frames -> the global batch's means (all ranks get them)."""
        if self.size == 1:
            return dict(values)
        keys = sorted(values)
        t = torch.tensor([values[k] * local for k in keys], dtype=torch.float64)
        dist.all_reduce(t)
        return {k: float(v) / global_ for k, v in zip(keys, t.tolist(), strict=True)}

    def resume_batch(self, k: int, saved_world: int, n: int, batch_size: int, pair: int, ckpt: Path) -> int:
        """Batch `k` of an epoch as saved under `saved_world` processes -> the batch of this world's layout that
        starts after the same frames (the layouts differ only when the epoch's last batch is smaller than one of
        the world sizes); a position inside a batch of this layout is refused rather than skipping frames."""
        if saved_world == self.size or k == 0:
            return k
        from model.train.schedule import epoch_batches

        old = epoch_batches(np.arange(n), batch_size, max(pair, saved_world))
        done = sum(len(b) for b in old[:k])
        starts = np.cumsum([0] + [len(b) for b in epoch_batches(np.arange(n), batch_size, max(pair, self.size))])
        if done not in starts:
            raise FreeclothError(
                f"{ckpt}: saved by {saved_world} processes inside an epoch whose last batch {self.size} processes "
                f"split differently: resume with {saved_world} processes (or from the next epoch's checkpoint)"
            )
        return int(np.searchsorted(starts, done))

    def barrier(self) -> None:
        if self.size > 1:
            dist.barrier()


def launched_by_torchrun() -> bool:
    """True under torchrun (or any launcher that sets WORLD_SIZE > 1 and RANK)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1 and "RANK" in os.environ


def init_from_env(device: str) -> World:
    """Join the process group torchrun described (env RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT): nccl when
    `device` resolves to CUDA, else gloo. Without torchrun: `World()` (one process), nothing initialised."""
    if not launched_by_torchrun():
        return World()
    from model.train.config import resolve_device

    backend = "nccl" if resolve_device(device).type == "cuda" else "gloo"
    if not dist.is_initialized():
        try:
            dist.init_process_group(backend, timeout=timedelta(minutes=30))
        except (RuntimeError, ValueError) as e:
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise FreeclothError(f"torchrun: cannot join the process group ({backend}): {msg}") from None
    return current()


def current() -> World:
    """The World of the initialised process group (World() when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return World()
    return World(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")))


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


# ------------------------------------------------------------------------------------------------------ the model
class _AllReduceSum(torch.autograd.Function):
    """y = sum over ranks of x (every rank gets y); the gradient of x is the sum over ranks of the gradients of y
    (each rank's loss depends on y)."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        g = grad.clone()
        dist.all_reduce(g)
        return g


class GlobalBatchNorm1d(nn.BatchNorm1d):
    """`nn.BatchNorm1d` whose training statistics run over the global batch of every rank (same parameters,
    buffers and state-dict keys; in one process or in eval mode it is `nn.BatchNorm1d`).

    x: (N, C) or (N, C, L). Mean first, then the variance of the centred values (two all-reduces: no cancellation
    in E[x²] − E[x]²); both all-reduces are differentiable, so gradients flow across ranks as in one process.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        dims = [0, *range(2, x.dim())]
        shape = [1, -1] + [1] * (x.dim() - 2)
        count = torch.tensor([x.numel() // x.shape[1]], dtype=x.dtype, device=x.device)
        sums = _AllReduceSum.apply(torch.cat([x.sum(dims), count]))
        n = sums[-1]
        mean = sums[:-1] / n
        centred = x - mean.view(shape)
        var = _AllReduceSum.apply(centred.pow(2).sum(dims)) / n
        y = centred * torch.rsqrt(var + self.eps).view(shape)
        if self.affine:
            y = y * self.weight.view(shape) + self.bias.view(shape)
        if self.track_running_stats and self.running_mean is not None and self.running_var is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)  # type: ignore[union-attr]
                m = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                unbiased = var.detach() * (n / (n - 1).clamp(min=1))
                self.running_var.mul_(1 - m).add_(unbiased, alpha=m)
        return y


def global_batchnorm(model: nn.Module) -> nn.Module:
    """Every `nn.BatchNorm1d` of `model` becomes a `GlobalBatchNorm1d` in place (same tensors, same keys)."""
    for mod in model.modules():
        if type(mod) is nn.BatchNorm1d:
            mod.__class__ = GlobalBatchNorm1d
    return model


def wrap(model: nn.Module, world: World, device: torch.device) -> nn.Module:
    """The module the loop calls forward on: `model` itself in one process, else DDP over it (global BatchNorm,
    no buffer broadcast: the running statistics are already equal on every rank)."""
    if world.size == 1:
        return model
    from torch.nn.parallel import DistributedDataParallel

    global_batchnorm(model)
    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(model, device_ids=ids, broadcast_buffers=False)
