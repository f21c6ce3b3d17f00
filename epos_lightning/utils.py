"""Small helpers every stage shares: argument checks that name what was wrong, and atomic file writes.

Written by hand: the checks mirror kornia's KORNIA_CHECK_SHAPE but raise ``ValueError`` naming the argument and
cannot be switched off; atomic writes (temporary file in the target folder, then ``os.replace``) guarantee that a
failing writer never leaves a half-written file behind.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch


def check_shape(x: torch.Tensor, name: str, shape: str) -> dict[str, int]:
    """Check that tensor ``x`` has the shape described by ``shape`` and return the named sizes.

    ``shape`` is a space-separated list of dimension names or integers, e.g. ``"B N 3"``; a leading ``"*"`` allows
    any number of leading dimensions. Named dimensions must be consistent within the call.

    Raises:
        ValueError: naming ``name``, the expected and the actual shape.
    """
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape ({shape}), got {type(x).__name__}")
    dims = shape.split()
    star = bool(dims) and dims[0] == "*"
    if star:
        dims = dims[1:]
    actual = tuple(x.shape)
    if (len(actual) < len(dims)) if star else (len(actual) != len(dims)):
        raise ValueError(f"{name}: expected shape ({shape}), got {actual}")
    sizes: dict[str, int] = {}
    for d, a in zip(dims, actual[len(actual) - len(dims):]):
        if d.lstrip("-").isdigit():
            if int(d) != a:
                raise ValueError(f"{name}: expected shape ({shape}), got {actual}")
        elif d in sizes and sizes[d] != a:
            raise ValueError(f"{name}: expected shape ({shape}) with consistent {d}, got {actual}")
        else:
            sizes[d] = a
    return sizes


def check_intrinsics(K: torch.Tensor, name: str = "K") -> None:
    """Check a (..., 3, 3) pinhole matrix: finite, positive focal lengths, no skew, last row (0, 0, 1).

    Skew is refused rather than half-honoured: pyrender's camera, kornia's projection and OpenCV have no skew term,
    so ground-truth maps and projections would disagree with the fitter (which, like the BOP toolkit, uses all of K).
    """
    check_shape(K, name, "* 3 3")
    if not torch.isfinite(K).all():
        raise ValueError(f"{name}: intrinsics contain NaN or inf")
    if (K[..., 0, 0] <= 0).any() or (K[..., 1, 1] <= 0).any():
        raise ValueError(f"{name}: focal lengths must be positive, got fx={K[..., 0, 0].tolist()}, "
                         f"fy={K[..., 1, 1].tolist()}")
    if (K[..., 0, 1].abs() > 1e-9 * K[..., 0, 0]).any() or (K[..., 1, 0].abs() > 1e-9 * K[..., 1, 1]).any():
        raise ValueError(f"{name}: expected no skew (K[0][1] = K[1][0] = 0; the renderer, like OpenCV, has no skew "
                         f"term), got K[0][1]={K[..., 0, 1].tolist()}, K[1][0]={K[..., 1, 0].tolist()}")
    last = torch.tensor([0.0, 0.0, 1.0], dtype=K.dtype, device=K.device)
    if not torch.allclose(K[..., 2, :], last.expand_as(K[..., 2, :])):
        raise ValueError(f"{name}: last row must be (0, 0, 1), got {K[..., 2, :].tolist()}")


@contextlib.contextmanager
def full_precision() -> Iterator[None]:
    """Mixed-precision autocast (CPU and CUDA) off inside, as a context manager or decorator.

    The geometry (P3P, EPnP, the LM, reprojection and pose errors) needs float32 or better, and Lightning's
    ``trainer.precision: bf16-mixed`` / ``16-mixed`` runs the validation, test and prediction steps, and with them
    the fitter and the evaluation, under autocast, which would compute every matrix product in 16 bits.
    """
    with torch.autocast("cpu", enabled=False), torch.autocast("cuda", enabled=False):
        yield


def cpu_capability() -> str:
    """The vector instruction set torch's CPU kernels use here (e.g. ``AVX2``, ``AVX512``)."""
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):
        return "unknown CPU capability"


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX, as oneDNN reports); without it torch emulates
    the bfloat16 convolutions, many times slower than float32 (README, the bf16 study)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch built without oneDNN
        return False


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically, on error it is removed.

    Usage::

        with atomic_path("out.png") as tmp:
            image.save(tmp, format="PNG")
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes it private (0600); the result is an ordinary file
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike, replaceable: Callable[[Path], bool] = lambda p: False) -> Iterator[Path]:
    """Yield a temporary folder next to ``path``; on success it becomes ``path``, on error it is removed.

    An existing ``path`` must be an empty folder or one that ``replaceable(path)`` accepts (for example an earlier
    output of the same writer); it is replaced only once the new folder is complete. Anything else is refused
    before work starts, so a mistyped output path never loses a user's folder.
    """
    path = Path(path)
    if path.exists() and not (path.is_dir() and (not any(path.iterdir()) or replaceable(path))):
        raise FileExistsError(f"{path}: exists and is not an empty folder or an earlier output of this writer; "
                              "give a new output folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes it private (0700); the result is an ordinary folder
    try:
        yield tmp
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.replace(path, old / path.name)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(obj, indent=indent))


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file; a missing or malformed file raises ``ValueError`` naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: malformed JSON ({e.msg} at line {e.lineno}, column {e.colno})") from e


def split_extra_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """A script's own arguments and, after ``--``, the ones it passes on to ``epos``: ``(own, extra)``."""
    if "--" not in argv:
        return list(argv), []
    i = argv.index("--")
    return list(argv[:i]), list(argv[i + 1:])


def max_time_string(seconds: float) -> str:
    """``seconds`` (rounded up to whole seconds) as Lightning's ``trainer.max_time`` string ``DD:HH:MM:SS``.

    >>> max_time_string(90.2)
    '00:00:01:31'
    """
    s = int(math.ceil(seconds))
    return f"{s // 86400:02d}:{s % 86400 // 3600:02d}:{s % 3600 // 60:02d}:{s % 60:02d}"


def settings_digest(*parts: Any) -> str:
    """A short digest of JSON-able settings: whether an artefact was made with the same ones."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def write_csv_atomic(path: str | os.PathLike, columns: list[str], rows: list[dict]) -> None:
    """A CSV with a header of ``columns`` and one line per row dict, written atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())


def read_csv(path: str | os.PathLike) -> list[dict]:
    """The rows of a CSV with a header line as dicts of strings (``write_csv_atomic``'s output); [] without a file."""
    path = Path(path)
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def dataset_argument(value: str | os.PathLike | None, env: str = "EPOS_LMO_DEV", flag: str = "--dataset") -> Path:
    """A BOP dataset folder from a command-line value or, when none is given, the environment variable ``env``;
    a clear error when neither is set or the folder has no ``models/``."""
    if value is None:
        value = os.environ.get(env) or None
    if value is None:
        raise ValueError(f"{flag}: give the BOP dataset folder (or set {env})")
    path = Path(value)
    if not (path / "models").is_dir():
        raise FileNotFoundError(f"{flag}: {path} has no models/ folder (a BOP dataset is needed)")
    return path

