"""Smoke tests of the benchmark harness (benchmarks/): tiny sizes, so the benchmarks never rot.

Not timed tests: they check that every piece runs, that the record contract holds (name, a rate,
compile_s, reference, ratio) and that the side-by-side trackers agree with the JAX tracker.
"""

from __future__ import annotations

import importlib
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCH))

common = importlib.import_module("common")
workloads = importlib.import_module("workloads")
numpy_vectorised = importlib.import_module("numpy_vectorised")
per_track = importlib.import_module("per_track_reference")
run = importlib.import_module("run")


def _tiny(scenes=2, frames=6, n=16, seed=0):
    return workloads.synthetic_nuscenes(scenes, frames, capacity=n, seed=seed)


def test_workload_shapes_and_determinism():
    dets, info = _tiny()
    assert dets.box.shape == (2, 6, 16, 7) and dets.valid.shape == (2, 6, 16)
    assert info["dets_per_frame_mean"] > 0 and info["dropped_rows"] >= 0
    again, _ = _tiny()
    np.testing.assert_array_equal(dets.box, again.box)
    params = workloads.nuscenes_params()
    assert params.P0.shape == (7, 11, 11) and params.R.shape == (7, 9, 9)
    assert float(params.threshold) == 11.0


@pytest.mark.parametrize("distance", ["mahalanobis", "centre"])
def test_numpy_vectorised_equals_per_track_oracle(distance):
    # Dense frames, small capacity: exercises matching, deletion, birth overflow and slot reuse.
    dets, _ = workloads.synthetic_nuscenes(2, 8, capacity=24, density=0.25, seed=3)
    params = workloads.nuscenes_params()
    cfg = workloads.config_for(16, distance=distance)
    ours = numpy_vectorised.track_batch(params, dets, cfg)
    ref = per_track.track_batch(params, dets, cfg, form="oracle")
    agree = per_track.agreement(ours, ref, dets.frame_valid, box_atol=1e-6)
    assert agree["exact"], agree
    assert agree["box"] == 1.0, agree
    np.testing.assert_array_equal(ours.overflow, ref.overflow)


def test_per_track_form_inverts_s_once_per_track_and_frame(monkeypatch):
    # The timed per-track reference must equal the oracle, with one inverse of S per track per frame
    # in the association (the oracle solves S for every detection-track pair).
    dets, _ = workloads.synthetic_nuscenes(2, 8, capacity=24, density=0.25, seed=3)
    params = workloads.nuscenes_params()
    cfg = workloads.config_for(16)
    oracle = per_track.track_batch(params, dets, cfg, form="oracle")
    calls = {"inv": 0, "solve": 0}
    inv, solve = np.linalg.inv, np.linalg.solve
    monkeypatch.setattr(np.linalg, "inv", lambda a: (calls.__setitem__("inv", calls["inv"] + 1), inv(a))[1])
    monkeypatch.setattr(np.linalg, "solve",
                        lambda a, b: (calls.__setitem__("solve", calls["solve"] + 1), solve(a, b))[1])
    timed = per_track.track_batch(params, dets, cfg)
    monkeypatch.undo()
    agree = per_track.agreement(timed, oracle, dets.frame_valid, box_atol=1e-9)
    assert agree["exact"] and agree["box"] == 1.0, agree
    assert calls["solve"] == 0
    # inverses: at most one per (predicted track, frame) for the distances, plus one per Kalman update
    fv = dets.frame_valid
    prev_live = (oracle.track_id[:, :-1] != -1) & fv[:, 1:, None]
    updates = int(((oracle.det_index != -1) & (oracle.track_id != -1)).sum())  # births included: bound
    assert 0 < calls["inv"] <= int(prev_live.sum()) + updates


def test_records_and_results_md(tmp_path, capsys):
    rec = common.record("grp/a", 123.4, 0.5, reference="x", ratio=2.0, S=1)
    assert list(rec)[:5] == list(common.REQUIRED_KEYS)
    common.emit(rec)
    line = capsys.readouterr().out.strip()
    assert common.parse_json_lines(line) == [json.loads(line)]
    other = common.record("grp2/b", 1.0, None, rate_key="grid_scenes_per_s")
    assert other["frames_per_s"] is None and other["grid_scenes_per_s"] == 1.0
    path = tmp_path / "RESULTS.md"
    common.append_results([rec, other], {"cpu": "test cpu", "jax": "0"}, "smoke", path)
    common.append_results([rec], {"cpu": "test cpu"}, "smoke again", path)
    text = path.read_text()
    sections = [line for line in text.splitlines() if line.startswith("## ")]
    assert len(sections) == 2 and "### grp" in text and "### grp2" in text and "test cpu" in text


def test_machine_description_has_the_fields():
    mach = common.machine_description()
    for key in ("cpu", "cores_usable", "ram_gib", "jax", "jaxlib", "numpy", "XLA_FLAGS"):
        assert key in mach


def test_smoke_run_tracker_side_by_side(tmp_path):
    # In-process (no subprocess start-up): the JAX tracker vs NumPy vs the per-track oracle, asserted equal.
    out = run.main(["--smoke", "--inprocess", "--only", "tracker_3d", "--record",
                    "--results", str(tmp_path / "R.md")])
    names = [r["name"] for r in out]
    assert "tracker_3d/jax_f32" in names, out
    for rec in out:
        assert not rec["name"].endswith("/error"), rec
        if rec["name"] != "tracker_3d/class_blocks":  # an analysis row (sizes, no timing)
            assert rec["frames_per_s"] > 0 and rec["ratio"] > 0
    assert "tracker_3d/class_blocks" in names
    assert "tracker_3d" in (tmp_path / "R.md").read_text()


def test_class_blocks_sizes_by_hand():
    # frame 0: class 0 x2, class 1 x1; frame 1: class 0 x1, class 1 x3; max_age 1. Per class the bound
    # is 2 and 3 live tracks, each rounded up to one 32-slot word; jointly 4 -> 32.
    from mmot_jax.types import Detections

    label = np.array([[[0, 0, 1, 0], [0, 1, 1, 1]]], np.int32)
    valid = np.array([[[True, True, True, False], [True] * 4]])
    z = np.zeros(label.shape, np.float32)
    dets = Detections(box=np.zeros(label.shape + (7,), np.float32),
                      vel=np.zeros(label.shape + (2,), np.float32), score=z + 1, label=label,
                      valid=valid, frame_valid=np.ones((1, 2), bool))
    params = types.SimpleNamespace(min_score=np.float32(0.0), max_age=np.int32(1))
    rec = run._class_blocks(dets, params, m=32)
    assert rec["class_N"] == [2, 3] and rec["class_M"] == [32, 32] and rec["joint_capacity"] == 32
    assert rec["pairwise_work_vs_joint"] == (2 * 32 + 3 * 32) / (4 * 32)
    assert rec["per_track_work_vs_joint"] == 2.0


def test_subprocess_records_report_timeouts_and_errors():
    recs = run._subprocess_records("t", [sys.executable, "-c", "import time; print('{\"name\": \"x\"}'); "
                                         "import sys; sys.stdout.flush(); time.sleep(30)"], 3, {})
    assert [r["name"] for r in recs] == ["x", "t/timeout"]
    recs = run._subprocess_records("t", [sys.executable, "-c", "raise SystemExit(3)"], 30, {})
    assert recs[-1]["name"] == "t/error" and recs[-1]["status"] == "exit 3"


def test_learned_flops_formula_counts_paper_sizes():
    from mmot_jax.nn.modules import ModelConfig

    flops = run.learned_flops_per_frame(ModelConfig(), n=128, m=256)
    # The pairwise MLPs of G2 and G3 dominate at N = 128, M = 256 (> 4 GFLOP per frame).
    assert flops["pairwise"] > 4e9 and flops["total"] > flops["pairwise"]



def test_learned_flops_of_the_tracking_form_by_hand():
    from mmot_jax.nn.modules import ModelConfig

    flops = run.learned_flops_listed(ModelConfig(), n=128, pairs=1000)
    # per detection: G1 hidden 1030 x 1536, then [1536 + 512*9] x (5 x 256), G4's MLP 256 x 128 (+ bias)
    per_det = 1030 * 1536 + (1536 + 512 * 9) * 5 * 256 + 256 * 128 + 128
    assert flops["per_detection"] == 2 * 128 * per_det
    assert flops["pairwise"] == 2 * 1000 * 2 * (256 * 128 + 128)
