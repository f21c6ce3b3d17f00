"""Headless pyrender renderer for multi-object scenes: RGB (lit, vertex colours or textures), depth in mm and
per-pixel instance ids, under OpenCV/BOP camera conventions.

The two conventions that differ between OpenCV and OpenGL are handled here and nowhere else (and proven by
``tests/render/test_renderer.py`` against kornia projection):

* Axes: an OpenCV model-to-camera pose becomes the OpenGL pose ``diag(1, -1, -1) @ [R | t]`` (camera at identity).
* Pixel centres: OpenGL samples pixel i at window coordinate i + 0.5 while OpenCV puts the centre of pixel i at i;
  passing ``cx + 0.5, cy + 0.5`` to pyrender's intrinsics camera makes pixel i sample the OpenCV point u = i.

Depth and instance ids come from pyrender's segmentation pass (no multisampling, so every pixel is a point sample
at its centre); RGB from a lit pass. GL contexts are created lazily in the process that renders (one made before a
DataLoader fork hangs the workers) and never pickled; one context per output size. A context dropped without
``delete()`` is freed at the start of the next frame, never by the garbage collector in the middle of one (pyrender's
own finaliser makes the dropped context current and destroys it, which leaves the frame in flight without one).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import numpy as np
import torch
import trimesh

from epos_lightning.render.gl import import_pyrender
from epos_lightning.utils import check_intrinsics

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass
class Instance:
    """One object instance in a scene: contiguous object index and its model-to-camera pose (mm)."""

    obj_index: int
    R_m2c: np.ndarray  # (3, 3)
    t_m2c: np.ndarray  # (3,) mm


@dataclass
class Lighting:
    """A directional light (direction in the camera frame, OpenCV axes) plus ambient light, intensities in [0, ~5]."""

    direction: tuple[float, float, float] = (0.3, 0.5, 1.0)
    intensity: float = 3.0
    ambient: float = 0.35
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)


@dataclass
class RenderOutput:
    """Depth (H, W) float32 mm (0 = background), instance (H, W) int32 (index into the instance list, -1 =
    background) and, when asked for, rgb (H, W, 3) uint8 (background black)."""

    depth_mm: np.ndarray
    instance: np.ndarray
    rgb: np.ndarray | None = None


_dropped: list = []  # (pid, offscreen renderer) that the garbage collector found unreachable, to free between frames


@functools.cache
def _offscreen_class(pyrender):
    """pyrender's OffscreenRenderer, whose finaliser only queues it for :func:`_free_dropped`, and whose inner
    renderer has none (pyrender's frees its shaders in whatever context is current; ``delete()`` frees them in
    their own) and keeps the meshes it has uploaded until it is deleted: pyrender frees the GL buffers of every
    mesh (and texture) that the frame's scene lacks and uploads them again when a later frame has them, which is
    most frames here (a scene holds some of the objects; a visibility render one of them)."""

    class _Inner(pyrender.renderer.Renderer):
        def __del__(self):
            pass

        def _update_context(self, scene, flags):
            # pyrender uploads scene - self._meshes and frees self._meshes - scene: present it with what is
            # uploaded and in this scene, so it uploads only what is new and frees nothing.
            meshes = scene.meshes
            textures = {t for m in meshes for p in m.primitives for t in p.material.textures}
            up_meshes, up_textures = getattr(self, "_uploaded", (set(), set()))
            self._meshes, self._mesh_textures = up_meshes & meshes, up_textures & textures
            self._uploaded = (up_meshes | meshes, up_textures | textures)
            super()._update_context(scene, flags)

        def delete(self):
            self._meshes, self._mesh_textures = getattr(self, "_uploaded", (self._meshes, self._mesh_textures))
            self._uploaded = (set(), set())
            super().delete()

    class _Offscreen(pyrender.OffscreenRenderer):
        def _create(self):
            super()._create()
            self._renderer.__class__ = _Inner

        def __del__(self):
            if getattr(self, "_platform", None) is not None:  # not deleted yet
                _dropped.append((os.getpid(), self))

        def delete(self):  # pyrender's, less its full garbage collection (some 0.1 s a context in a large process)
            self._platform.make_current()
            self._renderer.delete()
            self._platform.delete_context()
            self._renderer = self._platform = None

    return _Offscreen


def _free_dropped() -> None:
    """Free the queued contexts of this process (a fork's copies of its parent's are left alone)."""
    while _dropped:
        pid, offscreen = _dropped.pop()
        if pid == os.getpid():
            _delete_quietly(offscreen)


def _delete_quietly(offscreen) -> None:
    try:
        offscreen.delete()
    except Exception:  # a context already gone (e.g. at interpreter exit) needs no freeing
        pass


class _Context:
    """One pyrender OffscreenRenderer of a fixed size with its own copies of the meshes."""

    def __init__(self, pyrender, meshes: list[trimesh.Trimesh], width: int, height: int):
        self.pyrender = pyrender
        self.renderer = _offscreen_class(pyrender)(width, height)
        self.meshes = [pyrender.Mesh.from_trimesh(m, smooth=False) for m in meshes]
        _fix_program_cache(self.renderer)

    def delete(self) -> None:
        _delete_quietly(self.renderer)


class Renderer:
    """Renders scenes of the given meshes (mm) with a pinhole camera K (OpenCV convention).

    Args:
        meshes: one trimesh per contiguous object index.
        znear_mm, zfar_mm: clipping planes; None (default): each render's own, just around the depths its
            instances span (their centres' depths -/+ the radius of their mesh about its origin), so objects of any
            size at any distance are drawn, at the best depth precision (it is best with ``znear`` as large as the
            scene allows). Geometry nearer than 1/200 of the farthest point is clipped.
    """

    def __init__(self, meshes: list[trimesh.Trimesh], znear_mm: float | None = None, zfar_mm: float | None = None):
        if not meshes:
            raise ValueError("meshes: at least one mesh is needed")
        if (znear_mm is None) != (zfar_mm is None):
            raise ValueError(f"znear_mm, zfar_mm: give both or neither, got {znear_mm}, {zfar_mm}")
        if znear_mm is not None and not 0 < znear_mm < zfar_mm:
            raise ValueError(f"znear_mm, zfar_mm: need 0 < znear < zfar, got {znear_mm}, {zfar_mm}")
        self.meshes = list(meshes)
        self.znear_mm = None if znear_mm is None else float(znear_mm)
        self.zfar_mm = None if zfar_mm is None else float(zfar_mm)
        self.radii = [float(np.linalg.norm(np.asarray(m.vertices, dtype=np.float64), axis=1).max()) for m in meshes]
        self._contexts: dict[tuple[int, int], _Context] = {}
        self._pid: int | None = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_contexts"] = {}
        state["_pid"] = None
        return state

    def _context(self, width: int, height: int) -> _Context:
        if self._pid != os.getpid():  # new process (fork): the parent's contexts must not be touched
            self._contexts = {}
            self._pid = os.getpid()
        key = (int(width), int(height))
        if key not in self._contexts:
            self._contexts[key] = _Context(import_pyrender(), self.meshes, *key)
        return self._contexts[key]

    def gl_strings(self) -> dict[str, str]:
        """GL_VENDOR, GL_RENDERER and GL_VERSION of this process's context (after a first render), e.g. to tell a
        software rasteriser (Mesa llvmpipe) from a GPU; empty when nothing was rendered yet."""
        if self._pid != os.getpid() or not self._contexts:
            return {}
        ctx = next(iter(self._contexts.values()))
        ctx.renderer._platform.make_current()
        from OpenGL.GL import GL_RENDERER, GL_VENDOR, GL_VERSION, glGetString

        return {k: glGetString(v).decode(errors="replace") for k, v in
                (("vendor", GL_VENDOR), ("renderer", GL_RENDERER), ("version", GL_VERSION))}

    def delete(self) -> None:
        """Free the GL contexts of this process."""
        if self._pid == os.getpid():
            for c in self._contexts.values():
                c.delete()
        self._contexts = {}

    def render(self, K: np.ndarray | torch.Tensor, instances: list[Instance], width: int, height: int,
               rgb: bool = False, lighting: Lighting | None = None) -> RenderOutput:
        """Render the instances with intrinsics K into a ``width`` x ``height`` image.

        Returns depth (mm), instance ids and optionally a lit RGB image; see :class:`RenderOutput`.
        """
        K = _check_K(K)
        _free_dropped()
        ctx = self._context(width, height)
        pr = ctx.pyrender
        scene = pr.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(0.0, 0.0, 0.0))
        seg, near, far = {}, np.inf, 0.0
        for k, inst in enumerate(instances):
            if not 0 <= inst.obj_index < len(ctx.meshes):
                raise ValueError(f"instances[{k}].obj_index: {inst.obj_index} is not in 0..{len(ctx.meshes) - 1}")
            pose = np.eye(4)
            pose[:3, :3] = np.asarray(inst.R_m2c, dtype=np.float64).reshape(3, 3)
            pose[:3, 3] = np.asarray(inst.t_m2c, dtype=np.float64).reshape(3)
            if not np.isfinite(pose).all():
                raise ValueError(f"instances[{k}]: pose contains NaN or inf")
            if pose[2, 3] <= 0:
                raise ValueError(f"instances[{k}].t_m2c: the object is behind the camera (z = {pose[2, 3]} mm)")
            node = scene.add(ctx.meshes[inst.obj_index], pose=_CV_TO_GL @ pose)
            seg[node] = ((k + 1) % 256, (k + 1) // 256, 0)
            r = self.radii[inst.obj_index]
            near, far = min(near, pose[2, 3] - r), max(far, pose[2, 3] + r)
        if self.znear_mm is not None:
            near, far = self.znear_mm, self.zfar_mm
        elif not instances:
            near, far = 1.0, 2.0
        else:  # a margin around the instances' depth span
            far = 1.01 * far
            near = max(0.99 * near, far / 200.0)  # the ratio of the former fixed 50/10000 mm
        cam = pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5, znear=near, zfar=far)
        scene.add(cam, pose=np.eye(4))
        color, depth = ctx.renderer.render(scene, flags=pr.RenderFlags.SEG, seg_node_map=seg)
        ids = color[..., 0].astype(np.int32) + 256 * color[..., 1].astype(np.int32) - 1
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        ids[depth <= 0] = -1
        out = RenderOutput(depth_mm=depth, instance=ids)
        if rgb:
            light = lighting or Lighting()
            scene.ambient_light = np.array(light.color) * light.ambient
            d = np.asarray(light.direction, dtype=np.float64)
            d = d / (np.linalg.norm(d) + 1e-12)
            # A directional light shines along its node's -z axis; point that axis along -d in OpenGL camera axes.
            z_gl = _CV_TO_GL[:3, :3] @ -d
            pose = np.eye(4)
            pose[:3, :3] = _frame_with_z(z_gl)
            scene.add(pr.DirectionalLight(color=light.color, intensity=light.intensity), pose=pose)
            color, _ = ctx.renderer.render(scene)
            out.rgb = np.ascontiguousarray(color[..., :3])
        return out


def _fix_program_cache(offscreen) -> None:
    """Make pyrender's shader cache hit under OSMesa.

    pyrender keys compiled shader programs by the current GL context object; PyOpenGL's OSMesa context pointers
    compare by identity, so every frame recompiled every shader (about 20 ms a frame). Each of our renderers owns
    exactly one context, so keying by shaders and defines alone is safe.
    """
    cache = offscreen._renderer._program_cache
    programs: dict = {}
    original = cache.get_program

    def get_program(vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        key = (vertex_shader, fragment_shader, geometry_shader, tuple(sorted((defines or {}).items())))
        if key not in programs:
            programs[key] = original(vertex_shader, fragment_shader, geometry_shader, defines)
        return programs[key]

    cache.get_program = get_program


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    z = z / np.linalg.norm(z)
    a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(a, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def _check_K(K) -> np.ndarray:
    Kt = torch.as_tensor(np.asarray(K, dtype=np.float64))
    check_intrinsics(Kt, "K")
    return Kt.numpy()
