"""The inference path end to end on perfect (oracle) outputs: the GT poses come back, which also proves that the
correspondences' 2D points, the stride rule and the fitter agree on one pixel convention."""

import numpy as np
import pytest
import torch

from epos_lightning.data.datasets import SyntheticScenes
from epos_lightning.geometry.camera import project_points, transform_points
from epos_lightning.inference import PoseEstimator
from epos_lightning.inference.oracle import FixedOutputNet, oracle_net
from epos_lightning.model.outputs import EposSparseOutput
from epos_lightning.objects import furthest_point_fragments
from epos_lightning.objects.procedural import procedural_objects

pytestmark = pytest.mark.render


@pytest.fixture(scope="module")
def batch_and_frags():
    models = procedural_objects(["lbracket", "box", "mug", "cube"])
    frags = [furthest_point_fragments(m.vertices, 16) for m in models]
    ds = SyntheticScenes(models, frags, num_samples=2, width=320, height=240, objects_per_image=(3, 4),
                         distance_mm=(300, 500), seed=4)
    samples = [ds[0], ds[1]]
    batch = {k: torch.stack([s[k] for s in samples]) for k in samples[0]}
    return models, frags, batch


def test_oracle_outputs_give_back_the_gt_poses(batch_and_frags):
    models, frags, batch = batch_and_frags
    centers = torch.stack([f.centers for f in frags])
    sizes = torch.stack([f.sizes for f in frags])
    net = oracle_net(batch, len(models), 16)
    est = PoseEstimator(net, centers, sizes)
    targets = []
    for b in range(2):
        objs = batch["gt_obj"][b][batch["gt_valid"][b] & (batch["gt_visib"][b] >= 0.3)].tolist()
        targets.append([(k, objs.count(k)) for k in sorted(set(objs))])
    out = est(batch["image"], batch["K"], targets)
    assert out.times.network >= 0 and out.times.fitting > 0
    assert len(out.score) == sum(c for t in targets for _, c in t)
    for e in range(len(out.score)):
        b, k = int(out.image[e]), int(out.obj[e])
        m = models[k]
        pts = torch.as_tensor(np.asarray(m.vertices[:: max(1, len(m.vertices) // 500)]), dtype=torch.float32)
        uv = project_points(transform_points(out.R_m2c[e], out.t_m2c[e], pts)[None], batch["K"][b][None])[0]
        # The best-matching GT instance of that object (symmetric objects: compare reprojections, MSPD-style).
        errs = []
        for g in torch.nonzero((batch["gt_obj"][b] == k) & batch["gt_valid"][b]).flatten().tolist():
            uv_gt = project_points(transform_points(batch["gt_R"][b, g], batch["gt_t"][b, g], pts)[None],
                                   batch["K"][b][None])[0]
            errs.append(float((uv - uv_gt).norm(dim=1).max()))
        assert min(errs) < 2.0, f"image {b}, object {k}: max reprojection error {min(errs):.2f} px"
        assert 0 < float(out.score[e]) <= 1


def test_mixed_precision_outputs_give_float32_poses(batch_and_frags):
    """Under a bfloat16 autocast, with 16-bit network outputs (what ``bf16-mixed`` gives), the estimator casts the
    outputs to float32 and fits in full precision: the poses are those of the float32 outputs rounded to 16 bits."""
    models, frags, batch = batch_and_frags
    centers, sizes = torch.stack([f.centers for f in frags]), torch.stack([f.sizes for f in frags])
    oracle = oracle_net(batch, len(models), 16).output
    half = EposSparseOutput(obj_logits=oracle.obj_logits.bfloat16(), index=oracle.index,
                            frag_logits=oracle.frag_logits.bfloat16(), frag_coords=oracle.frag_coords.bfloat16())
    targets = [[(k, 1) for k in sorted(set(batch["gt_obj"][b][batch["gt_valid"][b]].tolist()))] for b in range(2)]
    plain = PoseEstimator(FixedOutputNet(half.float()), centers, sizes)(batch["image"], batch["K"], targets)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = PoseEstimator(FixedOutputNet(half), centers, sizes)(batch["image"], batch["K"], targets)
    assert mixed.R_m2c.dtype == torch.float32 and len(mixed.score) == len(plain.score) > 0
    for a, b in ((plain.R_m2c, mixed.R_m2c), (plain.t_m2c, mixed.t_m2c), (plain.score, mixed.score)):
        assert torch.equal(a, b)


def test_bad_targets(batch_and_frags):
    models, frags, batch = batch_and_frags
    est = PoseEstimator(oracle_net(batch, len(models), 16), torch.stack([f.centers for f in frags]),
                        torch.stack([f.sizes for f in frags]))
    with pytest.raises(ValueError, match="object index 9"):
        est(batch["image"], batch["K"], [[(9, 1)], []])
    with pytest.raises(ValueError, match="one list per image"):
        est(batch["image"], batch["K"], [[(0, 1)]])
    none = est(batch["image"], batch["K"], [[], []])
    assert len(none.score) == 0


def test_estimator_options(batch_and_frags):
    """The caps and the fitter settings reach the fit: too few correspondences give no estimate, the cap bounds each
    problem, a dict of fit settings is the FitOptions with those fields, and a bad setting is named."""
    from epos_lightning.fitting import FitOptions

    models, frags, batch = batch_and_frags
    centers, sizes = torch.stack([f.centers for f in frags]), torch.stack([f.sizes for f in frags])
    net = oracle_net(batch, len(models), 16)
    targets = [[(int(k), 1)] for k in batch["gt_obj"][:, 0]]
    none = PoseEstimator(net, centers, sizes, min_correspondences=10 ** 7)(batch["image"], batch["K"], targets)
    assert len(none.score) == 0
    full = PoseEstimator(net, centers, sizes)(batch["image"], batch["K"], targets)
    capped = PoseEstimator(net, centers, sizes, max_correspondences=30)(batch["image"], batch["K"], targets)
    assert len(capped.score) == 2 and int(full.num_correspondences.min()) > 30
    assert capped.num_correspondences.tolist() == [30, 30]
    est = PoseEstimator(net, centers, sizes, fit={"max_iterations": 64, "extra_iterations": 0})
    assert est.fit == FitOptions(max_iterations=64, extra_iterations=0)
    assert int(est(batch["image"], batch["K"], targets).iterations.max()) <= 64
    with pytest.raises(ValueError, match="fit: .*unknown max_iters"):
        PoseEstimator(net, centers, sizes, fit={"max_iters": 10})
    with pytest.raises(ValueError, match="fragment_centers/fragment_sizes"):
        PoseEstimator(net, centers, torch.full_like(sizes, float("nan")))
