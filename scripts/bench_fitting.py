"""Benchmark of the batched EPOS fitter against OpenCV and PoseLib on PnP problems with many-to-many
correspondences (``../shared/bench/README.md`` describes the file format and the peers' figures).

Every method runs in this one process at 4 px: the peers with 400 iterations, ours with ``FitOptions``' defaults
(the paper's 400 and the adaptive extra ones; variant ``extra_iterations=0`` for the fixed 400). Several instances
per problem are fitted by all peers sequentially, removing the whole pixels of each instance's inliers before the
next fit (the lesson of the bench README); ours does it batched inside :func:`epos_lightning.fitting.fit_poses`.
Accuracy uses the symmetry-aware MSPD/MSSD with the BOP thresholds, estimates matched greedily by score to the GT
instances of their problem, recall over all GT instances, all computed by the package's BOP19 code
(:mod:`epos_lightning.fitting.benchmark`). Each method runs ``--repeat`` times (3), interleaved with the others,
and the fastest run counts, so that a slow phase of a shared machine does not decide a ratio.

Every method is randomised (ours: ``FitOptions.seed``; PoseLib: its ``RansacOptions`` seed; OpenCV:
``cv2.setRNGSeed``). ``--sampler-seeds 0,1,2,3,4`` gives the runs of each method these seeds in turn (at least one
run per seed) and reports each method's accuracy as the mean over them: the expected accuracy of the method, not
that of one random stream, where a single hard problem solved by one stream and missed by another moves a level's
mean.

    python scripts/bench_fitting.py [--data PATH] [--fresh 100] [--fresh-seeds 1,2,3] [--no-public]
                                    [--methods ours,poselib,cv_p3p,cv_usac] [--repeat 3] [--sampler-seeds 0]

Fresh problems are drawn at the public set's difficulty levels (``LEVELS``) from several seeds; the report gives
each level's recall per method as mean and spread over the seeds, so a change that helps one set and hurts another
shows. The public set is reported last and is not for tuning.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

from epos_lightning.errors import run_command
from epos_lightning.fitting import FitOptions, fit_poses
from epos_lightning.fitting.benchmark import (
    ProblemSet,
    by_level,
    collect_estimates,
    generate_problems,
    load_npz,
    problem_batches,
    problem_records,
    summarize,
)

REPO = Path(__file__).resolve().parents[1]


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


def run_poselib(ps, tau=4.0, iters=400, seed=0):
    import poselib

    K = ps.K
    cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    ropt = {"max_iterations": iters, "min_iterations": min(iters, 100), "max_reproj_error": tau, "success_prob": 0.99,
            "seed": seed}

    def fit_one(uv, xyz):
        pose, info = poselib.estimate_absolute_pose(uv, xyz, cam, ropt, {})
        inl = np.asarray(info["inliers"], bool)
        return np.asarray(pose.R), np.asarray(pose.t), inl, inl.sum()

    return _run_peer(ps, fit_one)


def run_opencv(ps, usac: bool, tau=4.0, iters=400, seed=0):
    import cv2

    cv2.setNumThreads(1)
    cv2.setRNGSeed(seed)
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


def run_ours(ps, device="cpu", dtype=torch.float32, **params):
    """All problems batched (``problem_batches``); returns the estimates, wall and CPU seconds of the fitting."""
    batches = problem_batches(ps, device, dtype)
    if device != "cpu":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    c0 = time.process_time()
    results = [(b, fit_poses(**args, **params)) for b, args in batches]
    if device != "cpu":
        torch.cuda.synchronize()
    total = time.perf_counter() - t0
    cpu = time.process_time() - c0
    return collect_estimates(ps, results), total, cpu


def _with_median(ests, times, cpu):
    return ests, float(np.median(times)), float(times.sum()), cpu


def _batched(ests, total, cpu):
    return ests, float("nan"), total, cpu


def parse_variant(text: str) -> dict:
    """``default`` or ``name=value[+name=value...]`` with field names of ``FitOptions`` (values: int, float, None,
    True/False or a string), e.g. ``local_optimization=lsq+extra_iterations=0``."""
    if text == "default":
        return {}
    known = {f.name for f in dataclasses.fields(FitOptions)}
    options = {}
    for item in text.split("+"):
        name, sep, value = item.partition("=")
        if not sep or name not in known:
            raise ValueError(f"--ours-variants: {item!r} is not name=value with a FitOptions field name "
                             f"({', '.join(sorted(known))})")
        if value in ("True", "False"):
            options[name] = value == "True"
            continue
        for cast in (int, float):
            try:
                options[name] = cast(value)
                break
            except ValueError:
                pass
        else:
            options[name] = None if value == "None" else value
    return options


def _mean_metrics(ms: list[dict]) -> dict:
    """The mean of metric dicts of one shape (nested per level; counts and unknown values taken from the first)."""
    out = {}
    for k, v in ms[0].items():
        if isinstance(v, dict):
            out[k] = _mean_metrics([m[k] for m in ms])
        elif isinstance(v, float):
            out[k] = float(np.mean([m[k] for m in ms]))
        else:
            out[k] = v
    return out


def measure(ps: ProblemSet, methods: list[str], variants: list[str], repeat: int,
            sampler_seeds: tuple[int, ...] = (0,)) -> list[dict]:
    """Every method on ``ps``, ``max(repeat, len(sampler_seeds))`` times interleaved (a slow phase of the machine
    then hits all alike), run k with sampler seed ``sampler_seeds[k % len]``; the accuracy is the mean over the
    seeds, the fastest run counts for the time: by CPU time, on CUDA by wall time. Returns per method: name, metrics
    (overall and per level), median / total wall s, CPU s."""
    runs = []  # name, run(seed) -> (estimates, median wall s (nan: batched), total wall s, total CPU s)
    if "poselib" in methods:
        runs.append(("poselib_400", lambda s: _with_median(*run_poselib(ps, seed=s))))
    if "cv_p3p" in methods:
        runs.append(("cv_p3p_lm", lambda s: _with_median(*run_opencv(ps, usac=False, seed=s))))
    if "cv_usac" in methods:
        runs.append(("cv_usac_default", lambda s: _with_median(*run_opencv(ps, usac=True, seed=s))))
    if "ours" in methods:
        for dev in ["cpu"] + (["cuda"] if torch.cuda.is_available() else []):
            for variant in variants:
                kw = parse_variant(variant)
                run_ours(ps, device=dev, **kw)  # warm-up (allocator, kernels)
                name = f"ours_{variant}_{dev}"
                runs.append((name, lambda s, dev=dev, kw=kw: _batched(*run_ours(ps, device=dev, **{"seed": s, **kw}))))
    best, scored = {}, {}
    for k in range(max(repeat, len(sampler_seeds), 1)):
        seed = sampler_seeds[k % len(sampler_seeds)]
        for name, run in runs:
            ests, med, tot, cpu = run(seed)
            if k < len(sampler_seeds):
                records = problem_records(ps, ests)  # the errors once, scored overall and per level
                scored.setdefault(name, []).append({"overall": summarize(records),
                                                    "levels": by_level(ps, ests, records)})
            speed = tot if name.endswith("_cuda") else cpu
            if name not in best or speed < best[name][0]:
                best[name] = (speed, med, tot, cpu)
    return [{"name": name, **_mean_metrics(scored[name]), "med": best[name][1], "total": best[name][2],
             "cpu": best[name][3]} for name, _ in runs]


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
    ap.add_argument("--ours-variants", default="default,extra_iterations=0,local_optimization=lsq",
                    help="comma list of FitOptions settings for ours: 'default' or name=value[+name=value], e.g. "
                         "extra_iterations=0 (the paper's fixed budget), sampler=confidence_ordered+confidence=0.99")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per method, interleaved; the fastest counts")
    ap.add_argument("--sampler-seeds", default="0",
                    help="comma list of the methods' random seeds, one run each at least; accuracy is their mean")
    args = ap.parse_args(argv)
    if args.fresh < 0:
        raise ValueError(f"--fresh: expected a number of problems >= 0, got {args.fresh}")
    try:
        seeds = [int(x) for x in args.fresh_seeds.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--fresh-seeds: expected a comma list of integers, got {args.fresh_seeds!r}") from None
    try:
        sampler_seeds = tuple(int(x) for x in args.sampler_seeds.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--sampler-seeds: expected a comma list of integers, got {args.sampler_seeds!r}") from None
    if not sampler_seeds:
        raise ValueError("--sampler-seeds: expected at least one seed")
    if args.threads:
        torch.set_num_threads(args.threads)
    methods, variants = args.methods.split(","), args.ours_variants.split(",")
    public = load_npz(args.data)
    fresh_rows = []
    for seed in seeds if args.fresh else []:
        ps = generate_problems(public, args.fresh, seed)
        ps.name = f"fresh (seed {seed})"
        fresh_rows.append(measure(ps, methods, variants, args.repeat, sampler_seeds))
        print_set(ps, fresh_rows[-1])
    streams = f"; accuracy: mean over sampler seeds {list(sampler_seeds)}" if len(sampler_seeds) > 1 else ""
    if fresh_rows:
        print_levels(f"fresh problems, {args.fresh} per seed, seeds {seeds}{streams}", fresh_rows)
    if args.public:
        rows = measure(public, methods, variants, args.repeat, sampler_seeds)
        print_set(public, rows)
        print_levels(f"public set{streams}", [rows])


if __name__ == "__main__":
    sys.exit(run_command(main))
