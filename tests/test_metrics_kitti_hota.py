"""KITTI HOTA / CLEAR / Identity (mmot_jax.metrics.kitti_hota) cross-checked against TrackEval 1.3.0.

TrackEval runs unmodified in its own venv (MMOT_TRACKEVAL_PYTHON, default .venv-trackeval/bin/python)
through tests/trackeval_scripts/kitti2d_reference.py, every case in ONE subprocess call:

* the project tracker's KITTI val outputs for Car and Pedestrian (made here with
  ``experiments/track.py``; KITTI-derived files are never committed), 2D protocol, files to metrics;
* randomised KITTI-format sequences (id swaps, fragments, duplicates, false positives inside
  DontCare regions, small boxes, distractor classes, occluded / truncated GT, negative ids, empty
  and missing sequences), both classes;
* the metric layer alone on a generic similarity: random sparse similarities, and the 3D variant's
  preprocessed KITTI val detections (3D IoU) fed to TrackEval's metric classes.
Every figure TrackEval reports must be equal within 1e-6.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from mmot_jax.errors import InputError
from mmot_jax.metrics import hota, kitti_hota

REPO = Path(__file__).resolve().parents[1]
REFERENCE_SCRIPT = REPO / "tests" / "trackeval_scripts" / "kitti2d_reference.py"
TOLERANCE = 1e-6
CATEGORIES = ("Car", "Pedestrian")
NUM_RANDOM = 8
TRACK_TIMEOUT_S = 600
IMAGE_W, IMAGE_H = 1242.0, 375.0


# --- KITTI-format writers and the random world ---------------------------------------------------


def _row(frame, tid, typ, trunc, occl, box, score=None):
    x1, y1, x2, y2 = box
    cells = [str(frame), str(tid), typ, str(trunc), str(occl), "-1.000000",
             *(f"{v:.6f}" for v in (x1, y1, x2, y2)), "1.5", "1.6", "3.9", "1.0", "1.6", "20.0", "0.1"]
    if score is not None:
        cells.append(f"{score:.4f}")
    return " ".join(cells)


def random_world(seed: int, folder: Path) -> list[list]:
    """Write labels/<seq>.txt and results/<seq>.txt of a random case; returns the seqmap."""
    rng = np.random.default_rng(seed)
    (folder / "labels").mkdir(parents=True)
    (folder / "results").mkdir()
    seqmap = []
    num_seqs = int(rng.integers(1, 5))
    for s in range(num_seqs):
        seq = f"{s:04d}"
        frames = int(rng.integers(4, 60))
        seqmap.append([seq, frames])
        labels, results = [], []
        kind = rng.choice(["normal", "normal", "normal", "no_tracker_file", "empty_tracker", "no_gt"])
        num_obj = 0 if kind == "no_gt" else int(rng.integers(3, 25))
        crowd = rng.uniform(0, IMAGE_W - 200, 2)  # objects start near here: overlapping boxes
        next_tid = 100
        for obj in range(num_obj):
            typ = rng.choice(["Car", "Car", "Van", "Pedestrian", "Pedestrian", "Person", "Cyclist", "Truck"])
            start = int(rng.integers(0, frames // 2 + 1))
            stop = int(rng.integers(start + 1, frames + 1))
            h = rng.uniform(12, 160) if typ not in ("Pedestrian", "Person") else rng.uniform(15, 120)
            w = h * (rng.uniform(1.2, 2.5) if typ in ("Car", "Van", "Truck") else rng.uniform(0.3, 0.6))
            if rng.random() < 0.4:
                x, y = crowd[0] + rng.normal(0, 0.3 * w), crowd[1] % (IMAGE_H - h) + rng.normal(0, 0.2 * h)
            else:
                x, y = rng.uniform(0, IMAGE_W - w), rng.uniform(0, IMAGE_H - h)
            vx, vy = rng.normal(0, 4), rng.normal(0, 1)
            trk_type = {"Car": "Car", "Van": "Car", "Truck": "Car", "Pedestrian": "Pedestrian",
                        "Person": "Pedestrian", "Cyclist": "Cyclist"}[typ]
            if rng.random() < 0.2:
                trk_type = trk_type.lower() if rng.random() < 0.5 else "Van"
            tid = next_tid
            next_tid += 1
            p_detect = rng.uniform(0.6, 1.0)
            noise = rng.uniform(0.005, 0.08)
            for f in range(start, stop):
                box = np.array([x + vx * (f - start), y + vy * (f - start), 0, 0])
                box[2:] = box[:2] + [w, h]
                occl = int(rng.choice([0, 1, 2, 3])) if rng.random() < 0.2 else 0
                trunc = int(rng.choice([1, 2])) if rng.random() < 0.1 else 0
                labels.append(_row(f, obj, typ, trunc, occl, box))
                if rng.random() < 0.04:  # id switch to a fresh id
                    tid = next_tid
                    next_tid += 1
                if rng.random() < p_detect:
                    det = box + rng.normal(0, noise * h, 4)
                    out_id = -1 if rng.random() < 0.02 else tid
                    results.append((f, out_id, trk_type, det))
                    if rng.random() < 0.05:  # a duplicate box on the same object
                        results.append((f, next_tid, trk_type, box + rng.normal(0, noise * h, 4)))
                        next_tid += 1
        # DontCare regions and false positives, some inside them, some small.
        for f in range(frames):
            for _ in range(int(rng.integers(0, 3))):
                x, y = rng.uniform(0, IMAGE_W - 80), rng.uniform(0, IMAGE_H - 60)
                dc = np.array([x, y, x + rng.uniform(20, 200), y + rng.uniform(20, 100)])
                labels.append(_row(f, -1, "DontCare", -1, -1, dc))
                if rng.random() < 0.5:  # a false positive partly (often mostly) inside the region
                    size = dc[2:] - dc[:2]
                    corner = dc[:2] + rng.uniform(-0.4, 0.6, 2) * size
                    fp = np.concatenate([corner, corner + rng.uniform(0.3, 1.0, 2) * size])
                    results.append((f, next_tid, rng.choice(["Car", "Pedestrian"]), fp))
                    next_tid += 1
            for _ in range(int(rng.integers(0, 3))):
                x, y = rng.uniform(0, IMAGE_W - 50), rng.uniform(0, IMAGE_H - 50)
                hh = rng.uniform(5, 60)
                results.append((f, next_tid, rng.choice(["Car", "Pedestrian"]),
                                np.array([x, y, x + rng.uniform(5, 80), y + hh])))
                next_tid += 1
        # Id swaps: exchange the ids of two tracks from a random frame on.
        tracked = sorted({r[1] for r in results if r[1] >= 0})
        if len(tracked) >= 2 and rng.random() < 0.7:
            a, b = rng.choice(tracked, 2, replace=False)
            at = int(rng.integers(0, frames))
            swap = {a: b, b: a}
            results = [(f, swap.get(t, t) if f >= at else t, ty, bx) for f, t, ty, bx in results]
        # One id per frame (TrackEval refuses a repeated id): drop the later duplicates.
        seen, unique = set(), []
        for r in results:
            if r[1] >= 0 and (r[0], r[1]) in seen:
                continue
            seen.add((r[0], r[1]))
            unique.append(r)
        lines = [_row(f, t, ty, 0, 0, bx, score=float(rng.random())) for f, t, ty, bx in sorted(
            unique, key=lambda r: r[0])]
        (folder / "labels" / f"{seq}.txt").write_text("".join(ln + "\n" for ln in labels))
        if kind == "no_tracker_file":
            continue
        text = "" if kind == "empty_tracker" else "".join(ln + "\n" for ln in lines)
        (folder / "results" / f"{seq}.txt").write_text(text)
    (folder / "splits").mkdir()
    (folder / "splits" / "evaluate_tracking.seqmap.case").write_text(
        "".join(f"{seq} empty 000000 {n:06d}\n" for seq, n in seqmap))
    return seqmap


# --- the metric layer on generic similarities ---------------------------------------------------


def to_trackeval_sequences(data: hota.MatchInputs) -> list[dict]:
    """MatchInputs -> TrackEval's preprocessed per-sequence data (ids renumbered per sequence)."""
    pairs = zip(data.pair_gt.tolist(), data.pair_trk.tolist(), data.pair_sim.tolist(), strict=True)
    sim_of = {(g, t): v for g, t, v in pairs}
    gt_at, trk_at = {}, {}
    for det, f in enumerate(data.gt_frame.tolist()):
        gt_at.setdefault(f, []).append(det)
    for det, f in enumerate(data.trk_frame.tolist()):
        trk_at.setdefault(f, []).append(det)
    out = []
    for s in range(data.seq_bounds.size - 1):
        lo, hi = int(data.seq_bounds[s]), int(data.seq_bounds[s + 1])
        g_sel = np.flatnonzero((data.gt_frame >= lo) & (data.gt_frame < hi))
        t_sel = np.flatnonzero((data.trk_frame >= lo) & (data.trk_frame < hi))
        g_map = {int(i): k for k, i in enumerate(np.unique(data.gt_id[g_sel]))}
        t_map = {int(i): k for k, i in enumerate(np.unique(data.trk_id[t_sel]))}
        seq = {"num_gt_ids": len(g_map), "num_tracker_ids": len(t_map), "gt_ids": [], "tracker_ids": [],
               "similarity": []}
        for f in range(lo, hi):
            gs, ts = gt_at.get(f, []), trk_at.get(f, [])
            seq["gt_ids"].append([g_map[int(data.gt_id[g])] for g in gs])
            seq["tracker_ids"].append([t_map[int(data.trk_id[t])] for t in ts])
            seq["similarity"].append([[sim_of.get((g, t), 0.0) for t in ts] for g in gs])
        out.append(seq)
    return out


def random_match_inputs(seed: int) -> hota.MatchInputs:
    """Random sequences of GT / tracker ids with a sparse continuous similarity."""
    rng = np.random.default_rng(seed)
    lengths = [int(n) for n in rng.integers(1, 30, size=int(rng.integers(1, 4)))]
    bounds = np.concatenate([[0], np.cumsum(lengths)])
    gt_frame, gt_id, trk_frame, trk_id = [], [], [], []
    g_base = t_base = 0
    for s, n in enumerate(lengths):
        num_g, num_t = int(rng.integers(0, 6)), int(rng.integers(0, 8))
        for f in range(n):
            for g in range(num_g):
                if rng.random() < 0.7:
                    gt_frame.append(bounds[s] + f)
                    gt_id.append(g_base + g)
            for t in range(num_t):
                if rng.random() < 0.6:
                    trk_frame.append(bounds[s] + f)
                    trk_id.append(t_base + t)
        g_base += num_g
        t_base += num_t
    gt_frame, trk_frame = np.asarray(gt_frame, np.int64), np.asarray(trk_frame, np.int64)
    gt_id = np.unique(np.asarray(gt_id, np.int64), return_inverse=True)[1].reshape(-1)
    trk_id = np.unique(np.asarray(trk_id, np.int64), return_inverse=True)[1].reshape(-1)
    pg, pt = np.nonzero(gt_frame[:, None] == trk_frame[None, :])
    keep = rng.random(pg.size) < 0.5
    pg, pt = pg[keep], pt[keep]
    sim = np.where(rng.random(pg.size) < 0.5, rng.uniform(0.3, 1.0, pg.size), rng.uniform(0.0, 0.6, pg.size))
    pos = sim > 0
    return hota.MatchInputs(gt_frame, gt_id, trk_frame, trk_id, pg[pos], pt[pos], sim[pos],
                            int(gt_id.max()) + 1 if gt_id.size else 0,
                            int(trk_id.max()) + 1 if trk_id.size else 0, bounds.astype(np.int64))


# --- fixtures -------------------------------------------------------------------------------------


def _track(category: str, out: Path) -> Path:
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, str(REPO / "experiments" / "track.py"), "data=kitti", "data.split=val",
         f"data.category={category}", f"hydra.run.dir={out}"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=TRACK_TIMEOUT_S,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out / "results"


@pytest.fixture(scope="module")
def tracker_results(kitti_dir, tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("track")
    return {c: _track(c, base / c) for c in CATEGORIES}


@pytest.fixture(scope="module")
def cross_check(trackeval_python, kitti_dir, tracker_results, tmp_path_factory):
    """(our results, TrackEval's) for every case, TrackEval in one subprocess call."""
    work = tmp_path_factory.mktemp("trackeval")
    val = kitti_hota.kitti.resolve_sequences(kitti_dir, "val")[1]
    seqmap = [[s, kitti_hota.num_frames(kitti_dir, s)] for s in val]
    cases, ours = [], {}
    for c in CATEGORIES:
        name = f"val_{c}"
        cases.append({"name": name, "labels": str(kitti_dir / "labels"), "results": str(tracker_results[c]),
                      "seqmap": seqmap, "classes": [c.lower()]})
        ours[name] = {c.lower(): kitti_hota.evaluate_2d(tracker_results[c], kitti_dir, "val", c)}
    for seed in range(NUM_RANDOM):
        folder = work / f"random_{seed}"
        seqmap_r = random_world(seed, folder)
        name = f"random_{seed}"
        cases.append({"name": name, "labels": str(folder / "labels"), "results": str(folder / "results"),
                      "seqmap": seqmap_r, "classes": ["car", "pedestrian"]})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # sequences without a result file
            seqs = [s for s, _ in seqmap_r]
            ours[name] = {c.lower(): kitti_hota.evaluate_2d(folder / "results", folder, seqs, c)
                          for c in CATEGORIES}
    for seed in range(4):
        data = random_match_inputs(100 + seed)
        name = f"metrics_{seed}"
        cases.append({"name": name, "kind": "metrics", "sequences": to_trackeval_sequences(data)})
        ours[name] = {"all": hota.evaluate(data)}
    data3d, _ = kitti_hota.match_inputs_3d(tracker_results["Car"], kitti_dir, "val", "Car")
    cases.append({"name": "val_Car_3d", "kind": "metrics", "threshold": kitti_hota.THRESHOLD_3D,
                  "sequences": to_trackeval_sequences(data3d)})
    ours["val_Car_3d"] = {"all": hota.evaluate(data3d, kitti_hota.THRESHOLD_3D)}
    (work / "cases.json").write_text(json.dumps(cases))
    command = [str(trackeval_python), str(REFERENCE_SCRIPT), str(work / "cases.json"), str(work / "ref.json")]
    subprocess.run(command, check=True, timeout=TRACK_TIMEOUT_S)
    return ours, json.loads((work / "ref.json").read_text())


def assert_equal_to_trackeval(ours: dict, theirs: dict, where: str) -> None:
    assert "error" not in theirs, f"{where}: TrackEval failed: {theirs.get('error')}"
    for cls, families in theirs["classes"].items():
        for family, fields in families.items():
            for key, value in fields.items():
                got = np.asarray(ours[cls][family][key], float)
                want = np.asarray(value, float)
                assert got.shape == want.shape, (where, cls, family, key)
                np.testing.assert_allclose(got, want, rtol=0, atol=TOLERANCE,
                                           err_msg=f"{where} {cls} {family} {key}")


# --- the cross-checks -----------------------------------------------------------------------------


@pytest.mark.parametrize("category", CATEGORIES)
def test_kitti_val_tracker_output_equals_trackeval(cross_check, category):
    ours, theirs = cross_check
    name = f"val_{category}"
    assert_equal_to_trackeval(ours[name], theirs[name], name)
    summary = ours[name][category.lower()]["summary"]
    assert 0 < summary["HOTA"] < 100 and summary["IDSW"] >= 0
    h = theirs[name]["classes"][category.lower()]
    print(f"\n{category}: HOTA {summary['HOTA']:.3f} / TrackEval {100 * np.mean(h['HOTA']['HOTA']):.3f}, "
          f"DetA {summary['DetA']:.3f}, AssA {summary['AssA']:.3f}, MOTA {summary['MOTA']:.3f}, "
          f"IDF1 {summary['IDF1']:.3f}")


@pytest.mark.parametrize("seed", range(NUM_RANDOM))
def test_random_kitti_cases_equal_trackeval(cross_check, seed):
    ours, theirs = cross_check
    assert_equal_to_trackeval(ours[f"random_{seed}"], theirs[f"random_{seed}"], f"random_{seed}")


@pytest.mark.parametrize("seed", range(4))
def test_random_similarities_equal_trackeval(cross_check, seed):
    ours, theirs = cross_check
    assert_equal_to_trackeval(ours[f"metrics_{seed}"], theirs[f"metrics_{seed}"], f"metrics_{seed}")


def test_3d_variant_metrics_equal_trackeval_metric_classes(cross_check):
    ours, theirs = cross_check
    assert_equal_to_trackeval(ours["val_Car_3d"], theirs["val_Car_3d"], "val_Car_3d")


def test_random_cases_exercise_the_protocol(tmp_path):
    """The random worlds hold what they are meant to test (no TrackEval needed)."""
    totals = dict(removed=0, kept=0, distractor_gt=0, dontcare=0, IDSW=0, Frag=0, CLR_TP=0)
    for seed in range(NUM_RANDOM):
        folder = tmp_path / str(seed)
        seqmap = random_world(seed, folder)
        seqs, frames = [s for s, _ in seqmap], [n for _, n in seqmap]
        for c in CATEGORIES:
            labels = [kitti_hota.read_labels(folder, s, c) for s in seqs]
            tracks = [kitti_hota.read_rows(folder / "results" / f"{s}.txt")
                      if (folder / "results" / f"{s}.txt").exists() else kitti_hota.EMPTY_ROWS for s in seqs]
            inputs = kitti_hota._flatten_2d(labels, tracks, frames, seqs, c)
            data = kitti_hota.preprocess(inputs, kitti_hota.PREPROCESS_IOU)
            totals["removed"] += inputs.trk_frame.size - data.num_trk
            totals["kept"] += data.num_trk
            totals["distractor_gt"] += int(inputs.gt_distractor.sum())
            totals["dontcare"] += inputs.dc_frame.size
            clear = hota.clear(data)
            for key in ("IDSW", "Frag", "CLR_TP"):
                totals[key] += clear[key]
    assert all(totals[k] > 20 for k in totals), totals


# --- protocol cases without TrackEval -------------------------------------------------------------


def _perfect_results(kitti_dir: Path, out: Path, seqs: list[str], types: tuple[str, ...]) -> None:
    out.mkdir()
    for seq in seqs:
        rows = [ln.split() for ln in (kitti_dir / "labels" / f"{seq}.txt").read_text().splitlines()]
        keep = [r for r in rows if r[2] in types and int(r[1]) >= 0]
        (out / f"{seq}.txt").write_text("".join(" ".join([*r, "1.0"]) + "\n" for r in keep))


@pytest.mark.parametrize("category,types", [("Car", ("Car",)), ("Pedestrian", ("Pedestrian",))])
def test_ground_truth_as_tracker_scores_100(kitti_dir, tmp_path, category, types):
    seqs = ["0001", "0012"]
    _perfect_results(kitti_dir, tmp_path / "res", seqs, types)
    for evaluate in (kitti_hota.evaluate_2d, kitti_hota.evaluate_3d):
        s = evaluate(tmp_path / "res", kitti_dir, seqs, category)["summary"]
        for key in ("HOTA", "DetA", "AssA", "LocA", "MOTA", "IDF1"):
            assert s[key] == pytest.approx(100.0), (evaluate.__name__, key)
        assert s["IDSW"] == 0


def test_missing_result_file_is_listed(kitti_dir, tmp_path):
    (tmp_path / "res").mkdir()
    with pytest.warns(UserWarning, match="0012"):
        out = kitti_hota.evaluate_2d(tmp_path / "res", kitti_dir, ["0012"], "Car")
    assert out["missing_sequences"] == ["0012"] and out["summary"]["HOTA"] == 0.0
    with pytest.raises(InputError, match="0012.txt"):
        kitti_hota.evaluate_2d(tmp_path / "res", kitti_dir, ["0012"], "Car", allow_missing=False)


@pytest.fixture()
def tiny_root(tmp_path) -> Path:
    """A KITTI-like folder with one 10-frame sequence 0000 and one Car per frame."""
    root = tmp_path / "kitti"
    (root / "labels").mkdir(parents=True)
    (root / "splits").mkdir()
    (root / "labels" / "0000.txt").write_text("".join(
        _row(f, 0, "Car", 0, 0, (100 + f, 100, 300 + f, 200)) + "\n" for f in range(10)))
    (root / "splits" / "evaluate_tracking.seqmap.tiny").write_text("0000 empty 000000 000010\n")
    return root


@pytest.mark.parametrize("line,message", [
    ("0 1 Car 0 0 0 1 2 3 4 1 1 1 1 1 1 1 1 9", "expected 17 or 18 columns"),
    ("0 1 Bus 0 0 0 1 2 3 40 1 1 1 1 1 1 1 1", "unknown type 'Bus'"),
    ("0 1 Car 0 0 0 x 2 3 40 1 1 1 1 1 1 1 1", "non-numeric token 'x'"),
    ("0 1 Car 0 0 0 nan 2 3 40 1 1 1 1 1 1 1 1", "non-finite"),
    ("-1 1 Car 0 0 0 1 2 3 40 1 1 1 1 1 1 1 1", "negative frame"),
    ("10 1 Car 0 0 0 1 2 3 40 1 1 1 1 1 1 1 1", "frame 10 outside"),
])
def test_bad_result_lines_name_file_and_line(tiny_root, tmp_path, line, message):
    res = tmp_path / "res"
    res.mkdir()
    (res / "0000.txt").write_text("0 7 Car 0 0 0 1 2 300 340 1 1 1 1 1 1 1 1\n" + line + "\n")
    with pytest.raises(InputError, match=message) as err:
        kitti_hota.evaluate_2d(res, tiny_root, ["0000"], "Car")
    assert "0000.txt: line 2" in str(err.value)


def test_duplicate_id_in_a_frame_is_an_error(tiny_root, tmp_path):
    res = tmp_path / "res"
    res.mkdir()
    row = "0 7 Car 0 0 0 {} 200 {} 340 1 1 1 1 1 1 1 1\n"
    (res / "0000.txt").write_text(row.format(10, 200) + row.format(600, 800))
    with pytest.raises(InputError, match="0000.txt: tracker id 7 occurs more than once in frame 0"):
        kitti_hota.evaluate_2d(res, tiny_root, ["0000"], "Car")


def test_protocol_steps_on_a_hand_case(tiny_root, tmp_path):
    """Frame 0 of the tiny sequence, one step each; figures counted by hand."""
    labels = tiny_root / "labels" / "0000.txt"
    extra = [_row(0, 1, "Van", 0, 0, (600, 100, 800, 200)), _row(0, 2, "Car", 0, 3, (900, 100, 1100, 200)),
             _row(0, -1, "DontCare", -1, -1, (0, 250, 200, 370))]
    labels.write_text(labels.read_text() + "".join(e + "\n" for e in extra))
    res = tmp_path / "res"
    res.mkdir()
    trk = [
        _row(0, 1, "Car", 0, 0, (100, 100, 300, 200), 1.0),  # the Car: TP
        _row(0, 2, "Car", 0, 0, (605, 100, 805, 200), 1.0),  # on the Van (distractor): removed
        _row(0, 3, "Car", 0, 0, (905, 100, 1105, 200), 1.0),  # on the occluded Car: removed
        _row(0, 4, "Car", 0, 0, (10, 260, 150, 360), 1.0),  # inside DontCare: removed
        _row(0, 5, "Car", 0, 0, (400, 100, 500, 120), 1.0),  # 20 px high: removed
        _row(0, 6, "Car", 0, 0, (400, 150, 500, 250), 1.0),  # unmatched: FP
        _row(0, 7, "Van", 0, 0, (400, 300, 500, 370), 1.0),  # another class: not loaded
        _row(0, -1, "Car", 0, 0, (700, 300, 800, 370), 1.0),  # negative id: not loaded
    ]
    (res / "0000.txt").write_text("".join(t + "\n" for t in trk))
    data, _ = kitti_hota.match_inputs_2d(res, tiny_root, ["0000"], "Car")
    assert data.num_trk == 2 and data.num_gt == 10  # tracks 1 and 6; the ten Cars of the sequence
    clear = hota.clear(data)
    assert (clear["CLR_TP"], clear["CLR_FP"], clear["CLR_FN"]) == (1, 1, 9)


def test_2d_protocol_refuses_cyclist(tiny_root, tmp_path):
    with pytest.raises(InputError, match="Kitti2DBox"):
        kitti_hota.evaluate_2d(tmp_path, tiny_root, ["0000"], "Cyclist")
