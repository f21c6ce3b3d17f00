"""The BOP19 6D-localisation scoring procedure: valid GTs, the top-n cut, greedy matching, pooled recalls and the
average recalls AR_VSD, AR_MSSD, AR_MSPD and AR, per dataset and per object.

Written by hand because no installable library provides it (the BOP toolkit pins numpy < 2 and cannot be a
dependency); it follows the toolkit's ``scripts/eval_calc_errors.py``, ``pose_matching.py`` and ``score.py``, corner cases
included:

* Only targets count: estimates of an (image, object) that is not a target are ignored. Per target, the estimates
  are sorted by score, descending and stably (ties keep input order), and cut to the first ``inst_count`` before
  any matching, so a confident wrong estimate pushes out a correct one.
* Valid GTs: all GT instances of the image sorted by ``visib_fract`` descending (stable); walking that list, an
  instance of a target object with remaining count > 0 is valid and the count goes down. Only valid GTs can be
  matched and only they are counted.
* Greedy matching per image and object: estimates in the sorted order, each to the unmatched valid GT with the
  smallest error strictly below the threshold (a tie between GTs keeps the first in ``scene_gt`` order).
* Recall per threshold = matched valid GTs / valid GTs, pooled over the whole dataset (0 when there are none).
  MSSD is divided by the object diameter, MSPD multiplied by 640 / image width; thresholds 0.05..0.5 (VSD: each
  tau x each theta, 100 recalls), 0.05..0.5 x diameter and 5..50 px. AR_e is the mean of its recalls and AR the
  mean of the three.

Evaluation is split for data-parallel use: :meth:`Bop19Evaluator.image_record` computes the errors of one image
into a small picklable :class:`ImageRecord` (numpy arrays only), records can be gathered across processes
(``torch.distributed.all_gather_object``), and :func:`score_records` scores any list of them. Without test depth
VSD cannot be computed; the scores then hold AR_MSSD and AR_MSPD only and ``ar = None`` with a note saying why.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from epos_lightning.eval.pose_errors import VSD_DELTA_MM, VSD_TAUS, mspd, mssd, vsd_image
from epos_lightning.objects.model import MAX_SYM_DISC_STEP, ObjectModel, hull_vertices, symmetry_transformations

#: Error types of BOP19, in the order AR averages them.
ERROR_TYPES = ("vsd", "mssd", "mspd")
#: Correctness thresholds of VSD (theta) and MSSD (fraction of the diameter): 0.05, 0.10, ..., 0.50.
CORRECT_THS = VSD_TAUS
#: MSPD thresholds in px at 640 px image width: 5, 10, ..., 50.
MSPD_THS_PX = tuple(float(x) for x in np.arange(5, 51, 5))
#: Width (px) MSPD is normalised to.
MSPD_REFERENCE_WIDTH = 640.0

NOTE_VSD_NEEDS_DEPTH = ("VSD (and so AR) needs depth maps of the test images, which this dataset does not have; "
                        "only MSSD and MSPD were computed and AR is not reported")


# ------------------------------------------------------------------------------------------------ building blocks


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


# ------------------------------------------------------------------------------------------------------- records


@dataclass
class ImageRecord:
    """The errors of one image, ready to be scored (picklable, numpy only; gather these across processes).

    Attributes:
        gt_obj_ids: (G,) obj_id of every GT instance of the image (scene_gt order).
        gt_valid: (G,) which GTs are valid targets (see :func:`valid_gt_mask`).
        est_obj_ids, est_scores: (E,) the kept estimates (top-n per target), in matching order.
        est_index: (E,) their positions in the image's input estimate list.
        errors: per error type, "mssd": (E, G) in object diameters, "mspd": (E, G) in px at 640 px width,
            "vsd": (E, G, len(VSD_TAUS)); inf for pairs of different objects.
        num_estimates: estimates given for the image before the cut.
    """

    scene_id: int
    im_id: int
    gt_obj_ids: np.ndarray
    gt_valid: np.ndarray
    est_obj_ids: np.ndarray
    est_scores: np.ndarray
    est_index: np.ndarray
    errors: dict[str, np.ndarray]
    num_estimates: int = 0


def _thresholds(error_type: str) -> tuple[np.ndarray, list]:
    """Threshold slots of an error type: (K,) thresholds and, per slot, the index of the error's last dimension."""
    if error_type == "vsd":
        ths = np.array([th for _ in VSD_TAUS for th in CORRECT_THS])
        return ths, [i for i in range(len(VSD_TAUS)) for _ in CORRECT_THS]
    if error_type == "mssd":
        return np.asarray(CORRECT_THS), [None] * len(CORRECT_THS)
    if error_type == "mspd":
        return np.asarray(MSPD_THS_PX), [None] * len(MSPD_THS_PX)
    raise ValueError(f"error_type: expected one of {ERROR_TYPES}, got {error_type!r}")


def _slot_errors(record: ImageRecord, error_type: str) -> np.ndarray:
    """(E, G, K) errors of one record, one per threshold slot of the error type."""
    err = np.asarray(record.errors[error_type], dtype=np.float64)
    ths, idx = _thresholds(error_type)
    num_e, num_g = len(record.est_obj_ids), len(record.gt_obj_ids)
    if error_type == "vsd":
        if err.shape != (num_e, num_g, len(VSD_TAUS)):
            raise ValueError(f"records: scene {record.scene_id} image {record.im_id}: vsd errors have shape "
                             f"{err.shape}, expected {(num_e, num_g, len(VSD_TAUS))}")
        return err[:, :, idx]
    if err.shape != (num_e, num_g):
        raise ValueError(f"records: scene {record.scene_id} image {record.im_id}: {error_type} errors have shape "
                         f"{err.shape}, expected {(num_e, num_g)}")
    return np.repeat(err[:, :, None], len(ths), axis=2)


# -------------------------------------------------------------------------------------------------------- scores


@dataclass
class ErrorScores:
    """Scores of one error type.

    Attributes:
        thresholds: correctness thresholds (VSD: theta, on the VSD error; MSSD: fractions of the object diameter;
            MSPD: px at 640 px width).
        taus: VSD only, the misalignment tolerances (fractions of the diameter).
        recalls: pooled recall per threshold (VSD: one list per tau, each over the thresholds).
        true_positives: matched valid GTs per threshold (same layout as recalls).
        ar: mean of all recalls.
        per_object_recalls / per_object_ar: the same per obj_id (pooled over that object's valid GTs).
    """

    error_type: str
    thresholds: list[float]
    recalls: list
    true_positives: list
    ar: float
    taus: list[float] | None = None
    per_object_recalls: dict[int, list] = field(default_factory=dict)
    per_object_ar: dict[int, float | None] = field(default_factory=dict)


@dataclass
class Bop19Scores:
    """BOP19 scores of a set of images.

    Attributes:
        ar: (AR_VSD + AR_MSSD + AR_MSPD) / 3, or None when VSD was not computed (see ``notes``).
        ar_vsd, ar_mssd, ar_mspd: the average recalls, None for an error type not computed.
        errors_computed: the error types computed, e.g. ``("mssd", "mspd")`` without depth.
        scores: per error type, the per-threshold and per-object details.
        num_images: images with targets; num_targets: valid GT instances (the recall denominator);
        num_estimates: estimates given for those images; num_estimates_used: kept by the top-n cut.
        per_object_targets: valid GT instances per obj_id.
        notes: plain-language remarks (e.g. why AR is missing).
    """

    ar: float | None
    ar_vsd: float | None
    ar_mssd: float | None
    ar_mspd: float | None
    errors_computed: tuple[str, ...]
    scores: dict[str, ErrorScores]
    num_images: int
    num_targets: int
    num_estimates: int
    num_estimates_used: int
    per_object_targets: dict[int, int]
    notes: list[str] = field(default_factory=list)

    def per_object_ar(self) -> dict[int, dict[str, float | None]]:
        """{obj_id: {"ar_vsd", "ar_mssd", "ar_mspd", "ar"}} (None where not computed or no targets)."""
        out = {}
        for o in sorted(self.per_object_targets):
            row = {f"ar_{e}": (self.scores[e].per_object_ar.get(o) if e in self.scores else None)
                   for e in ERROR_TYPES}
            vals = [row[f"ar_{e}"] for e in ERROR_TYPES]
            row["ar"] = None if any(v is None for v in vals) else float(np.mean(vals))
            out[o] = row
        return out

    def format_table(self, names: Mapping[int, str] | None = None) -> str:
        """The scores as text (percent): the averages, then one line per object, optionally with its name."""
        def pct(x: float | None) -> str:
            return "   n/a" if x is None else f"{100.0 * x:6.2f}"

        names = names or {}
        width = max([len(n) for n in names.values()] + [0])
        lines = [f"AR      {pct(self.ar)}", f"AR_VSD  {pct(self.ar_vsd)}", f"AR_MSSD {pct(self.ar_mssd)}",
                 f"AR_MSPD {pct(self.ar_mspd)}",
                 f"images {self.num_images}, targets {self.num_targets}, estimates {self.num_estimates} "
                 f"({self.num_estimates_used} used)", "",
                 f"{'obj_id':>6} {'':<{width}} {'targets':>7} {'AR_VSD':>7} {'AR_MSSD':>7} {'AR_MSPD':>7} {'AR':>7}"]
        for o, row in self.per_object_ar().items():
            lines.append(f"{o:>6} {names.get(o, ''):<{width}} {self.per_object_targets[o]:>7} "
                         f"{pct(row['ar_vsd']):>7} {pct(row['ar_mssd']):>7} {pct(row['ar_mspd']):>7} "
                         f"{pct(row['ar']):>7}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """A JSON-ready dictionary (obj_id keys as strings)."""
        d = {"ar": self.ar, "ar_vsd": self.ar_vsd, "ar_mssd": self.ar_mssd, "ar_mspd": self.ar_mspd,
             "errors_computed": list(self.errors_computed), "notes": list(self.notes),
             "counts": {"images": self.num_images, "targets": self.num_targets, "estimates": self.num_estimates,
                        "estimates_used": self.num_estimates_used},
             "recalls": {}, "per_object": {}}
        for e, s in self.scores.items():
            rec = asdict(s)
            rec.pop("per_object_recalls")
            rec.pop("per_object_ar")
            if s.taus is None:
                rec.pop("taus")
            d["recalls"][e] = rec
        for o, row in self.per_object_ar().items():
            d["per_object"][str(o)] = {"targets": self.per_object_targets[o], **row,
                                       "recalls": {e: s.per_object_recalls.get(o) for e, s in self.scores.items()}}
        return d


def _mean_or_none(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def score_records(records: Sequence[ImageRecord], error_types: Sequence[str] | None = None,
                  notes: Sequence[str] = ()) -> Bop19Scores:
    """BOP19 scores of records from :meth:`Bop19Evaluator.image_record` (from any number of processes).

    Args:
        records: one per image with targets; images without estimates still count their valid GTs.
        error_types: which to score; default: every error type present in all records (in BOP order).
        notes: remarks to carry into the result (the VSD note is added when VSD is missing).

    Raises:
        ValueError: when a record lacks a requested error type or the same image appears twice.
    """
    seen = set()
    for r in records:
        key = (int(r.scene_id), int(r.im_id))
        if key in seen:
            raise ValueError(f"records: scene {key[0]} image {key[1]} appears more than once")
        seen.add(key)
    if error_types is None:
        error_types = [e for e in ERROR_TYPES if all(e in r.errors for r in records)] if records else []
    error_types = tuple(error_types)
    for e in error_types:
        if e not in ERROR_TYPES:
            raise ValueError(f"error_types: {e!r} is not one of {ERROR_TYPES}")
        for r in records:
            if e not in r.errors:
                raise ValueError(f"records: scene {r.scene_id} image {r.im_id} has no {e!r} errors")
    per_obj_targets: dict[int, int] = {}
    for r in records:
        for o in np.asarray(r.gt_obj_ids)[np.asarray(r.gt_valid, dtype=bool)]:
            per_obj_targets[int(o)] = per_obj_targets.get(int(o), 0) + 1
    num_targets = sum(per_obj_targets.values())
    scores: dict[str, ErrorScores] = {}
    for e in error_types:
        ths, _ = _thresholds(e)
        tp = np.zeros(len(ths), dtype=np.int64)
        tp_obj = {o: np.zeros(len(ths), dtype=np.int64) for o in per_obj_targets}
        for r in records:
            if len(r.gt_obj_ids) == 0:
                continue
            valid = np.asarray(r.gt_valid, dtype=bool)
            gt_obj = np.asarray(r.gt_obj_ids, dtype=np.int64)
            err = _slot_errors(r, e)
            # Pairs of different objects can never match, whatever the stored error.
            same = np.asarray(r.est_obj_ids, dtype=np.int64)[:, None] == gt_obj[None, :]
            err = np.where(same[:, :, None], err, np.inf)
            hit = (match_greedy(err, ths, valid) >= 0) & valid[None, :]  # (K, G)
            tp += hit.sum(axis=1)
            for o in np.unique(gt_obj[valid]):
                tp_obj[int(o)] += hit[:, gt_obj == o].sum(axis=1)
        recall = tp / num_targets if num_targets else np.zeros(len(ths))
        obj_recall = {o: tp_obj[o] / n for o, n in per_obj_targets.items()}
        shape = (len(VSD_TAUS), len(CORRECT_THS)) if e == "vsd" else (len(ths),)
        scores[e] = ErrorScores(
            error_type=e, thresholds=[float(t) for t in (CORRECT_THS if e == "vsd" else ths)],
            taus=list(VSD_TAUS) if e == "vsd" else None,
            recalls=recall.reshape(shape).tolist(), true_positives=tp.reshape(shape).tolist(),
            ar=float(recall.mean()),
            per_object_recalls={o: v.reshape(shape).tolist() for o, v in sorted(obj_recall.items())},
            per_object_ar={o: float(v.mean()) for o, v in sorted(obj_recall.items())})
    ars = {e: (scores[e].ar if e in scores else None) for e in ERROR_TYPES}
    ar = float(np.mean([ars[e] for e in ERROR_TYPES])) if all(ars[e] is not None for e in ERROR_TYPES) else None
    notes = list(notes)
    if "vsd" not in scores and not any("VSD" in n for n in notes):
        notes.append("VSD was not computed, so AR (the mean of AR_VSD, AR_MSSD and AR_MSPD) is not reported")
    return Bop19Scores(ar=ar, ar_vsd=ars["vsd"], ar_mssd=ars["mssd"], ar_mspd=ars["mspd"],
                       errors_computed=error_types, scores=scores, num_images=len(records),
                       num_targets=num_targets,
                       num_estimates=int(sum(r.num_estimates for r in records)),
                       num_estimates_used=int(sum(len(r.est_obj_ids) for r in records)),
                       per_object_targets=dict(sorted(per_obj_targets.items())), notes=notes)


def gather_records(records: Sequence[ImageRecord]) -> list[ImageRecord]:
    """Every process's records on every process, each image once (for scoring at the end of a distributed epoch).

    Uses ``torch.distributed.all_gather_object`` when a process group is initialised (the same call on every rank);
    otherwise returns the records as they are. Images seen by several ranks (a distributed sampler pads its last
    batch with repeats) are kept once, from the lowest rank.
    """
    import torch.distributed as dist

    records = list(records)
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        parts: list = [None] * dist.get_world_size()
        dist.all_gather_object(parts, records)
        records = [r for part in parts for r in part]
    seen, out = set(), []
    for r in records:
        key = (int(r.scene_id), int(r.im_id))
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


# ----------------------------------------------------------------------------------------------------- evaluator


@dataclass
class _EvalObject:
    index: int
    diameter: float
    points: torch.Tensor  # (V, 3) mm, all vertices (MSPD)
    hull_points: torch.Tensor  # (H, 3) mm, the vertices on the convex hull (MSSD: same value, far fewer points)
    sym_R: torch.Tensor  # (S, 3, 3)
    sym_t: torch.Tensor  # (S, 3)


def _as_array(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


class Bop19Evaluator:
    """Computes the BOP19 errors of images into :class:`ImageRecord` s and scores them.

    Args:
        models: the evaluation models (``models_eval``: all vertices are used, diameters and symmetries from their
            ``models_info``).
        im_width: the dataset's image width (px); MSPD is scored multiplied by 640 / im_width.
        error_types: the errors to compute; VSD needs the test depth of every image.
        vsd_delta_mm: VSD visibility tolerance (15 mm; 5 mm for ITODD).
        max_sym_disc_step: discretisation of continuous symmetries (BOP19: 0.01, 315 steps).
        device, dtype: where MSSD/MSPD are computed (default CPU, float64).
    """

    def __init__(self, models: Sequence[ObjectModel], im_width: int, error_types: Sequence[str] = ERROR_TYPES,
                 vsd_delta_mm: float = VSD_DELTA_MM, max_sym_disc_step: float = MAX_SYM_DISC_STEP,
                 device: torch.device | str | None = None, dtype: torch.dtype = torch.float64):
        if not models:
            raise ValueError("models: at least one object model is needed")
        if not (isinstance(im_width, (int, np.integer)) and im_width > 0):
            raise ValueError(f"im_width: expected a positive integer (px), got {im_width!r}")
        error_types = tuple(error_types)
        if not error_types or any(e not in ERROR_TYPES for e in error_types) or len(set(error_types)) != len(
                error_types):
            raise ValueError(f"error_types: expected distinct values of {ERROR_TYPES}, got {error_types!r}")
        if not vsd_delta_mm > 0:
            raise ValueError(f"vsd_delta_mm: expected a positive number, got {vsd_delta_mm!r}")
        self.error_types = tuple(e for e in ERROR_TYPES if e in error_types)
        self.im_width = int(im_width)
        self.vsd_delta_mm = float(vsd_delta_mm)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.dtype = dtype
        self.models = list(models)
        self.objects: dict[int, _EvalObject] = {}
        for i, m in enumerate(self.models):
            if m.obj_id in self.objects:
                raise ValueError(f"models: obj_id {m.obj_id} appears twice")
            sym_R, sym_t = symmetry_transformations(m.info(), max_sym_disc_step)
            self.objects[m.obj_id] = _EvalObject(
                index=i, diameter=float(m.diameter),
                points=torch.as_tensor(m.vertices, dtype=dtype, device=self.device),
                hull_points=torch.as_tensor(hull_vertices(m.vertices), dtype=dtype, device=self.device),
                sym_R=torch.as_tensor(sym_R, dtype=dtype, device=self.device),
                sym_t=torch.as_tensor(sym_t, dtype=dtype, device=self.device))
        self._renderer = None

    @property
    def renderer(self):
        """The project renderer of the evaluation meshes (created on first use, in the process that renders)."""
        if self._renderer is None:
            from epos_lightning.render.renderer import Renderer

            self._renderer = Renderer([m.mesh for m in self.models])
        return self._renderer

    def close(self) -> None:
        """Free the renderer's GL contexts."""
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def image_record(self, scene_id: int, im_id: int, targets: Mapping[int, int], gt_obj_ids, gt_R_m2c, gt_t_m2c,
                     gt_visib_fract, est_obj_ids, est_scores, est_R_m2c, est_t_m2c, K,
                     depth_mm: np.ndarray | None = None) -> ImageRecord:
        """The errors of one image's estimates against its GT instances.

        Args:
            targets: {obj_id: inst_count} of the image (BOP19 test targets).
            gt_*: every GT instance of the image in ``scene_gt`` order (non-target ones included).
            est_*: the image's estimates (any number; only the top-n per target are evaluated).
            K: the image's intrinsics.
            depth_mm: the test depth (mm, 0 = missing); required when VSD is computed.

        Shape:
            - gt_obj_ids, gt_visib_fract: (G,); gt_R_m2c: (G, 3, 3); gt_t_m2c: (G, 3) mm
            - est_obj_ids, est_scores: (E,); est_R_m2c: (E, 3, 3); est_t_m2c: (E, 3) mm
            - K: (3, 3); depth_mm: (H, W)

        Raises:
            ValueError: naming the argument, for wrong shapes, non-finite values, unknown target objects or
            missing depth.
        """
        where = f"scene {scene_id} image {im_id}"
        gt_obj = _as_array(gt_obj_ids, np.int64).reshape(-1)
        num_g = len(gt_obj)
        gt_R = _as_array(gt_R_m2c).reshape(-1, 3, 3) if num_g else np.zeros((0, 3, 3))
        gt_t = _as_array(gt_t_m2c).reshape(-1, 3) if num_g else np.zeros((0, 3))
        visib = _as_array(gt_visib_fract).reshape(-1)
        if len(gt_R) != num_g or len(gt_t) != num_g or len(visib) != num_g:
            raise ValueError(f"gt_R_m2c, gt_t_m2c, gt_visib_fract: {where}: expected {num_g} GT instances like "
                             f"gt_obj_ids, got {len(gt_R)}, {len(gt_t)}, {len(visib)}")
        est_obj = _as_array(est_obj_ids, np.int64).reshape(-1)
        num_e = len(est_obj)
        est_s = _as_array(est_scores).reshape(-1)
        est_R = _as_array(est_R_m2c).reshape(-1, 3, 3) if num_e else np.zeros((0, 3, 3))
        est_t = _as_array(est_t_m2c).reshape(-1, 3) if num_e else np.zeros((0, 3))
        if len(est_s) != num_e or len(est_R) != num_e or len(est_t) != num_e:
            raise ValueError(f"est_scores, est_R_m2c, est_t_m2c: {where}: expected {num_e} estimates like "
                             f"est_obj_ids, got {len(est_s)}, {len(est_R)}, {len(est_t)}")
        if not (np.isfinite(est_s).all() and np.isfinite(est_R).all() and np.isfinite(est_t).all()):
            bad = int(np.nonzero(~(np.isfinite(est_s) & np.isfinite(est_R).all((1, 2))
                                   & np.isfinite(est_t).all(1)))[0][0])
            raise ValueError(f"est_scores, est_R_m2c, est_t_m2c: {where}: estimate {bad} has NaN or inf")
        targets = {int(o): int(n) for o, n in targets.items()}
        for o in targets:
            if o not in self.objects:
                raise ValueError(f"targets: {where}: obj_id {o} has no evaluation model "
                                 f"(known: {sorted(self.objects)})")
        K = _as_array(K).reshape(3, 3)
        if "vsd" in self.error_types and depth_mm is None and num_e:
            raise ValueError(f"depth_mm: {where}: VSD needs the test depth map; pass it or evaluate without 'vsd'")
        keep = top_n_estimates(est_obj, est_s, targets)
        valid = valid_gt_mask(gt_obj, visib, targets)
        errors = {e: np.full((len(keep), num_g) + ((len(VSD_TAUS),) if e == "vsd" else ()), np.inf)
                  for e in self.error_types}
        kept_obj = est_obj[keep]
        for o in np.unique(kept_obj):
            obj = self.objects[int(o)]
            rows = np.nonzero(kept_obj == o)[0]
            cols = np.nonzero(gt_obj == o)[0]
            if len(cols) == 0:
                continue
            e_idx = keep[rows]
            if "mssd" in self.error_types or "mspd" in self.error_types:
                pe = np.repeat(e_idx, len(cols))
                pg = np.tile(cols, len(rows))
                tt = self._tensor
                args = (tt(est_R[pe]), tt(est_t[pe]), tt(gt_R[pg]), tt(gt_t[pg]))
                if "mssd" in self.error_types:
                    val = mssd(*args, obj.hull_points, obj.sym_R, obj.sym_t, diameter=obj.diameter)
                    errors["mssd"][np.ix_(rows, cols)] = val.cpu().numpy().reshape(len(rows), len(cols)) / obj.diameter
                if "mspd" in self.error_types:
                    val = mspd(*args, tt(K), obj.points, obj.sym_R, obj.sym_t)
                    errors["mspd"][np.ix_(rows, cols)] = (val.cpu().numpy().reshape(len(rows), len(cols))
                                                          * (MSPD_REFERENCE_WIDTH / self.im_width))
            if "vsd" in self.error_types:
                errors["vsd"][np.ix_(rows, cols)] = vsd_image(
                    self.renderer, obj.index, obj.diameter, est_R[e_idx], est_t[e_idx], gt_R[cols], gt_t[cols],
                    depth_mm, K, self.vsd_delta_mm)
        return ImageRecord(scene_id=int(scene_id), im_id=int(im_id), gt_obj_ids=gt_obj, gt_valid=valid,
                           est_obj_ids=kept_obj, est_scores=est_s[keep], est_index=keep, errors=errors,
                           num_estimates=num_e)

    def _tensor(self, a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=self.dtype, device=self.device)

    def score(self, records: Sequence[ImageRecord], notes: Sequence[str] = ()) -> Bop19Scores:
        """:func:`score_records` with this evaluator's error types."""
        return score_records(records, self.error_types, notes)


# ------------------------------------------------------------------------------------------------ whole datasets


def targets_from_gt_info(dataset) -> list[dict]:
    """BOP19 targets of a split enumerated as the toolkit's ``enumerate_test_targets.py`` does: per image and
    object, the number of GT instances with visib_fract >= 0.1."""
    out = []
    for key in dataset.image_keys:
        infos = dataset.gt_info(key)
        if infos is None:
            raise ValueError(f"{dataset.scene_dir(key.scene_id)}: no scene_gt_info.json and no test targets file; "
                             f"one of them is needed to know the targets")
        counts: dict[int, int] = {}
        for g, info in zip(dataset.gt(key), infos):
            if info["visib_fract"] >= 0.1:
                counts[g["obj_id"]] = counts.get(g["obj_id"], 0) + 1
        out += [{"scene_id": key.scene_id, "im_id": key.im_id, "obj_id": o, "inst_count": c}
                for o, c in sorted(counts.items())]
    return out


def evaluate_bop19(dataset, estimates: Sequence, targets: Sequence[Mapping] | None = None,
                   error_types: Sequence[str] | None = None, im_width: int | None = None,
                   vsd_delta_mm: float = VSD_DELTA_MM, device: torch.device | str | None = None) -> Bop19Scores:
    """BOP19 scores of pose estimates on a BOP dataset split.

    Args:
        dataset: a :class:`epos_lightning.bop.BopDataset`.
        estimates: :class:`epos_lightning.bop.PoseEstimate` s (e.g. from ``read_results_csv``).
        targets: BOP19 targets ({scene_id, im_id, obj_id, inst_count}); default: the dataset's
            ``test_targets_bop19.json``, else enumerated from ``scene_gt_info.json``.
        error_types: default: all three when every target image has depth, else MSSD and MSPD (with a note).
        im_width: the dataset's image width; default ``camera.json``'s, else the first image's.

    Raises:
        ValueError: when a target names an unknown image or object, or VSD is asked for without depth.
    """
    targets = list(targets if targets is not None else (dataset.targets or targets_from_gt_info(dataset)))
    by_image: dict[tuple[int, int], dict[int, int]] = {}
    dataset.check_targets(targets)
    known_objs = set(dataset.obj_ids)
    for t in targets:
        key = (int(t["scene_id"]), int(t["im_id"]))
        by_image.setdefault(key, {})
        by_image[key][int(t["obj_id"])] = by_image[key].get(int(t["obj_id"]), 0) + int(t["inst_count"])
    from epos_lightning.bop.dataset import ImageKey

    keys = [ImageKey(*k) for k in sorted(by_image)]
    notes = []
    if error_types is None:
        if all(dataset.has_depth(k) for k in keys):
            error_types = ERROR_TYPES
        else:
            error_types = ("mssd", "mspd")
            notes.append(NOTE_VSD_NEEDS_DEPTH)
    elif "vsd" in error_types:
        missing = [k for k in keys if not dataset.has_depth(k)]
        if missing:
            raise ValueError(f"error_types: VSD needs depth, but scene {missing[0].scene_id} image "
                             f"{missing[0].im_id} has none ({len(missing)} images without depth)")
    if im_width is None:
        im_width = dataset.camera["width"] if dataset.camera else int(dataset.image(keys[0]).shape[1]) if keys else 640
    est_by_image: dict[tuple[int, int], list] = {}
    for e in estimates:
        est_by_image.setdefault((int(e.scene_id), int(e.im_id)), []).append(e)
    ignored = sum(len(v) for k, v in est_by_image.items() if k not in by_image)
    if ignored:
        notes.append(f"{ignored} estimates of images without targets were ignored")
    evaluator = Bop19Evaluator(dataset.load_models(sorted(known_objs), evaluation=True), int(im_width),
                               error_types, vsd_delta_mm=vsd_delta_mm, device=device)
    records = []
    try:
        for key in keys:
            gts = dataset.gt(key)
            infos = dataset.gt_info(key)
            if infos is None:
                raise ValueError(f"{dataset.scene_dir(key.scene_id)}: scene_gt_info.json is needed for the "
                                 f"visibility of the GT instances")
            ests = est_by_image.get((key.scene_id, key.im_id), [])
            records.append(evaluator.image_record(
                key.scene_id, key.im_id, by_image[(key.scene_id, key.im_id)],
                [g["obj_id"] for g in gts], np.array([g["cam_R_m2c"] for g in gts]).reshape(-1, 3, 3),
                np.array([g["cam_t_m2c"] for g in gts]).reshape(-1, 3), [i["visib_fract"] for i in infos],
                [e.obj_id for e in ests], [e.score for e in ests],
                np.array([e.R_m2c for e in ests]).reshape(-1, 3, 3), np.array([e.t_m2c for e in ests]).reshape(-1, 3),
                dataset.K(key), dataset.depth(key) if "vsd" in evaluator.error_types else None))
    finally:
        evaluator.close()
    return evaluator.score(records, notes)


def average_time_per_image(estimates: Sequence) -> float:
    """BOP19 ``average_time_per_image``: mean over the images in the results of their time, or -1 when any
    estimate has no time (< 0)."""
    times: dict[tuple[int, int], float] = {}
    for e in estimates:
        if e.time is None or e.time < 0 or not math.isfinite(e.time):
            return -1.0
        times[(int(e.scene_id), int(e.im_id))] = float(e.time)
    return float(np.mean(list(times.values()))) if times else -1.0
