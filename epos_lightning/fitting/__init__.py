"""Pure-torch pose fitting: batched multi-instance PnP-RANSAC with the EPOS quality.

:func:`fit_poses` (``api``) runs, per instance, the search of ``instances`` (hypotheses from ``sampling``, scored
with the quality q of ``quality``, refined by ``refine``, optionally with the coherent inliers of ``graph_lo``) on
the batched kernels of ``kernels``; :class:`FitOptions` (``options``) holds every setting. ``benchmark`` holds
the PnP problems the fitter is measured on.
"""

from epos_lightning.fitting.api import PoseFitResult, fit_poses
from epos_lightning.fitting.options import FitOptions
from epos_lightning.fitting.quality import compact_pixel_ids, pose_quality

__all__ = ["FitOptions", "PoseFitResult", "compact_pixel_ids", "fit_poses", "pose_quality"]
