"""Object models: meshes in millimetres, BOP ``models_info`` records and their symmetry transformations.

Mesh I/O is trimesh (vertex order preserved with ``process=False``, so fragments are reproducible); the diameter is
the largest vertex distance, found exactly on the convex hull. ``models_info.json`` reading/writing and the
discretisation of symmetries follow the BOP toolkit's conventions (``misc.get_symmetry_transformations``): identity
plus the discrete symmetries, each continuous axis sampled with ``ceil(pi / max_sym_disc_step)`` steps, and the
product of both sets. Those conventions are re-implemented here because no installable library provides them.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from epos_lightning.bop.io import read_models_info, write_models_info
from epos_lightning.geometry.rotations import rotation_about_axis

#: BOP19 step for discretising continuous symmetries.
MAX_SYM_DISC_STEP = 0.01

UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def unreadable_mesh(path: Path, error: Exception) -> ValueError:
    """The error for a file trimesh cannot load. An ImportError is trimesh trying an optional decoder on content
    that is not the format the suffix names (a text file called .stl), not a missing dependency of ours."""
    if isinstance(error, ImportError):
        return ValueError(f"{path}: not a {path.suffix.lstrip('.').upper() or 'mesh'} file that can be read "
                          "(its content is not in the format its suffix names)")
    return ValueError(f"{path}: cannot read the mesh ({type(error).__name__}: {error})")


def read_geometries(path: str | Path, units: str = "mm") -> list[trimesh.Trimesh]:
    """The triangle meshes of a PLY/OBJ/STL/GLB file (one per geometry of a scene, scene-graph transforms applied;
    point clouds and lines left out), in millimetres, each in the file's vertex order and with its visuals.

    Raises:
        FileNotFoundError / ValueError: naming the file, when it is missing or unreadable, when it has no faces or
            non-finite vertices; ValueError naming ``units`` when they are not mm, cm or m.
    """
    path = Path(path)
    if units not in UNIT_TO_MM:
        raise ValueError(f"units: expected one of {sorted(UNIT_TO_MM)}, got {units!r}")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mesh file not found")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many different types for corrupt files
        raise unreadable_mesh(path, e) from e
    found = loaded.dump() if isinstance(loaded, trimesh.Scene) else [loaded]
    meshes = [g for g in found if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not meshes:
        kinds = sorted({type(g).__name__ for g in found}) or ["nothing"]
        raise ValueError(f"{path}: the file has no faces (found {', '.join(kinds)}; a point cloud or lines cannot "
                         f"be rendered)")
    for g in meshes:
        if not np.isfinite(np.asarray(g.vertices)).all():
            raise ValueError(f"{path}: the mesh has non-finite vertex coordinates")
        if units != "mm":
            g.apply_scale(UNIT_TO_MM[units])
    return meshes


def load_mesh(path: str | Path, units: str = "mm") -> trimesh.Trimesh:
    """Load a PLY/OBJ/STL/GLB mesh with trimesh (:func:`read_geometries`, the geometries of a scene joined in their
    order) and return it in millimetres.

    The vertex order of the file is kept. Warns when the result looks like metres (diameter < 1 mm) or is absurdly
    large (diameter > 10 m).

    Raises:
        FileNotFoundError / ValueError: naming the file, when it is missing, unreadable or has no faces.
    """
    parts = read_geometries(path, units)
    mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    check_mesh_scale(mesh, str(path))
    return mesh


def check_mesh_scale(mesh: trimesh.Trimesh, name: str) -> None:
    """Warn when a mesh that should be in millimetres looks like metres or is absurdly large."""
    extent = float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))
    if extent < 1.0:
        warnings.warn(f"{name}: the model is only {extent:.3g} mm across; it looks like it is in metres "
                      f"(BOP models are in millimetres; convert with units='m')", stacklevel=3)
    elif extent > 10000.0:
        warnings.warn(f"{name}: the model is {extent:.3g} mm across (over 10 m); check its units", stacklevel=3)


def hull_vertices(vertices: np.ndarray) -> np.ndarray:
    """The vertices on the convex hull of a point set (all of them when the hull is degenerate, e.g. flat).

    Maxima of convex functions of a point (pairwise distance, MSSD's ``|A x + b|``) over the vertices are attained
    on these, so they give the same value from far fewer points.
    """
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(vertices, dtype=np.float64)
    try:
        return pts[np.sort(ConvexHull(pts).vertices)]
    except (QhullError, ValueError):
        return pts


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (mm), computed exactly on the convex hull's vertices."""
    pts = hull_vertices(vertices) if len(vertices) > 64 else np.asarray(vertices, dtype=np.float64)
    best = 0.0
    for i in range(0, len(pts), 2048):
        d = np.linalg.norm(pts[i:i + 2048, None, :] - pts[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


@dataclass
class ObjectModel:
    """A rigid object: BOP ``obj_id``, its mesh in mm and its symmetry annotations (as BOP stores them)."""

    obj_id: int
    mesh: trimesh.Trimesh
    symmetries_discrete: list[np.ndarray] = field(default_factory=list)  # each (4, 4), translation in mm
    symmetries_continuous: list[dict] = field(default_factory=list)  # {"axis": (3,), "offset": (3,) mm}
    name: str = ""
    diameter: float | None = None

    def __post_init__(self) -> None:
        self.symmetries_discrete = [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in self.symmetries_discrete]
        self.symmetries_continuous = [
            {"axis": [float(a) for a in s["axis"]], "offset": [float(o) for o in s["offset"]]}
            for s in self.symmetries_continuous
        ]
        if self.diameter is None:
            self.diameter = mesh_diameter(self.mesh.vertices)

    @property
    def vertices(self) -> np.ndarray:
        """(V, 3) float64 vertices in mm."""
        return np.asarray(self.mesh.vertices, dtype=np.float64)

    def info(self) -> dict:
        """This object's ``models_info.json`` record."""
        lo = self.vertices.min(0)
        size = self.vertices.max(0) - lo
        rec = {"diameter": float(self.diameter),
               "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
               "size_x": float(size[0]), "size_y": float(size[1]), "size_z": float(size[2])}
        if self.symmetries_discrete:
            rec["symmetries_discrete"] = [[float(x) for x in s.reshape(-1)] for s in self.symmetries_discrete]
        if self.symmetries_continuous:
            rec["symmetries_continuous"] = self.symmetries_continuous
        return rec

    def symmetry_transformations(self, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> tuple[np.ndarray, np.ndarray]:
        """Discretised symmetry set of this object; see :func:`symmetry_transformations`."""
        return symmetry_transformations(self.info(), max_sym_disc_step)


def symmetry_transformations(info: dict, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> tuple[np.ndarray, np.ndarray]:
    """The BOP discretised set of symmetry transformations of an object, identity included.

    A transformation (R_s, t_s) maps the model onto itself: the pose (R, t) is equivalent to (R R_s, R t_s + t).

    Args:
        info: a ``models_info`` record (optional ``symmetries_discrete`` and ``symmetries_continuous``).
        max_sym_disc_step: continuous axes are sampled with ``ceil(pi / step)`` rotations (315 for 0.01).

    Shape:
        - output: R (S, 3, 3), t (S, 3) float64, with S = |discrete + 1| * max(1, |continuous samples|).
    """
    disc = [(np.eye(3), np.zeros(3))]
    for s in info.get("symmetries_discrete", []):
        M = np.asarray(s, dtype=np.float64).reshape(4, 4)
        disc.append((M[:3, :3], M[:3, 3]))
    cont = []
    for s in info.get("symmetries_continuous", []):
        axis = np.asarray(s["axis"], dtype=np.float64)
        offset = np.asarray(s["offset"], dtype=np.float64)
        steps = int(math.ceil(math.pi / max_sym_disc_step))
        for i in range(steps):
            R = rotation_about_axis(i * 2.0 * math.pi / steps, axis)
            cont.append((R, -R @ offset + offset))
    pairs = disc if not cont else [(Rc @ Rd, Rc @ td + tc) for Rd, td in disc for Rc, tc in cont]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def model_filename(obj_id: int) -> str:
    """BOP model file name of ``obj_id``: ``obj_000001.ply``."""
    return f"obj_{obj_id:06d}.ply"


def load_models(models_dir: str | Path, obj_ids: list[int] | None = None) -> list[ObjectModel]:
    """Load the models of a BOP ``models*/`` folder (``obj_XXXXXX.ply`` + ``models_info.json``).

    Raises:
        ValueError: when a requested obj_id is absent from models_info, or a model file is missing.
    """
    models_dir = Path(models_dir)
    infos = read_models_info(models_dir / "models_info.json")
    ids = sorted(infos) if obj_ids is None else list(obj_ids)
    models = []
    for obj_id in ids:
        if obj_id not in infos:
            raise ValueError(f"{models_dir / 'models_info.json'}: obj_id {obj_id} is absent "
                             f"(known: {sorted(infos)})")
        info = infos[obj_id]
        mesh = load_mesh(models_dir / model_filename(obj_id))
        models.append(ObjectModel(
            obj_id=obj_id, mesh=mesh,
            symmetries_discrete=[np.reshape(s, (4, 4)) for s in info.get("symmetries_discrete", [])],
            symmetries_continuous=info.get("symmetries_continuous", []),
            name=f"obj_{obj_id:06d}", diameter=info["diameter"]))
    return models


def save_models(models_dir: str | Path, models: list[ObjectModel]) -> None:
    """Write models as a BOP ``models/`` folder: ``obj_XXXXXX.ply`` (binary, with vertex colours) and models_info."""
    from epos_lightning.utils import atomic_path

    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    for m in models:
        with atomic_path(models_dir / model_filename(m.obj_id)) as tmp:
            m.mesh.export(tmp, file_type="ply")
    write_models_info(models_dir / "models_info.json", {m.obj_id: m.info() for m in models})
