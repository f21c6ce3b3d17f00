"""PnP problems for measuring the fitter: the format of ``../shared/bench/pnp_public.npz`` (what an EPOS network
emits for one object in one VGA image: per-pixel many-to-many correspondences, pooled over the instances, plus
outliers), a generator of fresh problems at the public set's difficulty levels, :func:`fit_problems` (all problems
through :func:`~epos_lightning.fitting.fit_poses`, batched) and :func:`evaluate`, which scores estimates with the
package's BOP19 code (:func:`~epos_lightning.eval.mssd`, :func:`~epos_lightning.eval.mspd`,
:func:`~epos_lightning.eval.score_records`): the same code users' results are scored with.

Used by ``scripts/bench_fitting.py`` (ours against OpenCV and PoseLib) and by the fitter's tests. Written by hand:
the generator is ours, and no library reads this format.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from epos_lightning.eval import ImageRecord, mspd, mssd, score_records
from epos_lightning.fitting.api import fit_poses
from epos_lightning.geometry.rotations import random_rotation

#: The difficulty levels of the public set (``../shared/bench/README.md``): share of outlier pixels, instances per
#: problem, and the share of problems at that level.
LEVELS = {"L0_easy": ((0.0, 0.2), (1, 1), 0.20), "L1_mid": ((0.2, 0.5), (1, 1), 0.20),
          "L2_hard": ((0.5, 0.7), (1, 1), 0.20), "L3_extreme": ((0.7, 0.8), (1, 1), 0.15),
          "L4_multi": ((0.0, 0.6), (2, 3), 0.25)}

#: One estimate of a problem: R (3, 3), t (3,) mm, score.
Estimate = tuple[np.ndarray, np.ndarray, float]


@dataclass
class ProblemSet:
    """PnP problems on a few objects; one problem is one object in one image, with all its instances.

    Attributes:
        K: (3, 3) intrinsics of every problem (VGA).
        obj_pts: per object, (V, 3) surface samples in mm (what the errors are computed on).
        obj_syms: per object, (S, 4, 4) symmetry transformations, identity first.
        obj_diam: (O,) diameters in mm.
        prob_obj, prob_level: per problem, the object index and the difficulty level (a key of ``LEVELS``).
        gt: per problem, R (M, 3, 3) and t (M, 3) of its M instances.
        corr: per problem, "uv" (N, 2) px, "xyz" (N, 3) mm, "conf" (N,), "pix" (N,) pixel ids (all alternatives of
            a pixel share one), "kind" (N,) 0 correct, 1 correct up to a symmetry, 2 outlier.
        within_tau: per problem, the share of correspondences within tau px of the GT (the inlier share the fitter
            meets), when known.
    """

    name: str
    K: np.ndarray
    obj_pts: list[np.ndarray]
    obj_syms: list[np.ndarray]
    obj_diam: np.ndarray
    prob_obj: np.ndarray
    prob_level: np.ndarray
    gt: list[tuple[np.ndarray, np.ndarray]]
    corr: list[dict] = field(default_factory=list)
    within_tau: np.ndarray | None = None


def load_npz(path: str | Path) -> ProblemSet:
    """Read a problem set in the format of ``../shared/bench/README.md``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such problem set")
    d = np.load(path)
    off, goff = d["corr_off"], d["gt_off"]
    n_obj = len(d["obj_names"])
    ps = ProblemSet("public", d["K"], [d[f"obj{o}_pts"].astype(np.float64) for o in range(n_obj)],
                    [d[f"obj{o}_syms"].astype(np.float64) for o in range(n_obj)], d["obj_diam"].astype(np.float64),
                    d["prob_obj"], d["prob_level"],
                    [(d["gt_R"][goff[p]:goff[p + 1]], d["gt_t"][goff[p]:goff[p + 1]]) for p in range(len(off) - 1)],
                    within_tau=d["prob_within_tau"].astype(np.float64))
    for p in range(len(off) - 1):
        s, e = off[p], off[p + 1]
        ps.corr.append({"uv": d["uv"][s:e].astype(np.float64), "xyz": d["xyz"][s:e].astype(np.float64),
                        "conf": d["conf"][s:e].astype(np.float64), "pix": d["pix"][s:e].astype(np.int64),
                        "kind": d["kind"][s:e].astype(np.int8)})
    return ps


def generate_problems(base: ProblemSet, n: int, seed: int, width: int = 640, height: int = 480,
                      tau: float = 4.0, max_pixels: int = 350) -> ProblemSet:
    """Fresh problems on the objects of ``base``, built like the public set (``../shared/bench/README.md``).

    Per problem: a difficulty level drawn with the shares of ``LEVELS``, an object, 1-3 instances at random
    poses (depth 400-1200 mm, centre inside the image) and 2D/3D noise (sigma 1-2 px, 0.5-2 mm). Each instance
    covers the stride-2 pixels its surface samples project to (nearest first, also between instances), part of it
    cut off by a random straight occluder edge in a third of the instances; at most ``max_pixels`` of them (a
    random choice) carry correspondences. At such a pixel sits the correspondence of its true model point (the
    identity alternative, at 95 % of the pixels) and, for a symmetric object, those of a few symmetric
    alternatives chosen per problem (each at half of the pixels), as from a network that spreads its fragment
    probabilities over the symmetric parts of the surface. Outliers (model surface points unrelated to the pixel)
    make up the level's share of all correspondences, 80 % of them at object pixels and the rest at pixels of a
    band around the silhouette. Confidences are informative to a degree drawn per problem (sometimes inverted).

    ``within_tau`` records, per problem, the share of correspondences that re-project within ``tau`` px under
    the GT pose of their alternative (the inlier share the fitter meets); each correspondence's ``kind`` is 0
    (identity), 1 (symmetric alternative) or 2 (outlier), as in the public set.
    """
    rng = np.random.default_rng(seed)
    K = base.K
    f = np.array([K[0, 0], K[1, 1]])
    names = list(LEVELS)
    out = ProblemSet("fresh", K, base.obj_pts, base.obj_syms, base.obj_diam, np.zeros(n, np.int32),
                     np.empty(n, dtype="<U10"), [])
    out.within_tau = np.zeros(n)

    def project(Xc):
        return Xc[:, :2] / Xc[:, 2:] * f + K[:2, 2]

    for p in range(n):
        level = names[int(rng.choice(len(names), p=[LEVELS[k][2] for k in names]))]
        (f_lo, f_hi), (i_lo, i_hi), _ = LEVELS[level]
        o = int(rng.integers(len(base.obj_pts)))
        pts, syms = base.obj_pts[o], base.obj_syms[o]
        sig2, sig3 = float(rng.uniform(1.0, 2.0)), float(rng.uniform(0.5, 2.0))
        n_alt = min(len(syms) - 1, int(rng.integers(1, 4)))
        alt_syms = syms[1 + rng.choice(len(syms) - 1, n_alt, replace=False)] if n_alt > 0 else syms[:0]
        owner = {}  # pixel id -> (instance, model point, projection), nearest instance first
        Rs, ts = [], []
        for _ in range(int(rng.integers(i_lo, i_hi + 1))):
            R = random_rotation(rng)
            z = rng.uniform(400, 1200)
            c = rng.uniform([0.15 * width, 0.15 * height], [0.85 * width, 0.85 * height])
            t = np.array([*((c - K[:2, 2]) / f * z), z])
            Rs.append(R)
            ts.append(t)
            # Dense-ish surface samples: jittered copies of the points fill the silhouette.
            dense = np.repeat(pts, 8, 0) + rng.normal(size=(len(pts) * 8, 3)) * 3.0
            Xc = dense @ R.T + t
            proj = project(Xc)
            cell = np.round((proj - 0.5) / 2).astype(np.int64)
            inside = (cell[:, 0] >= 0) & (cell[:, 0] * 2 < width) & (cell[:, 1] >= 0) & (cell[:, 1] * 2 < height)
            order = np.argsort(Xc[:, 2])
            order = order[inside[order]]
            _, first = np.unique(cell[order, 1] * width + cell[order, 0], return_index=True)
            sel = order[first]
            if rng.random() < 1 / 3:  # an occluder edge hides up to 45 % of the instance
                normal = rng.normal(size=2)
                side = (proj[sel] - proj[sel].mean(0)) @ normal
                sel = sel[side <= np.quantile(side, 1 - rng.uniform(0, 0.45))]
            for i in sel:
                pid = int(cell[i, 1] * 2) * width + int(cell[i, 0] * 2)
                if pid not in owner or Xc[i, 2] < owner[pid][3]:
                    owner[pid] = (len(Rs) - 1, dense[i], proj[i], Xc[i, 2])
        # At most ``max_pixels`` of each instance's visible pixels carry correspondences (a random choice).
        inst_of = np.array([v[0] for v in owner.values()], np.int64)
        kept = np.zeros(len(owner), bool)
        for k in range(len(Rs)):
            mine = np.flatnonzero(inst_of == k)
            kept[rng.permutation(mine)[:max_pixels]] = True
        uv, xyz, pix, kind, within = [], [], [], [], 0
        for (pid, (k, x0, u0, _)), keep in zip(owner.items(), kept):
            if not keep:
                continue
            for a, S in enumerate([np.eye(4), *alt_syms]):
                if rng.random() >= (0.95 if a == 0 else 0.5):
                    continue
                # The alternative x' with S x' = x0 is correct under the symmetric GT pose R S.
                Sinv = np.linalg.inv(S)
                xa = Sinv[:3, :3] @ x0 + Sinv[:3, 3] + rng.normal(size=3) * sig3
                u = u0 + rng.normal(size=2) * sig2
                c = Rs[k] @ (S[:3, :3] @ xa + S[:3, 3]) + ts[k]
                within += int(np.linalg.norm(project(c[None])[0] - u) < tau)
                uv.append(u)
                xyz.append(xa)
                pix.append(pid)
                kind.append(0 if a == 0 else 1)
        n_in = len(uv)
        out_frac = float(rng.uniform(f_lo, f_hi))
        n_out = round(n_in * out_frac / (1 - out_frac))
        obj_pix = np.array(list(owner), np.int64)[kept]
        band = _band_pixels(obj_pix, width, height)
        for _ in range(n_out):
            on_object = rng.random() < 0.8 or len(band) == 0
            pid = int(obj_pix[rng.integers(len(obj_pix))] if on_object else band[rng.integers(len(band))])
            uv.append(np.array([pid % width, pid // width], np.float64) + rng.normal(size=2) * sig2)
            xyz.append(pts[rng.integers(len(pts))] + rng.normal(size=3) * sig3)
            pix.append(pid)
            kind.append(2)
        if not uv:
            uv, xyz, pix, kind = [[0.0, 0.0]], [[0.0, 0.0, 0.0]], [0], [2]
        kind = np.asarray(kind, np.int8)
        info = rng.uniform(0.3, 0.9) * (-1 if rng.random() < 0.2 else 1)
        good = (kind < 2).astype(np.float64)
        conf = np.clip((1 - abs(info)) * rng.uniform(size=len(kind))
                       + abs(info) * rng.uniform(0.4, 1.0, len(kind)) * (good if info > 0 else 1 - good), 0.01, 1)
        perm = rng.permutation(len(kind))
        out.corr.append({"uv": np.asarray(uv, np.float64)[perm], "xyz": np.asarray(xyz, np.float64)[perm],
                         "conf": conf[perm], "pix": np.asarray(pix, np.int64)[perm], "kind": kind[perm]})
        out.prob_obj[p] = o
        out.prob_level[p] = level
        out.within_tau[p] = within / len(kind)
        out.gt.append((np.array(Rs), np.array(ts)))
    return out


def _band_pixels(obj_pix: np.ndarray, width: int, height: int) -> np.ndarray:
    """The stride-2 pixels within 16 px of the object pixels ``obj_pix`` but not among them (where a network's
    background mistakes lie)."""
    if len(obj_pix) == 0:
        return obj_pix
    u, v = obj_pix % width, obj_pix // width
    du, dv = np.meshgrid(np.arange(-16, 17, 2), np.arange(-16, 17, 2))
    uu, vv = (u[:, None] + du.ravel()).ravel(), (v[:, None] + dv.ravel()).ravel()
    ok = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
    return np.setdiff1d(np.unique(vv[ok] * width + uu[ok]), obj_pix)


def problem_batches(ps: ProblemSet, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                    bucket_budget: int = 60000) -> list[tuple[list[int], dict]]:
    """The problems as padded ``fit_poses`` inputs, in buckets of similar size (padding waste stays small; a
    bucket holds at most ``bucket_budget`` padded correspondences): [(problem indices, fit_poses arguments)]."""
    n = np.array([len(c["uv"]) for c in ps.corr])
    buckets, cur = [], []
    for p in np.argsort(n, kind="stable"):
        if cur and n[p] * (len(cur) + 1) > bucket_budget:
            buckets.append(cur)
            cur = []
        cur.append(int(p))
    if cur:
        buckets.append(cur)
    out = []
    for b in buckets:
        N, B = int(n[b].max()), len(b)
        u, X, cf = np.zeros((B, N, 2)), np.zeros((B, N, 3)), np.zeros((B, N))
        pix, v = np.zeros((B, N), np.int64), np.zeros((B, N), bool)
        for i, p in enumerate(b):
            c, m = ps.corr[p], len(ps.corr[p]["uv"])
            u[i, :m], X[i, :m], cf[i, :m], pix[i, :m], v[i, :m] = c["uv"], c["xyz"], c["conf"], c["pix"], True
        kw = {"dtype": dtype, "device": device}
        out.append((b, {"points_2d": torch.tensor(u, **kw), "points_3d": torch.tensor(X, **kw),
                        "confidences": torch.tensor(cf, **kw), "pixel_ids": torch.tensor(pix, device=device),
                        "K": torch.tensor(ps.K, **kw).expand(B, 3, 3),
                        "max_instances": torch.tensor([len(ps.gt[p][0]) for p in b], device=device),
                        "valid": torch.tensor(v, device=device)}))
    return out


def collect_estimates(ps: ProblemSet, batches: Sequence[tuple[list[int], object]]) -> list[list[Estimate]]:
    """Per problem, the found poses of ``fit_poses`` results [(problem indices, PoseFitResult)]."""
    ests: list[list[Estimate]] = [[] for _ in ps.corr]
    for b, r in batches:
        R, t, s = (x.cpu().double().numpy() for x in (r.R_m2c, r.t_m2c, r.score))
        found = r.found.cpu().numpy()
        for i, p in enumerate(b):
            ests[p] = [(R[i, k], t[i, k], float(s[i, k])) for k in range(R.shape[1]) if found[i, k]]
    return ests


def fit_problems(ps: ProblemSet, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                 **options) -> list[list[Estimate]]:
    """Every problem of ``ps`` through ``fit_poses`` (``options``: its keyword arguments), batched."""
    results = [(b, fit_poses(**args, **options)) for b, args in problem_batches(ps, device, dtype)]
    return collect_estimates(ps, results)


def evaluate(ps: ProblemSet, estimates: Sequence[Sequence[Estimate]], problems: Sequence[int] | None = None
             ) -> dict[str, float]:
    """BOP19 scores of the estimates over the GT instances of ``problems`` (default all), each problem scored as an
    image whose targets are its instances: AR_MSPD, AR_MSSD, and the success rates MSPD < 10 px and MSSD < 0.1 of
    the diameter (the recalls at those thresholds). MSPD needs no width normalisation: the problems are VGA."""
    return summarize(problem_records(ps, estimates, problems))


def problem_records(ps: ProblemSet, estimates: Sequence[Sequence[Estimate]], problems: Sequence[int] | None = None
                    ) -> list[ImageRecord]:
    """The BOP19 record (errors of every estimate against every GT instance) of each of ``problems`` (default all),
    in that order; :func:`evaluate` and :func:`by_level` score subsets of them."""
    problems = range(len(ps.corr)) if problems is None else problems
    records = []
    for p in problems:
        R_g, t_g = (torch.as_tensor(a, dtype=torch.float64) for a in ps.gt[p])
        o, m = int(ps.prob_obj[p]), len(ps.gt[p][0])
        ests = sorted(estimates[p], key=lambda e: -e[2])  # stable: ties keep the fitter's order
        errors = {"mssd": np.full((len(ests), m), np.inf), "mspd": np.full((len(ests), m), np.inf)}
        if ests:
            syms = torch.as_tensor(ps.obj_syms[o], dtype=torch.float64)
            pts = torch.as_tensor(ps.obj_pts[o], dtype=torch.float64)
            e_idx, g_idx = np.divmod(np.arange(len(ests) * m), m)
            R_e = torch.as_tensor(np.stack([ests[i][0] for i in e_idx]), dtype=torch.float64)
            t_e = torch.as_tensor(np.stack([ests[i][1] for i in e_idx]), dtype=torch.float64)
            args = (R_e, t_e, R_g[g_idx], t_g[g_idx])
            errors["mssd"] = (mssd(*args, pts, syms[:, :3, :3], syms[:, :3, 3]).numpy() / ps.obj_diam[o]
                              ).reshape(len(ests), m)
            errors["mspd"] = mspd(*args, torch.as_tensor(ps.K, dtype=torch.float64), pts, syms[:, :3, :3],
                                  syms[:, :3, 3]).numpy().reshape(len(ests), m)
        records.append(ImageRecord(scene_id=0, im_id=int(p), gt_obj_ids=np.full(m, o), gt_valid=np.ones(m, bool),
                                   est_obj_ids=np.full(len(ests), o), est_scores=np.array([e[2] for e in ests]),
                                   est_index=np.arange(len(ests)), errors=errors, num_estimates=len(ests)))
    return records


def summarize(records: Sequence[ImageRecord]) -> dict[str, float]:
    """The scores of :func:`evaluate` from records of :func:`problem_records`."""
    scores = score_records(records, error_types=("mssd", "mspd"))
    return {"mspd10": scores.scores["mspd"].recalls[1], "mssd01": scores.scores["mssd"].recalls[1],
            "ar_mspd": scores.ar_mspd, "ar_mssd": scores.ar_mssd}


def by_level(ps: ProblemSet, estimates: Sequence[Sequence[Estimate]],
             records: Sequence[ImageRecord] | None = None) -> dict[str, dict]:
    """:func:`evaluate` per difficulty level, with the level's problem count and mean share within tau;
    ``records`` (:func:`problem_records` of all problems) saves computing the errors again."""
    records = problem_records(ps, estimates) if records is None else records
    out = {}
    for level in sorted(set(ps.prob_level.tolist())):
        problems = [p for p in range(len(ps.corr)) if ps.prob_level[p] == level]
        out[level] = dict(summarize([records[p] for p in problems]), problems=len(problems),
                          within_tau=float(np.mean(ps.within_tau[problems])) if ps.within_tau is not None else None)
    return out
