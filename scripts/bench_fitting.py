"""Benchmark of the batched EPOS fitter against OpenCV and PoseLib on PnP problems with many-to-many
correspondences (``../shared/bench/README.md`` describes the file format and the peers' figures).

Every method runs in this one process at 4 px and 400 iterations. Several instances per problem are fitted by
all peers sequentially, removing the whole pixels of each instance's inliers before the next fit (the lesson of
the bench README); ours does it batched inside :func:`epos_lightning.fitting.fit_poses`. Accuracy uses the
symmetry-aware MSPD/MSSD with the BOP thresholds, estimates matched greedily by score to the GT instances of
their problem, recall over all GT instances. Each method runs ``--repeat`` times (3), interleaved with the others,
and the fastest run counts, so that a slow phase of a shared machine does not decide a ratio.

    python scripts/bench_fitting.py [--data PATH] [--fresh 100] [--fresh-seeds 1,2,3] [--no-public]
                                    [--methods ours,poselib,cv_p3p,cv_usac] [--repeat 3]

Fresh problems are drawn at the public set's difficulty levels (``LEVELS``) from several seeds; the report gives
each level's recall per method as mean and spread over the seeds, so a change that helps one set and hurts another
shows. The public set is reported last and is not for tuning.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from epos_lightning.geometry.rotations import random_rotation
from epos_lightning.errors import run_command
from epos_lightning.fitting import fit_poses

REPO = Path(__file__).resolve().parents[1]
MSPD_THR = np.arange(5, 55, 5, dtype=np.float64)
MSSD_THR = np.arange(1, 11, dtype=np.float64) * 0.05


@dataclass
class ProblemSet:
    name: str
    K: np.ndarray
    obj_pts: list[np.ndarray]
    obj_syms: list[np.ndarray]
    obj_diam: np.ndarray
    prob_obj: np.ndarray
    prob_level: np.ndarray
    gt: list[tuple[np.ndarray, np.ndarray]]  # per problem: R (M,3,3), t (M,3)
    corr: list[dict] = field(default_factory=list)  # per problem: uv, xyz, conf, pix
    within_tau: np.ndarray | None = None  # per problem: share of correspondences within tau px of the GT


def load_npz(path: Path) -> ProblemSet:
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
        ps.corr.append(dict(uv=d["uv"][s:e].astype(np.float64), xyz=d["xyz"][s:e].astype(np.float64),
                            conf=d["conf"][s:e].astype(np.float64), pix=d["pix"][s:e].astype(np.int64)))
    return ps



#: The difficulty levels of the public set (``../shared/bench/README.md``): share of outlier pixels, instances per
#: problem, and the share of problems at that level.
LEVELS = {"L0_easy": ((0.0, 0.2), (1, 1), 0.20), "L1_mid": ((0.2, 0.5), (1, 1), 0.20),
          "L2_hard": ((0.5, 0.7), (1, 1), 0.20), "L3_extreme": ((0.7, 0.8), (1, 1), 0.15),
          "L4_multi": ((0.0, 0.6), (2, 3), 0.25)}


def generate_problems(base: ProblemSet, n: int, seed: int, width: int = 640, height: int = 480,
                      tau: float = 4.0) -> ProblemSet:
    """Fresh problems on the public set's objects, at the public set's difficulty levels (``LEVELS``): random
    poses, stride-2 pixels of the projected surface samples (nearest sample per pixel), 2D/3D noise, every
    symmetric alternative of a pixel (discrete symmetries, or 8 of the continuous ones), outlier pixels with 1-2
    random model points. ``within_tau`` records, per problem, the share of correspondences that re-project
    within ``tau`` px under the GT pose of their alternative (the inlier share the fitter meets)."""
    rng = np.random.default_rng(seed)
    K = base.K
    names = list(LEVELS)
    out = ProblemSet("fresh", K, base.obj_pts, base.obj_syms, base.obj_diam, np.zeros(n, np.int32),
                     np.empty(n, dtype="<U10"), [])
    out.within_tau = np.zeros(n)
    for p in range(n):
        level = names[int(rng.choice(len(names), p=[LEVELS[k][2] for k in names]))]
        (f_lo, f_hi), (i_lo, i_hi), _ = LEVELS[level]
        o = int(rng.integers(len(base.obj_pts)))
        pts = base.obj_pts[o]
        syms = base.obj_syms[o]
        ninst = int(rng.integers(i_lo, i_hi + 1))
        out_frac = float(rng.uniform(f_lo, f_hi))
        sig2, sig3 = float(rng.uniform(0.5, 2.5)), float(rng.uniform(0.5, 2.0))
        Rs, ts, uv, xyz, pix = [], [], [], [], []
        within = 0
        used = set()
        for _ in range(ninst):
            R = random_rotation(rng)
            t = np.array([rng.uniform(-150, 150), rng.uniform(-100, 100), rng.uniform(450, 1100)])
            Rs.append(R)
            ts.append(t)
            # Dense-ish surface samples: jitter the 500 points to fill the silhouette.
            dense = np.repeat(pts, 8, 0) + rng.normal(size=(len(pts) * 8, 3)) * 3.0
            Xc = dense @ R.T + t
            proj = Xc[:, :2] / Xc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
            cell = np.round((proj - 0.5) / 2).astype(int)
            key = cell[:, 1] * 1000 + cell[:, 0]
            order = np.argsort(Xc[:, 2])  # nearest first
            _, first = np.unique(key[order], return_index=True)
            sel = order[first]
            for i in sel:
                cu, cv = cell[i] * 2 + 0.5
                if not (0 <= cu < width and 0 <= cv < height):
                    continue
                pid = int(cv) * width + int(cu)
                if pid in used:
                    continue
                used.add(pid)
                # The model point that projects to this pixel centre (approximately: the sample's own point).
                x0 = dense[i]
                alts = syms if len(syms) <= 8 else syms[rng.choice(len(syms), 8, replace=False)]
                if rng.random() < out_frac:
                    for _a in range(int(rng.integers(1, 3))):
                        uv.append(proj[i] * 0 + [cu, cv])
                        xyz.append(pts[rng.integers(len(pts))] + rng.normal(size=3) * 5)
                        pix.append(pid)
                    continue
                for S in alts:
                    # Alternative model point x' with S x' = x, i.e. x' = S^-1 x.
                    Sinv = np.linalg.inv(S)
                    xa = Sinv[:3, :3] @ x0 + Sinv[:3, 3] + rng.normal(size=3) * sig3
                    u = proj[i] + rng.normal(size=2) * sig2
                    uv.append(u)
                    xyz.append(xa)
                    pix.append(pid)
                    c = R @ (S[:3, :3] @ xa + S[:3, 3]) + t  # under the GT pose of this alternative
                    within += int(np.linalg.norm(c[:2] / c[2] * [K[0, 0], K[1, 1]] + K[:2, 2] - u) < tau)
        if not uv:
            uv, xyz, pix = [[0.0, 0.0]], [[0.0, 0.0, 0.0]], [0]
        uv, xyz = np.asarray(uv, np.float64), np.asarray(xyz, np.float64)
        conf = rng.uniform(0.2, 1.0, size=len(uv))
        out.corr.append(dict(uv=uv, xyz=xyz, conf=conf, pix=np.asarray(pix, np.int64)))
        out.prob_obj[p] = o
        out.prob_level[p] = level
        out.within_tau[p] = within / len(uv)
        out.gt.append((np.array(Rs), np.array(ts)))
    return out


# --------------------------------------------------------------------------------------------------- metrics

def _mspd_mssd(R_e, t_e, R_g, t_g, pts, syms, K):
    """Symmetry-aware MSPD (px) and MSSD (mm) of one estimate against one GT pose."""
    pe = pts @ R_e.T + t_e
    ue = pe[:, :2] / pe[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
    Rg = R_g @ syms[:, :3, :3]  # (S, 3, 3)
    tg = (R_g @ syms[:, :3, 3:]).squeeze(-1) + t_g
    pg = np.einsum("sij,nj->sni", Rg, pts) + tg[:, None, :]
    ug = pg[..., :2] / pg[..., 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
    mspd = np.linalg.norm(ug - ue[None], axis=-1).max(-1).min()
    mssd = np.linalg.norm(pg - pe[None], axis=-1).max(-1).min()
    return mspd, mssd


def evaluate(ps: ProblemSet, estimates: list[list[tuple[np.ndarray, np.ndarray, float]]],
             problems: list[int] | None = None):
    """Recall at the BOP thresholds with greedy matching by score, per problem (all, or ``problems``)."""
    problems = range(len(estimates)) if problems is None else problems
    n_gt = sum(len(ps.gt[p][0]) for p in problems)
    hits_p = np.zeros(len(MSPD_THR))
    hits_s = np.zeros(len(MSSD_THR))
    succ_p = succ_s = 0
    for p in problems:
        ests = estimates[p]
        R_g, t_g = ps.gt[p]
        o = ps.prob_obj[p]
        diam = ps.obj_diam[o]
        ests = sorted(ests, key=lambda e: -e[2])
        if not ests:
            continue
        E = np.array([[_mspd_mssd(Re, te, R_g[g], t_g[g], ps.obj_pts[o], ps.obj_syms[o], ps.K)
                       for g in range(len(R_g))] for Re, te, _ in ests])  # (n_est, n_gt, 2)
        for which, thrs, hits in ((0, MSPD_THR, hits_p), (1, MSSD_THR * diam, hits_s)):
            for k, thr in enumerate(list(thrs) + [10.0 if which == 0 else 0.1 * diam]):
                used = np.zeros(len(R_g), bool)
                m = 0
                for e in range(len(ests)):
                    err = np.where(used, np.inf, E[e, :, which])
                    g = int(err.argmin())
                    if err[g] < thr:
                        used[g] = True
                        m += 1
                if k < len(thrs):
                    hits[k] += m
                elif which == 0:
                    succ_p += m
                else:
                    succ_s += m
    return dict(mspd10=succ_p / n_gt, mssd01=succ_s / n_gt, ar_mspd=hits_p.mean() / n_gt,
                ar_mssd=hits_s.mean() / n_gt)


def by_level(ps: ProblemSet, estimates) -> dict[str, dict]:
    """``evaluate`` per difficulty level, with the level's problem count and mean share within tau."""
    out = {}
    for level in sorted(set(ps.prob_level.tolist())):
        problems = [p for p in range(len(ps.corr)) if ps.prob_level[p] == level]
        out[level] = dict(evaluate(ps, estimates, problems), problems=len(problems),
                          within_tau=float(np.mean(ps.within_tau[problems])) if ps.within_tau is not None else None)
    return out


# --------------------------------------------------------------------------------------------------- methods

def _sequential(fit_one, c, n_inst):
    """Fit n_inst instances one after the other, removing the whole inlier pixels of each."""
    keep = np.ones(len(c["uv"]), bool)
    ests = []
    for _ in range(n_inst):
        if keep.sum() < 6:
            break
        res = fit_one(c["uv"][keep], c["xyz"][keep])
        if res is None:
            break
        R, t, inl, score = res
        if inl.sum() < 6:
            break
        ests.append((R, t, float(score)))
        pix_in = np.unique(c["pix"][keep][inl])
        keep &= ~np.isin(c["pix"], pix_in)
    return ests


def run_poselib(ps, tau=4.0, iters=400):
    import poselib

    K = ps.K
    cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    ropt = {"max_iterations": iters, "min_iterations": min(iters, 100), "max_reproj_error": tau, "success_prob": 0.99}

    def fit_one(uv, xyz):
        pose, info = poselib.estimate_absolute_pose(uv, xyz, cam, ropt, {})
        inl = np.asarray(info["inliers"], bool)
        return np.asarray(pose.R), np.asarray(pose.t), inl, inl.sum()

    return _run_peer(ps, fit_one)


def run_opencv(ps, usac: bool, tau=4.0, iters=400):
    import cv2

    cv2.setNumThreads(1)
    K = ps.K

    def fit_one(uv, xyz):
        if len(uv) < 4:
            return None
        if usac:
            # OpenCV 5 routes solvePnPRansac with a USAC flag to USAC (default: MSAC-style score, LO, LSQ polish).
            ok, rvec, tvec, inl = cv2.solvePnPRansac(xyz, uv, K, None, iterationsCount=iters, reprojectionError=tau,
                                                     confidence=0.99, flags=cv2.USAC_DEFAULT)
        else:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(xyz, uv, K, None, iterationsCount=iters, reprojectionError=tau,
                                                     confidence=0.99, flags=cv2.SOLVEPNP_P3P)
        if not ok or inl is None or len(inl) < 6:
            return None
        idx = inl.ravel()
        if not usac:
            rvec, tvec = cv2.solvePnPRefineLM(xyz[idx], uv[idx], K, None, rvec, tvec)
        R, _ = cv2.Rodrigues(rvec)
        mask = np.zeros(len(uv), bool)
        mask[idx] = True
        return R, tvec.ravel(), mask, len(idx)

    return _run_peer(ps, fit_one)


def _run_peer(ps, fit_one):
    ests, times = [], []
    c0 = time.process_time()
    for p, c in enumerate(ps.corr):
        t0 = time.perf_counter()
        ests.append(_sequential(fit_one, c, len(ps.gt[p][0])))
        times.append(time.perf_counter() - t0)
    return ests, np.array(times), time.process_time() - c0


def run_ours(ps, device="cpu", dtype=torch.float32, bucket_budget=60000, **params):
    """All problems batched, in buckets of similar size (padding waste stays small)."""
    n = np.array([len(c["uv"]) for c in ps.corr])
    order = np.argsort(n)
    buckets, cur = [], []
    for p in order:
        if cur and n[p] * (len(cur) + 1) > bucket_budget:
            buckets.append(cur)
            cur = []
        cur.append(p)
    if cur:
        buckets.append(cur)
    ests = [None] * len(ps.corr)
    batches = []
    for b in buckets:
        N = int(n[b].max())
        B = len(b)
        u = np.zeros((B, N, 2))
        X = np.zeros((B, N, 3))
        cf = np.zeros((B, N))
        pix = np.zeros((B, N), np.int64)
        v = np.zeros((B, N), bool)
        for i, p in enumerate(b):
            c = ps.corr[p]
            m = len(c["uv"])
            u[i, :m], X[i, :m], cf[i, :m], pix[i, :m], v[i, :m] = c["uv"], c["xyz"], c["conf"], c["pix"], True
        kw = dict(dtype=dtype, device=device)
        batches.append((b, torch.tensor(u, **kw), torch.tensor(X, **kw), torch.tensor(cf, **kw),
                        torch.tensor(pix, device=device), torch.tensor(ps.K, **kw).expand(B, 3, 3),
                        torch.tensor([len(ps.gt[p][0]) for p in b], device=device), torch.tensor(v, device=device)))
    if device != "cpu":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    c0 = time.process_time()
    results = []
    for b, u, X, cf, pix, K, mi, v in batches:
        results.append((b, fit_poses(u, X, cf, pix, K, mi, v, **params)))
    if device != "cpu":
        torch.cuda.synchronize()
    total = time.perf_counter() - t0
    cpu = time.process_time() - c0
    for b, r in results:
        R, t, s, f = (x.cpu().double().numpy() if x.is_floating_point() else x.cpu().numpy()
                      for x in (r.R_m2c, r.t_m2c, r.score, r.found))
        for i, p in enumerate(b):
            ests[p] = [(R[i, k], t[i, k], s[i, k]) for k in range(R.shape[1]) if f[i, k]]
    return ests, total, cpu


def _with_median(ests, times, cpu):
    return ests, float(np.median(times)), float(times.sum()), cpu


def _batched(ests, total, cpu):
    return ests, float("nan"), total, cpu


def measure(ps: ProblemSet, methods: list[str], variants: list[str], repeat: int) -> list[dict]:
    """Every method on ``ps``, ``repeat`` times interleaved (a slow phase of the machine then hits all alike); the
    fastest run of each counts (results are deterministic, so its accuracy is that of every run): by CPU time, on
    CUDA by wall time. Returns per method: name, metrics (overall and per level), median / total wall s, CPU s."""
    runs = []  # name, run() -> (estimates, median wall s (nan: batched), total wall s, total CPU s)
    if "poselib" in methods:
        runs.append(("poselib_400", lambda: _with_median(*run_poselib(ps))))
    if "cv_p3p" in methods:
        runs.append(("cv_p3p_lm", lambda: _with_median(*run_opencv(ps, usac=False))))
    if "cv_usac" in methods:
        runs.append(("cv_usac_default", lambda: _with_median(*run_opencv(ps, usac=True))))
    if "ours" in methods:
        for dev in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
            for variant in variants:
                lo, sampler, conf = (variant.split("/") + ["", ""])[:3]
                kw = dict(local_optimization=lo, sampler=sampler or "uniform",
                          confidence=float(conf) if conf else None)
                run_ours(ps, device=dev, **kw)  # warm-up (allocator, kernels)
                name = f"ours_{lo}_{kw['sampler']}" + (f"_conf{conf}" if conf else "") + f"_{dev}"
                runs.append((name, lambda dev=dev, kw=kw: _batched(*run_ours(ps, device=dev, **kw))))
    best, metrics = {}, {}
    for _ in range(max(repeat, 1)):
        for name, run in runs:
            ests, med, tot, cpu = run()
            if name not in metrics:
                metrics[name] = (evaluate(ps, ests), by_level(ps, ests))
            speed = tot if name.endswith("_cuda") else cpu
            if name not in best or speed < best[name][0]:
                best[name] = (speed, med, tot, cpu)
    return [dict(name=name, overall=metrics[name][0], levels=metrics[name][1], med=best[name][1],
                 total=best[name][2], cpu=best[name][3]) for name, _ in runs]


def print_set(ps: ProblemSet, rows: list[dict]) -> None:
    ref = next((r for r in rows if r["name"] == "poselib_400"), None)
    print(f"\n## {ps.name}: {len(ps.corr)} problems, {sum(len(g[0]) for g in ps.gt)} GT instances, "
          f"torch threads {torch.get_num_threads()}")
    print("| method | MSPD<10px | MSSD<0.1d | AR_MSPD | AR_MSSD | time med ms | wall total s | CPU total s | "
          "wall / PoseLib | CPU / PoseLib |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        m = r["overall"]
        rw = f"{r['total'] / ref['total']:.2f}" if ref else "-"
        rc = f"{r['cpu'] / ref['cpu']:.2f}" if ref else "-"
        med_s = f"batched ({1e3 * r['total'] / len(ps.corr):.2f}/problem)" if np.isnan(r["med"]) else \
            f"{1e3 * r['med']:.2f}"
        print(f"| {r['name']} | {m['mspd10']:.3f} | {m['mssd01']:.3f} | {m['ar_mspd']:.3f} | {m['ar_mssd']:.3f} | "
              f"{med_s} | {r['total']:.2f} | {r['cpu']:.2f} | {rw} | {rc} |")


def _spread(values: list[float]) -> str:
    v = np.asarray(values, dtype=np.float64)
    return f"{v.mean():.3f}" if len(v) == 1 else f"{v.mean():.3f} ± {v.std(ddof=1):.3f}"


def print_levels(title: str, per_seed: list[list[dict]]) -> None:
    """Per level and overall, each method's AR_MSPD, AR_MSSD and MSPD < 10 px success as mean ± standard
    deviation over the seeds (one value: one seed), and the CPU time against PoseLib's in the same run."""
    names = [r["name"] for r in per_seed[0]]
    levels = list(per_seed[0][0]["levels"])
    print(f"\n## {title}: per level, over {len(per_seed)} seed(s) (mean ± std across seeds)")
    print("| level | problems | share within 4 px | method | AR_MSPD | AR_MSSD | MSPD<10px |")
    print("|---|---:|---:|---|---:|---:|---:|")
    for level in levels + ["all"]:
        for i, name in enumerate(names):
            ms = [rows[i]["levels"][level] if level != "all" else rows[i]["overall"] for rows in per_seed]
            if level == "all":
                count = sum(per_seed[0][i]["levels"][lv]["problems"] for lv in levels)
                share = "-"
            else:
                count = ms[0]["problems"]
                share = "-" if ms[0]["within_tau"] is None else _spread([m["within_tau"] for m in ms])
            print(f"| {level if i == 0 else ''} | {count if i == 0 else ''} | {share if i == 0 else ''} | {name} | "
                  f"{_spread([m['ar_mspd'] for m in ms])} | {_spread([m['ar_mssd'] for m in ms])} | "
                  f"{_spread([m['mspd10'] for m in ms])} |")
    if "poselib_400" in names:
        ref = names.index("poselib_400")
        print("\n| method | CPU time / PoseLib (mean ± std over seeds) |\n|---|---:|")
        for i, name in enumerate(names):
            print(f"| {name} | {_spread([rows[i]['cpu'] / rows[ref]['cpu'] for rows in per_seed])} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "bench" / "pnp_public.npz",
                    help="the public problem set (its objects are also those of the fresh problems)")
    ap.add_argument("--public", action=argparse.BooleanOptionalAction, default=True,
                    help="also report the public set (keep it for final reports: nothing is tuned on it)")
    ap.add_argument("--fresh", type=int, default=100, help="freshly generated problems per seed (0: none)")
    ap.add_argument("--fresh-seeds", default="123", help="comma list of generator seeds, e.g. 1,2,3")
    ap.add_argument("--methods", default="ours,poselib,cv_p3p,cv_usac")
    ap.add_argument("--ours-variants", default="none,none/uniform/0.99,lsq",
                    help="comma list of LO[/SAMPLER[/CONFIDENCE]] for ours, e.g. lsq,none,graph,lsq/prosac,"
                         "none/uniform/0.99 (adaptive termination)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per method, interleaved; the fastest counts")
    args = ap.parse_args(argv)
    if args.fresh < 0:
        raise ValueError(f"--fresh: expected a number of problems >= 0, got {args.fresh}")
    try:
        seeds = [int(x) for x in args.fresh_seeds.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--fresh-seeds: expected a comma list of integers, got {args.fresh_seeds!r}") from None
    if args.threads:
        torch.set_num_threads(args.threads)
    methods, variants = args.methods.split(","), args.ours_variants.split(",")
    public = load_npz(args.data)
    fresh_rows = []
    for seed in seeds if args.fresh else []:
        ps = generate_problems(public, args.fresh, seed)
        ps.name = f"fresh (seed {seed})"
        fresh_rows.append(measure(ps, methods, variants, args.repeat))
        print_set(ps, fresh_rows[-1])
    if fresh_rows:
        print_levels(f"fresh problems, {args.fresh} per seed, seeds {seeds}", fresh_rows)
    if args.public:
        rows = measure(public, methods, variants, args.repeat)
        print_set(public, rows)
        print_levels("public set", [rows])


if __name__ == "__main__":
    sys.exit(run_command(main))
