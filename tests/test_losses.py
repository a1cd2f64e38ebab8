"""Losses: hand-computed values, ignored / invalid pixels, deep supervision, empty batches."""

from __future__ import annotations

import math

import pytest
import torch
from roadseg_model.losses import compute_loss, depth_loss, normals_loss, segmentation_loss
from roadseg_model.model import get_config


def test_cross_entropy_by_hand_and_ignore_label():
    logits = torch.zeros(1, 2, 1, 3)
    logits[0, 1, 0] = torch.tensor([2.0, -1.0, 0.5])
    label = torch.tensor([[[1, 0, 255]]])
    # -log softmax: pixel 0 class 1 with logits (0, 2); pixel 1 class 0 with logits (0, -1); pixel 2 ignored
    expected = (math.log(1 + math.exp(-2.0)) + math.log(1 + math.exp(-1.0))) / 2
    assert segmentation_loss(logits, label).item() == pytest.approx(expected, rel=1e-6)
    perturbed = logits.clone()
    perturbed[0, :, 0, 2] = torch.tensor([50.0, -30.0])  # the ignored pixel's prediction does not matter
    assert segmentation_loss(perturbed, label).item() == pytest.approx(expected, rel=1e-6)
    changed = label.clone()
    changed[0, 0, 1] = 1  # an evaluated label does
    assert segmentation_loss(logits, changed).item() != pytest.approx(expected, rel=1e-3)


def test_depth_l1_over_valid_pixels_by_hand():
    pred = torch.tensor([[[[1.0, 5.0, 2.0, 9.0]]]])
    depth = torch.tensor([[[[2.0, 0.0, 4.0, 0.0]]]])  # 0 = unknown
    assert depth_loss(pred, depth).item() == pytest.approx((1.0 + 2.0) / 2)
    pred2 = pred.clone()
    pred2[..., 1] = -100.0
    pred2[..., 3] = 1e6
    assert depth_loss(pred2, depth).item() == pytest.approx(1.5)
    depth_nan = depth.clone()
    depth_nan[..., 3] = float("nan")  # not finite = invalid too
    assert depth_loss(pred, depth_nan).item() == pytest.approx(1.5)


def test_normals_l1_of_the_normalised_prediction_by_hand():
    pred = torch.zeros(1, 3, 1, 2)
    pred[0, :, 0, 0] = torch.tensor([0.0, 0.0, 5.0])  # normalises to (0, 0, 1)
    pred[0, :, 0, 1] = torch.tensor([3.0, 4.0, 0.0])  # normalises to (0.6, 0.8, 0)
    target = torch.zeros(1, 3, 1, 2)
    target[0, :, 0, 0] = torch.tensor([0.0, 0.6, 0.8])
    target[0, :, 0, 1] = torch.tensor([1.0, 0.0, 0.0])
    valid = torch.tensor([[[[True, True]]]])
    # |(0,0,1)-(0,.6,.8)| = 0 + .6 + .2; |(.6,.8,0)-(1,0,0)| = .4 + .8 + 0; mean over 6 components
    assert normals_loss(pred, target, valid).item() == pytest.approx((0.8 + 1.2) / 6, rel=1e-6)
    assert normals_loss(pred * 7.0, target, valid).item() == pytest.approx((0.8 + 1.2) / 6, rel=1e-6)
    only_first = torch.tensor([[[[True, False]]]])
    assert normals_loss(pred, target, only_first).item() == pytest.approx(0.8 / 3, rel=1e-6)
    pred2 = pred.clone()
    pred2[0, :, 0, 1] = torch.tensor([-9.0, 1.0, 2.0])  # invalid pixel
    assert normals_loss(pred2, target, only_first).item() == pytest.approx(0.8 / 3, rel=1e-6)


def test_no_valid_pixels_gives_zero_loss_and_finite_gradients():
    logits = torch.randn(2, 2, 4, 4, requires_grad=True)
    pred_d = torch.randn(2, 1, 4, 4, requires_grad=True)
    pred_n = torch.randn(2, 3, 4, 4, requires_grad=True)
    total = (
        segmentation_loss(logits, torch.full((2, 4, 4), 255))
        + depth_loss(pred_d, torch.zeros(2, 1, 4, 4))
        + normals_loss(pred_n, torch.zeros(2, 3, 4, 4), torch.zeros(2, 1, 4, 4, dtype=torch.bool))
    )
    assert total.item() == 0.0
    total.backward()
    for t in (logits, pred_d, pred_n):
        assert torch.isfinite(t.grad).all() and torch.all(t.grad == 0)


def test_labels_outside_the_classes_are_an_error():
    with pytest.raises(ValueError, match=r"label values \[2\]"):
        segmentation_loss(torch.zeros(1, 2, 1, 2), torch.tensor([[[1, 2]]]))


def _constant_outputs(cfg, h: int, w: int, final: dict[str, float], initial: dict[str, float]) -> dict:
    """Model-like outputs whose every pixel holds the same value per task (upsampling keeps constants)."""
    ch = {"S": 2, "D": 1, "N": 3}

    def const(task: str, value: float, hh: int, ww: int) -> torch.Tensor:
        x = torch.zeros(1, ch[task], hh, ww)
        if task == "S":
            x[:, 1] = value  # logit of road; background 0
        elif task == "D":
            x[:] = value
        else:
            x[:, 2] = value  # normal along +z
        return x

    return {
        "final": {t: const(t, final[t], h, w) for t in cfg.tasks},
        "initial": {
            s: {a: const(a, initial[a], h // 2 ** (s + 2), w // 2 ** (s + 2)) for a in cfg.aux_tasks} for s in range(4)
        },
    }


def test_compute_loss_weights_and_deep_supervision_by_hand():
    cfg = get_config("paper-fusion-sd-n", backbone="hrnet_w18_small_v2")
    h, w = 32, 64
    label = torch.ones(1, h, w, dtype=torch.long)
    label[:, :, :16] = 255
    depth = torch.full((1, 1, h, w), 10.0)
    depth[:, :, :, ::2] = 0
    normals = torch.zeros(1, 3, h, w)
    normals[:, 1] = 1.0  # target (0, 1, 0); predictions (0, 0, 1): L1 = 2 per pixel, 2/3 per component
    targets = {
        "label": label,
        "depth": depth,
        "normals": normals,
        "normals_valid": torch.ones(1, 1, h, w, dtype=torch.bool),
    }
    out = _constant_outputs(cfg, h, w, final={"S": 1.0, "D": 7.0}, initial={"S": 0.0, "D": 4.0, "N": 3.0})
    total, terms = compute_loss(out, targets, cfg)
    s_final = math.log(1 + math.exp(-1.0))  # road logit 1 vs 0, label road
    s_init = math.log(2.0)  # logits equal
    d_final, d_init = 3.0, 6.0  # |7 - 10|, |4 - 10| over valid pixels
    n_init = 2.0 / 3.0
    assert terms["S"].item() == pytest.approx(s_final, rel=1e-5)
    assert terms["D"].item() == pytest.approx(d_final, rel=1e-5)
    assert "N" not in terms  # N is only auxiliary in -sd-n
    for s in range(4):
        assert terms[f"S_init{s}"].item() == pytest.approx(s_init, rel=1e-5)
        assert terms[f"D_init{s}"].item() == pytest.approx(d_init, rel=1e-5)
        assert terms[f"N_init{s}"].item() == pytest.approx(n_init, rel=1e-5)
    expected = 1.0 * (s_final + 4 * s_init) + 0.8 * (d_final + 4 * d_init) + 0.1 * 4 * n_init
    assert total.item() == pytest.approx(expected, rel=1e-5)
    assert terms["total"].item() == pytest.approx(expected, rel=1e-5)
    assert not any(v.requires_grad for v in terms.values())


def test_loss_weights_from_the_config():
    cfg = get_config("paper-rgb-sd", backbone="hrnet_w18_small_v2", loss_weights={"S": 0.0, "D": 2.0})
    h, w = 32, 32
    targets = {"label": torch.ones(1, h, w, dtype=torch.long), "depth": torch.full((1, 1, h, w), 5.0)}
    out = _constant_outputs(cfg, h, w, final={"S": 0.0, "D": 4.0}, initial={"S": 0.0, "D": 5.0})
    total, _ = compute_loss(out, targets, cfg)
    assert total.item() == pytest.approx(2.0 * 1.0)  # only the final depth term: |4 - 5|, weight 2


def test_missing_target_names_the_key():
    cfg = get_config("paper-rgb-sd-n", backbone="hrnet_w18_small_v2")
    out = _constant_outputs(cfg, 32, 32, final={"S": 0.0, "D": 1.0}, initial={"S": 0.0, "D": 1.0, "N": 1.0})
    targets = {"label": torch.ones(1, 32, 32, dtype=torch.long), "depth": torch.ones(1, 1, 32, 32)}
    with pytest.raises(KeyError, match="normals"):
        compute_loss(out, targets, cfg)


def test_random_predictions_at_ignored_and_invalid_pixels_do_not_change_compute_loss():
    torch.manual_seed(0)
    cfg = get_config("paper-fusion-sd-n", backbone="hrnet_w18_small_v2")
    h, w = 32, 64
    label = torch.randint(0, 2, (1, h, w))
    label[:, :, 32:] = 255
    depth = torch.rand(1, 1, h, w) + 1
    depth[:, :, :, 32:] = 0
    valid = torch.ones(1, 1, h, w, dtype=torch.bool)
    valid[:, :, :, 32:] = False
    targets = {"label": label, "depth": depth, "normals": torch.randn(1, 3, h, w), "normals_valid": valid}
    out = {"final": {t: torch.randn(1, c, h, w) for t, c in (("S", 2), ("D", 1))}, "initial": {}}
    out["initial"] = {
        s: {a: torch.randn(1, c, h // 2 ** (s + 2), w // 2 ** (s + 2)) for a, c in (("S", 2), ("D", 1), ("N", 3))}
        for s in range(4)
    }
    base, _ = compute_loss(out, targets, cfg)
    for t in ("S", "D"):
        out["final"][t][..., 32:] = torch.randn_like(out["final"][t][..., 32:]) * 100
    targets["normals"][..., 32:] = 123.0
    after, _ = compute_loss(out, targets, cfg)
    assert after.item() == pytest.approx(base.item(), rel=1e-6)
    out["final"]["D"][..., :32] += 1.0  # the evaluated half does count
    changed, _ = compute_loss(out, targets, cfg)
    assert changed.item() != pytest.approx(base.item(), rel=1e-3)


def test_half_precision_predictions_do_not_overflow():
    """Under AMP the outputs are fp16; a sum of |errors| over a frame exceeds fp16's range (65504)."""
    pred = torch.zeros(1, 1, 384, 1280, dtype=torch.float16)
    depth = torch.full((1, 1, 384, 1280), 50.0, dtype=torch.float16)
    assert depth_loss(pred, depth).item() == pytest.approx(50.0)
    normals = torch.zeros(1, 3, 384, 1280, dtype=torch.float16)
    normals[:, 0] = 1
    pred_n = torch.zeros(1, 3, 384, 1280, dtype=torch.float16)
    pred_n[:, 0] = -1
    valid = torch.ones(1, 1, 384, 1280, dtype=torch.bool)
    assert normals_loss(pred_n, normals, valid).item() == pytest.approx(2.0 / 3.0)
