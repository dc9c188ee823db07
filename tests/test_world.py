"""Synthetic world: reproducibility, detector noise vs the configured PT-2020 R, world properties,
the make_world command end to end (files, formats, devkit loading), and the split cache."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mmot_jax.classes import NUSCENES_CLASS_RANGE, NUSCENES_CLASSES
from mmot_jax.data import features, nuscenes, world
from mmot_jax.data.synthetic_config import PT2020_R_STD, WorldConfig, config_from_overrides
from mmot_jax.data.synthetic_detector import (
    KIND_CONFUSED,
    KIND_TRUE,
    base_noise_std,
    flip_prob,
    noise_factor,
)
from mmot_jax.geometry import wrap_angle_np as wrap_angle
from mmot_jax.settings import WorldData

REPO = Path(__file__).resolve().parents[1]
PT2020_JSON = REPO.parent / "shared" / "reference" / "pt2020_nuscenes_covariances.json"
TINY = config_from_overrides({"density_scale": 0.3})


def _scenes(cfg, n, split="val", seed=0):
    return [world.generate_scene_with_detections(cfg, seed, split, i) for i in range(n)]


def test_pt2020_table_is_the_reference_file():
    if not PT2020_JSON.exists():
        pytest.skip(f"{PT2020_JSON} not present")
    ref = json.loads(PT2020_JSON.read_text())["R"]
    for name in NUSCENES_CLASSES:
        np.testing.assert_allclose(PT2020_R_STD[name], np.sqrt(ref[name][:7]), rtol=1e-4)


def test_scenes_reproducible_and_independent():
    a_truth, a_det = world.generate_scene_with_detections(TINY, 5, "train", 3)
    b_truth, b_det = world.generate_scene_with_detections(TINY, 5, "train", 3)
    np.testing.assert_array_equal(a_truth.box, b_truth.box)
    np.testing.assert_array_equal(a_det.box, b_det.box)
    np.testing.assert_array_equal(a_det.latent3d, b_det.latent3d)
    assert a_truth.frame_tokens == b_truth.frame_tokens
    for other in (world.generate_scene_with_detections(TINY, 5, "train", 4),
                  world.generate_scene_with_detections(TINY, 5, "val", 3),
                  world.generate_scene_with_detections(TINY, 6, "train", 3)):
        assert other[0].token != a_truth.token
        assert other[0].box.shape != a_truth.box.shape or not np.allclose(other[0].box, a_truth.box)


def test_detection_noise_matches_configured_r():
    """Normalised errors of true detections have unit std (x, y, z, size, velocity); the pi-flip rate
    and the total yaw variance match r_scale^2 * R_yaw of the PT-2020 file, within sampling error."""
    cfg = WorldConfig()
    if PT2020_JSON.exists():
        r_ref = {k: np.sqrt(v[:7]) for k, v in json.loads(PT2020_JSON.read_text())["R"].items()}
    else:
        r_ref = {k: np.array(v) for k, v in PT2020_R_STD.items()}
    errs, labels, flips, yaw_all = [], [], [], []
    for truth, det in _scenes(cfg, 6):
        m = det.kind == KIND_TRUE
        src, fr, lab = det.source[m], det.frame[m], det.label[m]
        gt = truth.box[src, fr]
        factor = noise_factor(cfg, lab, truth.ego_range[src, fr], truth.visibility[src, fr])
        e = np.concatenate([det.box[m, :3] - gt[:, :3], det.box[m, 4:7] - gt[:, 4:7],
                            det.vel[m] - truth.vel[src, fr]], 1)
        std = base_noise_std(cfg, lab)[:, [0, 1, 2, 4, 5, 6, 7, 8]] * factor[:, None]
        keep = np.all(det.box[m, 4:7] > 0.1 * gt[:, 4:7] + 1e-9, axis=1)  # size clipping changes the law
        errs.append((e / std)[keep])
        labels.append(lab[keep])
        dyaw = wrap_angle(det.box[m, 3] - gt[:, 3])
        flips.append(np.abs(dyaw) > np.pi / 2)
        yaw_all.append((dyaw, lab))
    errs, labels, flips = np.concatenate(errs), np.concatenate(labels), np.concatenate(flips)
    for c in (NUSCENES_CLASSES.index("car"), NUSCENES_CLASSES.index("pedestrian")):
        z = errs[labels == c]
        assert len(z) > 2000
        # AR(1)-correlated errors: allow a generous 6 % on the std
        np.testing.assert_allclose(z.std(0), 1.0, atol=0.06)
        np.testing.assert_allclose(z.mean(0), 0.0, atol=0.08)
    # base std is r_scale * sqrt(R) of the reference file
    for name in NUSCENES_CLASSES:
        c = NUSCENES_CLASSES.index(name)
        base = base_noise_std(cfg, np.array([c]))[0]
        box = [0, 1, 2, 4, 5, 6]
        np.testing.assert_allclose(base[box], cfg.detector.r_scale * r_ref[name][box], rtol=1e-4)
        # pi-flip rate from R_yaw: total yaw variance = r_scale^2 R_yaw
        expected_var = (cfg.detector.r_scale * r_ref[name][3]) ** 2
        p = flip_prob(cfg, np.array(c))
        assert math.isclose(p * np.pi**2 + cfg.detector.yaw_std[name] ** 2, expected_var, rel_tol=1e-3)
    dyaw = np.concatenate([d for d, _ in yaw_all])
    ylab = np.concatenate([lab for _, lab in yaw_all])
    car = ylab == NUSCENES_CLASSES.index("car")
    p_car = float(flip_prob(cfg, np.array(NUSCENES_CLASSES.index("car"))))
    n = car.sum()
    assert abs(flips[car].mean() - p_car) < 4 * math.sqrt(p_car * (1 - p_car) / n)


def test_world_properties():
    cfg = WorldConfig()
    counts = np.zeros(len(NUSCENES_CLASSES))
    for truth, det in _scenes(cfg, 3):
        # global coordinates of map-like magnitude, ego inside the scene
        assert np.all(np.abs(truth.ego[:, :2]) > 100)
        assert np.all(np.diff(truth.timestamps) == cfg.motion.frame_interval_us)
        speed = np.hypot(truth.vel[..., 0], truth.vel[..., 1])
        assert speed.max() < 25.0  # m/s: nothing faster than a fast car
        step = np.hypot(*np.diff(truth.box[..., :2], axis=1).transpose(2, 0, 1))
        np.testing.assert_allclose(step, 0.5 * (speed[:, 1:] + speed[:, :-1]) * 0.5, atol=0.6)
        assert np.all(truth.box[..., 4:7] > 0)
        assert np.all((det.score > 0) & (det.score < 1))
        assert np.all(np.bincount(det.frame, minlength=truth.num_frames) <= cfg.detector.max_boxes_per_sample)
        r = np.array([NUSCENES_CLASS_RANGE[c] for c in NUSCENES_CLASSES])[truth.label][:, None]
        seen = (truth.ego_range < r) & (truth.num_pts > 0)
        counts += np.bincount(truth.label[np.nonzero(seen)[0]], minlength=len(NUSCENES_CLASSES))
        # detections of real objects lie near their object; confusion only within the configured pairs
        conf = det.kind == KIND_CONFUSED
        true_label = truth.label[det.source[conf]]
        pairs = cfg.detector.confusion_pairs
        assert all(NUSCENES_CLASSES[b] == pairs[NUSCENES_CLASSES[a]]
                   for a, b in zip(true_label, det.label[conf], strict=True))
    order = [NUSCENES_CLASSES[i] for i in np.argsort(-counts)]
    assert order[:3] == ["car", "pedestrian", "truck"]
    per_frame = counts.sum() / (3 * cfg.frames)
    assert 25 < per_frame < 60  # nuScenes-like density (~40 per frame)


def test_unknown_override_fails_loudly():
    with pytest.raises(KeyError, match="detector.r_scal"):
        config_from_overrides({"detector": {"r_scal": 0.5}})
    from mmot_jax.errors import InputError

    with pytest.raises(InputError, match="unknown world preset 'huge'"):
        world.preset_config("huge")


# ---------------------------------------------------------------------------------------------
# make_world end to end


def _run_make_world(out: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, str(REPO / "experiments" / "make_world.py"), *args,
                           f"hydra.run.dir={out}", "progress=false"],
                          capture_output=True, text=True, timeout=300, env=env, cwd=REPO)


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("world") / "tiny"
    proc = _run_make_world(out, "preset=tiny", "seed=7")
    assert proc.returncode == 0, proc.stderr
    return out


def test_make_world_writes_the_formats(tiny_world):
    for split, n_scenes in world.PRESETS["tiny"].scenes.items():
        d = tiny_world / split
        det = json.loads((d / "detections.json").read_text())
        gt = json.loads((d / "gt.json").read_text())
        assert det["meta"] == {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
                               "use_external": False}
        assert len(gt["frames"]) == n_scenes and set(gt["scenes"]) == set(gt["frames"])
        tokens = [f["sample_token"] for fr in gt["frames"].values() for f in fr]
        assert set(det["results"]) == set(tokens) and len(tokens) == len(set(tokens))
        for scene, frames in gt["frames"].items():
            ts = [f["timestamp"] for f in frames]
            assert [f["frame_index"] for f in frames] == list(range(len(frames)))
            assert all(isinstance(t, int) for t in ts) and np.all(np.diff(ts) > 0)
            assert all(b["sample_token"] in {f["sample_token"] for f in frames} for b in gt["scenes"][scene])
        boxes = [b for v in det["results"].values() for b in v]
        assert all(len(v) <= 500 for v in det["results"].values())
        assert {b["detection_name"] for b in boxes} <= set(NUSCENES_CLASSES)
        keys = {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                "detection_score", "attribute_name"}
        assert all(set(b) == keys for b in boxes)
        q = np.array([b["rotation"] for b in boxes])
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-3)
        assert np.all(np.abs(np.array([b["translation"][:2] for b in boxes])) > 100)  # global coordinates
        for v in det["results"].values():  # sorted by score within a sample
            s = [b["detection_score"] for b in v]
            assert s == sorted(s, reverse=True)
        gt_keys = {"sample_token", "timestamp", "frame_index", "translation", "size", "rotation", "velocity",
                   "tracking_id", "tracking_name", "num_pts"}
        g_boxes = [b for v in gt["scenes"].values() for b in v]
        assert all(set(b) == gt_keys and isinstance(b["tracking_id"], str) and isinstance(b["num_pts"], int)
                   for b in g_boxes)
        assert set(gt["ego_poses"]) == set(tokens)
        z = np.load(d / "features.npz")
        assert z["sample_index"].shape[0] == len(boxes) == z["latent3d"].shape[0]
        # box_index is the position within the sample's list
        for i in range(0, len(boxes), 97):
            tok = str(z["sample_tokens"][z["sample_index"][i]])
            assert z["box_index"][i] < len(det["results"][tok])
        model = json.loads((d / "features.json").read_text())
        assert model["features"]["f3d_channels"] == 16 and model["latent"]["dim3d"] == z["latent3d"].shape[1]


def test_make_world_is_deterministic(tiny_world, tmp_path):
    proc = _run_make_world(tmp_path / "again", "preset=tiny", "seed=7")
    assert proc.returncode == 0, proc.stderr
    for split in ("train", "test"):
        for name in ("detections.json", "gt.json"):
            again = (tmp_path / "again" / split / name).read_bytes()
            assert again == (tiny_world / split / name).read_bytes()
        a = np.load(tiny_world / split / "features.npz")
        b = np.load(tmp_path / "again" / split / "features.npz")
        for k in a.files:
            np.testing.assert_array_equal(a[k], b[k])


def test_tune_split_is_disjoint_from_the_others(tiny_world):
    # Held-out tuning must share no scene, sample, timestamp or object with train / val / test.
    seen: dict[str, set] = {"scene": set(), "sample": set(), "timestamp": set(), "tracking_id": set()}
    for split in world.SPLITS:
        gt = json.loads((tiny_world / split / "gt.json").read_text())
        frames = [f for fr in gt["frames"].values() for f in fr]
        mine = {"scene": set(gt["frames"]), "sample": {f["sample_token"] for f in frames},
                "timestamp": {f["timestamp"] for f in frames},
                "tracking_id": {b["tracking_id"] for v in gt["scenes"].values() for b in v}}
        for key, values in mine.items():
            assert values and not values & seen[key], f"{split}: {key} shared with an earlier split"
            seen[key] |= values
    assert world.PRESETS["small"].scenes["tune"] == world.PRESETS["small"].scenes["val"] == 20


def _array_digest(path: Path) -> str:
    z = np.load(path)
    h = hashlib.sha256()
    for key in sorted(z.files):
        a = z[key]
        h.update(f"{key}{a.dtype.str}{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


# Written by the generator before the tune split existed (GENERATOR_VERSION 1, seed 0): adding a split
# must leave the others byte-identical, since cached worlds, checkpoints and published figures are
# keyed by these splits. Cache keys of the presets' default split sizes, and the files of one tiny scene.
PRE_TUNE_CACHE_KEYS = {
    ("tiny", "train"): "82fe9ade99417cc2", ("tiny", "val"): "d32ece2e09554fb5",
    ("tiny", "test"): "5093731f928e3940", ("small", "train"): "b7a5ff14849fc10c",
    ("small", "val"): "72fcd7e3c5299304", ("small", "test"): "64d23b7064275377",
    ("medium", "train"): "8a40ebf8897645a3", ("medium", "val"): "a25988b1a80e6652",
    ("medium", "test"): "c53aa01aa2ffce7d", ("nuscenes", "train"): "d5bb4d3fd8c067c2",
    ("nuscenes", "val"): "035e0043a63fddb6", ("nuscenes", "test"): "102c93870bfe8250",
}
PRE_TUNE_TINY_SCENE = {
    "train": ("c73beeb16da777ef89c7c2e658a8451f9729a881cb75636fff974ed6240c2997",
              "fede9a08eb44d098660f3dc89c0fe9c62531cbb33113695e6f0419d57e683bbb",
              "983a260deba582c193d833f7e485bdce688b815002c80ff9a7df00581b6010c1"),
    "val": ("1bed023d48683f69b17650b68a9c67c55c4b12591db03828d6dcb761a7fe3155",
            "71dbeb566445c864362bb16a6d7e0ef87b23a90f05603a79bfe562a409a35fc0",
            "39af1eaa88723259544e1a816917e2606fbb8b94b4e196d35899e208b5f27de9"),
    "test": ("74668cdecd287b5d76881066de960e53885adad8aa1c99a614547827c9252de6",
             "75f4b4ff0875813c6ec161997ec9a6eb8f84b1d1fbb07ed2a46a9314a1ef113c",
             "74750f6a84dea9555c9d82f27659cfa83432ba482c77e7e36b623fe79caf0e2d"),
}


def test_existing_splits_unchanged_by_the_tune_split(tmp_path):
    for (preset, split), key in PRE_TUNE_CACHE_KEYS.items():
        p, cfg = world.preset_config(preset)
        assert world.cache_key(preset, p.scenes[split], cfg, 0, split) == key, (preset, split)
    _, cfg = world.preset_config("tiny")
    for split, (det, gt, feats) in PRE_TUNE_TINY_SCENE.items():
        world.write_split(cfg, 0, split, 1, tmp_path / split)
        got = [hashlib.sha256((tmp_path / split / name).read_bytes()).hexdigest()
               for name in ("detections.json", "gt.json")]
        assert got == [det, gt], split
        assert _array_digest(tmp_path / split / "features.npz") == feats, split


def test_make_world_bad_preset_is_one_clean_message(tmp_path):
    proc = _run_make_world(tmp_path / "x", "preset=huge")
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: unknown world preset 'huge'; expected one of ['medium', 'nuscenes', 'small', 'tiny']"]


def test_written_split_loads_through_the_nuscenes_path(tiny_world):
    d = world.split_files(tiny_world / "val")
    dets, metas, gts = nuscenes.scenes_from_json(str(d["detections"]), str(d["gt"]))
    det = json.loads(d["detections"].read_text())
    assert dets.box.shape[0] == len(metas) == 4
    n_valid = sum(int(np.asarray(dets.valid[s]).sum()) for s in range(4))
    assert n_valid == sum(map(len, det["results"].values()))
    assert all(m.extra["counts"]["missing_samples"] == 0 for m in metas)
    src, inp = features.load_inputs(d["features"], metas, dets.box.shape[-3], dets.box.shape[-2])
    f3d, f2d = src.expand(inp)
    assert f3d.shape[-3:] == (16, 3, 3) and f2d.shape[-1] == 32 + 6
    valid = np.asarray(dets.valid)
    assert np.all(np.asarray(f3d)[~valid] == 0) and np.all(np.asarray(f2d)[~valid] == 0)
    # camera of every valid slot agrees with the box's azimuth in the ego frame (independent recompute)
    s, t, n = np.nonzero(valid)
    ego = np.stack([np.asarray(metas[i].extra["ego_poses"])[j] - np.asarray(metas[i].origin)
                    for i, j in zip(s, t, strict=True)])
    gt_json = json.loads(d["gt"].read_text())
    ego_yaw = {}
    for sc, m in enumerate(metas):  # the ego drives along the scene's main road: heading of its path
        e = np.asarray(m.extra["ego_poses"])
        step = e[-1, :2] - e[0, :2]
        ego_yaw[sc] = math.atan2(step[1], step[0]) if np.hypot(*step) > 5 else None
    cam = inp["camera"][s, t, n].astype(int)
    xy = np.asarray(dets.box)[s, t, n, :2] - ego[:, :2]
    az = np.arctan2(xy[:, 1], xy[:, 0])
    moving = np.array([ego_yaw[i] is not None for i in s])
    rel = wrap_angle(az[moving] - np.array([ego_yaw[i] for i in s[moving]]))
    seen = cam[moving] >= 0
    expected = np.round(-rel / (np.pi / 3)).astype(int) % 6
    assert seen.sum() > 100 and np.mean(expected[seen] == cam[moving][seen]) > 0.97
    assert gt_json["scenes"]


def _tracking_file(gt_path: Path, out: Path) -> None:
    gt = json.loads(gt_path.read_text())
    results = {f["sample_token"]: [] for fr in gt["frames"].values() for f in fr}
    keys = ("sample_token", "translation", "size", "rotation", "velocity", "tracking_id", "tracking_name")
    for boxes in gt["scenes"].values():
        for b in boxes:
            results[b["sample_token"]].append({k: b[k] for k in keys} | {"tracking_score": 1.0})
    out.write_text(json.dumps({"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                                        "use_map": False, "use_external": False}, "results": results}))


DEVKIT_SCRIPT = """
import json, sys
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.loaders import load_prediction
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.tracking.data_classes import TrackingBox
config_factory("tracking_nips_2019")  # registers the tracking class names
det, meta = load_prediction(sys.argv[1], 500, DetectionBox)
trk, _ = load_prediction(sys.argv[2], 500, TrackingBox)
print(json.dumps({"det_samples": len(det.sample_tokens), "det_boxes": len(det.all),
                  "trk_samples": len(trk.sample_tokens), "trk_boxes": len(trk.all), "meta": meta}))
"""


@pytest.mark.devkit
def test_devkit_loads_world_files(tiny_world, tmp_path, devkit_python):
    d = tiny_world / "val"
    _tracking_file(d / "gt.json", tmp_path / "tracking.json")
    proc = subprocess.run([str(devkit_python), "-c", DEVKIT_SCRIPT, str(d / "detections.json"),
                           str(tmp_path / "tracking.json")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    det = json.loads((d / "detections.json").read_text())
    gt = json.loads((d / "gt.json").read_text())
    assert got["det_samples"] == got["trk_samples"] == len(det["results"])
    assert got["det_boxes"] == sum(map(len, det["results"].values()))
    assert got["trk_boxes"] == sum(map(len, gt["scenes"].values()))
    assert got["meta"]["use_lidar"] is True


# ---------------------------------------------------------------------------------------------
# Cache


def test_ensure_split_caches_atomically(tmp_path):
    data = WorldData(preset="tiny", seed=1, split="test", cache_dir=str(tmp_path), scenes={"test": 1})
    first = world.ensure_split(data)
    assert set(first) >= {"detections", "gt", "features"}
    assert all(first[k].exists() for k in ("gt", "features"))
    stamp = first["detections"].stat().st_mtime_ns
    again = world.ensure_split(data)
    assert again["detections"] == first["detections"] and again["detections"].stat().st_mtime_ns == stamp
    other = world.ensure_split(dataclasses.replace(data, seed=2))
    assert other["dir"] != first["dir"]
    changed = world.ensure_split(dataclasses.replace(data, world={"detector": {"r_scale": 0.5}}))
    assert changed["dir"] not in (first["dir"], other["dir"])
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp")]


# ---------------------------------------------------------------------------------------------
# Configs and the statistics report


@pytest.mark.parametrize("preset", ["tiny", "small", "medium", "nuscenes"])
def test_data_presets_compose(preset):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose(config_name="world_stats", overrides=[f"data={preset}"])
        mw = compose(config_name="make_world", overrides=[f"preset={preset}"])
    assert cfg.data.name == "world" and cfg.data.preset == preset and cfg.data.split == "val"
    p, wcfg = world.preset_config(cfg.data.preset, dict(cfg.data.world))
    assert set(p.scenes) == set(world.SPLITS) and wcfg.frames == 40
    assert mw.preset == preset and list(mw.splits) == list(world.SPLITS)


def test_auc_matches_pairwise_count():
    from mmot_jax.data.synthetic_stats import _auc

    rng = np.random.default_rng(0)
    pos, neg = rng.integers(0, 5, 40).astype(float), rng.integers(0, 6, 30).astype(float)
    brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert math.isclose(_auc(pos, neg), brute, rel_tol=1e-12)


def test_world_stats_end_to_end(tmp_path):
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / "world_stats.py"), "data=tiny",
                           f"data.cache_dir={tmp_path / 'cache'}", f"hydra.run.dir={tmp_path / 'out'}"],
                          capture_output=True, text=True, timeout=600, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert (tmp_path / "out" / "stats.md").read_text().startswith("# World tiny / val")
    det = stats["detector"]
    assert 0 < det["recall@0.3"] <= det["recall@0.1"] <= det["recall@0.0"] <= 1
    assert det["precision@0.0"] <= det["precision@0.3"]
    car = det["per_class"]["car"]
    # measured error std: at least the configured base, at most its range/occlusion growth
    base = car["pos_err_std_configured_base"]
    assert base <= car["pos_err_std"][0] <= 2.2 * base
    assert abs(car["yaw_err_std_with_flips"] - car["yaw_err_std_configured"]) < 0.2
    probe = stats["probe"]
    assert 0.55 < probe["auc_f3d+f2d"] < 0.95  # informative, far from a trivial flag
    assert stats["features"]["f3d"]["auc"] > 0.6
