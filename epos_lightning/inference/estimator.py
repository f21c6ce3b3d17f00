"""The pose estimator: images (+ K, + the BOP localisation targets) in, poses with scores and per-stage times out.

Network (inference path: fragment heads only where an object passes tau_a) -> correspondences -> one batched
``fit_poses`` call for every (image, object) problem of the batch. Stage times are wall-clock seconds with the
device synchronised, so they mean the same on CPU and GPU.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch

from epos_lightning.fitting import FitOptions, fit_poses
from epos_lightning.inference.correspondences import establish_correspondences, group_problems
from epos_lightning.model.deeplab import EposNet
from epos_lightning.utils import check_intrinsics, check_shape, full_precision


@dataclass
class StageTimes:
    """Seconds spent on a batch in each stage."""

    network: float = 0.0
    correspondences: float = 0.0
    fitting: float = 0.0

    @property
    def total(self) -> float:
        return self.network + self.correspondences + self.fitting


@dataclass
class PoseEstimates:
    """Estimated instances of a batch (E rows).

    Attributes:
        image: (E,) image index in the batch; obj: (E,) object index.
        R_m2c: (E, 3, 3); t_m2c: (E, 3) mm; score: (E,) the fitter's quality q in [0, 1].
        num_inliers: (E,) inlier pixels; num_correspondences: (E,) correspondences of the (image, object) problem.
        times: per-stage seconds for the whole batch.
    """

    image: torch.Tensor
    obj: torch.Tensor
    R_m2c: torch.Tensor
    t_m2c: torch.Tensor
    score: torch.Tensor
    num_inliers: torch.Tensor
    num_correspondences: torch.Tensor
    times: StageTimes = field(default_factory=StageTimes)
    iterations: torch.Tensor | None = None


def batch_targets(batch: dict[str, torch.Tensor]) -> list[list[tuple[int, int]]]:
    """Localisation targets of a batch of the DataModules: per image, (object index, instance count) from its
    ``target_counts`` (BOP19: GT instances with visib_fract >= 0.1; for image folders: the user's list)."""
    return [[(k, int(c)) for k, c in enumerate(counts.tolist()) if c > 0] for counts in batch["target_counts"]]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class PoseEstimator:
    """EPOS inference around a trained ``EposNet``.

    Args:
        net: the network (used in eval mode, without gradients).
        fragment_centers: (m, n, 3) mm; fragment_sizes: (m, n) mm.
        tau_a, tau_b: correspondence thresholds (paper: 0.1, 0.5).
        min_correspondences: objects with fewer correspondences get no estimate (authors' code: 6).
        max_correspondences: optional cap per (image, object), highest confidence first.
        use_regression: False uses fragment centres instead of the regressed points (ablation).
        fit: the fitter's settings (:class:`~epos_lightning.fitting.FitOptions`, or a dict of its fields;
            default: its defaults).

    The network runs under the caller's mixed-precision autocast, if any (Lightning's ``bf16-mixed``); its outputs
    are then cast to float32, and the correspondences and the fitting run with autocast off.
    """

    def __init__(self, net: EposNet, fragment_centers: torch.Tensor, fragment_sizes: torch.Tensor, stride: int = 4,
                 tau_a: float = 0.1, tau_b: float = 0.5, min_correspondences: int = 6,
                 max_correspondences: int | None = None, use_regression: bool = True,
                 fit: FitOptions | dict | None = None):
        self.net = net
        self.fragment_centers = torch.as_tensor(fragment_centers, dtype=torch.float32)
        self.fragment_sizes = torch.as_tensor(fragment_sizes, dtype=torch.float32)
        if torch.isnan(self.fragment_sizes).any() or torch.isnan(self.fragment_centers).any():
            raise ValueError("fragment_centers/fragment_sizes: unknown (NaN); the model needs the fragments of its "
                             "objects to turn predictions into 3D points")
        self.stride, self.tau_a, self.tau_b = stride, tau_a, tau_b
        self.min_correspondences, self.max_correspondences = min_correspondences, max_correspondences
        self.use_regression = use_regression
        self.fit = FitOptions.coerce(fit)

    @classmethod
    def for_module(cls, module, net: torch.nn.Module | None = None) -> PoseEstimator:
        """The estimator of a trained ``lit.EposModule``: its network, fragments and inference settings (``tau_a``,
        ``tau_b``, ``pose_max_correspondences``, ``use_regression``, ``fit``). ``net`` replaces the network (e.g.
        ``inference.oracle.oracle_net``: the same fitting on GT-derived outputs)."""
        hp = module.hparams
        return cls(module.net if net is None else net, module.fragment_centers_mm, module.fragment_sizes_mm,
                   tau_a=hp.tau_a, tau_b=hp.tau_b, max_correspondences=hp.pose_max_correspondences,
                   use_regression=hp.use_regression, fit=module.fit_settings)

    @torch.no_grad()
    def __call__(self, images: torch.Tensor, K: torch.Tensor,
                 targets: list[list[tuple[int, int]]] | None = None) -> PoseEstimates:
        """Estimate poses.

        Args:
            images: (B, 3, H, W) RGB in [0, 1]; K: (B, 3, 3) their intrinsics.
            targets: per image a list of (object index, instance count) to look for (BOP localisation); None fits
                one instance of every object that has enough correspondences.
        """
        check_shape(images, "images", "B 3 H W")
        check_shape(K, "K", f"{images.shape[0]} 3 3")
        check_intrinsics(K)
        m = self.fragment_centers.shape[0]
        B = images.shape[0]
        if targets is not None:
            if len(targets) != B:
                raise ValueError(f"targets: expected one list per image ({B}), got {len(targets)}")
            for b, tlist in enumerate(targets):
                for obj, count in tlist:
                    if not 0 <= obj < m:
                        raise ValueError(f"targets[{b}]: object index {obj} is not in 0..{m - 1}")
                    if count < 0:
                        raise ValueError(f"targets[{b}]: instance count {count} is negative")
        device = images.device
        was_training = self.net.training
        self.net.eval()
        times = StageTimes()
        try:
            _sync(device)
            t0 = time.perf_counter()
            out = self.net.forward_infer(images, self.tau_a)  # under the caller's autocast, if any
            _sync(device)
            t1 = time.perf_counter()
            with full_precision():
                corr = establish_correspondences(out.float(), self.fragment_centers.to(device),
                                                 self.fragment_sizes.to(device), self.stride, self.tau_a,
                                                 self.tau_b, self.use_regression)
            counts = torch.zeros(B, m, dtype=torch.int64, device=device)
            counts.index_put_((corr.batch, corr.obj), torch.ones_like(corr.batch), accumulate=True)
            counts = counts.cpu()
            if targets is None:
                wanted = [(b, k, 1) for b in range(B) for k in range(m)]
            else:
                wanted = [(b, k, c) for b, tl in enumerate(targets) for k, c in tl]
            wanted = [(b, k, c) for b, k, c in wanted if c > 0 and counts[b, k] >= self.min_correspondences]
            problems = group_problems(corr, [(b, k) for b, k, _ in wanted], self.max_correspondences)
            _sync(device)
            t2 = time.perf_counter()
            if wanted:
                res = fit_poses(problems.points_2d, problems.points_3d, problems.confidences, problems.pixel_ids,
                                K[problems.image].to(problems.points_2d.dtype),
                                torch.tensor([c for _, _, c in wanted], device=device), problems.valid,
                                options=self.fit)
            _sync(device)
            t3 = time.perf_counter()
        finally:
            self.net.train(was_training)
        times.network, times.correspondences, times.fitting = t1 - t0, t2 - t1, t3 - t2
        if not wanted:
            z = torch.zeros(0, dtype=torch.int64)
            return PoseEstimates(z, z, torch.zeros(0, 3, 3), torch.zeros(0, 3), torch.zeros(0), z, z, times)
        found = res.found
        q, i = found.nonzero(as_tuple=True)
        n_corr = problems.valid.sum(1)
        return PoseEstimates(image=problems.image[q].cpu(), obj=problems.obj[q].cpu(), R_m2c=res.R_m2c[q, i].cpu(),
                             t_m2c=res.t_m2c[q, i].cpu(), score=res.score[q, i].cpu(),
                             num_inliers=res.num_inliers[q, i].cpu(), num_correspondences=n_corr[q].cpu(),
                             times=times, iterations=res.iterations[q, i].cpu())
