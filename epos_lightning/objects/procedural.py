"""The embedded default object set: seven procedural objects in millimetres with exact BOP symmetry annotations.

They cover the cases EPOS is about: no symmetry (an L-bracket, a cube with six coloured faces), discrete symmetry
(a box: three 180-degree flips; a plus-shaped part with a boss: 4-fold about z), continuous symmetry (a cylinder:
the z axis plus a flip; a bowl: the z axis) and partial symmetry (a mug: symmetric until the handle shows). Most
are texture-less (one colour), two are coloured. Meshes come from trimesh's primitives, are subdivided so that
furthest point sampling over vertices gives evenly spread fragments, and are centred on their bounding box as BOP
models are.
"""

from __future__ import annotations

import numpy as np
import trimesh

from epos_lightning.objects.model import ObjectModel

#: Largest edge (mm) after subdivision: dense enough for 64 fragments per object.
_MAX_EDGE_MM = 6.0


def _rot(axis: str, degrees: float) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = trimesh.transformations.rotation_matrix(np.radians(degrees), {"x": [1, 0, 0], "y": [0, 1, 0],
                                                                            "z": [0, 0, 1]}[axis])[:3, :3]
    return np.round(M, 12)


def _finish(mesh: trimesh.Trimesh, color) -> trimesh.Trimesh:
    """Subdivide, colour (a single RGB or an (F, 3) per-face array) and centre on the bounding box."""
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    colors = np.asarray(color, dtype=np.uint8)
    if colors.ndim == 1:
        colors = np.broadcast_to(colors, (len(mesh.faces), 3))
    v, f, idx = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=_MAX_EDGE_MM, return_index=True)
    # Colour per vertex from its face; vertices are not shared between differently coloured faces by construction.
    vc = np.zeros((len(v), 4), dtype=np.uint8)
    vc[:, 3] = 255
    vc[f.reshape(-1), :3] = np.repeat(colors[idx], 3, axis=0)
    out = trimesh.Trimesh(v, f, vertex_colors=vc, process=False)
    out.apply_translation(-(out.bounds[0] + out.bounds[1]) / 2.0)
    return out


def _extrude(profile: np.ndarray, triangles: list[tuple[int, int, int]], height: float) -> trimesh.Trimesh:
    return trimesh.creation.extrude_triangulation(profile, np.asarray(triangles), height)


def _concat(*meshes: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.util.concatenate([trimesh.Trimesh(m.vertices, m.faces, process=False) for m in meshes])


def l_bracket() -> tuple[trimesh.Trimesh, list, list]:
    """An L-bracket with unequal legs: no rotational symmetry."""
    p = np.array([[0, 0], [70, 0], [70, 16], [16, 16], [16, 50], [0, 50]], dtype=float)
    mesh = _extrude(p, [(0, 1, 2), (0, 2, 3), (0, 3, 4), (0, 4, 5)], 40.0)
    return _finish(mesh, (90, 110, 160)), [], []


def box() -> tuple[trimesh.Trimesh, list, list]:
    """A uniformly coloured 80 x 60 x 40 mm box: 180-degree flips about x, y and z."""
    mesh = trimesh.creation.box(extents=(80.0, 60.0, 40.0))
    return _finish(mesh, (200, 170, 90)), [_rot("x", 180), _rot("y", 180), _rot("z", 180)], []


def plus_part() -> tuple[trimesh.Trimesh, list, list]:
    """A plus-shaped plate with a round boss on top: 4-fold symmetric about z."""
    a, b = 45.0, 12.0
    p = np.array([[-b, -a], [b, -a], [b, -b], [a, -b], [a, b], [b, b], [b, a], [-b, a], [-b, b], [-a, b],
                  [-a, -b], [-b, -b]])
    tris = [(0, 1, 2), (0, 2, 11), (11, 2, 5), (11, 5, 8), (2, 3, 4), (2, 4, 5), (5, 6, 7), (5, 7, 8),
            (8, 9, 10), (8, 10, 11)]
    plate = _extrude(p, tris, 14.0)
    boss = trimesh.creation.cylinder(radius=10.0, height=12.0, sections=48)
    boss.apply_translation((0.0, 0.0, 14.0 + 6.0 - 0.01))
    mesh = _concat(plate, boss)
    return _finish(mesh, (150, 150, 150)), [_rot("z", 90), _rot("z", 180), _rot("z", 270)], []


def cylinder() -> tuple[trimesh.Trimesh, list, list]:
    """A closed cylinder (radius 30, height 90 mm): continuous about z, plus a flip about x."""
    mesh = trimesh.creation.cylinder(radius=30.0, height=90.0, sections=96)
    return _finish(mesh, (120, 170, 120)), [_rot("x", 180)], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]


def bowl() -> tuple[trimesh.Trimesh, list, list]:
    """A thick-walled bowl (surface of revolution): continuous symmetry about z only."""
    profile = np.array([[0.0, 0.0], [30.0, 0.0], [55.0, 40.0], [50.0, 40.0], [27.0, 5.0], [0.0, 5.0]])
    mesh = trimesh.creation.revolve(profile, sections=96)
    return _finish(mesh, (180, 120, 100)), [], [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]


def mug() -> tuple[trimesh.Trimesh, list, list]:
    """A two-coloured mug: rotationally symmetric body and a handle that breaks the symmetry."""
    wall = trimesh.creation.annulus(r_min=30.0, r_max=34.0, height=85.0, sections=96)
    bottom = trimesh.creation.cylinder(radius=30.5, height=5.0, sections=96)
    bottom.apply_translation((0, 0, -40.0))
    handle = trimesh.creation.torus(major_radius=22.0, minor_radius=5.0, major_sections=48, minor_sections=16)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    handle.apply_translation((42.0, 0.0, 0.0))
    keep = handle.vertices[handle.faces].mean(1)[:, 0] > 33.0  # only the outer half of the torus
    handle = trimesh.Trimesh(handle.vertices, handle.faces[keep], process=False)
    handle.remove_unreferenced_vertices()
    mesh = _concat(wall, bottom, handle)
    n_body = len(wall.faces) + len(bottom.faces)
    colors = np.zeros((len(mesh.faces), 3), dtype=np.uint8)
    colors[:n_body] = (200, 60, 50)
    colors[n_body:] = (230, 230, 220)
    return _finish(mesh, colors), [], []


def color_cube() -> tuple[trimesh.Trimesh, list, list]:
    """A 50 mm cube whose six faces have six colours: the colours break every symmetry."""
    h = 25.0
    faces, verts, colors = [], [], []
    palette = [(220, 40, 40), (40, 180, 60), (40, 70, 220), (230, 210, 40), (200, 60, 200), (40, 200, 210)]
    for axis in range(3):
        for sign, col in zip((-1.0, 1.0), palette[2 * axis:2 * axis + 2]):
            u, w = [a for a in range(3) if a != axis]
            quad = np.zeros((4, 3))
            quad[:, axis] = sign * h
            quad[:, u] = [-h, h, h, -h]
            quad[:, w] = [-h, -h, h, h]
            base = len(verts) * 4
            verts.append(quad)
            tri = [(0, 1, 2), (0, 2, 3)]
            # Outward orientation: flip the winding where the quad's normal points inwards.
            normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
            if np.dot(normal, quad[0]) < 0:
                tri = [(0, 2, 1), (0, 3, 2)]
            faces += [[base + a, base + b, base + c] for a, b, c in tri]
            colors += [col, col]
    mesh = trimesh.Trimesh(np.concatenate(verts), np.asarray(faces), process=False)
    return _finish(mesh, np.asarray(colors)), [], []


_BUILDERS = [("lbracket", l_bracket), ("box", box), ("plus", plus_part), ("cylinder", cylinder), ("bowl", bowl),
             ("mug", mug), ("cube", color_cube)]

#: Names of the procedural objects, in obj_id order (obj_id = position + 1).
PROCEDURAL_NAMES = [name for name, _ in _BUILDERS]


def procedural_objects(names: list[str] | None = None) -> list[ObjectModel]:
    """The procedural object set (all seven by default), obj_id 1..7 in the order of :data:`PROCEDURAL_NAMES`."""
    wanted = PROCEDURAL_NAMES if names is None else list(names)
    unknown = [n for n in wanted if n not in PROCEDURAL_NAMES]
    if unknown:
        raise ValueError(f"names: unknown procedural objects {unknown}; known: {PROCEDURAL_NAMES}")
    models = []
    for obj_id, (name, build) in enumerate(_BUILDERS, start=1):
        if name in wanted:
            mesh, disc, cont = build()
            models.append(ObjectModel(obj_id=obj_id, mesh=mesh, symmetries_discrete=disc,
                                      symmetries_continuous=cont, name=name))
    return models
