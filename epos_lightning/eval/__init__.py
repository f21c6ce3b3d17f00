"""BOP19 evaluation: pose errors (VSD, MSSD, MSPD) and the BOP19 scoring procedure (matching, recalls, AR)."""

from epos_lightning.eval.bop19 import (
    CORRECT_THS,
    ERROR_TYPES,
    MSPD_THS_PX,
    Bop19Evaluator,
    Bop19Scores,
    ErrorScores,
    ImageRecord,
    average_time_per_image,
    evaluate_bop19,
    gather_records,
    match_greedy,
    score_records,
    targets_from_gt_info,
    top_n_estimates,
    valid_gt_mask,
)
from epos_lightning.eval.pose_errors import (
    VSD_DELTA_MM,
    VSD_TAUS,
    depth_to_distance,
    mspd,
    mssd,
    spheres_overlap,
    visibility_mask,
    vsd_from_distances,
    vsd_image,
)

__all__ = [
    "CORRECT_THS", "ERROR_TYPES", "MSPD_THS_PX", "VSD_DELTA_MM", "VSD_TAUS", "Bop19Evaluator", "Bop19Scores",
    "ErrorScores", "ImageRecord", "average_time_per_image", "depth_to_distance", "evaluate_bop19", "gather_records",
    "match_greedy",
    "mspd", "mssd", "score_records", "spheres_overlap", "targets_from_gt_info", "top_n_estimates", "valid_gt_mask",
    "visibility_mask", "vsd_from_distances", "vsd_image",
]
