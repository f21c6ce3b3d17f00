"""The BOP19 6D-localisation protocol itself, numpy only: which GTs are valid, the top-n cut of the estimates, the
greedy matching, and the correctness thresholds of each error type.

Written by hand because no installable library provides it (the BOP toolkit pins numpy < 2 and cannot be a
dependency); it follows the toolkit's ``scripts/eval_calc_errors.py``, ``pose_matching.py`` and ``score.py``,
corner cases included:

* Only targets count: estimates of an (image, object) that is not a target are ignored. Per target, the estimates
  are sorted by score, descending and stably (ties keep input order), and cut to the first ``inst_count`` before
  any matching, so a confident wrong estimate pushes out a correct one.
* Valid GTs: all GT instances of the image sorted by ``visib_fract`` descending (stable); walking that list, an
  instance of a target object with remaining count > 0 is valid and the count goes down. Only valid GTs can be
  matched and only they are counted.
* Greedy matching per image and object: estimates in the sorted order, each to the unmatched valid GT with the
  smallest error strictly below the threshold (a tie between GTs keeps the first in ``scene_gt`` order).
* Thresholds: MSSD is divided by the object diameter, MSPD multiplied by 640 / image width; 0.05..0.5 (VSD: each
  tau x each theta, 100 slots), 0.05..0.5 x diameter and 5..50 px.

Pooling the matches into recalls and average recalls is :mod:`epos_lightning.eval.scores`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

#: Error types of BOP19, in the order AR averages them.
ERROR_TYPES = ("vsd", "mssd", "mspd")
#: VSD misalignment tolerances (fractions of the object diameter): 0.05, 0.10, ..., 0.50.
VSD_TAUS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: Correctness thresholds of VSD (theta) and MSSD (fraction of the diameter): 0.05, 0.10, ..., 0.50.
CORRECT_THS = VSD_TAUS
#: MSPD thresholds in px at 640 px image width: 5, 10, ..., 50.
MSPD_THS_PX = tuple(float(x) for x in np.arange(5, 51, 5))
#: Width (px) MSPD is normalised to.
MSPD_REFERENCE_WIDTH = 640.0


def valid_gt_mask(gt_obj_ids: Sequence[int], gt_visib_fract: Sequence[float], targets: Mapping[int, int]
                  ) -> np.ndarray:
    """Which GT instances of an image are valid targets: the ``inst_count`` most visible ones of each target object.

    Shape:
        - gt_obj_ids, gt_visib_fract: (G,) -> (G,) bool
    """
    obj = np.asarray(gt_obj_ids, dtype=np.int64).reshape(-1)
    visib = np.asarray(gt_visib_fract, dtype=np.float64).reshape(-1)
    if obj.shape != visib.shape:
        raise ValueError(f"gt_visib_fract: expected {obj.shape[0]} values like gt_obj_ids, got {visib.shape[0]}")
    remaining = {int(k): int(v) for k, v in targets.items()}
    valid = np.zeros(len(obj), dtype=bool)
    for g in np.argsort(-visib, kind="stable"):
        o = int(obj[g])
        if remaining.get(o, 0) > 0:
            valid[g] = True
            remaining[o] -= 1
    return valid


def top_n_estimates(est_obj_ids: Sequence[int], est_scores: Sequence[float], targets: Mapping[int, int]
                    ) -> np.ndarray:
    """Indices of the estimates BOP19 evaluates, in matching order (score descending, ties in input order).

    Per target object, the ``inst_count`` highest-scoring estimates are kept; estimates of other objects are dropped.

    Shape:
        - est_obj_ids, est_scores: (E,) -> (E',) int64
    """
    obj = np.asarray(est_obj_ids, dtype=np.int64).reshape(-1)
    score = np.asarray(est_scores, dtype=np.float64).reshape(-1)
    if obj.shape != score.shape:
        raise ValueError(f"est_scores: expected {obj.shape[0]} values like est_obj_ids, got {score.shape[0]}")
    order = np.argsort(-score, kind="stable")
    taken: dict[int, int] = {}
    keep = []
    for e in order:
        o = int(obj[e])
        if taken.get(o, 0) < targets.get(o, 0):
            taken[o] = taken.get(o, 0) + 1
            keep.append(e)
    return np.asarray(keep, dtype=np.int64)


def match_greedy(errors: np.ndarray, thresholds: np.ndarray, gt_valid: np.ndarray) -> np.ndarray:
    """Greedy BOP matching of estimates (rows, already in descending score order) to GTs (columns), per threshold.

    For each estimate in turn, the unmatched valid GT with the smallest error strictly below the threshold is taken
    (the first such GT on ties). Errors of pairs that may not match (another object) must be inf; NaN never matches.

    Shape:
        - errors: (E, G, K) one error per threshold slot, thresholds: (K,), gt_valid: (G,)
        - output: (K, G) int64, the matched estimate's row or -1
    """
    errors = np.asarray(errors, dtype=np.float64)
    thresholds = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    num_e, num_g, k = errors.shape
    if k != thresholds.shape[0]:
        raise ValueError(f"thresholds: expected {k} values (errors' last dimension), got {thresholds.shape[0]}")
    gt_valid = np.asarray(gt_valid, dtype=bool).reshape(-1)
    if gt_valid.shape[0] != num_g:
        raise ValueError(f"gt_valid: expected {num_g} values, got {gt_valid.shape[0]}")
    match = np.full((k, num_g), -1, dtype=np.int64)
    slots = np.arange(k)
    for e in range(num_e):
        err = errors[e].T  # (K, G)
        ok = (err < thresholds[:, None]) & gt_valid[None, :] & (match < 0)
        cand = np.where(ok, err, np.inf)
        best = np.argmin(cand, axis=1)  # first index on ties
        hit = ok[slots, best]
        match[slots[hit], best[hit]] = e
    return match


def thresholds(error_type: str) -> tuple[np.ndarray, list]:
    """Threshold slots of an error type: (K,) thresholds and, per slot, the index of the error's last dimension."""
    if error_type == "vsd":
        ths = np.array([th for _ in VSD_TAUS for th in CORRECT_THS])
        return ths, [i for i in range(len(VSD_TAUS)) for _ in CORRECT_THS]
    if error_type == "mssd":
        return np.asarray(CORRECT_THS), [None] * len(CORRECT_THS)
    if error_type == "mspd":
        return np.asarray(MSPD_THS_PX), [None] * len(MSPD_THS_PX)
    raise ValueError(f"error_type: expected one of {ERROR_TYPES}, got {error_type!r}")
