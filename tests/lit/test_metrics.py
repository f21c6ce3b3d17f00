"""The epoch pixel metrics summed over batches: equal to the IoU, fragment accuracy and coordinate error of the
pooled pixels computed here with numpy; undefined ones are left out; reset starts over."""

import warnings

import numpy as np
import torch

from epos_lightning.lit.metrics import PixelMetricSums
from epos_lightning.model import PixelMetrics


def _batch_metrics(gt, pred, hit, err, m):
    inter = np.array([np.sum((gt == k) & (pred == k)) for k in range(1, m + 1)], float)
    union = np.array([np.sum((gt == k) | (pred == k)) for k in range(1, m + 1)], float)
    z = torch.zeros(0)
    return PixelMetrics(obj_iou=None, frag_acc=None, coord_err=None, coord_err_mm=True,
                        pred_obj_label=torch.as_tensor(pred), pixel_coord_err=torch.as_tensor(err), pred_frag=z,
                        frag_hit=torch.as_tensor(hit), obj_inter=torch.as_tensor(inter),
                        obj_union=torch.as_tensor(union))


def test_sums_over_batches_equal_the_pooled_pixels():
    rng = np.random.default_rng(0)
    m = 4
    gts = [rng.integers(0, 3, size=(2, 5, 6)), rng.integers(0, 5, size=(1, 5, 6))]  # object 4 only in batch 2
    preds = [rng.integers(0, 3, size=(2, 5, 6)), rng.integers(0, 4, size=(1, 5, 6))]
    hits = [rng.random(17) < 0.3, rng.random(9) < 0.6]
    errs = [rng.random(17) * 10, rng.random(9) * 5]
    metric = PixelMetricSums(m)
    for g, p, h, e in zip(gts, preds, hits, errs):
        metric.update(_batch_metrics(g, p, h, e, m))
    got = metric.compute()
    gt, pred = np.concatenate([g.ravel() for g in gts]), np.concatenate([p.ravel() for p in preds])
    ious = [np.sum((gt == k) & (pred == k)) / np.sum((gt == k) | (pred == k)) for k in range(1, m + 1)
            if np.any((gt == k) | (pred == k))]
    assert abs(float(got["obj_iou"]) - np.mean(ious)) < 1e-6
    assert abs(float(got["frag_acc"]) - np.concatenate(hits).mean()) < 1e-6
    assert abs(float(got["coord_err"]) - np.concatenate(errs).mean()) < 1e-5
    metric.reset()
    with warnings.catch_warnings():  # torchmetrics warns about a compute before any update
        warnings.simplefilter("ignore", UserWarning)
        assert metric.compute() == {}


def test_undefined_metrics_are_left_out():
    metric = PixelMetricSums(2)
    empty = np.zeros((1, 3, 3), int)
    metric.update(_batch_metrics(empty, empty, np.zeros(0, bool), np.zeros(0), 2))
    assert metric.compute() == {}
    metric.update(_batch_metrics(empty, np.ones((1, 3, 3), int), np.zeros(0, bool), np.zeros(0), 2))
    assert set(metric.compute()) == {"obj_iou"} and float(metric.compute()["obj_iou"]) == 0.0
