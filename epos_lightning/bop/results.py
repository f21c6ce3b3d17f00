"""BOP19 results files: ``scene_id,im_id,obj_id,score,R,t,time`` with R row-major (9 numbers separated by spaces),
t in mm, and the same per-image wall time on every estimate of an image.

Written exactly as the BOP toolkit's ``save_bop_results`` writes them (full-precision floats, header line) and read
with the checks of its ``check_bop_results``: seven fields per line, integers where integers belong, finite
numbers, and one time per image. Errors name the file and line.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from epos_lightning.bop.io import check_rotation
from epos_lightning.utils import write_text_atomic

HEADER = "scene_id,im_id,obj_id,score,R,t,time"


@dataclass
class PoseEstimate:
    """One estimate: image, object, score (higher = more confident), R_m2c (3, 3), t_m2c (3,) mm, time (s)."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R_m2c: np.ndarray
    t_m2c: np.ndarray
    time: float = -1.0


def result_filename(method: str, dataset: str, split: str = "test", split_type: str | None = None) -> str:
    """``METHOD_DATASET-SPLIT[-TYPE].csv``; the method name must not contain ``_`` or ``-``."""
    if not method or re.search(r"[_\-\s]", method):
        raise ValueError(f"method: {method!r} must be non-empty and contain no '_', '-' or spaces (BOP parses "
                         f"result file names on them)")
    return f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "") + ".csv"


#: Times of one image may differ by this much (s), as in the toolkit's check_consistent_timings.
TIME_TOLERANCE_S = 0.001


def _check_times(estimates: list[PoseEstimate], where: str, lines: list[int] | None = None) -> None:
    times: dict[tuple[int, int], float] = {}
    for n, e in enumerate(estimates):
        key = (e.scene_id, e.im_id)
        if key in times and abs(times[key] - e.time) > TIME_TOLERANCE_S:
            at = f"line {lines[n]}" if lines is not None else f"estimates[{n}]"
            raise ValueError(f"{where}: {at}: scene {key[0]} image {key[1]} has inconsistent times "
                             f"({times[key]} and {e.time}); BOP needs one time per image")
        times.setdefault(key, e.time)


def write_results_csv(path: str | Path, estimates: list[PoseEstimate]) -> None:
    """Write a BOP19 results CSV atomically (validated first: finite values, one time per image)."""
    lines = [HEADER]
    for i, e in enumerate(estimates):
        R = np.asarray(e.R_m2c, dtype=np.float64).reshape(-1)
        t = np.asarray(e.t_m2c, dtype=np.float64).reshape(-1)
        if R.size != 9 or t.size != 3:
            raise ValueError(f"estimates[{i}]: R_m2c needs 9 values and t_m2c 3, got {R.size} and {t.size}")
        if not (np.isfinite(R).all() and np.isfinite(t).all() and math.isfinite(e.score) and math.isfinite(e.time)):
            raise ValueError(f"estimates[{i}] (scene {e.scene_id}, image {e.im_id}, obj {e.obj_id}): "
                             f"non-finite score, time, R or t")
        lines.append(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{float(e.score)!r},"
                     f"{' '.join(repr(float(x)) for x in R)},{' '.join(repr(float(x)) for x in t)},"
                     f"{float(e.time)!r}")
    _check_times(estimates, str(path))
    write_text_atomic(path, "\n".join(lines))


def read_results_csv(path: str | Path, known_obj_ids: set[int] | None = None) -> list[PoseEstimate]:
    """Read and validate a BOP19 results CSV (a header alone is a valid file without estimates).

    Raises:
        ValueError: naming the file and line of the first problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: results file not found")
    text = path.read_text(encoding="utf-8")
    rows = text.splitlines()
    out, line_numbers = [], []
    for n, line in enumerate(rows, start=1):
        if n == 1 and line.strip().replace(" ", "") == HEADER:
            continue
        if n == 1 and line[:1].isalpha():
            raise ValueError(f"{path}: line 1: wrong header {line!r}; expected {HEADER!r}")
        if not line.strip():
            continue
        where = f"{path}: line {n}"
        fields = line.split(",")
        if len(fields) != 7:
            raise ValueError(f"{where}: expected 7 comma-separated fields, got {len(fields)}")
        try:
            scene_id, im_id, obj_id = (int(f) for f in fields[:3])
        except ValueError:
            raise ValueError(f"{where}: scene_id, im_id and obj_id must be integers") from None
        try:
            score = float(fields[3])
            R = np.array([float(x) for x in fields[4].split()])
            t = np.array([float(x) for x in fields[5].split()])
            time = float(fields[6])
        except ValueError:
            raise ValueError(f"{where}: score, R, t and time must be numbers") from None
        if R.size != 9:
            raise ValueError(f"{where}: R needs 9 numbers (row-major), got {R.size}")
        if t.size != 3:
            raise ValueError(f"{where}: t needs 3 numbers (mm), got {t.size}")
        if not (np.isfinite(R).all() and np.isfinite(t).all() and math.isfinite(score) and math.isfinite(time)):
            raise ValueError(f"{where}: non-finite value (NaN or inf)")
        if known_obj_ids is not None and obj_id not in known_obj_ids:
            raise ValueError(f"{where}: unknown obj_id {obj_id} (known: {sorted(known_obj_ids)})")
        check_rotation(R.reshape(3, 3), f"{where}: R")
        out.append(PoseEstimate(scene_id, im_id, obj_id, score, R.reshape(3, 3), t, time))
        line_numbers.append(n)
    if not rows:
        raise ValueError(f"{path}: empty file (a results CSV without estimates still has the header line)")
    _check_times(out, str(path), line_numbers)
    return out
