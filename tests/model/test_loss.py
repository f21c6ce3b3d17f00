"""The three-part EPOS loss against hand-computed values and an explicit per-pixel oracle, plus the empty-foreground
case (no NaN, zero gradients) and bad labels; pixel metrics on a hand-made case."""

from __future__ import annotations

import math

import pytest
import torch

from epos_lightning.model import EposOutput, EposSparseOutput, epos_loss, foreground_index, gather_dense, pixel_metrics


def _ce(logits, target):
    return math.log(sum(math.exp(v) for v in logits)) - logits[target]


def _huber(d, delta=1.0):
    return 0.5 * d * d if abs(d) <= delta else delta * (abs(d) - 0.5 * delta)


def test_hand_computed_case():
    # 1 image, 1x3 pixels, m = 2 objects, n = 2 fragments. Pixel 0 background, pixel 1 object index 1 (label 2),
    # pixel 2 ignored.
    # rows are pixels, columns classes (background, object 0, object 1)
    obj_logits = torch.tensor([[1.0, 0.0, -1.0], [0.5, 2.0, 0.0], [0.0, 0.0, 3.0]]).t().reshape(1, 3, 1, 3)
    obj_label = torch.tensor([[[0, 2, 255]]])
    frag_label = torch.tensor([[[0, 1, 0]]])
    gt_coords = torch.zeros(1, 1, 3, 3)
    gt_coords[0, 0, 1] = torch.tensor([0.5, -0.5, 0.0])
    index = foreground_index(obj_label, 2)
    assert index.tolist() == [[0, 1, 0, 1]]
    frag_logits = torch.tensor([[0.3, -0.2]])
    pred = torch.tensor([[[9.0, 9.0, 9.0], [2.0, -0.3, -0.4]]])  # fragment 0 must not be used
    out = EposSparseOutput(obj_logits=obj_logits, index=index, frag_logits=frag_logits, frag_coords=pred)
    terms = epos_loss(out, obj_label, frag_label, gt_coords)

    # by hand: pixel 0: logits (1, 0, -1), target 0; pixel 1: (0.5, 2, 0), target 2; pixel 2 ignored but counted
    obj = (math.log(math.exp(1) + 1 + math.exp(-1)) - 1 + math.log(math.exp(0.5) + math.exp(2) + 1) - 0) / 3
    frag = math.log(math.exp(0.3) + math.exp(-0.2)) + 0.2
    # residuals (1.5, 0.2, -0.4): 1.5 is in the linear part, 1 * (1.5 - 0.5) = 1.0
    coord = (1.0 + 0.5 * 0.04 + 0.5 * 0.16) / 3
    assert terms.obj.item() == pytest.approx(obj, rel=1e-6)
    assert terms.frag.item() == pytest.approx(frag, rel=1e-6)
    assert terms.coord.item() == pytest.approx(coord, rel=1e-6)
    assert terms.total.item() == pytest.approx(obj + frag + 100 * coord, rel=1e-6)
    assert int(terms.num_fg) == 1
    t2 = epos_loss(out, obj_label, frag_label, gt_coords, lambda1=2.0, lambda2=0.5)
    assert t2.total.item() == pytest.approx(obj + 2 * frag + 0.5 * coord, rel=1e-6)


def test_random_case_against_per_pixel_oracle():
    torch.manual_seed(1)
    B, m, n, h, w = 2, 3, 4, 3, 5
    dense = EposOutput(torch.randn(B, m + 1, h, w, dtype=torch.float64),
                       torch.randn(B, m, n, h, w, dtype=torch.float64),
                       torch.randn(B, m, n, 3, h, w, dtype=torch.float64))
    obj_label = torch.randint(0, m + 1, (B, h, w))
    obj_label[1, 0, :2] = 255
    frag_label = torch.randint(0, n, (B, h, w))
    gt = torch.randn(B, h, w, 3, dtype=torch.float64) * 2
    terms = epos_loss(gather_dense(dense, foreground_index(obj_label, m)), obj_label, frag_label, gt)

    obj_sum, frag_sum, coord_sum, fg = 0.0, 0.0, 0.0, 0
    for b in range(B):
        for i in range(h):
            for j in range(w):
                lab = int(obj_label[b, i, j])
                if lab == 255:
                    continue
                obj_sum += _ce(dense.obj_logits[b, :, i, j].tolist(), lab)
                if lab == 0:
                    continue
                fg += 1
                k, f = lab - 1, int(frag_label[b, i, j])
                frag_sum += _ce(dense.frag_logits[b, k, :, i, j].tolist(), f)
                for c in range(3):
                    coord_sum += _huber(float(dense.frag_coords[b, k, f, c, i, j] - gt[b, i, j, c]))
    assert terms.obj.item() == pytest.approx(obj_sum / (B * h * w), rel=1e-9)
    assert terms.frag.item() == pytest.approx(frag_sum / fg, rel=1e-9)
    assert terms.coord.item() == pytest.approx(coord_sum / (3 * fg), rel=1e-9)


def test_no_foreground_gives_no_nan():
    obj_logits = torch.randn(2, 3, 4, 4, requires_grad=True)
    frag_w = torch.randn(5, 8, requires_grad=True)
    index = torch.zeros(0, 4, dtype=torch.long)
    feats = torch.zeros(0, 8)
    out = EposSparseOutput(obj_logits, index, feats @ frag_w.t(), (feats @ torch.cat([frag_w] * 3).t()).view(0, 5, 3))
    label = torch.zeros(2, 4, 4, dtype=torch.long)
    label[0, 0] = 255
    terms = epos_loss(out, label, torch.zeros_like(label), torch.zeros(2, 4, 4, 3))
    assert torch.isfinite(terms.total) and terms.frag.item() == 0.0 and terms.coord.item() == 0.0
    terms.total.backward()
    assert torch.isfinite(obj_logits.grad).all()
    assert torch.equal(frag_w.grad, torch.zeros_like(frag_w))


def test_bad_label_and_shapes():
    out = EposSparseOutput(torch.randn(1, 3, 2, 2), torch.zeros(0, 4, dtype=torch.long), torch.zeros(0, 4),
                           torch.zeros(0, 4, 3))
    label = torch.zeros(1, 2, 2, dtype=torch.long)
    label[0, 0, 0] = 7
    with pytest.raises(ValueError, match="obj_label"):
        epos_loss(out, label, torch.zeros_like(label), torch.zeros(1, 2, 2, 3))
    with pytest.raises(ValueError, match="frag_coords"):
        epos_loss(out, torch.zeros_like(label), torch.zeros_like(label), torch.zeros(1, 2, 2, 2))


def test_pixel_metrics_hand_case():
    # m = 2; GT (1 x 4): [0, 1, 1, 2]; prediction argmax: [1, 1, 0, 2]
    obj_logits = torch.full((1, 3, 1, 4), -5.0)
    for col, k in enumerate([1, 1, 0, 2]):
        obj_logits[0, k, 0, col] = 5.0
    obj_label = torch.tensor([[[0, 1, 1, 2]]])
    index = foreground_index(obj_label, 2)  # pixels 1, 2 (object 0) and 3 (object 1)
    frag_label = torch.tensor([[[0, 1, 0, 1]]])
    frag_logits = torch.tensor([[0.0, 1.0], [0.0, 1.0], [2.0, 1.0]])  # right, wrong, wrong
    pred = torch.zeros(3, 2, 3)
    pred[0, 1] = torch.tensor([3.0, 4.0, 0.0])  # error 5 (normalised)
    gt = torch.zeros(1, 1, 4, 3)
    sizes = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    met = pixel_metrics(EposSparseOutput(obj_logits, index, frag_logits, pred), obj_label, frag_label, gt, sizes)
    # IoU object 1: inter 1, union 3; object 2: 1 / 1
    assert met.obj_iou.item() == pytest.approx((1 / 3 + 1) / 2)
    assert met.frag_acc.item() == pytest.approx(1 / 3)
    # errors in mm: 5 * h[0, 1] = 100, 0, 0
    assert met.coord_err_mm and met.coord_err.item() == pytest.approx(100 / 3)
    met2 = pixel_metrics(EposSparseOutput(obj_logits, index, frag_logits, pred), obj_label, frag_label, gt)
    assert not met2.coord_err_mm and met2.coord_err.item() == pytest.approx(5 / 3)


def test_fragment_label_out_of_range():
    label = torch.tensor([[[1, 0]]])
    out = EposSparseOutput(torch.randn(1, 2, 1, 2), foreground_index(label, 1), torch.randn(1, 4),
                           torch.randn(1, 4, 3))
    with pytest.raises(ValueError, match="frag_label"):
        epos_loss(out, label, torch.tensor([[[4, 0]]]), torch.zeros(1, 1, 2, 3))
