"""Headless OpenGL platform selection for pyrender, done in one place before pyrender is imported.

PyOpenGL binds its platform at import time, so ``PYOPENGL_PLATFORM`` must be set before the first ``import
pyrender``: an explicit setting wins; otherwise EGL when an NVIDIA GPU is visible, else OSMesa (software, CPU).
"""

from __future__ import annotations

import os
import sys

_VALID = ("osmesa", "egl")


def choose_gl_platform() -> tuple[str, str]:
    """The platform to use and why: (platform, reason)."""
    env = os.environ.get("PYOPENGL_PLATFORM")
    if env:
        return env, "PYOPENGL_PLATFORM is set"
    if os.path.exists("/dev/nvidia0") or os.environ.get("NVIDIA_VISIBLE_DEVICES") not in (None, "", "void"):
        return "egl", "an NVIDIA GPU is visible"
    return "osmesa", "no GPU visible: software rendering"


def import_pyrender():
    """Import pyrender after fixing ``PYOPENGL_PLATFORM``; raises a RuntimeError with the fix when it fails."""
    if "pyrender" not in sys.modules:
        platform, _ = choose_gl_platform()
        if platform not in _VALID:
            raise RuntimeError(f"PYOPENGL_PLATFORM={platform!r} is not a headless platform; use 'osmesa' (CPU, "
                               f"needs the libosmesa6 package) or 'egl' (GPU)")
        os.environ["PYOPENGL_PLATFORM"] = platform
    try:
        import pyrender
    except Exception as e:  # missing libOSMesa / libEGL surface as ImportError or AttributeError
        raise RuntimeError(_fix_message(e)) from e
    return pyrender


def _fix_message(e: Exception) -> str:
    platform = os.environ.get("PYOPENGL_PLATFORM", "?")
    hint = ("install OSMesa: sudo apt-get install -y libosmesa6" if platform == "osmesa"
            else "install the EGL driver (libegl1 and the NVIDIA EGL vendor library) or use PYOPENGL_PLATFORM=osmesa")
    return f"headless OpenGL ({platform}) is not available: {type(e).__name__}: {e}. Fix: {hint}"
