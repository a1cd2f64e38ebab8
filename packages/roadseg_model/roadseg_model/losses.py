"""Multi-task losses of 3MT-RoadSeg / MTI-Net (reference.md §5).

- S: cross-entropy over the 2 road logits, label 255 ignored (mean over the evaluated pixels).
- D: L1 between predicted and target depth over valid pixels (target > 0 and finite).
- N: L1 between the L2-normalised predicted normal and the target over valid pixels (mean over the 3 components
  of the valid pixels, as MTI-Net's NormalsLoss).
- Deep supervision: every aux task's initial prediction at every scale, bilinearly upsampled to the target size,
  with the same loss and task weight.  total = sum_t w_t L_t(final) + sum_a w_a sum_s L_a(initial_s).

Every mean divides by max(number of valid elements, 1), so a batch without valid pixels gives a loss of 0 (and
zero gradients) instead of NaN; predictions at ignored / invalid pixels never enter the loss.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from roadseg_model.model import ModelConfig

IGNORE_LABEL = 255


def segmentation_loss(logits: Tensor, label: Tensor) -> Tensor:
    """Cross-entropy of (B, C, H, W) logits against (B, H, W) labels, 255 ignored; 0 when nothing is evaluated."""
    if label.dim() == 4 and label.shape[1] == 1:
        label = label[:, 0]
    label = label.long()
    logits = logits.float()
    valid = label != IGNORE_LABEL
    if bool(((label < 0) | (label >= logits.shape[1]))[valid].any()):
        bad = torch.unique(label[valid & ((label < 0) | (label >= logits.shape[1]))]).tolist()
        raise ValueError(f"label values {bad} are not classes 0..{logits.shape[1] - 1} or the ignore label 255")
    total = F.cross_entropy(logits, label, ignore_index=IGNORE_LABEL, reduction="sum")
    return total / valid.sum().clamp(min=1)


def depth_loss(pred: Tensor, depth: Tensor) -> Tensor:
    """Mean |pred - depth| over pixels with depth > 0 (and finite); 0 when there are none."""
    pred, depth = pred.float(), depth.float()
    valid = torch.isfinite(depth) & (depth > 0)
    diff = torch.where(valid, (pred - torch.where(valid, depth, torch.zeros_like(depth))).abs(), torch.zeros_like(pred))
    return diff.sum() / valid.sum().clamp(min=1)


def normals_loss(pred: Tensor, normals: Tensor, valid: Tensor) -> Tensor:
    """Mean |pred/|pred| - n| over the 3 components of valid pixels; 0 when there are none."""
    if valid.dim() == 3:
        valid = valid[:, None]
    pred, normals = pred.float(), normals.float()
    valid = valid.bool() & torch.isfinite(normals).all(dim=1, keepdim=True)
    unit = F.normalize(pred, p=2, dim=1, eps=1e-12)
    target = torch.where(valid, normals, torch.zeros_like(normals))
    diff = torch.where(valid, (unit - target).abs(), torch.zeros_like(unit))
    return diff.sum() / (3 * valid.sum()).clamp(min=1)


def task_loss(task: str, pred: Tensor, targets: dict[str, Tensor]) -> Tensor:
    """The loss of one task's prediction at the targets' size (predictions are upsampled if smaller)."""
    size = _target_size(task, targets)
    pred = pred.float()  # under AMP the outputs are fp16: sums over a batch would overflow fp16's 65504
    if tuple(pred.shape[-2:]) != size:
        pred = F.interpolate(pred, size=size, mode="bilinear", align_corners=False)
    if task == "S":
        return segmentation_loss(pred, targets["label"])
    if task == "D":
        return depth_loss(pred, targets["depth"])
    if task == "N":
        return normals_loss(pred, targets["normals"], targets["normals_valid"])
    raise ValueError(f"unknown task {task!r}")


_TARGET_KEYS = {"S": ("label",), "D": ("depth",), "N": ("normals", "normals_valid")}


def _target_size(task: str, targets: dict[str, Tensor]) -> tuple[int, int]:
    for key in _TARGET_KEYS[task]:
        if key not in targets:
            raise KeyError(f"task {task} needs the target {key!r}; got {', '.join(sorted(targets)) or 'none'}")
    t = targets[_TARGET_KEYS[task][0]]
    return int(t.shape[-2]), int(t.shape[-1])


def compute_loss(out: dict[str, Any], targets: dict[str, Tensor], cfg: ModelConfig) -> tuple[Tensor, dict[str, Tensor]]:
    """(total, terms): weighted sum of final and deep-supervision losses; terms are detached scalars.

    Terms: '<t>' for each final task, '<a>_init' (sum over the 4 scales) and '<a>_init<s>' for each aux task,
    and 'total'.
    """
    w = cfg.loss_weights
    terms: dict[str, Tensor] = {}
    total: Tensor | None = None
    for t in cfg.tasks:
        loss = task_loss(t, out["final"][t], targets)
        terms[t] = loss
        total = w[t] * loss if total is None else total + w[t] * loss
    for a in cfg.aux_tasks:
        per_scale = [task_loss(a, out["initial"][s][a], targets) for s in sorted(out["initial"])]
        for s, loss in zip(sorted(out["initial"]), per_scale, strict=True):
            terms[f"{a}_init{s}"] = loss
        init = torch.stack(per_scale).sum()
        terms[f"{a}_init"] = init
        total = w[a] * init if total is None else total + w[a] * init
    if total is None:
        raise ValueError("a model configuration without tasks has no loss")
    terms["total"] = total
    return total, {k: v.detach() for k, v in terms.items()}
