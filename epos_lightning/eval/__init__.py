"""BOP19 evaluation: the protocol (valid GTs, top-n cut, matching, thresholds; numpy only), the scores (recalls,
AR; numpy only), the pose errors (VSD, MSSD, MSPD) and the evaluator that computes them on a dataset."""

from epos_lightning.eval.bop19 import (
    NOTE_VSD_NEEDS_DEPTH,
    Bop19Evaluator,
    average_time_per_image,
    evaluate_bop19,
    gather_records,
    targets_from_gt_info,
)
from epos_lightning.eval.pose_errors import (
    VSD_DELTA_MM,
    depth_to_distance,
    mspd,
    mssd,
    spheres_overlap,
    visibility_mask,
    vsd_from_distances,
    vsd_image,
)
from epos_lightning.eval.protocol import (
    CORRECT_THS,
    ERROR_TYPES,
    MSPD_THS_PX,
    VSD_TAUS,
    match_greedy,
    top_n_estimates,
    valid_gt_mask,
)
from epos_lightning.eval.scores import Bop19Scores, ErrorScores, ImageRecord, score_records

__all__ = [
    "CORRECT_THS", "ERROR_TYPES", "MSPD_THS_PX", "NOTE_VSD_NEEDS_DEPTH", "VSD_DELTA_MM", "VSD_TAUS",
    "Bop19Evaluator", "Bop19Scores", "ErrorScores", "ImageRecord", "average_time_per_image", "depth_to_distance",
    "evaluate_bop19", "gather_records", "match_greedy", "mspd", "mssd", "score_records", "spheres_overlap",
    "targets_from_gt_info", "top_n_estimates", "valid_gt_mask", "visibility_mask", "vsd_from_distances",
    "vsd_image",
]
