"""The fitter's settings: one frozen :class:`FitOptions`, the single source of every default of
:func:`~epos_lightning.fitting.fit_poses` (also what ``model.fit`` of the CLI and ``PoseEstimator`` take)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import torch


@dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`~epos_lightning.fitting.fit_poses` (paper Sec. 3.3 and the authors' published set-up).

    Attributes:
        tau_r_px: inlier-outlier threshold tau_r (px).
        truncation: the effective threshold is ``truncation * tau_r_px`` (6 px by default, as GC-RANSAC's
            truncated threshold in the authors' code); it is the tau of the quality q and the inlier test.
        max_iterations: tau_i, sampled triplets per instance (degenerate samples count) before the adaptive
            extra iterations below.
        tau_q: early stop once the best hypothesis has q >= tau_q (q over the still unexplained pixels).
        split_by_instances: with k of a problem's instances still to find, the search for the next one stops at
            q >= tau_q / k, and the counts of ``confidence`` and ``extra_iterations`` are those of a sample that is
            all-inlier for any of the k (probability k w^3), the instances taken as equally large: one pose can
            explain only its own instance's share of the pixels and correspondences, so the paper's tau_q (one
            instance) is never reached while others remain and every such search would run its whole budget.
            False: tau_q and w^3 as for a single instance.
        min_iterations: the early stops are not tested before this many iterations.
        confidence: if given (e.g. 0.99), also stop a problem as RANSAC does, once its iterations reach
            ``log(1 - confidence) / log(1 - w^3)``, w the share of valid correspondences within the threshold of
            the best pose so far (checked after every chunk; k w^3 with ``split_by_instances``). ``None`` (the
            authors' setting, GC-RANSAC with confidence 1): only ``tau_q`` and the budget end the search before
            ``max_iterations``. RANSAC's stop lets the multi-instance problems end a search on a poor first
            instance (see the README's fitter benchmark).
        extra_iterations: an adaptive budget for hard problems: a problem that reaches ``max_iterations`` goes on
            by up to this many iterations while its count ``log(1 - extra_confidence) / log(1 - w^3)`` is not met
            (w and k as for ``confidence``), so a problem whose best pose explains few correspondences keeps
            sampling. 0: the paper's fixed budget. Hypotheses are cheap in a batch, and the fixed 400 miss the
            all-inlier triplet of a few percent of the hardest problems.
        extra_confidence: the confidence of that count.
        tau_t_px2: minimum 2D triangle area of a sample (px^2).
        tau_d: radius of the 5D neighbourhood graph ([u, v] px and 0.1 * xyz mm) of the spatial-coherence LO.
        min_inliers: minimum inlier pixels of an accepted instance.
        sampler: ``"uniform"`` (default) or ``"confidence_ordered"``: triplets drawn uniformly from the top
            fraction of the correspondences by confidence, the fraction growing linearly from
            ``ordered_start_fraction`` to all of them over ``ordered_growth_fraction`` of ``max_iterations`` (the
            idea of PROSAC without its T_n schedule). Ordering by confidence gave no consistent gain on the
            benchmark, for the peers neither.
        ordered_start_fraction, ordered_growth_fraction: see ``sampler``.
        chunk_iterations: iterations of the first batched step; each next step doubles (early stops and LO are
            checked between steps); in the adaptive phase a problem's step ends at its own count.
        presample_size: correspondences of the pre-scoring subset.
        candidates_per_chunk: hypotheses per problem and chunk that get the full quality.
        local_optimization: ``"none"``, ``"lsq"`` (LM on the inliers) or ``"graph"`` (LM on spatially coherent
            inliers) after each chunk. Off by default: with the final refinement, neither helped on the benchmark
            (they lift the q of wrong hypotheses over tau_q, which then stop the search early), and ``"graph"``
            is many times slower.
        lo_iterations: LM iterations of one local optimisation (inliers re-selected before each).
        lo_max_points: at most this many candidates (a fixed random choice) enter a local optimisation.
        spatial_coherence_weight: weight of the neighbourhood term of the ``"graph"`` inlier selection.
        refine_iterations: LM iterations of the final refinement, the inliers re-selected before each (among the
            correspondences within twice the threshold of the start pose); each pose stops on its own once
            neither its inliers nor its cost change.
        refine_rtol: relative cost decrease below which the LM of the final refinement, the re-assignment and the
            local optimisation ends (1e-5: far below what the noise of a few hundred correspondences lets one
            resolve; the LM's own default, convergence to float precision, spends iterations on no visible change).
        refine_tau_px: inlier threshold of the final refinement (default: the effective threshold).
        refine_max_points: at most this many of its candidates (fixed random choice) enter the final refinement.
        reassign: PEARL-like re-assignment of pixels to instances and refit when several were found.
        reassign_rounds: re-assignment + LM (3 iterations) rounds.
        p3p_dtype: precision of the P3P algebra, ``"float32"`` or ``"float64"`` (None: that of the inputs; see
            :func:`~epos_lightning.geometry.p3p.solve_p3p`).
        seed: seed of the sampler; results are deterministic for a seed, and a problem's do not depend on the other
            problems of its batch.
    """

    tau_r_px: float = 4.0
    truncation: float = 1.5
    max_iterations: int = 400
    tau_q: float = 0.5
    split_by_instances: bool = True
    min_iterations: int = 0
    confidence: float | None = None
    extra_iterations: int = 3600
    extra_confidence: float = 0.9
    tau_t_px2: float = 100.0
    tau_d: float = 20.0
    min_inliers: int = 6
    sampler: Literal["uniform", "confidence_ordered"] = "uniform"
    ordered_start_fraction: float = 0.1
    ordered_growth_fraction: float = 0.5
    chunk_iterations: int = 64
    presample_size: int = 128
    candidates_per_chunk: int = 8
    local_optimization: Literal["none", "lsq", "graph"] = "none"
    lo_iterations: int = 10
    lo_max_points: int = 256
    spatial_coherence_weight: float = 0.1
    refine_iterations: int = 20
    refine_rtol: float = 1e-5
    refine_tau_px: float | None = None
    refine_max_points: int | None = None
    reassign: bool = True
    reassign_rounds: int = 2
    p3p_dtype: Literal["float32", "float64"] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.chunk_iterations < 1:
            raise ValueError(f"max_iterations/chunk_iterations: expected >= 1, got "
                             f"{self.max_iterations}/{self.chunk_iterations}")
        if self.sampler not in ("uniform", "confidence_ordered"):
            raise ValueError(f"sampler: expected 'uniform' or 'confidence_ordered', got {self.sampler!r}")
        if self.local_optimization not in ("none", "lsq", "graph"):
            raise ValueError(f"local_optimization: expected 'none', 'lsq' or 'graph', got "
                             f"{self.local_optimization!r}")
        if self.confidence is not None and not 0 < self.confidence < 1:
            raise ValueError(f"confidence: expected None or a value in (0, 1), got {self.confidence!r}")
        if self.extra_iterations < 0 or not 0 < self.extra_confidence < 1:
            raise ValueError(f"extra_iterations/extra_confidence: expected >= 0 and a value in (0, 1), got "
                             f"{self.extra_iterations}/{self.extra_confidence!r}")
        if self.tau_r_px <= 0 or self.truncation <= 0:
            raise ValueError(f"tau_r_px/truncation: expected > 0, got {self.tau_r_px}/{self.truncation}")
        if not 0 <= self.refine_rtol < 1:
            raise ValueError(f"refine_rtol: expected a value in [0, 1), got {self.refine_rtol!r}")
        if self.min_inliers < 1:
            raise ValueError(f"min_inliers: expected >= 1, got {self.min_inliers}")
        if self.p3p_dtype not in (None, "float32", "float64"):
            raise ValueError(f"p3p_dtype: expected None, 'float32' or 'float64', got {self.p3p_dtype!r}")

    @property
    def tau(self) -> float:
        """The effective inlier threshold (px): ``truncation * tau_r_px``."""
        return float(self.tau_r_px * self.truncation)

    @property
    def p3p_torch_dtype(self) -> torch.dtype | None:
        return None if self.p3p_dtype is None else getattr(torch, self.p3p_dtype)

    @classmethod
    def coerce(cls, value: FitOptions | Mapping | None, where: str = "fit") -> FitOptions:
        """``value`` itself, or the defaults with the fields of a mapping (None: the defaults); an unknown field is a
        ``ValueError`` that names ``where`` and lists the known ones."""
        if isinstance(value, FitOptions):
            return value
        try:
            return cls().replace(**dict(value or {}))
        except TypeError as e:
            raise ValueError(f"{where}: {e}") from None

    def replace(self, **changes) -> FitOptions:
        """A copy with ``changes``; an unknown name is a ``TypeError`` that lists the known ones."""
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise TypeError(f"fit options: unknown {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        return dataclasses.replace(self, **changes)
