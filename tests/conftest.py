"""Shared pytest fixtures and options: ``--runslow`` for slow tests, a ``device`` fixture (CPU, plus CUDA when
present), headless OpenGL platform chosen before anything imports pyrender."""

from __future__ import annotations

import os

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import pytest
import torch


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run tests marked slow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


def _devices() -> list[str]:
    return ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.fixture(params=_devices())
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


@pytest.fixture(scope="session")
def lmo_dev():
    """The LM-O development subset (``../shared/datasets/lmo_dev`` beside the checkout, or ``$EPOS_LMO_DEV``)."""
    from pathlib import Path

    path = Path(os.environ.get("EPOS_LMO_DEV", Path(__file__).resolve().parents[2] / "shared/datasets/lmo_dev"))
    if not (path / "models").is_dir():
        pytest.skip(f"LM-O development subset not found at {path}")
    return path


@pytest.fixture(scope="session")
def load_script():
    """Import a file of ``scripts/`` as a module: ``load_script("demo")``."""
    import importlib.util
    from pathlib import Path

    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(f"{name}_script", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load
