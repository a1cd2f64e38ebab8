"""Precise BatchNorm statistics: recompute running means/variances over training batches before validation.

HRNet's BatchNorm momentum is 0.01 (reference.md §5): after a few hundred steps the running statistics still lag
far behind the features of the current weights, so a short run validated in eval mode looks much worse than it is
(on the demo's synthetic split, MaxF 46 with the lagging statistics, 84 after recalibration, same weights).
Recomputing the statistics as a plain average over a fixed set of training batches ("precise BN", as in pycls and
Detectron2) removes the lag without changing any weight.  It uses no global random state, so resumed runs stay
bit-identical to uninterrupted ones.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn
from torch.utils.data import default_collate


def batchnorm_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm layer of ``model``."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def calibration_batches(n_items: int, batch_size: int, max_batches: int, seed: int) -> list[list[int]]:
    """A fixed random choice of up to ``max_batches`` batches of dataset indices (numpy Generator, no global RNG)."""
    if n_items <= 0 or max_batches <= 0:
        return []
    order = np.random.default_rng(seed).permutation(n_items)
    n = min(max_batches, (n_items + batch_size - 1) // batch_size)
    return [order[i * batch_size : (i + 1) * batch_size].tolist() for i in range(n)]


@torch.no_grad()
def recalibrate_batchnorm(
    model: nn.Module, batches: Sequence[list[int]], load: Callable[[list[int]], dict], forward: Callable[[dict], object]
) -> int:
    """Reset BN running statistics and set them to the average over ``batches``; returns the batches used.

    ``load(indices)`` returns a collated batch, ``forward(batch)`` runs the model on it.  Momentum ``None`` makes
    torch keep a cumulative average (running = mean over the batches seen); the old momenta are restored.
    """
    layers = batchnorm_layers(model)
    if not layers or not batches:
        return 0
    momenta = [m.momentum for m in layers]
    was_training = model.training
    for m in layers:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    try:
        for idx in batches:
            forward(load(idx))
    finally:
        for m, mom in zip(layers, momenta, strict=True):
            m.momentum = mom
        model.train(was_training)
    return len(batches)


def dataset_loader(dataset) -> Callable[[list[int]], dict]:
    """``load(indices)`` for a map-style dataset: its items collated as the DataLoader would."""
    return lambda idx: default_collate([dataset[i] for i in idx])
