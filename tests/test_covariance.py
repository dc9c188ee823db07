"""Covariances: presets, PT-2020 estimation (hand-computed case and an independent KITTI recomputation)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mmot_jax import covariance
from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.config import settings_from
from mmot_jax.errors import InputError
from mmot_jax.settings import EstimateCovariance, TrackerSettings
from mmot_jax.types import Detections, SceneGT, SceneMeta, tracker_params

REPO = Path(__file__).resolve().parents[1]
PT_JSON = REPO.parent / "shared" / "reference" / "pt2020_nuscenes_covariances.json"
CONF = REPO / "conf" / "covariance"


def _yaml(path: Path) -> dict:
    import yaml

    return yaml.safe_load(path.read_text())


def _tracker(path: Path) -> TrackerSettings:
    """A conf/tracker/*.yaml file as TrackerSettings (its Hydra ``defaults:`` list dropped)."""
    node = _yaml(path)
    node.pop("defaults", None)
    return settings_from(TrackerSettings, node, "tracker")


# ---------------------------------------------------------------------------------------------
# presets


def test_pt2020_preset_equals_reference_json():
    ref = json.loads(PT_JSON.read_text())
    cov = covariance.preset(_yaml(CONF / "pt2020.yaml"), NUSCENES_CLASSES)
    assert cov.P0.shape == (7, 11, 11) and cov.Q.shape == (7, 11, 11) and cov.R.shape == (7, 9, 9)
    np.testing.assert_array_equal(cov.obs_mask, [1, 1, 1, 1, 1, 1, 1, 0, 0])
    for c, name in enumerate(NUSCENES_CLASSES):
        np.testing.assert_allclose(np.diag(cov.P0[c]), ref["P0"][name], rtol=0, atol=0)
        np.testing.assert_allclose(np.diag(cov.Q[c]), ref["Q"][name], rtol=0, atol=0)
        np.testing.assert_allclose(np.diag(cov.R[c])[:7], ref["R"][name], rtol=0, atol=0)
        assert np.count_nonzero(cov.P0[c] - np.diag(np.diag(cov.P0[c]))) == 0


def test_preset_kitti_aliases_and_unknown_class():
    cfg = _yaml(CONF / "pt2020.yaml")
    cov = covariance.preset(cfg, ("Car", "Pedestrian", "Cyclist"))
    ref = json.loads(PT_JSON.read_text())
    np.testing.assert_allclose(np.diag(cov.R[2])[:7], ref["R"]["bicycle"])
    np.testing.assert_allclose(np.diag(cov.Q[0]), ref["Q"]["car"])
    with pytest.raises(InputError, match="Tram"):
        covariance.preset(cfg, ("Car", "Tram"))


def test_preset_rejects_bad_values():
    cfg = _yaml(CONF / "pt2020.yaml")
    cfg["classes"]["car"]["Q"] = cfg["classes"]["car"]["Q"][:5]
    with pytest.raises(InputError, match="car.Q"):
        covariance.preset(cfg, NUSCENES_CLASSES)
    cfg = _yaml(CONF / "pt2020.yaml")
    cfg["classes"]["bus"]["R"][0] = float("nan")
    with pytest.raises(InputError, match="bus.R"):
        covariance.preset(cfg, NUSCENES_CLASSES)


def test_tracker_params_shapes_and_gates():
    import jax.numpy as jnp

    cov = covariance.preset(_yaml(CONF / "pt2020.yaml"), ("Car", "Pedestrian", "Cyclist"))
    tracker = _tracker(REPO / "conf" / "tracker" / "centerpoint.yaml")
    params = tracker_params(cov, tracker)
    assert params.P0.dtype == jnp.float32 and params.R.shape == (3, 9, 9)
    np.testing.assert_allclose(np.asarray(params.centre_gate), [4.0, 1.0, 3.0])
    assert int(params.max_age) == 2 and int(params.min_hits) == 3
    params = tracker_params(cov, _tracker(REPO / "conf" / "tracker" / "mahalanobis.yaml"))
    assert float(params.threshold) == 11.0
    assert np.all(np.isfinite(np.asarray(params.centre_gate)))
    assert float(params.min_score) == -np.inf


# ---------------------------------------------------------------------------------------------
# estimation: a hand-computed case


def _box(x, y, yaw, length=4.0, w=2.0, h=1.5, z=0.0):
    return [x, y, z, yaw, length, w, h]


def _hand_case():
    """Two GT cars over 4 frames, detections = GT + known offsets, plus a far false positive.

    GT A: x = 0, 1, 2, 4 (y 0, yaw 0); GT B: x = 10 fixed, yaw 3.0. Detection errors in x:
    A +0.1, -0.1, +0.1, -0.1; B +0.2 every frame. B's detected heading is -3.0 (error 2 pi - 6 once
    wrapped). Detected velocity: A = its GT displacement + 0.3, B = 0 (it does not move).
    """
    gt_x_a = [0.0, 1.0, 2.0, 4.0]
    err_a = [0.1, -0.1, 0.1, -0.1]
    disp_a = [1.0, 1.0, 1.0, 2.0]  # backward difference, forward at the first frame
    T, N, G = 4, 3, 2
    box = np.zeros((1, T, N, 7), np.float32)
    vel = np.zeros((1, T, N, 2), np.float32)
    valid = np.zeros((1, T, N), bool)
    gbox = np.zeros((T, G, 7))
    for t in range(T):
        gbox[t, 0] = _box(gt_x_a[t], 0.0, 0.0)
        gbox[t, 1] = _box(10.0, 0.0, 3.0)
        # detections listed B first to check the matching does not depend on order
        box[0, t, 0] = _box(10.2, 0.0, -3.0)
        box[0, t, 1] = _box(gt_x_a[t] + err_a[t], 0.0, 0.0)
        vel[0, t, 1] = [disp_a[t] + 0.3, 0.0]
        box[0, t, 2] = _box(50.0, 50.0, 0.0)  # false positive: never within 2 m
        valid[0, t] = True
    dets = Detections(
        box=box,
        vel=vel,
        score=np.ones((1, T, N), np.float32),
        label=np.zeros((1, T, N), np.int32),
        valid=valid,
        frame_valid=np.ones((1, T), bool),
    )
    gt = SceneGT(
        box=gbox,
        vel=np.zeros((T, G, 2)),
        track_id=np.tile(np.array([7, 9]), (T, 1)),
        label=np.zeros((T, G), np.int32),
        valid=np.ones((T, G), bool),
    )
    meta = SceneMeta(
        "s0", [str(t) for t in range(T)], [t * 100_000 for t in range(T)], (0, 0, 0), ("car", "bus")
    )
    return dets, [gt], [meta]


def test_estimate_hand_computed():
    dets, gts, metas = _hand_case()
    cov = covariance.estimate(
        dets, gts, metas, ("car", "bus"), has_velocity=True,
        settings=EstimateCovariance(p0_velocity="pt", min_samples=2),
    )
    r = np.diag(cov.R[0])
    # x errors [.1,-.1,.1,-.1,.2,.2,.2,.2]: mean .1, squared deviations sum .12 over 8
    assert r[0] == pytest.approx(0.015, abs=1e-7)
    assert r[1] == pytest.approx(0.0, abs=1e-6) and r[1] > 0  # floored, never singular
    yaw_b = 2 * np.pi - 6.0  # -3.0 - 3.0 wrapped
    assert r[3] == pytest.approx(yaw_b**2 / 4, rel=1e-5)  # errors [0]*4 + [yaw_b]*4
    assert r[7] == pytest.approx(0.3**2 / 4, rel=1e-5)  # velocity errors [.3]*4 + [0]*4
    q = np.diag(cov.Q[0])
    # second differences of x: A (0, 1), B (0, 0) -> var([0, 1, 0, 0]) = 0.1875
    assert q[0] == pytest.approx(0.1875) and q[7] == pytest.approx(0.1875)
    np.testing.assert_allclose(q[[4, 5, 6]], 0.0)
    p0 = np.diag(cov.P0[0])
    np.testing.assert_allclose(p0[:7], r[:7])
    # frame-to-frame change of the x error: A (-.2, .2, -.2), B (0, 0, 0): E[x^2] = .02, mean -.2/6
    assert p0[7] == pytest.approx(0.02 - (0.2 / 6) ** 2, rel=1e-5)
    assert cov.counts["car"]["err"] == 8
    # class "bus" is absent (no detection, no GT): the pooled statistics (= car's here), no warning
    np.testing.assert_allclose(cov.R[1], cov.R[0])
    assert cov.absent == ("bus",) and cov.fallbacks == ()
    np.testing.assert_array_equal(cov.obs_mask, np.ones(9))


def test_estimate_options_gt_motion_raw_yaw_no_velocity():
    dets, gts, metas = _hand_case()
    cov = covariance.estimate(
        dets,
        gts,
        metas,
        ("car",),
        has_velocity=False,
        settings=EstimateCovariance(p0_velocity="gt_motion", yaw_residual="raw", min_samples=2),
    )
    p0 = np.diag(cov.P0[0])
    # GT first differences of x: A (1, 1, 2), B (0, 0, 0) -> mean square 1
    assert p0[7] == pytest.approx(1.0)
    assert np.diag(cov.R[0])[3] == pytest.approx(36.0 / 4)  # raw error -6.0 on B's 4 frames
    np.testing.assert_array_equal(cov.obs_mask, [1, 1, 1, 1, 1, 1, 1, 0, 0])
    cov = covariance.estimate(
        dets, gts, metas, ("car",), has_velocity=False,
        settings=EstimateCovariance(p0_velocity="pt", yaw_residual="mod_pi", min_samples=2),
    )
    assert np.diag(cov.R[0])[3] == pytest.approx((2 * np.pi - 6.0) ** 2 / 4, rel=1e-5)
    with pytest.raises(InputError):  # the settings validate the option on construction now
        covariance.estimate(dets, gts, metas, ("car",), has_velocity=False,
                            settings=EstimateCovariance(p0_velocity="pt", yaw_residual="nope"))


def test_estimate_too_few_samples_warns_and_falls_back():
    dets, gts, metas = _hand_case()
    # car has 8 matched pairs < 100: pooled (car only, also < 100) -> default_variance, warned + counted
    with pytest.warns(UserWarning, match="pooled"):
        cov = covariance.estimate(
            dets, gts, metas, ("car",), has_velocity=False,
            settings=EstimateCovariance(p0_velocity="pt", min_samples=100, default_variance=0.5),
        )
    np.testing.assert_allclose(np.diag(cov.R[0])[:7], 0.5)
    np.testing.assert_allclose(np.diag(cov.Q[0])[:4], 0.5)
    assert "car:err" in cov.fallbacks and "car:accel" in cov.fallbacks and cov.absent == ()


def test_estimate_empty_split_uses_default():
    dets, gts, metas = _hand_case()
    dets = dets.replace(valid=np.zeros_like(dets.valid))
    gts = [SceneGT(g.box, g.vel, g.track_id, g.label, np.zeros_like(g.valid)) for g in gts]
    cov = covariance.estimate(dets, gts, metas, ("car",), has_velocity=False,
                              settings=EstimateCovariance(p0_velocity="pt", default_variance=0.5))
    assert np.all(np.isfinite(cov.R)) and np.diag(cov.R[0])[0] == 0.5 and cov.absent == ("car",)


def test_write_and_load_file_round_trip(tmp_path):
    dets, gts, metas = _hand_case()
    cov = covariance.estimate(dets, gts, metas, ("car",), has_velocity=True,
                              settings=EstimateCovariance(p0_velocity="pt", min_samples=2))
    path = tmp_path / "cov.yaml"
    covariance.write_file(path, cov, name="hand", description="test", extra={"counts": cov.counts})
    back = covariance.load_file(path, ("Car",))
    np.testing.assert_allclose(back.P0, cov.P0, rtol=1e-12)
    np.testing.assert_allclose(back.R, cov.R, rtol=1e-12)
    np.testing.assert_array_equal(back.obs_mask, cov.obs_mask)
    with pytest.raises(FileNotFoundError):
        covariance.load_file(tmp_path / "missing.yaml", ("car",))


# ---------------------------------------------------------------------------------------------
# estimation on KITTI train vs an independent per-object loop over the raw files

KITTI_TRAIN = ("0000", "0002", "0003", "0004", "0005", "0007", "0009", "0011", "0017", "0020")


def _to_tracking(h, w, length, x, y, z, ry):
    """KITTI camera-rect bottom centre -> tracking frame (x, y = BEV, z up centre, yaw = -rot_y)."""
    return np.array([x, z, -(y - h / 2.0), -ry, length, w, h])


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _reference_kitti(root: Path, category: str):
    """Straightforward loops over the raw KITTI files (labels + PointRCNN), PT statistics."""
    errs, changes, accels, motions = [], [], [], []
    for seq in KITTI_TRAIN:
        gt = defaultdict(dict)  # frame -> id -> box
        for line in (root / "labels" / f"{seq}.txt").read_text().splitlines():
            f = line.split()
            if f[2] != category:
                continue
            gt[int(f[0])][int(f[1])] = _to_tracking(*map(float, f[10:17]))
        det = defaultdict(list)
        for line in (
            (root / "detections" / "pointrcnn" / f"{category}_val" / f"{seq}.txt").read_text().splitlines()
        ):
            f = [float(v) for v in line.split(",")]
            det[int(f[0])].append(_to_tracking(*f[7:14]))
        prev_err = {}
        for frame in sorted(set(gt) | set(det)):
            cur_err = {}
            ids = list(gt[frame])
            if ids and det[frame]:
                d = np.array(det[frame])
                g = np.array([gt[frame][i] for i in ids])
                dist = np.sqrt((d[:, None, 0] - g[None, :, 0]) ** 2 + (d[:, None, 1] - g[None, :, 1]) ** 2)
                for r, c in zip(*linear_sum_assignment(dist), strict=True):
                    if dist[r, c] < 2.0:
                        e = d[r] - g[c]
                        e[3] = _wrap(e[3])
                        errs.append(e)
                        cur_err[ids[c]] = e
                        if ids[c] in prev_err and frame - 1 == prev_err[ids[c]][0]:
                            changes.append((e - prev_err[ids[c]][1])[:4])
            prev_err.update({k: (frame, v) for k, v in cur_err.items()})
            for i, b in gt[frame].items():
                if i in gt.get(frame - 1, {}):
                    m = b[:4] - gt[frame - 1][i][:4]
                    m[3] = _wrap(m[3])
                    motions.append(m)
                    if i in gt.get(frame - 2, {}):
                        m0 = gt[frame - 1][i][:4] - gt[frame - 2][i][:4]
                        m0[3] = _wrap(m0[3])
                        a = m - m0
                        a[3] = _wrap(a[3])
                        accels.append(a)
    return (
        np.var(errs, axis=0),
        np.var(changes, axis=0),
        np.var(accels, axis=0),
        np.mean(np.square(motions), axis=0),
        len(errs),
    )


@pytest.mark.kitti
@pytest.mark.parametrize("category", ["Car", "Cyclist"])
def test_estimate_kitti_train_matches_independent_loop(kitti_dir, category):
    kitti = pytest.importorskip("mmot_jax.data.kitti")
    dets, metas, gts = kitti.load_sequences(kitti_dir, list(KITTI_TRAIN), category)
    classes = metas[0].classes
    c = list(classes).index(category)
    cov_pt = covariance.estimate(dets, gts, metas, classes, has_velocity=False,
                                 settings=EstimateCovariance(p0_velocity="pt"))
    cov_gm = covariance.estimate(dets, gts, metas, classes, has_velocity=False,
                                 settings=EstimateCovariance(p0_velocity="gt_motion"))
    r_ref, change_ref, accel_ref, motion_ref, n_err = _reference_kitti(kitti_dir, category)
    assert cov_pt.counts[category]["err"] == n_err
    np.testing.assert_allclose(np.diag(cov_pt.R[c])[:7], r_ref, rtol=1e-4)
    np.testing.assert_allclose(np.diag(cov_pt.P0[c])[7:], change_ref, rtol=1e-4)
    np.testing.assert_allclose(np.diag(cov_pt.Q[c])[:4], accel_ref, rtol=1e-4)
    np.testing.assert_allclose(np.diag(cov_gm.P0[c])[7:], motion_ref, rtol=1e-4)
    for cov in (cov_pt, cov_gm):
        for mat in (cov.P0[c], cov.Q[c], cov.R[c]):
            assert np.all(np.isfinite(mat)) and np.linalg.eigvalsh(mat).min() >= 0
        assert np.linalg.eigvalsh(cov.R[c][:7, :7]).min() > 0
