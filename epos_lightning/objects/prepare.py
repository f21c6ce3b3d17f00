"""``epos objects prepare``: turn a folder of meshes (PLY/OBJ/GLB/glTF/STL) into the object folder EPOS trains on.

For each mesh file, in sorted file-name order (obj_id 1..N): read it with trimesh, merge a scene of several
geometries into one mesh (textures become vertex colours, sampled at the vertices' UV coordinates, after the long
edges were split so that the colours have enough vertices), convert to millimetres, split edges longer than
diameter / 16 (fragments are furthest-point samples of the *vertices*, so a CAD box with 8 vertices would otherwise
give 8 fragments at best), re-centre on the bounding-box centre as BOP models are, and suggest its symmetries
(:mod:`epos_lightning.objects.symmetry`). The result is written as::

    OBJ_DIR/models/obj_000001.ply ...   binary PLY in mm with vertex colours
    OBJ_DIR/models/models_info.json     diameter, bounding box, symmetries (only with --accept-symmetries)
    OBJ_DIR/objects.json                obj_id -> source file, name, units, re-centring shift
    OBJ_DIR/fragments/                  the fragment cache, which training from OBJ_DIR reuses

A mesh is refused, naming the file and the reason, when it cannot be read, has no faces, has zero area or is flat,
or is not closed enough to render: after merging coincident vertices, each loop of boundary edges (edges of one
face only) is a hole, and its vector area (the area of the loop projected on its best plane) is summed; more than
``max_hole_fraction`` (default 1 %) of the surface area lets the camera see through the object, which makes wrong
renders and wrong ground truth. Small cracks and openings hidden inside the object (e.g. a handle pushed into a
wall) stay far below that. When any file is refused nothing is written. Every file is written atomically.

Written by hand: the checks, the unit handling and the BOP layout are specific to this project; mesh reading,
merging, subdivision and colour conversion are trimesh's.
"""

from __future__ import annotations

import argparse
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from epos_lightning.objects.fragments import load_or_compute_fragments
from epos_lightning.objects.model import (
    UNIT_TO_MM,
    ObjectModel,
    load_models,
    mesh_diameter,
    model_filename,
    read_geometries,
    save_models,
)
from epos_lightning.objects.symmetry import SymmetryReport, detect_symmetries
from epos_lightning.utils import read_json, write_json_atomic

#: Mesh file types read (lower-case suffixes).
MESH_SUFFIXES = (".ply", ".obj", ".glb", ".gltf", ".stl")
#: Sub-folder of a prepared object folder holding the fragment cache.
FRAGMENT_CACHE_SUBDIR = "fragments"
#: Edges are split until no edge is longer than the diameter divided by this.
EDGE_DIVISOR = 16.0
_GREY = np.array([160, 160, 160, 255], dtype=np.uint8)


@dataclass
class PreparedObject:
    """One prepared object: its obj_id, source file, the mesh in mm (centred), the re-centring shift (mm, added to
    the source coordinates) and the symmetry suggestion."""

    obj_id: int
    source: Path
    mesh: trimesh.Trimesh
    shift_mm: np.ndarray
    symmetries: SymmetryReport

    @property
    def name(self) -> str:
        return self.source.stem


def models_dir_of(objects: str | Path) -> Path:
    """The BOP models folder of ``objects``: the folder itself when it holds ``models_info.json``, or its
    ``models/`` sub-folder (a folder written by ``epos objects prepare``).

    Raises:
        FileNotFoundError: naming the folder, when it is neither.
    """
    folder = Path(objects)
    if (folder / "models_info.json").is_file():
        return folder
    if (folder / "models" / "models_info.json").is_file():
        return folder / "models"
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: objects folder not found")
    raise FileNotFoundError(f"{folder}: neither a BOP models folder (models_info.json + obj_XXXXXX.ply) nor a "
                            f"folder written by `epos objects prepare` (models/models_info.json)")


def fragment_cache_of(objects: str | Path) -> Path | None:
    """The fragment cache of a prepared object folder (``OBJ_DIR/fragments``), None for any other folder."""
    folder = Path(objects)
    if (folder / "models" / "models_info.json").is_file() and (folder / "objects.json").is_file():
        return folder / FRAGMENT_CACHE_SUBDIR
    return None


def _colour_kind(mesh: trimesh.Trimesh) -> str | None:
    try:
        return mesh.visual.kind
    except Exception:  # some loaders leave visuals trimesh cannot evaluate
        return None


def _with_vertex_colours(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """The mesh with edges split to ``max_edge`` and explicit RGBA vertex colours (grey when it has none)."""
    kind = _colour_kind(mesh)
    if kind == "texture":
        try:
            fine = mesh.subdivide_to_size(max_edge) if max_edge > 0 else mesh  # carries the UV coordinates
            colours = np.asarray(fine.visual.to_color().vertex_colors, dtype=np.uint8)
            return trimesh.Trimesh(fine.vertices, fine.faces, vertex_colors=colours, process=False)
        except Exception:
            kind = None  # a material without a readable texture: grey below
    if kind == "face":
        mesh = mesh.copy()
        fc = np.asarray(mesh.visual.face_colors, dtype=np.uint8)
        mesh.unmerge_vertices()  # one vertex per face corner, so each face keeps its own colour
        colours = np.repeat(fc, 3, axis=0)
    elif kind == "vertex":
        colours = np.asarray(mesh.visual.vertex_colors, dtype=np.uint8)
    else:
        colours = np.broadcast_to(_GREY, (len(mesh.vertices), 4))
    v, f = np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces)
    if max_edge > 0 and len(f):
        # Colours ride along as tiny extra coordinates: interpolated at the new vertices, negligible in the lengths.
        scale = 1e-6 * max_edge
        vc, f = trimesh.remesh.subdivide_to_size(np.hstack([v, colours * scale]), f, max_edge=max_edge)
        v, colours = vc[:, :3], np.clip(np.round(vc[:, 3:] / scale), 0, 255).astype(np.uint8)
    return trimesh.Trimesh(v, f, vertex_colors=colours, process=False)


def hole_fraction(mesh: trimesh.Trimesh) -> float:
    """Summed vector area of the boundary loops (holes) over the surface area, after merging coincident vertices.

    A watertight mesh gives 0; an open sheet gives about 1.
    """
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    edges = m.edges  # directed, in face order: (3F, 2)
    groups = trimesh.grouping.group_rows(m.edges_sorted, require_count=1)
    if len(groups) == 0:
        return 0.0
    boundary = edges[np.asarray(groups).reshape(-1)]
    labels = trimesh.graph.connected_component_labels(boundary, node_count=len(m.vertices))
    v = np.asarray(m.vertices, dtype=np.float64)
    cross = np.cross(v[boundary[:, 0]], v[boundary[:, 1]])
    loop = labels[boundary[:, 0]]
    vector_area = np.zeros((labels.max() + 1, 3))
    np.add.at(vector_area, loop, 0.5 * cross)
    return float(np.linalg.norm(vector_area, axis=1).sum() / max(float(m.area), 1e-300))


def read_mesh_file(path: str | Path, units: str = "mm", max_hole_fraction: float = 0.01) -> trimesh.Trimesh:
    """Read one mesh file as a single mesh in mm with vertex colours, edges split to diameter / 16, checked (see the
    module docstring); not yet centred.

    Raises:
        ValueError: naming the file and what is wrong with it.
    """
    path = Path(path)
    geoms = read_geometries(path, units)
    diameter = mesh_diameter(np.concatenate([np.asarray(g.vertices, dtype=np.float64) for g in geoms]))
    if diameter <= 0:
        raise ValueError(f"{path}: all vertices coincide (zero size)")
    max_edge = diameter / EDGE_DIVISOR
    parts = [_with_vertex_colours(g, max_edge) for g in geoms]
    mesh = trimesh.util.concatenate(parts) if len(parts) > 1 else parts[0]
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=mesh.visual.vertex_colors, process=False)
    keep = mesh.area_faces > 0
    if not keep.any():
        raise ValueError(f"{path}: every face has zero area (degenerate mesh)")
    if not keep.all():
        mesh.update_faces(keep)
        mesh.remove_unreferenced_vertices()
    extent = mesh.extents
    if float(extent.min()) <= 1e-3 * float(extent.max()):
        raise ValueError(f"{path}: the mesh is flat (extents {np.round(extent, 3).tolist()} mm); an object needs a "
                         f"closed surface with some thickness")
    holes = hole_fraction(mesh)
    if holes > max_hole_fraction:
        raise ValueError(f"{path}: the mesh is not closed: its holes (boundary loops) amount to {100 * holes:.1f} % "
                         f"of its surface area (at most {100 * max_hole_fraction:g} % renders correctly); close them, "
                         f"e.g. with MeshLab's 'Close Holes' or Blender's 'Fill Holes'")
    return mesh


def mesh_files(mesh_dir: str | Path) -> list[Path]:
    """The mesh files of a folder (not recursive), sorted by file name.

    Raises:
        FileNotFoundError / ValueError: naming the folder, when it is missing or holds no mesh file.
    """
    folder = Path(mesh_dir)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: mesh folder not found")
    files = sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES),
                   key=lambda p: p.name)
    if not files:
        others = sorted(p.name for p in folder.iterdir())[:5]
        raise ValueError(f"{folder}: no mesh files ({', '.join(MESH_SUFFIXES)})"
                         + (f"; found only {others}" if others else "; the folder is empty"))
    return files


def prepare_objects(mesh_dir: str | Path, out_dir: str | Path, units: str = "mm", num_fragments: int = 64,
                    accept_symmetries: bool = False, symmetry_tolerance: float = 0.01,
                    max_hole_fraction: float = 0.01, fragment_cache_dir: str | Path | None = None,
                    log=print) -> list[PreparedObject]:
    """Prepare every mesh of ``mesh_dir`` into ``out_dir`` (see the module docstring); returns the objects.

    Args:
        units: the unit of the mesh files: "mm", "cm" or "m".
        num_fragments: fragments per object to compute and cache (the paper: 64).
        accept_symmetries: write the suggested symmetries to models_info.json (they are printed either way).
        symmetry_tolerance: a symmetry moves no surface point farther than this fraction of the diameter.
        max_hole_fraction: refuse meshes whose holes exceed this fraction of the surface area.
        fragment_cache_dir: default ``out_dir/fragments``.
        log: where the report lines go.

    Raises:
        ValueError / FileNotFoundError: naming every refused file and the reason; nothing is written then.
    """
    if units not in UNIT_TO_MM:
        raise ValueError(f"--units: expected one of {sorted(UNIT_TO_MM)}, got {units!r}")
    if isinstance(num_fragments, bool) or not isinstance(num_fragments, int) or num_fragments < 1:
        raise ValueError(f"--num-fragments: expected a positive integer, got {num_fragments!r}")
    if not 0.0 < symmetry_tolerance < 0.5:
        raise ValueError(f"--symmetry-tolerance: expected a fraction of the diameter in (0, 0.5), got "
                         f"{symmetry_tolerance!r}")
    if not 0.0 <= max_hole_fraction <= 1.0:
        raise ValueError(f"--max-hole-fraction: expected a fraction in [0, 1], got {max_hole_fraction!r}")
    out_dir = Path(out_dir)
    files = mesh_files(mesh_dir)
    meshes, errors = [], []
    for path in files:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # trimesh's loader warnings; our checks say what matters
                meshes.append(read_mesh_file(path, units, max_hole_fraction))
        except (ValueError, FileNotFoundError) as e:
            errors.append(str(e))
    for path, mesh in zip(files, meshes):
        if len(mesh.vertices) < num_fragments:
            errors.append(f"{path}: the mesh has {len(mesh.vertices)} vertices, fewer than --num-fragments "
                          f"{num_fragments}")
    if errors:
        raise ValueError("refused:\n  " + "\n  ".join(errors))

    prepared = []
    for obj_id, (path, mesh) in enumerate(zip(files, meshes), start=1):
        shift = -(mesh.bounds[0] + mesh.bounds[1]) / 2.0
        mesh.apply_translation(shift)
        log(f"{path.name} -> obj_id {obj_id} ({model_filename(obj_id)}): {len(mesh.vertices)} vertices, "
            f"{len(mesh.faces)} faces")
        extent = float(np.linalg.norm(mesh.extents))
        if extent < 1.0 or extent > 10000.0:
            hint = "metres? use --units m" if extent < 1.0 else "check --units"
            log(f"  warning: the object is {extent:.3g} mm across with --units {units} ({hint})")
        if float(np.linalg.norm(shift)) > 1e-6 * max(float(mesh.scale), 1e-9):
            log(f"  re-centred on its bounding-box centre (as BOP models are): moved by "
                f"({shift[0]:+.3f}, {shift[1]:+.3f}, {shift[2]:+.3f}) mm, {np.linalg.norm(shift):.3f} mm in all")
        else:
            log("  already centred on its bounding-box centre")
        report = detect_symmetries(mesh, tolerance=symmetry_tolerance)
        log(f"  suggested symmetries (tolerance {report.tolerance_mm:.3g} mm = {symmetry_tolerance:g} x diameter):")
        for line in report.describe():
            log(f"    {line}")
        prepared.append(PreparedObject(obj_id, path, mesh, shift, report))

    models = [ObjectModel(obj_id=p.obj_id, mesh=p.mesh, name=p.name,
                          symmetries_discrete=[np.reshape(s, (4, 4)) for s in p.symmetries.symmetries_discrete]
                          if accept_symmetries else [],
                          symmetries_continuous=p.symmetries.symmetries_continuous if accept_symmetries else [])
              for p in prepared]
    models_dir = out_dir / "models"
    stale = _previous_model_files(out_dir) - {model_filename(p.obj_id) for p in prepared}
    save_models(models_dir, models)
    for name in sorted(stale):  # files of a previous run with more meshes
        (models_dir / name).unlink(missing_ok=True)
    write_json_atomic(out_dir / "objects.json", {
        str(p.obj_id): {"name": p.name, "source": str(p.source.resolve()), "units": units,
                        "shift_mm": [float(x) for x in p.shift_mm], "model": f"models/{model_filename(p.obj_id)}",
                        "symmetries_written": bool(accept_symmetries)} for p in prepared})
    for m in models:
        log(f"obj_id {m.obj_id} ({m.name}): diameter {m.diameter:.2f} mm, size "
            f"{' x '.join(f'{s:.1f}' for s in m.mesh.extents)} mm")
    log(f"wrote {len(models)} models to {models_dir}"
        + ("" if accept_symmetries or not any(p.symmetries.info_fields() for p in prepared) else
           " without symmetries (rerun with --accept-symmetries to write the suggested ones, or edit "
           "models_info.json)"))
    # Fragments from the models as training will load them (same vertices, same cache key).
    cache = Path(fragment_cache_dir) if fragment_cache_dir is not None else out_dir / FRAGMENT_CACHE_SUBDIR
    for m in load_models(models_dir):
        load_or_compute_fragments(m.vertices, num_fragments, cache)
    log(f"cached {num_fragments} fragments per object in {cache}")
    return prepared


def _previous_model_files(out_dir: Path) -> set[str]:
    try:
        previous = read_json(out_dir / "objects.json")
    except (FileNotFoundError, ValueError):
        return set()
    if not isinstance(previous, dict):
        return set()
    return {Path(str(rec.get("model", ""))).name for rec in previous.values()
            if isinstance(rec, dict) and str(rec.get("model", "")).startswith("models/obj_")}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="epos objects", description="Prepare your own objects for EPOS.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("prepare", help="meshes -> BOP models folder with models_info, symmetries and fragments",
                       description="Convert a folder of PLY/OBJ/GLB/glTF/STL meshes into OBJ_DIR/models "
                                   "(obj_000001.ply ..., models_info.json), OBJ_DIR/objects.json and the fragment "
                                   "cache; obj_ids follow the sorted file names.")
    p.add_argument("mesh_dir", metavar="MESH_DIR", help="folder of mesh files")
    p.add_argument("--out", required=True, metavar="OBJ_DIR", help="output folder")
    p.add_argument("--units", default="mm", choices=sorted(UNIT_TO_MM), help="unit of the mesh files (default mm)")
    p.add_argument("--num-fragments", type=int, default=64, help="fragments per object to cache (default 64)")
    p.add_argument("--accept-symmetries", action="store_true",
                   help="write the suggested symmetries to models_info.json (they are printed either way)")
    p.add_argument("--symmetry-tolerance", type=float, default=0.01,
                   help="largest surface displacement of a symmetry, as a fraction of the diameter (default 0.01)")
    p.add_argument("--max-hole-fraction", type=float, default=0.01,
                   help="refuse meshes whose holes exceed this fraction of the surface area (default 0.01)")
    p.add_argument("--fragment-cache-dir", default=None,
                   help="default OBJ_DIR/fragments, where training finds it (else give the same folder to "
                        "--data.fragment_cache_dir)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """``epos objects ...``; returns the exit code (argparse exits 2 on bad arguments; a bad mesh or folder raises
    with a message naming it, which ``epos`` prints as one line, exit code 2)."""
    args = build_parser().parse_args(argv)
    prepare_objects(args.mesh_dir, args.out, units=args.units, num_fragments=args.num_fragments,
                    accept_symmetries=args.accept_symmetries, symmetry_tolerance=args.symmetry_tolerance,
                    max_hole_fraction=args.max_hole_fraction, fragment_cache_dir=args.fragment_cache_dir)
    return 0
