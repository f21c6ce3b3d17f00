"""BOP file formats: camera and scene JSON files, ``models_info.json``, images, depth maps and masks, read with
validation and written atomically, with the field names and encodings of the BOP toolkit
(``docs/bop_datasets_format.md``).

Small and dependency-free on purpose (the toolkit itself pins numpy < 2): JSON via the standard library, images via
Pillow. Every reader names the file, the image id and the field when something is missing or malformed.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from epos_lightning.utils import atomic_path, check_intrinsics, read_json, write_json_atomic


def _num(value, where: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{where}: expected a positive number, got {value!r}")
    return float(value)


def _vec(value, n: int, where: str) -> np.ndarray:
    if not isinstance(value, list) or len(value) != n:
        raise ValueError(f"{where}: expected a list of {n} numbers, got {value!r}"[:300])
    return np.array([_num(v, where) for v in value], dtype=np.float64)


def _int_keys(raw, path: Path) -> dict[int, object]:
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object keyed by image id")
    out = {}
    for k, v in raw.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise ValueError(f"{path}: key {k!r} is not an integer image id") from None
    return out


def check_K(K: np.ndarray, where: str) -> np.ndarray:
    """Validate a 3x3 pinhole matrix (``utils.check_intrinsics``: finite, positive focal lengths, no skew, last row
    0 0 1); the error names ``where``."""
    check_intrinsics(torch.as_tensor(np.asarray(K, dtype=np.float64)), where)
    return K


def read_camera(path: str | Path) -> dict:
    """``camera.json``: fx, fy, cx, cy, width, height (and depth_scale when present) -> dict with K (3, 3)."""
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object")
    for k in ("fx", "fy", "cx", "cy", "width", "height"):
        if k not in raw:
            raise ValueError(f"{path}: field '{k}' is missing")
    cam = {k: _num(raw[k], f"{path}: field '{k}'") for k in ("fx", "fy", "cx", "cy", "width", "height")}
    cam["width"], cam["height"] = int(cam["width"]), int(cam["height"])
    if cam["width"] <= 0 or cam["height"] <= 0:
        raise ValueError(f"{path}: width and height must be positive")
    cam["depth_scale"] = _num(raw.get("depth_scale", 1.0), f"{path}: field 'depth_scale'")
    cam["K"] = check_K(np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]]), str(path))
    return cam


def read_scene_camera(path: str | Path) -> dict[int, dict]:
    """``scene_camera.json`` -> {im_id: {"cam_K": (3, 3), "depth_scale": float}}."""
    path = Path(path)
    out = {}
    for im_id, rec in _int_keys(read_json(path), path).items():
        where = f"{path}: image {im_id}"
        if not isinstance(rec, dict) or "cam_K" not in rec:
            raise ValueError(f"{where}: field 'cam_K' is missing")
        K = check_K(_vec(rec["cam_K"], 9, f"{where}: field 'cam_K'").reshape(3, 3), f"{where}: field 'cam_K'")
        out[im_id] = {"cam_K": K, "depth_scale": _num(rec.get("depth_scale", 1.0), f"{where}: field 'depth_scale'")}
    return out


ROTATION_ATOL = 0.05  # BOP files store rotations rounded (LM-O's GT: R R^T off I by up to 0.0095)


def check_rotation(R: np.ndarray, where: str) -> np.ndarray:
    """Validate a 3x3 rotation read from a file: orthonormal within ``ROTATION_ATOL`` and not a reflection."""
    if not np.allclose(R @ R.T, np.eye(3), atol=ROTATION_ATOL) or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: not a proper rotation matrix (R R^T != I or det(R) = -1)")
    return R


def _rotation(value, where: str) -> np.ndarray:
    return check_rotation(_vec(value, 9, where).reshape(3, 3), where)


def read_scene_gt(path: str | Path) -> dict[int, list[dict]]:
    """``scene_gt.json`` -> {im_id: [{"obj_id": int, "cam_R_m2c": (3, 3), "cam_t_m2c": (3,) mm}, ...]}.

    Raises:
        ValueError: naming the file, image, GT index and field; also for a pose behind the camera (t_z <= 0).
    """
    path = Path(path)
    out = {}
    for im_id, recs in _int_keys(read_json(path), path).items():
        if not isinstance(recs, list):
            raise ValueError(f"{path}: image {im_id}: expected a list of GT instances")
        gts = []
        for k, rec in enumerate(recs):
            where = f"{path}: image {im_id}, gt {k}"
            for f in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
                if not isinstance(rec, dict) or f not in rec:
                    raise ValueError(f"{where}: field '{f}' is missing")
            if isinstance(rec["obj_id"], bool) or not isinstance(rec["obj_id"], int):
                raise ValueError(f"{where}: field 'obj_id' must be an integer, got {rec['obj_id']!r}")
            t = _vec(rec["cam_t_m2c"], 3, f"{where}: field 'cam_t_m2c'")
            if t[2] <= 0:
                raise ValueError(f"{where}: field 'cam_t_m2c': the object is behind the camera (z = {t[2]} mm)")
            gts.append({"obj_id": rec["obj_id"], "cam_R_m2c": _rotation(rec["cam_R_m2c"], f"{where}: field "
                                                                                          "'cam_R_m2c'"),
                        "cam_t_m2c": t})
        out[im_id] = gts
    return out


_GT_INFO_INT = ("px_count_all", "px_count_valid", "px_count_visib")


def read_scene_gt_info(path: str | Path) -> dict[int, list[dict]]:
    """``scene_gt_info.json`` -> {im_id: [{"bbox_obj", "bbox_visib", "px_count_*", "visib_fract"}, ...]}."""
    path = Path(path)
    out = {}
    for im_id, recs in _int_keys(read_json(path), path).items():
        if not isinstance(recs, list):
            raise ValueError(f"{path}: image {im_id}: expected a list")
        infos = []
        for k, rec in enumerate(recs):
            where = f"{path}: image {im_id}, gt {k}"
            if not isinstance(rec, dict) or "visib_fract" not in rec:
                raise ValueError(f"{where}: field 'visib_fract' is missing")
            info = {"visib_fract": _num(rec["visib_fract"], f"{where}: field 'visib_fract'")}
            for f in ("bbox_obj", "bbox_visib"):
                if f in rec:
                    info[f] = [int(v) for v in _vec(rec[f], 4, f"{where}: field '{f}'")]
            for f in _GT_INFO_INT:
                if f in rec:
                    info[f] = int(_num(rec[f], f"{where}: field '{f}'"))
            infos.append(info)
        out[im_id] = infos
    return out


def read_models_info(path: str | Path) -> dict[int, dict]:
    """Read a BOP ``models_info.json``; keys become int ``obj_id``. Every field is validated.

    Raises:
        ValueError: naming the file, the object and the field that is missing or malformed.
    """
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object keyed by obj_id")
    out: dict[int, dict] = {}
    for key, rec in raw.items():
        try:
            obj_id = int(key)
        except ValueError:
            raise ValueError(f"{path}: key {key!r} is not an integer obj_id") from None
        where = f"{path}: obj_id {obj_id}"
        if not isinstance(rec, dict):
            raise ValueError(f"{where}: expected an object")
        if "diameter" not in rec:
            raise ValueError(f"{where}: field 'diameter' is missing")
        clean = {"diameter": _num(rec["diameter"], f"{where}: field 'diameter'", positive=True)}
        for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
            if k in rec:
                clean[k] = _num(rec[k], f"{where}: field '{k}'")
        if "symmetries_discrete" in rec:
            syms = rec["symmetries_discrete"]
            if not isinstance(syms, list):
                raise ValueError(f"{where}: field 'symmetries_discrete' must be a list")
            for i, s in enumerate(syms):
                if not isinstance(s, list) or len(s) != 16:
                    raise ValueError(f"{where}: symmetries_discrete[{i}] must be 16 numbers (a row-major 4x4)")
                for x in s:
                    _num(x, f"{where}: symmetries_discrete[{i}]")
                check_rotation(np.asarray(s, dtype=np.float64).reshape(4, 4)[:3, :3],
                               f"{where}: symmetries_discrete[{i}]")
            clean["symmetries_discrete"] = [[float(x) for x in s] for s in syms]
        if "symmetries_continuous" in rec:
            syms = rec["symmetries_continuous"]
            if not isinstance(syms, list):
                raise ValueError(f"{where}: field 'symmetries_continuous' must be a list")
            for i, s in enumerate(syms):
                if not isinstance(s, dict) or "axis" not in s or "offset" not in s:
                    raise ValueError(f"{where}: symmetries_continuous[{i}] needs 'axis' and 'offset'")
                for k in ("axis", "offset"):
                    if not isinstance(s[k], list) or len(s[k]) != 3:
                        raise ValueError(f"{where}: symmetries_continuous[{i}].{k} must be 3 numbers")
                    for x in s[k]:
                        _num(x, f"{where}: symmetries_continuous[{i}].{k}")
                if np.linalg.norm(s["axis"]) == 0:
                    raise ValueError(f"{where}: symmetries_continuous[{i}].axis is the zero vector")
            clean["symmetries_continuous"] = [{"axis": [float(a) for a in s["axis"]],
                                               "offset": [float(o) for o in s["offset"]]} for s in syms]
        out[obj_id] = clean
    return out


def write_models_info(path: str | Path, infos: dict[int, dict]) -> None:
    """Write a BOP ``models_info.json`` (keys as strings, atomically)."""
    write_json_atomic(path, {str(k): v for k, v in sorted(infos.items())})


def read_test_targets(path: str | Path) -> list[dict]:
    """``test_targets_bop19.json`` -> [{"scene_id", "im_id", "obj_id", "inst_count"}, ...]."""
    path = Path(path)
    raw = read_json(path)
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a JSON list of targets")
    out = []
    for i, rec in enumerate(raw):
        for f in ("scene_id", "im_id", "obj_id", "inst_count"):
            if not isinstance(rec, dict) or f not in rec:
                raise ValueError(f"{path}: target {i}: field '{f}' is missing")
            if isinstance(rec[f], bool) or not isinstance(rec[f], int) or rec[f] < 0:
                raise ValueError(f"{path}: target {i}: field '{f}' must be a non-negative integer")
        out.append({f: rec[f] for f in ("scene_id", "im_id", "obj_id", "inst_count")})
    return out


def read_image(path: str | Path) -> np.ndarray:
    """An RGB (or grey, replicated to 3 channels) image as (H, W, 3) uint8."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("I;16", "I", "F"):
                arr = np.asarray(im).astype(np.float64)
                arr = (255.0 * arr / max(arr.max(), 1.0)).astype(np.uint8)
                return np.repeat(arr[..., None], 3, axis=-1)
            return np.asarray(im.convert("RGB"))
    except OSError as e:
        raise ValueError(f"{path}: cannot read image ({e})") from e


def read_image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image from its header, without decoding it."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            return im.size
    except OSError as e:
        raise ValueError(f"{path}: cannot read image ({e})") from e


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """A BOP depth image (16-bit PNG) in millimetres: value * depth_scale, as (H, W) float32."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: depth image not found")
    try:
        with Image.open(path) as im:
            arr = np.asarray(im)
    except OSError as e:
        raise ValueError(f"{path}: cannot read depth image ({e})") from e
    if arr.ndim != 2:
        raise ValueError(f"{path}: a depth image must have one channel, got shape {arr.shape}")
    return arr.astype(np.float32) * np.float32(depth_scale)


def read_mask(path: str | Path) -> np.ndarray:
    """A BOP mask PNG as (H, W) bool."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mask not found")
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("L")) > 0
    except OSError as e:
        raise ValueError(f"{path}: cannot read mask ({e})") from e


def write_image(path: str | Path, rgb: np.ndarray) -> None:
    """Write an (H, W, 3) uint8 image as PNG or JPEG (by extension), atomically."""
    path = Path(path)
    fmt = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(path.suffix.lower())
    if fmt is None:
        raise ValueError(f"{path}: unsupported image extension (use .png or .jpg)")
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(tmp, format=fmt,
                                                                         **({"quality": 95} if fmt == "JPEG" else {}))


def write_depth(path: str | Path, depth_mm: np.ndarray, depth_scale: float) -> None:
    """Write depth (mm) as a 16-bit PNG with value = round(depth / depth_scale), atomically."""
    vals = np.round(np.asarray(depth_mm, dtype=np.float64) / depth_scale)
    if vals.max(initial=0) > 65535:
        raise ValueError(f"{path}: depth {float(np.max(depth_mm))} mm does not fit 16 bits at depth_scale "
                         f"{depth_scale}")
    with atomic_path(path) as tmp:
        Image.fromarray(vals.astype(np.uint16)).save(tmp, format="PNG")


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write a bool mask as an 8-bit PNG (0 / 255), atomically."""
    with atomic_path(path) as tmp:
        Image.fromarray((np.asarray(mask, dtype=bool) * 255).astype(np.uint8)).save(tmp, format="PNG")


def _flat(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


def write_camera(path: str | Path, K: np.ndarray, width: int, height: int, depth_scale: float = 1.0) -> None:
    write_json_atomic(path, {"cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(depth_scale),
                             "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(height), "width": int(width)})


def write_scene_camera(path: str | Path, cams: dict[int, dict]) -> None:
    write_json_atomic(path, {str(i): {"cam_K": _flat(c["cam_K"]), "depth_scale": float(c.get("depth_scale", 1.0))}
                             for i, c in sorted(cams.items())})


def write_scene_gt(path: str | Path, gts: dict[int, list[dict]]) -> None:
    write_json_atomic(path, {str(i): [{"cam_R_m2c": _flat(g["cam_R_m2c"]), "cam_t_m2c": _flat(g["cam_t_m2c"]),
                                       "obj_id": int(g["obj_id"])} for g in lst] for i, lst in sorted(gts.items())})


def write_scene_gt_info(path: str | Path, infos: dict[int, list[dict]]) -> None:
    write_json_atomic(path, {str(i): lst for i, lst in sorted(infos.items())})


def write_test_targets(path: str | Path, targets: list[dict]) -> None:
    write_json_atomic(path, [{"im_id": int(t["im_id"]), "inst_count": int(t["inst_count"]),
                              "obj_id": int(t["obj_id"]), "scene_id": int(t["scene_id"])} for t in targets])
