"""Shared test settings: CPU JAX, the persistent compilation cache, paths to the optional data and the
devkit venv."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = Path(__file__).resolve().parents[1]

# The test process and every command a test spawns (through MMOT_JAX_CACHE, which wins over a test's
# own MMOT_CACHE) load the programs an earlier run compiled; MMOT_JAX_CACHE=off times a cold run.
os.environ.setdefault("MMOT_JAX_CACHE", str(Path(os.environ.get("MMOT_CACHE", REPO / ".cache")) / "jax"))

from mmot_jax import compile_cache  # noqa: E402  (after JAX_PLATFORMS is set)

compile_cache.enable()


def kitti_root() -> Path:
    return Path(os.environ.get("MMOT_KITTI_ROOT", REPO.parent / "shared" / "data" / "kitti"))


def nusc_python() -> Path:
    return Path(os.environ.get("MMOT_NUSC_PYTHON", REPO / ".venv-nusc" / "bin" / "python"))


@pytest.fixture(scope="session")
def kitti_dir() -> Path:
    root = kitti_root()
    if not (root / "labels").is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"KITTI data not found at {root} (set MMOT_KITTI_ROOT)")
        pytest.skip(f"KITTI data not found at {root}")
    return root


@pytest.fixture(scope="session")
def devkit_python() -> Path:
    py = nusc_python()
    if not py.exists():
        if os.environ.get("CI"):
            pytest.fail(f"nuscenes-devkit venv not found at {py} (set MMOT_NUSC_PYTHON)")
        pytest.skip(f"nuscenes-devkit venv not found at {py}")
    return py
