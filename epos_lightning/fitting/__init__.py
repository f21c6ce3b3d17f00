"""Pure-torch pose fitting: batched multi-instance PnP-RANSAC with the EPOS quality (see :mod:`.ransac`)."""

from epos_lightning.fitting.quality import compact_pixel_ids, pose_quality
from epos_lightning.fitting.ransac import PoseFitResult, fit_poses

__all__ = ["PoseFitResult", "compact_pixel_ids", "fit_poses", "pose_quality"]
