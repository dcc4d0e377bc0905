"""The data order and augmentation schedule of training, as functions of (seed, epoch) and (seed, step) only — not of
a running random stream — so a resumed run sees exactly the batches and flips an uninterrupted one would: the order
of epoch e is `np.random.default_rng((seed, e)).permutation(n)`, the flips of global step s are drawn from
`np.random.default_rng((seed, 1, s))`.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler

__all__ = ["EpochBatchSampler", "epoch_batches", "epoch_order", "step_flips"]


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The frame order of `epoch`: (n,) int64 permutation, a function of (seed, epoch) only."""
    return np.random.default_rng((seed, epoch)).permutation(n).astype(np.int64)


def epoch_batches(order: np.ndarray, batch_size: int, min_batch: int = 1) -> list[list[int]]:
    """Split an epoch order into batches of `batch_size`; a last batch smaller than `min_batch` joins the previous
    one (BatchNorm over the batch needs ≥ 2 frames)."""
    idx = [int(i) for i in order]
    batches = [idx[s : s + batch_size] for s in range(0, len(idx), batch_size)]
    if len(batches) > 1 and len(batches[-1]) < min_batch:
        batches[-2].extend(batches.pop())
    return batches


def step_flips(seed: int, step: int, batch: int, prob: float) -> torch.Tensor:
    """Flip decisions of one global step: (batch,) bool, a function of (seed, step) only."""
    return torch.from_numpy(np.random.default_rng((seed, 1, step)).random(batch) < prob)


class EpochBatchSampler(Sampler[list[int]]):
    """Yields the batches of the current epoch from a start position (set by the loop; iterated in the main process,
    so persistent DataLoader workers see each epoch's order)."""

    def __init__(self) -> None:
        self.batches: list[list[int]] = []
        self.start = 0

    def set(self, batches: list[list[int]], start: int = 0) -> None:
        self.batches, self.start = batches, start

    def __iter__(self) -> Iterator[list[int]]:
        yield from self.batches[self.start :]

    def __len__(self) -> int:
        return len(self.batches) - self.start
