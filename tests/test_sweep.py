"""Sweeps (mmot_jax.experiments_lib.sweep_grid / sweep_report / sweep, experiments/sweep.py).

- the grid call equals the grid points run one by one (separate tracker calls with the scalar
  params, which equal the config path ``types.tracker_params``): identical decisions (ids, reported,
  matches, scores) and metrics, boxes within float32 rounding, in every layout of the grid call (one
  vmap, vmapped chunks with a remainder, a plain scan; (point, scene) items in 1 or 2 lanes); the
  learned modules too;
- the direct array conversion gives the same metrics as the JSON submission path;
- grid construction, best point, the multirun summary;
- the command end to end (tiny preset) and a 2-value multirun over C_contr with the basic and the
  joblib launchers, collected by ``sweep=summarize``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import covariance as cov_lib
from mmot_jax import datasets, runner
from mmot_jax.config import Settings
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import sweep as sweep_lib
from mmot_jax.experiments_lib import sweep_grid as grid_lib
from mmot_jax.experiments_lib import sweep_report as report_lib
from mmot_jax.metrics import nuscenes as nusc_metrics
from mmot_jax.settings import NoModel, RunSettings, SweepSettings
from mmot_jax.types import tracker_config, tracker_params
from tests.conf_settings import group_node, group_settings

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"
THRESHOLDS = [4.0, 11.0, 16.0]  # three points: a batch XLA vectorises differently from one point
ATOL_M = 1.0e-4


@pytest.fixture(scope="module")
def tiny():
    """Tiny val split, PT-2020 covariances, the Mahalanobis tracker; the grid run in each layout and
    point by point (each compiled once)."""
    data = group_settings("data", "tiny")
    tracker_s = group_settings("tracker", "mahalanobis")
    ds = datasets.load_data(data)
    cov = cov_lib.preset(group_node("covariance", "pt2020"), ds.classes)
    config = tracker_config(tracker_s, len(ds.classes), ds.dets)
    base = tracker_params(cov, tracker_s)
    grid = grid_lib.make_grid({"threshold": THRESHOLDS})
    inputs = runner.baseline_inputs(config)
    points_run = RunSettings(batch_mode="map", grid_layout="points")
    stacked = grid_lib.stack_params(base, grid)
    layouts = {name: grid_lib.run_grid(inputs, stacked, ds.dets, points_run, chunk_size=k)[0]
               for name, k in (("vmapped", None), ("chunked", 2), ("scan", 1))}
    for lanes in (1, 2):
        items_run = RunSettings(grid_layout="items", grid_lanes=lanes)
        layouts[f"items{lanes}"] = grid_lib.run_grid(inputs, stacked, ds.dets, items_run)[0]
    points = [grid_lib.point_params(base, p) for p in grid.points()]
    singles, _ = grid_lib.run_pointwise(inputs, points, ds.dets, points_run)
    gt_file = datasets.gt_path(data)
    prepared = nusc_metrics.prepare_gt(json.loads(gt_file.read_text()))
    return dict(ds=ds, data=data, cov=cov, tracker=tracker_s, base=base, grid=grid, layouts=layouts,
                singles=singles, prepared=prepared, gt_file=gt_file, config=config, run=points_run)


def test_point_params_equal_the_config_path(tiny) -> None:
    for value in THRESHOLDS:
        want = tracker_params(tiny["cov"], dataclasses.replace(tiny["tracker"], threshold=value))
        got = grid_lib.point_params(tiny["base"], {"threshold": value})
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
            assert a.dtype == b.dtype and np.array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("which", ["vmapped", "chunked", "scan", "items1", "items2"])
def test_grid_call_equals_pointwise_outputs(tiny, which: str) -> None:
    for g, single in enumerate(tiny["singles"]):
        check = grid_lib.compare_outputs(grid_lib.take_point(tiny["layouts"][which], g), single, ATOL_M)
        assert check["decisions_identical"], (g, check)
        assert check["equal"], (g, check)
    # the points differ from each other: the sweep is not trivially constant
    assert not np.array_equal(tiny["singles"][0].track_id, tiny["singles"][-1].track_id)


def test_learned_grid_equals_pointwise() -> None:
    """The learned tracker over the grid axis == the learned tracker point by point (random small
    modules and features on synthetic scenes, both switches on; weights passed as traced aux)."""
    from mmot_jax.nn import learned_tracker as lt
    from mmot_jax.nn import modules as mod
    from mmot_jax.nn import train as train_lib
    from mmot_jax.nn.inputs import FeatureInputs
    from mmot_jax.types import Detections, TrackerConfig, TrackerParams

    c, s, t, n = 2, 3, 6, 5
    rng = np.random.default_rng(1)
    cfg = mod.ModelConfig(mode="2d3d", f3d_channels=4, f3d_size=1, f2d_dim=3, g1_hidden=8, conv_channels=6,
                          mlp_hidden=5)
    model = lt.LearnedModel(mod.init_params(jax.random.key(0), cfg), cfg, {})
    config = TrackerConfig(capacity=8, num_classes=c)
    start, vel = rng.uniform(-15, 15, (s, 1, n, 2)), rng.uniform(-1, 1, (s, 1, n, 2))
    box = np.zeros((s, t, n, 7), np.float32)
    box[..., :2] = start + vel * np.arange(t)[None, :, None, None] + rng.normal(0, 0.3, (s, t, n, 2))
    box[..., 4:7] = [4.0, 2.0, 1.5]
    dets = Detections(box=box, vel=np.broadcast_to(vel, (s, t, n, 2)).astype(np.float32),
                      score=rng.uniform(0.2, 1, (s, t, n)).astype(np.float32),
                      label=np.broadcast_to(rng.integers(0, c, (s, 1, n)), (s, t, n)).astype(np.int32),
                      valid=rng.random((s, t, n)) < 0.85, frame_valid=np.ones((s, t), bool))
    latents = {"f3d": rng.normal(size=(s, t, n, 4, 1, 1)).astype(np.float32),
               "f2d": rng.normal(size=(s, t, n, 3)).astype(np.float32)}
    eye = lambda d, v: jnp.asarray(np.broadcast_to(np.eye(d) * v, (c, d, d)), jnp.float32)  # noqa: E731
    base = TrackerParams(P0=eye(11, 1.0), Q=eye(11, 0.1), R=eye(9, 0.1), obs_mask=jnp.ones(9, jnp.float32),
                         threshold=jnp.float32(11), centre_gate=jnp.ones(c, jnp.float32),
                         max_age=jnp.int32(2), min_hits=jnp.int32(1), min_score=jnp.float32(0))
    grid = grid_lib.make_grid({"threshold": [2.0, 8.0, 20.0]})
    feats = FeatureInputs(latents=latents, feature_fn=train_lib.RawFeatures(), feature_params=None,
                          f3d_shape=(4, 1, 1), f2d_dim=3, description="random latents")
    inputs = runner.learned_inputs(model, feats, config)
    run = RunSettings()
    singles, _ = grid_lib.run_pointwise(inputs, [grid_lib.point_params(base, p) for p in grid.points()],
                                        dets, run)
    stacked = grid_lib.stack_params(base, grid)
    chunked, _ = grid_lib.run_grid(inputs, stacked, dets, dataclasses.replace(run, grid_layout="points"),
                                   chunk_size=2)
    items, _ = grid_lib.run_grid(inputs, stacked, dets, dataclasses.replace(run, grid_layout="items",
                                                                             grid_lanes=2))
    for out in (chunked, items):
        for g, single in enumerate(singles):
            check = grid_lib.compare_outputs(grid_lib.take_point(out, g), single, ATOL_M)
            assert check["equal"], (g, check)
    assert not np.array_equal(singles[0].track_id, singles[-1].track_id)


def test_learned_sweep_applies_the_data_guard(tiny, monkeypatch, caplog) -> None:
    """A checkpoint trained from fewer positives than train.min_positive_* sweeps with the baseline
    rule (as experiments/track.py and the ablation rows): baseline inputs, the guard in the info."""
    import logging

    from mmot_jax.nn import learned_tracker as lt
    from mmot_jax.nn import modules as mod
    from mmot_jax.nn import train as train_lib

    m_cfg = mod.ModelConfig(mode="3d", f3d_channels=4, f2d_dim=6, g1_hidden=8, conv_channels=4, mlp_hidden=4)
    meta = {"model": dataclasses.asdict(m_cfg), "train": dataclasses.asdict(train_lib.TrainConfig()),
            "data_stats": {"pairs_pos": 364, "init_pos": 17}}  # both below the defaults 600 / 30
    model = lt.LearnedModel(mod.init_params(jax.random.key(0), m_cfg), m_cfg, meta)
    monkeypatch.setattr(lt, "load_for_tracking", lambda path: model)
    s = Settings(model=NoModel(checkpoint="ckpt", use_dc=True, use_ti=True), run=tiny["run"],
                 data=tiny["data"], sweep=SweepSettings(learned=True))
    with caplog.at_level(logging.WARNING, logger="mmot_jax.nn.guard"):
        inputs, info = sweep_lib._learned_inputs(s, tiny["ds"], Path("unused"), tiny["config"])
    assert info["data_guard"]["used"] == {"use_dc": False, "use_ti": False}
    # the baseline's inputs: no traced extras, no learned chunk bound
    assert inputs.max_chunk is None and inputs.scene_aux is None and inputs.shared_aux is None
    assert [r.getMessage() for r in caplog.records] == [info["data_guard"]["warning"]]
    # the baseline inputs track exactly as the baseline sweep function
    stacked = grid_lib.stack_params(tiny["base"], tiny["grid"])
    got, _ = grid_lib.run_grid(inputs, stacked, tiny["ds"].dets, tiny["run"], chunk_size=None)
    np.testing.assert_array_equal(np.asarray(got.track_id), np.asarray(tiny["layouts"]["vmapped"].track_id))


def test_grid_metrics_equal_pointwise_metrics(tiny) -> None:
    ds, prepared, n = tiny["ds"], tiny["prepared"], tiny["grid"].size
    chunked = tiny["layouts"]["chunked"]
    grid_rec, _ = report_lib.evaluate_grid(lambda g: grid_lib.take_point(chunked, g), n, ds.metas, prepared,
                                           ds.classes)
    point_rec, _ = report_lib.evaluate_grid(lambda g: tiny["singles"][g], n, ds.metas, prepared, ds.classes)
    assert json.dumps(grid_rec) == json.dumps(point_rec)
    amota = [r["overall"]["amota"] for r in grid_rec]
    assert all(np.isfinite(amota)) and len(set(amota)) > 1


def test_arrays_equal_the_json_submission_path(tiny, tmp_path: Path) -> None:
    """prediction_arrays + evaluate_arrays == write_submission + evaluate (the devkit-equal path)."""
    from mmot_jax.data import nuscenes

    ds, prepared, out = tiny["ds"], tiny["prepared"], tiny["singles"][1]
    nuscenes.write_submission(tmp_path / "results.json", out, ds.metas, ds.extra.get("meta"))
    want = nusc_metrics.evaluate(json.loads((tmp_path / "results.json").read_text()), prepared)
    arr = report_lib.prediction_arrays(out, ds.metas, prepared)
    got = nusc_metrics.evaluate_arrays(prepared, arr["scene"], arr["frame"], arr["xy"], arr["cls"],
                                       arr["track_id"], arr["score"])
    assert json.dumps(got.to_json()) == json.dumps(want.to_json())
    assert len(arr["scene"]) == int(np.asarray(out.reported).sum())


# ---------------------------------------------------------------------------------------------
# Grid, best point, summary (no tracker)


def test_make_grid_and_stack() -> None:
    grid = grid_lib.make_grid({"threshold": {"start": 2.0, "stop": 8.0, "num": 4}, "max_age": [1, 3]})
    assert grid.shape == (4, 2) and grid.size == 8
    assert grid.points()[1] == {"threshold": 2.0, "max_age": 3}
    from mmot_jax.types import TrackerParams

    c = 7
    base = TrackerParams(P0=np.zeros((c, 11, 11), np.float32), Q=np.zeros((c, 11, 11), np.float32),
                         R=np.zeros((c, 9, 9), np.float32), obs_mask=np.ones(9, np.float32),
                         threshold=np.float32(11), centre_gate=np.arange(c, dtype=np.float32),
                         max_age=np.int32(2), min_hits=np.int32(3), min_score=np.float32(0))
    stacked = grid_lib.stack_params(base, grid)
    assert stacked.P0.shape == (8, c, 11, 11) and stacked.max_age.dtype == np.int32
    assert np.asarray(stacked.threshold).tolist() == [2.0, 2.0, 4.0, 4.0, 6.0, 6.0, 8.0, 8.0]
    scaled = grid_lib.point_params(base, {"centre_gate_scale": 2.0, "min_score": 0.25})
    assert np.allclose(scaled.centre_gate, 2 * np.arange(c)) and float(scaled.min_score) == 0.25


@pytest.mark.parametrize("axes", [{"thresh": [1.0]}, {"threshold": []}, {"max_age": [1.5]},
                                  {"threshold": {"start": 1, "num": 3}}, {}])
def test_bad_grid_is_an_input_error(axes) -> None:
    with pytest.raises(InputError):
        grid_lib.make_grid(axes)


def test_bad_layout_sizes_are_input_errors() -> None:
    # the settings validate the layout sizes on construction (to_settings: at the entry point)
    with pytest.raises(InputError, match="chunk_size"):
        SweepSettings(chunk_size=0)
    with pytest.raises(InputError, match="grid_lanes"):
        RunSettings(grid_layout="items", grid_lanes=0)


def _record(amota: float, car: float) -> dict:
    overall = {m: 0.0 for m in report_lib.POINT_METRICS} | {"amota": amota}
    return {"overall": overall, "per_class": {"car": {"amota": car}}}


def test_best_points_overall_and_per_class() -> None:
    points = [{"threshold": t} for t in (1.0, 2.0, 3.0)]
    records = [_record(0.1, 0.9), _record(float("nan"), 0.2), _record(0.5, 0.3)]
    best = report_lib.best_points(points, records, ["car"])
    assert best["overall"]["point"] == {"threshold": 3.0} and best["overall"]["index"] == 2
    assert best["per_class"]["car"]["point"] == {"threshold": 1.0}


def test_summarize_multirun(tmp_path: Path) -> None:
    for job, c in enumerate([6.0, 3.0]):
        rep = {"job": {"overrides": {"train.c_contr": c}},
               "grid": {"names": ["threshold"], "values": [[5.0, 9.0]]},
               "points": [_record(c / 10, 0.0), _record(c / 10 + 0.05, 0.0)]}
        (tmp_path / str(job)).mkdir()
        (tmp_path / str(job) / "sweep.json").write_text(json.dumps(rep))
    reports = report_lib.load_job_reports(tmp_path, "sweep.json")
    summary = report_lib.summarize_multirun(reports, "train.c_contr")
    assert summary["row_values"] == [3.0, 6.0] and summary["col_values"] == [5.0, 9.0]
    assert np.allclose(summary["grid"], [[0.3, 0.35], [0.6, 0.65]])
    assert summary["best"] == {"train.c_contr": 6.0, "threshold": 9.0, "amota": 0.65}
    files = {"json": "s.json", "markdown": "s.md", "csv": "s.csv", "figure": "s.png"}
    written = report_lib.write_summary(tmp_path / "out", summary, files, 3)
    assert all(Path(p).is_file() for p in written.values())
    with pytest.raises(InputError):
        report_lib.summarize_multirun(reports, "train.c_pos")


# ---------------------------------------------------------------------------------------------
# The command (subprocesses: Hydra owns the process)


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / "sweep.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc


# small learned modules and a short schedule: the mechanism, not the paper's training
LEARNED_TINY = ["data=tiny", "model.g1_hidden=16", "model.conv_channels=8", "model.mlp_hidden=16",
                "train.stage1_epochs=1", "train.stage2_epochs=1", "train.progress=false",
                "sweep.axes.threshold=[6.0,11.0]"]


@pytest.mark.slow
def test_threshold_command_tiny(tmp_path: Path) -> None:
    _run(["data=tiny", "covariance=pt2020", "sweep.axes.threshold.num=3", f"hydra.run.dir={tmp_path}"], REPO)
    report = json.loads((tmp_path / "sweep.json").read_text())
    assert report["grid"]["size"] == 3 and report["equal_to_pointwise"]["equal"]
    assert report["best"]["overall"]["amota"] == max(p["overall"]["amota"] for p in report["points"])
    for name in ("sweep.md", "sweep.csv", "sweep.png"):
        assert (tmp_path / name).is_file()


@pytest.mark.slow
@pytest.mark.parametrize("launcher", ["basic", "joblib"])
def test_margins_multirun_two_values(tmp_path: Path, launcher: str) -> None:
    """A 2-value multirun over C_contr (each job retrains G3 and sweeps T), then the summary heatmap."""
    sweep_dir = tmp_path / "multirun"
    _run(["-m", "sweep=margins", f"hydra/launcher={launcher}", "train.c_contr=3.0,6.0", *LEARNED_TINY,
          f"hydra.sweep.dir={sweep_dir}"], REPO)
    jobs = sorted(p.parent.name for p in sweep_dir.glob("*/sweep.json"))
    assert jobs == ["0", "1"]
    reports = [json.loads((sweep_dir / j / "sweep.json").read_text()) for j in jobs]
    margins = {r["train"]["margins"]["c_contr"] for r in reports}
    assert margins == {3.0, 6.0}
    out = tmp_path / "summary"
    _run(["sweep=summarize", f"sweep.dir={sweep_dir}", f"hydra.run.dir={out}"], REPO)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["row_values"] == [3.0, 6.0] and summary["col_values"] == [6.0, 11.0]
    assert np.isfinite(np.asarray(summary["grid"], float)).all()
    assert (out / "summary_heatmap.png").is_file() and (out / "summary.md").is_file()
