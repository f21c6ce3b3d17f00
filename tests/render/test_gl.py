"""The headless GL platform choice and its error messages."""

import subprocess
import sys

from epos_lightning.render import gl


def test_an_explicit_platform_wins(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    assert gl.choose_gl_platform() == ("egl", "PYOPENGL_PLATFORM is set")


def test_egl_when_an_nvidia_gpu_is_visible_else_osmesa(monkeypatch):
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    monkeypatch.setattr(gl.os.path, "exists", lambda p: False)
    for visible, platform in ((None, "osmesa"), ("void", "osmesa"), ("", "osmesa"), ("0", "egl"), ("all", "egl")):
        if visible is None:
            monkeypatch.delenv("NVIDIA_VISIBLE_DEVICES", raising=False)
        else:
            monkeypatch.setenv("NVIDIA_VISIBLE_DEVICES", visible)
        assert gl.choose_gl_platform()[0] == platform, visible
    monkeypatch.delenv("NVIDIA_VISIBLE_DEVICES", raising=False)
    monkeypatch.setattr(gl.os.path, "exists", lambda p: p == "/dev/nvidia0")
    assert gl.choose_gl_platform()[0] == "egl"


def test_a_platform_that_is_not_headless_is_refused_before_pyrender_is_imported():
    code = ("import os; os.environ['PYOPENGL_PLATFORM'] = 'glx'\n"
            "from epos_lightning.render.gl import import_pyrender\n"
            "try:\n    import_pyrender()\nexcept RuntimeError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert "PYOPENGL_PLATFORM='glx' is not a headless platform" in out.stdout


def test_the_fix_message_names_the_package_to_install(monkeypatch):
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")
    assert "libosmesa6" in gl._fix_message(ImportError("libOSMesa.so.8"))
    monkeypatch.setenv("PYOPENGL_PLATFORM", "egl")
    msg = gl._fix_message(AttributeError("no EGL"))
    assert "libegl1" in msg and "AttributeError: no EGL" in msg
