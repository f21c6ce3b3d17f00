"""``epos doctor`` passes on this machine and fails with the fix when PYOPENGL_PLATFORM names no usable platform."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.render


def _doctor(platform: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYOPENGL_PLATFORM": platform}
    return subprocess.run([sys.executable, "-m", "epos_lightning.cli", "doctor"], env=env, capture_output=True,
                          text=True, timeout=120)


def test_doctor_passes_here():
    res = _doctor(os.environ.get("PYOPENGL_PLATFORM", "osmesa"))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "verdict  OK" in res.stdout and "torch" in res.stdout and "OpenGL   osmesa" in res.stdout


def test_doctor_fails_with_the_fix():
    res = _doctor("wayland")
    assert res.returncode == 1
    assert "render   FAILED" in res.stdout and "Fix: set PYOPENGL_PLATFORM=osmesa" in res.stdout
