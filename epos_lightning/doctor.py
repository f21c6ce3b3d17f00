"""``epos doctor``: a self-check of the set-up, the most common failure of 6D-pose code being the renderer.

It prints the Python, torch and CUDA versions, the CPU's vector instructions and whether it has native bfloat16
(without, ``trainer.precision: bf16-mixed`` trains many times slower on the CPU), the OpenGL platform chosen and
why, renders a test scene and times it, names the GL renderer (so a software rasteriser behind EGL is not mistaken
for the GPU), checks the pixel-centre convention on this machine (a rendered silhouette against the kornia
projection of the same mesh), and ends with a one-line verdict. When rendering cannot work it exits non-zero with
the fix.
"""

from __future__ import annotations

import platform
import sys
import time


def _fix_for(gl_platform: str) -> str:
    if gl_platform == "osmesa":
        return "install OSMesa: sudo apt-get install -y libosmesa6 (or run make, which does it as root)"
    if gl_platform == "egl":
        return ("install the EGL libraries (libegl1, and the NVIDIA EGL vendor library on a GPU machine) or use "
                "PYOPENGL_PLATFORM=osmesa")
    return "set PYOPENGL_PLATFORM=osmesa (CPU) or PYOPENGL_PLATFORM=egl (GPU); other platforms need a display"


def run_doctor() -> int:
    """Print the report; return the exit code (0 when everything works)."""
    import numpy as np
    import torch
    import trimesh

    from epos_lightning.render.gl import choose_gl_platform
    from epos_lightning.utils import cpu_capability, cpu_has_native_bf16

    print(f"python   {platform.python_version()} ({sys.executable})")
    cuda = f"available: {torch.cuda.get_device_name()}" if torch.cuda.is_available() else "not available"
    print(f"torch    {torch.__version__}; CUDA {cuda}")
    bf16 = "native" if cpu_has_native_bf16() else "emulated (keep trainer.precision 32-true for training on the CPU)"
    print(f"cpu      {cpu_capability()}, {torch.get_num_threads()} torch threads; bfloat16 {bf16}")
    gl_platform, why = choose_gl_platform()
    print(f"OpenGL   {gl_platform} ({why})")
    try:
        from epos_lightning.geometry.camera import project_points, transform_points
        from epos_lightning.render.renderer import Instance, Renderer

        mesh = trimesh.creation.box(extents=(80.0, 60.0, 40.0))
        renderer = Renderer([mesh])
        K = np.array([[500.0, 0.0, 159.5], [0.0, 500.0, 119.5], [0.0, 0.0, 1.0]])
        inst = Instance(0, np.eye(3), np.array([0.0, 0.0, 500.0]))
        renderer.render(K, [inst], 320, 240)
        t0 = time.perf_counter()
        out = renderer.render(K, [inst], 320, 240, rgb=True)
        ms = 1e3 * (time.perf_counter() - t0)
    except Exception as e:  # any failure of the GL stack ends here
        print(f"render   FAILED: {type(e).__name__}: {e}")
        print(f"verdict  rendering does not work here. Fix: {_fix_for(gl_platform)}")
        return 1
    print(f"render   320x240 RGB + depth + instance ids in {ms:.1f} ms")
    try:
        gl = renderer.gl_strings()
    except Exception:  # informative only; the render itself worked
        gl = {}
    if gl:
        software = any(w in gl["renderer"].lower() for w in ("llvmpipe", "softpipe", "swrast"))
        print(f"GL       {gl['renderer']} ({gl['vendor']}), OpenGL {gl['version']}"
              + ("; a software rasteriser: no GPU is used" if software else ""))
    # The box is centred on the optical axis, so the silhouette is symmetric about the projection of its centre
    # (kornia): the centroid of the covered pixel centres lands there exactly, while a half-pixel error of the
    # convention moves it by about 0.5 px.
    centre = project_points(transform_points(torch.eye(3, dtype=torch.float64), torch.tensor(inst.t_m2c),
                                             torch.zeros(1, 3, dtype=torch.float64))[None],
                            torch.tensor(K)[None])[0, 0].numpy()
    vv, uu = np.nonzero(out.instance >= 0)
    off = np.array([uu.mean(), vv.mean()]) - centre
    depth = float(out.depth_mm[120, 160])
    ok = bool(np.abs(off).max() < 0.1) and abs(depth - 480.0) < 0.01
    print(f"pixels   silhouette centroid - projected centre: ({off[0]:+.3f}, {off[1]:+.3f}) px (expected 0); "
          f"depth of the front face {depth:.3f} mm (expected 480)")
    renderer.delete()
    if not ok:
        print("verdict  rendering works but the pixel-centre convention does not hold: please report this")
        return 2
    print("verdict  OK: rendering works and follows the OpenCV pixel-centre convention")
    return 0
