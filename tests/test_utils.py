"""Atomic writes: the result has the permissions of a file or folder made the ordinary way (not the private mode
of the temporary one), a failing writer leaves nothing, and atomic_dir refuses a folder that is not its own."""

import os

import pytest

from epos_lightning.utils import atomic_dir, cpu_capability, cpu_has_native_bf16, write_text_atomic


def _mode(path) -> int:
    return os.stat(path).st_mode & 0o777


def test_atomic_file_and_folder_have_ordinary_permissions(tmp_path):
    (tmp_path / "plain.txt").write_text("x")
    (tmp_path / "plain").mkdir()
    write_text_atomic(tmp_path / "atomic.txt", "x")
    with atomic_dir(tmp_path / "atomic") as tmp:
        (tmp / "inside.txt").write_text("x")
    assert _mode(tmp_path / "atomic.txt") == _mode(tmp_path / "plain.txt")
    assert _mode(tmp_path / "atomic") == _mode(tmp_path / "plain")
    assert (tmp_path / "atomic" / "inside.txt").read_text() == "x"


def test_atomic_dir_keeps_the_old_folder_on_failure_and_refuses_foreign_ones(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "v1.txt").write_text("1")
    with pytest.raises(RuntimeError):
        with atomic_dir(out, replaceable=lambda p: True) as tmp:
            (tmp / "v2.txt").write_text("2")
            raise RuntimeError("writer failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and (out / "v1.txt").is_file()
    with atomic_dir(out, replaceable=lambda p: (p / "v1.txt").is_file()) as tmp:
        (tmp / "v2.txt").write_text("2")
    assert [p.name for p in out.iterdir()] == ["v2.txt"]
    with pytest.raises(FileExistsError, match="not an empty folder"):
        with atomic_dir(out):
            pass


@pytest.mark.skipif(not os.path.isfile("/proc/cpuinfo"), reason="needs Linux's /proc/cpuinfo")
def test_native_bf16_agrees_with_the_cpu_flags():
    """oneDNN's report against the kernel's: native bfloat16 is the AVX512-BF16 or the AMX-BF16 flag."""
    with open("/proc/cpuinfo") as f:
        flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    assert cpu_has_native_bf16() == bool({"avx512_bf16", "amx_bf16"} & set(flags))
    assert cpu_capability() != "unknown CPU capability"
