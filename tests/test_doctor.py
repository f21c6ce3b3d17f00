"""``epos doctor`` passes on this machine and fails with the fix when PYOPENGL_PLATFORM names no usable platform:
an unknown name, or EGL on a machine without libEGL (simulated by refusing to load it, as dlopen would there)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.render


_WITHOUT_LIBEGL = """
import ctypes
_load = ctypes.CDLL.__init__
def _refuse_egl(self, name, *args, **kwargs):
    if name and "EGL" in str(name):
        raise OSError(f"{name}: cannot open shared object file: No such file or directory")
    _load(self, name, *args, **kwargs)
ctypes.CDLL.__init__ = _refuse_egl
from epos_lightning.cli import main
main(["doctor"])
"""


def _doctor(platform: str, without_libegl: bool = False) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYOPENGL_PLATFORM": platform}
    cmd = ["-c", _WITHOUT_LIBEGL] if without_libegl else ["-m", "epos_lightning.cli", "doctor"]
    return subprocess.run([sys.executable, *cmd], env=env, capture_output=True, text=True, timeout=120)


def test_doctor_passes_here():
    res = _doctor(os.environ.get("PYOPENGL_PLATFORM", "osmesa"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "verdict  OK" in res.stdout and "torch" in res.stdout and "OpenGL   osmesa" in res.stdout
    assert "\nGL       " in res.stdout  # the GL renderer is named
    assert "\ncpu      " in res.stdout and "bfloat16 " in res.stdout


def test_doctor_fails_with_the_fix():
    res = _doctor("wayland")
    assert res.returncode == 1
    assert "PYOPENGL_PLATFORM='wayland' is not a headless platform" in res.stdout
    assert "render   FAILED" in res.stdout and "Fix: set PYOPENGL_PLATFORM=osmesa" in res.stdout


def test_doctor_fails_with_the_fix_when_egl_is_missing():
    res = _doctor("egl", without_libegl=True)
    assert res.returncode == 1, res.stdout + res.stderr
    assert "OpenGL   egl (PYOPENGL_PLATFORM is set)" in res.stdout and "render   FAILED" in res.stdout
    assert "Fix: install the EGL libraries" in res.stdout and "or use PYOPENGL_PLATFORM=osmesa" in res.stdout
