"""The error breakdown of a trained EPOS model on BOP images: from pixels to poses, per object.

Used by ``scripts/error_breakdown.py`` (the table) and ``scripts/learning_curve.py`` (a row per checkpoint). Per
object, then over all objects, the symmetric ones and the others:

  1. segmentation IoU of the argmax object label at stride 4 (cells with an ignore label excluded);
  2. fragment accuracy at the object's GT foreground, and on the cells where the object is predicted correctly;
  3. correspondences of the inference path (``establish_correspondences`` with the model's tau_a, tau_b):
     the share of BOP19 target instances with at least 6 (the estimator's minimum) and 20 correct ones, and the
     median over targets of the share of correct ones among the object's correspondences (see
     :mod:`epos_lightning.inference.diagnostics` for "correct": on the instance's visible cells, re-projected by its GT
     pose within tau_r px, symmetry-aware);
  4. BOP19 AR_MSSD, AR_MSPD (and AR_VSD, AR with depth) of the network's poses, scored as pose validation does;
  5. optionally the same for poses fitted by the same estimator to GT-derived correspondences (``oracle_net``): what
     the fitter alone loses.

Written by hand: the accumulation and pooling; every measurement is a function of ``eval`` and ``inference``.
"""

from __future__ import annotations

import math
import re
import time
from pathlib import Path

import numpy as np
import torch

from epos_lightning.eval import Bop19Scores, score_records, valid_gt_mask
from epos_lightning.eval.bop19 import Bop19Evaluator
from epos_lightning.inference import PoseEstimator, batch_targets, establish_correspondences
from epos_lightning.inference.diagnostics import (
    PixelCounts,
    check_correspondences,
    instance_map_from_gt,
    network_outputs,
    pixel_counts,
)
from epos_lightning.inference.oracle import FixedOutputNet, oracle_net
from epos_lightning.vis import batch_pose_overlay

#: Correct-correspondence counts a target instance is checked against: the estimator's minimum, and more.
MIN_CORRECT = (6, 20)
COLUMNS = ["targets", "IoU", "frag acc", "frag acc|obj ok", "inst >=6 correct", "inst >=20 correct",
           "corr correct (median)", "AR_MSSD", "AR_MSPD", "oracle AR_MSSD", "oracle AR_MSPD"]
DEPTH_COLUMNS = ["AR_VSD", "AR", "oracle AR_VSD", "oracle AR"]


def load_weights(module, ckpt: Path) -> int:
    """Load a Lightning checkpoint's weights into the CLI-built module (refusing another object set, fragment
    count or backbone); returns the checkpoint's global step."""
    try:
        checkpoint = torch.load(ckpt, map_location="cpu", weights_only=False)
    except Exception as e:  # a truncated or foreign file: say which one
        raise ValueError(f"--ckpt: {ckpt}: cannot be read as a checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise ValueError(f"--ckpt: {ckpt}: not a Lightning checkpoint (no 'state_dict')")
    try:
        module.on_load_checkpoint(checkpoint)
        module.load_state_dict(checkpoint["state_dict"])
    except (ValueError, RuntimeError) as e:
        raise ValueError(f"--ckpt: {ckpt}: does not fit the model built from the config and arguments: {e}") from e
    return int(checkpoint.get("global_step", -1))


class Breakdown:
    """Accumulates the per-object numbers of the images seen, batch by batch."""

    def __init__(self, module, evaluator: Bop19Evaluator, stride: int, tau_r_px: float, oracle: bool = True,
                 overlays: bool = True):
        self.module, self.evaluator = module, evaluator
        self.oracle, self.overlays = oracle, overlays
        self.stride, self.tau_r_px = stride, tau_r_px
        hp = module.hparams
        self.m, self.n = hp.num_objects, hp.num_fragments
        self.symmetries = [tuple(torch.as_tensor(a) for a in mdl.symmetry_transformations())
                           for mdl in evaluator.models]
        self.pixels: PixelCounts | None = None
        self.instance_correct: list[tuple[int, int]] = []  # (object index, correct correspondences) per target GT
        self.target_share: list[tuple[int, float]] = []  # (object index, correct / all correspondences) per target
        self.records, self.oracle_records, self.panels = [], [], []
        self.images = 0
        self.seconds = {"network": 0.0, "correspondences": 0.0, "fitting": 0.0}  # of the network's estimates

    @torch.no_grad()
    def add(self, batch: dict) -> None:
        module, hp = self.module, self.module.hparams
        images, K = batch["image"], batch["K"]
        t = time.perf_counter()
        outs = network_outputs(module.net, images, batch["obj_label"], hp.tau_a)  # both paths: a bound on the time
        self.seconds["network"] += time.perf_counter() - t
        counts = pixel_counts(outs.gt, batch["obj_label"], batch["frag_label"])
        self.pixels = counts if self.pixels is None else self.pixels + counts
        centers, sizes = module.fragment_centers_mm, module.fragment_sizes_mm
        corr = establish_correspondences(outs.infer, centers, sizes, self.stride, hp.tau_a, hp.tau_b,
                                         hp.use_regression)
        instances = instance_map_from_gt(batch["obj_label"], batch["frag_label"], batch["frag_coords"], centers,
                                         sizes, batch["gt_obj"], batch["gt_R"], batch["gt_t"], batch["gt_valid"], K,
                                         self.stride)
        check = check_correspondences(corr, instances, batch["gt_obj"], batch["gt_R"], batch["gt_t"], K,
                                      self.symmetries, self.tau_r_px)
        targets = batch_targets(batch)
        for b, tlist in enumerate(targets):
            slots = batch["gt_valid"][b].nonzero().flatten().cpu()
            gt_obj = batch["gt_obj"][b].cpu()[slots]
            valid = valid_gt_mask(gt_obj.tolist(), batch["gt_visib"][b].cpu()[slots].tolist(), dict(tlist))
            for g in slots[torch.from_numpy(valid)].tolist():
                self.instance_correct.append((int(batch["gt_obj"][b, g]), int(check.correct_per_instance[b, g])))
            for k, _ in tlist:
                total = int(check.per_object_total[b, k])
                self.target_share.append((k, int(check.per_object_correct[b, k]) / total if total else 0.0))
        est = PoseEstimator.for_module(module, FixedOutputNet(outs.infer, hp.tau_a))(images, K, targets)
        self.seconds["correspondences"] += est.times.correspondences
        self.seconds["fitting"] += est.times.fitting
        cpu = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
        self.records += self.evaluator.batch_records(cpu, est, targets)
        if self.oracle:
            oracle = PoseEstimator.for_module(module, oracle_net(batch, self.m, self.n))(images, K, targets)
            self.oracle_records += self.evaluator.batch_records(cpu, oracle, targets)
        if self.overlays:
            self.panels += [batch_pose_overlay(self.evaluator.renderer, cpu, est, b) for b in range(len(targets))]
        self.images += len(targets)

    def scores(self, notes: list[str]) -> tuple[Bop19Scores, Bop19Scores | None]:
        """BOP19 scores of the network's poses and (None without ``oracle``) of the oracle's."""
        errors = self.evaluator.error_types
        oracle = score_records(self.oracle_records, errors, notes) if self.oracle else None
        return score_records(self.records, errors, notes), oracle


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return float(np.mean(vals)) if vals else None


def _pooled_ar(scores: Bop19Scores, obj_ids: list[int], key: str) -> float | None:
    """AR of a group of objects pooled over their targets, as BOP19 pools over all (recalls are linear in them)."""
    per, n = scores.per_object_ar(), scores.per_object_targets
    pairs = [(per[o][key], n[o]) for o in obj_ids if o in per and n.get(o, 0) > 0]
    if not pairs or any(v is None for v, _ in pairs):
        return None
    return float(sum(v * c for v, c in pairs) / sum(c for _, c in pairs))


def breakdown_rows(acc: Breakdown, net: Bop19Scores, oracle: Bop19Scores | None) -> list[dict]:
    """One row per object with targets, then "all", "symmetric" and "other" (numbers as fractions, None = n/a)."""
    models = acc.evaluator.models
    obj_ids = [mdl.obj_id for mdl in models]
    symmetric = [len(s[0]) > 1 for s in acc.symmetries]
    px = acc.pixels
    iou = px.iou().tolist()
    ar_keys = [f"ar_{e}" for e in acc.evaluator.error_types] + (["ar"] if "vsd" in acc.evaluator.error_types else [])

    def row(label: str, objs: list[int], obj_id: int | None = None) -> dict:
        correct = [c for k, c in acc.instance_correct if k in objs]
        shares = [s for k, s in acc.target_share if k in objs]
        ids = [obj_ids[k] for k in objs]
        fg = sum(int(px.fg[k]) for k in objs)
        fg_ok = sum(int(px.fg_obj_ok[k]) for k in objs)
        r = {"label": label, "obj_id": obj_id, "objects": ids, "targets": len(correct),
             "iou": _mean(iou[k] for k in objs),
             "frag_acc": sum(int(px.frag_correct[k]) for k in objs) / fg if fg else None,
             "frag_acc_obj_ok": sum(int(px.frag_correct_obj_ok[k]) for k in objs) / fg_ok if fg_ok else None,
             "correct_share_median": float(np.median(shares)) if shares else None}
        for t in MIN_CORRECT:
            r[f"instances_ge{t}_correct"] = sum(c >= t for c in correct) / len(correct) if correct else None
        for key in ar_keys:
            r[key] = _pooled_ar(net, ids, key)
            r[f"oracle_{key}"] = _pooled_ar(oracle, ids, key) if oracle is not None else None
        return r

    with_targets = sorted({k for k, _ in acc.instance_correct})
    rows = []
    for k in with_targets:
        name = models[k].name if not re.fullmatch(r"obj_\d{6}", models[k].name) else ""
        label = " ".join(x for x in (str(obj_ids[k]), name, "(symmetric)" if symmetric[k] else "") if x)
        rows.append(row(label, [k], obj_ids[k]) | {"symmetric": symmetric[k]})
    rows.append(row("all", with_targets))
    rows.append(row("symmetric", [k for k in with_targets if symmetric[k]]))
    rows.append(row("other", [k for k in with_targets if not symmetric[k]]))
    return rows


def format_table(rows: list[dict], with_depth: bool) -> str:
    """The rows as a Markdown table, percentages with one decimal."""
    def pct(x):
        return "n/a" if x is None else f"{100.0 * x:.1f}"

    keys = ["iou", "frag_acc", "frag_acc_obj_ok", "instances_ge6_correct", "instances_ge20_correct",
            "correct_share_median", "ar_mssd", "ar_mspd", "oracle_ar_mssd", "oracle_ar_mspd"]
    cols = list(COLUMNS)
    if with_depth:
        keys += ["ar_vsd", "ar", "oracle_ar_vsd", "oracle_ar"]
        cols += DEPTH_COLUMNS
    lines = ["| object | " + " | ".join(cols) + " |", "|---|" + "---:|" * len(cols)]
    for r in rows:
        lines.append(f"| {r['label']} | {r['targets']} | " + " | ".join(pct(r.get(k)) for k in keys) + " |")
    return "\n".join(lines)


def json_ready(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {str(k): json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_ready(v) for v in x]
    return x
