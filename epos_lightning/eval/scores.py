"""BOP19 scores from per-image error records: pooled recalls per threshold, the average recalls AR_VSD, AR_MSSD,
AR_MSPD and AR, per dataset and per object, and their text and JSON forms. Numpy only.

Recall per threshold = matched valid GTs / valid GTs, pooled over the whole dataset (0 when there are none); AR_e is
the mean of its recalls and AR the mean of the three. :class:`ImageRecord` holds what one image contributes, so
records computed in several processes (:func:`epos_lightning.eval.bop19.gather_records`) score as one set. Without
VSD the scores hold AR_MSSD and AR_MSPD only and ``ar = None`` with a note saying why.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from epos_lightning.eval.protocol import CORRECT_THS, ERROR_TYPES, VSD_TAUS, match_greedy, thresholds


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


def _slot_errors(record: ImageRecord, error_type: str) -> np.ndarray:
    """(E, G, K) errors of one record, one per threshold slot of the error type."""
    err = np.asarray(record.errors[error_type], dtype=np.float64)
    ths, idx = thresholds(error_type)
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
        ths, _ = thresholds(e)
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
