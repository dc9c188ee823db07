"""Shared test settings: CPU JAX, paths to the optional data, the devkit and TrackEval venvs."""

import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = Path(__file__).resolve().parents[1]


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


def trackeval_python_path() -> Path:
    return Path(os.environ.get("MMOT_TRACKEVAL_PYTHON", REPO / ".venv-trackeval" / "bin" / "python"))


@pytest.fixture(scope="session")
def trackeval_python() -> Path:
    py = trackeval_python_path()
    if not py.exists():
        if os.environ.get("CI"):
            pytest.fail(f"TrackEval venv not found at {py} (set MMOT_TRACKEVAL_PYTHON)")
        pytest.skip(f"TrackEval venv not found at {py}")
    return py
