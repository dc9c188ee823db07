"""Shared test settings: CPU JAX, the persistent compilation cache, paths to the optional data, the
devkit and TrackEval venvs.

Where each library module is tested (``TEST_INDEX``; tests/test_index.py checks that it names every
module of ``mmot_jax`` and only files that exist). A module with a file of its own name is listed too.
"""

import os
from pathlib import Path

import pytest

os.environ.setdefault("JAX_PLATFORMS", "cpu")

REPO = Path(__file__).resolve().parents[1]

TEST_INDEX: dict[str, tuple[str, ...]] = {
    "mmot_jax.classes": ("test_metrics_nuscenes.py", "test_world.py"),
    "mmot_jax.compile_cache": ("test_compile_cache.py",),
    "mmot_jax.config": ("test_config.py",),
    "mmot_jax.console": ("test_track_cli.py",),
    "mmot_jax.covariance": ("test_covariance.py", "test_track_cli.py"),
    "mmot_jax.covariance_learn": ("test_covariance_learn.py",),
    "mmot_jax.covariance_source": ("test_covariance.py", "test_track_cli.py", "test_covariance_learn.py"),
    "mmot_jax.data.batch": ("test_data_batch.py",),
    "mmot_jax.data.features": ("test_features.py",),
    "mmot_jax.data.kitti": ("test_data_kitti.py",),
    "mmot_jax.data.nuscenes": ("test_data_nuscenes.py",),
    "mmot_jax.data.nuscenes_export": ("test_data_nuscenes.py",),
    "mmot_jax.data.report": ("test_cli_errors.py", "test_faults.py"),
    "mmot_jax.data.synthetic": ("test_world.py",),
    "mmot_jax.data.synthetic_config": ("test_world.py",),
    "mmot_jax.data.synthetic_detector": ("test_world.py",),
    "mmot_jax.data.synthetic_stats": ("test_world.py",),
    "mmot_jax.data.world": ("test_world.py",),
    "mmot_jax.derived_cache": ("test_program_cache.py",),
    "mmot_jax.datasets": ("test_track_cli.py", "test_descriptors_kitti.py", "test_sweep.py"),
    "mmot_jax.distances": ("test_distances.py", "test_properties.py"),
    "mmot_jax.errors": ("test_cli_errors.py", "test_faults.py", "test_evaluate_cli.py"),
    "mmot_jax.experiments_lib.ablation": ("test_ablation.py",),
    "mmot_jax.experiments_lib.ablation_cache": ("test_ablation.py",),
    "mmot_jax.experiments_lib.ablation_figures": ("test_ablation.py", "test_figures.py"),
    "mmot_jax.experiments_lib.ablation_tables": ("test_ablation.py",),
    "mmot_jax.experiments_lib.learned": ("test_nn_experiment.py", "test_nn_train.py"),
    "mmot_jax.experiments_lib.sweep": ("test_sweep.py",),
    "mmot_jax.experiments_lib.sweep_grid": ("test_sweep.py",),
    "mmot_jax.experiments_lib.sweep_report": ("test_sweep.py",),
    "mmot_jax.experiments_lib.track_command": ("test_track_cli.py",),
    "mmot_jax.figures": ("test_figures.py",),
    "mmot_jax.geometry": ("test_geometry.py",),
    "mmot_jax.io": ("test_faults.py",),
    "mmot_jax.kalman": ("test_kalman.py",),
    "mmot_jax.kalman_axes": ("test_kalman_axes.py", "test_tracker.py"),
    "mmot_jax.lanes": ("test_lanes.py",),
    "mmot_jax.lifecycle": ("test_tracker.py", "test_properties.py"),
    "mmot_jax.matching": ("test_matching.py", "test_properties.py"),
    "mmot_jax.experiments_lib.ablation_tune": ("test_ablation_tune.py",),
    "mmot_jax.experiments_lib.sensitivity": ("test_ablation_tune.py",),
    "mmot_jax.metrics.assignment": ("test_metrics_hota.py",),
    "mmot_jax.metrics.hota": ("test_metrics_hota.py", "test_metrics_kitti_hota.py"),
    "mmot_jax.metrics.kitti_hota": ("test_metrics_kitti_hota.py",),
    "mmot_jax.metrics.kitti_rows": ("test_metrics_kitti_rows.py",),
    "mmot_jax.metrics.births": ("test_metrics_births.py",),
    "mmot_jax.metrics.kitti": ("test_metrics_kitti.py",),
    "mmot_jax.metrics.kitti_clear": ("test_metrics_kitti.py",),
    "mmot_jax.metrics.nuscenes": ("test_metrics_nuscenes.py",),
    "mmot_jax.metrics.nuscenes_clear": ("test_metrics_nuscenes.py",),
    "mmot_jax.metrics.nuscenes_parse": ("test_metrics_nuscenes.py",),
    "mmot_jax.metrics.nuscenes_prep": ("test_metrics_nuscenes.py",),
    "mmot_jax.nn.checkpoint": ("test_nn_train.py", "test_faults.py"),
    "mmot_jax.nn.descriptors": ("test_descriptors_kitti.py",),
    "mmot_jax.nn.guard": ("test_nn_train.py", "test_ablation.py"),
    "mmot_jax.nn.inputs": ("test_nn_experiment.py",),
    "mmot_jax.nn.learned_tracker": ("test_nn_learned_tracker.py",),
    "mmot_jax.nn.losses": ("test_nn_losses.py",),
    "mmot_jax.nn.modules": ("test_nn_modules.py",),
    "mmot_jax.nn.pair_lists": ("test_nn_learned_tracker.py", "test_nn_experiment.py"),
    "mmot_jax.nn.pairs": ("test_nn_learned_tracker.py", "test_nn_train.py"),
    "mmot_jax.nn.train": ("test_nn_train.py",),
    "mmot_jax.runner": ("test_track_cli.py", "test_sweep.py", "test_nn_learned_tracker.py"),
    "mmot_jax.program_cache": ("test_program_cache.py",),
    "mmot_jax.pytree": ("test_text_table.py", "test_tracker.py"),
    "mmot_jax.settings": ("test_config.py",),
    "mmot_jax.text_table": ("test_text_table.py", "test_metrics_kitti_rows.py", "test_data_kitti.py"),
    "mmot_jax.tracker": ("test_tracker.py", "test_properties.py"),
    "mmot_jax.tracklet_filter": ("test_ablation_tune.py",),
    "mmot_jax.types": ("test_tracker.py", "test_covariance.py"),
}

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
