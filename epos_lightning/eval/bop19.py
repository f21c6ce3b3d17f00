"""BOP19 evaluation of pose estimates on a BOP dataset: the errors of each image (VSD with a depth renderer, MSSD,
MSPD, on the device given) into :class:`~epos_lightning.eval.scores.ImageRecord` s, gathered across processes for
data-parallel use, then scored by :func:`~epos_lightning.eval.scores.score_records`; and the dataset-level entry
point :func:`evaluate_bop19`.

:meth:`Bop19Evaluator.image_record` computes the errors of one image into a small picklable record (numpy arrays
only), records can be gathered across processes (``torch.distributed.all_gather_object``), and any list of them is
scored at once. Without test depth VSD cannot be computed; the scores then hold AR_MSSD and AR_MSPD only and
``ar = None`` with a note saying why.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from epos_lightning.eval.pose_errors import VSD_DELTA_MM, mspd, mssd, vsd_image
from epos_lightning.eval.protocol import (
    ERROR_TYPES,
    MSPD_REFERENCE_WIDTH,
    VSD_TAUS,
    top_n_estimates,
    valid_gt_mask,
)
from epos_lightning.eval.scores import Bop19Scores, ImageRecord, score_records
from epos_lightning.objects.model import MAX_SYM_DISC_STEP, ObjectModel, hull_vertices, symmetry_transformations
from epos_lightning.utils import full_precision

NOTE_VSD_NEEDS_DEPTH = ("VSD (and so AR) needs depth maps of the test images, which this dataset does not have; "
                        "only MSSD and MSPD were computed and AR is not reported")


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

    @full_precision()  # Lightning's mixed precision runs validation steps under autocast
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

    def batch_records(self, batch: Mapping, estimates, targets: Sequence[Sequence[tuple[int, int]]]
                      ) -> list[ImageRecord]:
        """The records of the first ``len(targets)`` images of a batch of the DataModules.

        Args:
            batch: the batch dict (GT poses, visibilities, K at input resolution, ``depth_mm`` when VSD is computed);
                its object indices are those of this evaluator's models.
            estimates: ``inference.PoseEstimates`` of those images (image indices into the batch).
            targets: per image, (object index, instance count), as ``inference.batch_targets`` gives them.
        """
        obj_ids = [m.obj_id for m in self.models]
        records = []
        for b in range(len(targets)):
            valid = batch["gt_valid"][b].cpu()
            sel = (estimates.image == b).nonzero().flatten()
            records.append(self.image_record(
                int(batch["scene_id"][b]), int(batch["im_id"][b]),
                {obj_ids[k]: c for k, c in targets[b]}, [obj_ids[k] for k in batch["gt_obj"][b][valid].tolist()],
                batch["gt_R"][b][valid].double().cpu(), batch["gt_t"][b][valid].double().cpu(),
                batch["gt_visib"][b][valid].double().cpu(), [obj_ids[k] for k in estimates.obj[sel].tolist()],
                estimates.score[sel].double(), estimates.R_m2c[sel].double(), estimates.t_m2c[sel].double(),
                batch["K"][b].double().cpu().numpy(),
                depth_mm=batch["depth_mm"][b].cpu().numpy() if "vsd" in self.error_types else None))
        return records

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
