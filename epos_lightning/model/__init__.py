"""The EPOS network (DeepLabv3+ with object, fragment and coordinate heads), its three-part loss and pixel metrics.

Plain torch; no Lightning. ``EposNet.forward_train`` and ``EposNet.forward_infer`` evaluate the fragment heads
only where needed (GT object at foreground pixels; objects above tau_a), so memory does not grow with the number
of objects; ``EposNet.forward`` gives the full dense output.
"""

from epos_lightning.model.backbones import BACKBONES, BackboneName
from epos_lightning.model.deeplab import EposNet
from epos_lightning.model.loss import IGNORE_LABEL, EposLossTerms, epos_loss
from epos_lightning.model.metrics import PixelMetrics, object_iou_counts, pixel_metrics
from epos_lightning.model.outputs import EposOutput, EposSparseOutput, confident_index, foreground_index, gather_dense

__all__ = [
    "BACKBONES",
    "BackboneName",
    "EposNet",
    "EposOutput",
    "EposSparseOutput",
    "confident_index",
    "foreground_index",
    "gather_dense",
    "IGNORE_LABEL",
    "EposLossTerms",
    "epos_loss",
    "PixelMetrics",
    "object_iou_counts",
    "pixel_metrics",
]
