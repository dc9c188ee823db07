"""FeatureSource: seeded expansion of latents (shapes, jit/vmap, padding, camera one-hot) and real
feature files aligned with the tracker's padded detections (scenes_from_json), bad files."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax.data import features as F
from mmot_jax.data import nuscenes
from mmot_jax.errors import InputError


def _latents(shape, l3=8, l2=6, seed=0):
    rng = np.random.default_rng(seed)
    cam = rng.integers(-1, 6, shape).astype(np.int8)
    return {"latent3d": rng.standard_normal((*shape, l3)).astype(np.float32),
            "latent2d": rng.standard_normal((*shape, l2)).astype(np.float32), "camera": cam}


@pytest.mark.parametrize("sizes", [dict(f3d_channels=512, f3d_spatial=3, f2d_dim=1024),
                                   dict(f3d_channels=4, f3d_spatial=1, f2d_dim=5)])
@pytest.mark.parametrize("shape", [(0,), (1,), (3, 5)])
def test_synthetic_expand_shapes_jit_and_vmap(sizes, shape):
    src = F.SyntheticFeatureSource.create(seed=3, dim3d=8, dim2d=6, **sizes)
    inp = _latents(shape)
    f3d, f2d = src.expand(inp)
    k = sizes["f3d_spatial"]
    assert f3d.shape == (*shape, sizes["f3d_channels"], k, k)
    assert f2d.shape == (*shape, sizes["f2d_dim"] + 6) and src.f2d_dim == sizes["f2d_dim"] + 6
    j3, j2 = jax.jit(lambda s, i: s.expand(i))(src, inp)
    np.testing.assert_allclose(j3, f3d, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(j2, f2d, rtol=1e-5, atol=1e-5)
    if len(shape) == 2:
        v3, v2 = jax.vmap(src.expand)(inp)
        np.testing.assert_allclose(v3, f3d, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(v2, f2d, rtol=1e-5, atol=1e-5)


def test_camera_one_hot_padding_and_no_camera():
    src = F.SyntheticFeatureSource.create(seed=0, dim3d=8, dim2d=6, f3d_channels=4, f2d_dim=7)
    inp = _latents((50,))
    inp["latent3d"][:5] = 0.0  # padding slots: zero latents, no camera
    inp["latent2d"][:5] = 0.0
    inp["camera"][:5] = F.NO_CAMERA
    f3d, f2d = map(np.asarray, src.expand(inp))
    cam = inp["camera"].astype(int)
    expected = np.where((cam >= 0)[:, None], np.eye(6)[np.clip(cam, 0, 5)], 0.0)
    np.testing.assert_array_equal(f2d[:, -6:], expected)
    unseen = cam < 0
    assert unseen.sum() > 5
    assert np.all(f2d[unseen] == 0.0)  # no camera: zero image feature and all-zero one-hot
    assert np.all(f3d[:5] == 0.0)
    assert np.all(f2d[~unseen, :-6].sum(1) > 0)  # ReLU of a Gaussian projection: never all zero here


def test_projection_is_seeded():
    a = F.SyntheticFeatureSource.create(seed=1, dim3d=8, dim2d=6, f3d_channels=4, f2d_dim=5)
    b = F.SyntheticFeatureSource.create(seed=1, dim3d=8, dim2d=6, f3d_channels=4, f2d_dim=5)
    c = F.SyntheticFeatureSource.create(seed=2, dim3d=8, dim2d=6, f3d_channels=4, f2d_dim=5)
    np.testing.assert_array_equal(a.w3d, b.w3d)
    assert not np.allclose(a.w3d, c.w3d)


def test_expansion_preserves_latent_distances():
    """Nearby latents give nearby features: the projection keeps the identity information."""
    src = F.SyntheticFeatureSource.create(seed=0, dim3d=16, dim2d=16, f3d_channels=64, f2d_dim=256)
    rng = np.random.default_rng(0)
    base = rng.standard_normal((200, 16)) / 4
    near = base + 0.02 * rng.standard_normal(base.shape)
    far = rng.standard_normal((200, 16)) / 4
    cam = np.zeros(200, np.int8)

    def f(z):
        return np.asarray(src.expand({"latent3d": z, "latent2d": z, "camera": cam})[0]).reshape(200, -1)

    d_near = np.linalg.norm(f(base) - f(near), axis=1)
    d_far = np.linalg.norm(f(base) - f(far), axis=1)
    assert np.median(d_near) < 0.2 * np.median(d_far)


# ---------------------------------------------------------------------------------------------
# Real feature files: alignment with scenes_from_json


def _scene_files(tmp_path):
    """Two scenes, 2-3 frames, boxes including a non-tracking class (barrier) and an empty frame."""
    rng = np.random.default_rng(0)
    gt = {"scenes": {}, "frames": {}, "ego_poses": {}}
    results = {}
    for s in range(2):
        scene = f"scene{s}"
        gt["scenes"][scene] = []
        gt["frames"][scene] = []
        for t in range(3 - s):
            tok = f"s{s}f{t}"
            gt["frames"][scene].append({"sample_token": tok, "timestamp": 1_000_000 + 500_000 * t,
                                        "frame_index": t})
            gt["ego_poses"][tok] = [1000.0 + s, 500.0, 0.0]
            boxes = []
            n = 0 if (s, t) == (0, 1) else int(rng.integers(2, 6))
            for i in range(n):
                name = "barrier" if i == 1 else ["car", "pedestrian", "truck"][i % 3]
                boxes.append({"sample_token": tok, "translation": [1000.0 + i, 500.0 + t, 1.0],
                              "size": [2.0, 4.0, 1.5], "rotation": [1.0, 0.0, 0.0, 0.0],
                              "velocity": [0.0, 0.0], "detection_name": name,
                              "detection_score": float(round(rng.uniform(0.05, 0.95), 4)),
                              "attribute_name": ""})
            results[tok] = boxes
    det = {"meta": {"use_lidar": True}, "results": results}
    (tmp_path / "det.json").write_text(json.dumps(det))
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    return det, gt


def _real_npz(det, path, c3=(2, 1, 1), f2=5, shuffle=True):
    """Real-feature file whose f2d[:, 0] is the box's detection score (an independent alignment check)."""
    tokens = sorted(det["results"])
    rows = [(ti, bi, b["detection_score"]) for ti, tok in enumerate(tokens)
            for bi, b in enumerate(det["results"][tok])]
    order = np.random.default_rng(1).permutation(len(rows)) if shuffle else np.arange(len(rows))
    rows = [rows[i] for i in order]
    f2d = np.zeros((len(rows), f2), np.float32)
    f2d[:, 0] = [r[2] for r in rows]
    np.savez(path, sample_tokens=np.array(tokens), sample_index=np.array([r[0] for r in rows], np.int32),
             box_index=np.array([r[1] for r in rows], np.int32),
             f3d=np.ones((len(rows), *c3), np.float32), f2d=f2d)


def test_npz_features_align_with_scenes_from_json(tmp_path):
    det, gt = _scene_files(tmp_path)
    _real_npz(det, tmp_path / "feat.npz")
    dets, metas, _ = nuscenes.scenes_from_json(str(tmp_path / "det.json"), str(tmp_path / "gt.json"))
    t, n = dets.box.shape[-3], dets.box.shape[-2]
    src, inp = F.load_inputs(tmp_path / "feat.npz", metas, t, n)
    assert isinstance(src, F.NpzFeatureSource) and src.f3d_shape == (2, 1, 1) and src.f2d_dim == 5
    assert inp["f2d"].shape == (2, t, n, 5) and inp["f3d"].shape == (2, t, n, 2, 1, 1)
    valid = np.asarray(dets.valid)
    np.testing.assert_allclose(inp["f2d"][..., 0][valid], np.asarray(dets.score)[valid], rtol=1e-6)
    assert np.all(inp["f3d"][~valid] == 0) and np.all(inp["f3d"][valid] == 1)
    f3d, f2d = jax.jit(lambda s, i: s.expand(i))(src, inp)
    assert f3d.shape == inp["f3d"].shape and jnp.allclose(f2d, inp["f2d"])


def test_missing_row_is_a_clear_error(tmp_path):
    det, _ = _scene_files(tmp_path)
    _real_npz(det, tmp_path / "feat.npz", shuffle=False)
    z = dict(np.load(tmp_path / "feat.npz"))
    s1f1 = list(z["sample_tokens"]).index("s1f1")
    keep = ~((z["sample_index"] == s1f1) & (z["box_index"] == 0))  # box 0 is a tracked class
    z = {k: (v[keep] if k != "sample_tokens" else v) for k, v in z.items()}
    np.savez(tmp_path / "short.npz", **z)
    dets, metas, _ = nuscenes.scenes_from_json(str(tmp_path / "det.json"), str(tmp_path / "gt.json"))
    with pytest.raises(InputError, match=r"short\.npz.*sample s1f1.*box_index"):
        F.load_inputs(tmp_path / "short.npz", metas, dets.box.shape[-3], dets.box.shape[-2])


@pytest.mark.parametrize("bad, match", [
    (dict(f3d=np.ones((3, 2, 1), np.float32)), r"bad\.npz: array 'f3d' has shape"),
    (dict(f2d=np.ones((2, 5), np.float32)), r"bad\.npz: array 'f2d' has shape"),
    (dict(box_index=np.zeros(3, np.float32)), r"bad\.npz: array 'box_index' must be integer"),
    (dict(sample_index=np.array([0, 0, 9], np.int32)), r"bad\.npz: array 'sample_index' out of range"),
])
def test_bad_real_feature_files(tmp_path, bad, match):
    arrays = dict(sample_tokens=np.array(["a"]), sample_index=np.zeros(3, np.int32),
                  box_index=np.arange(3, dtype=np.int32), f3d=np.ones((3, 2, 1, 1), np.float32),
                  f2d=np.ones((3, 5), np.float32))
    arrays.update(bad)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match=match):
        F.read_feature_file(tmp_path / "bad.npz")


def test_missing_array_and_missing_file(tmp_path):
    np.savez(tmp_path / "bad.npz", sample_tokens=np.array(["a"]), sample_index=np.zeros(1, np.int32),
             box_index=np.zeros(1, np.int32), f3d=np.ones((1, 2, 1, 1), np.float32))
    with pytest.raises(InputError, match=r"bad\.npz: missing array 'f2d'"):
        F.read_feature_file(tmp_path / "bad.npz")
    with pytest.raises(InputError, match="not found"):
        F.read_feature_file(tmp_path / "none.npz")


def test_wrong_feature_size_for_source(tmp_path):
    src = F.NpzFeatureSource(f3d_shape=(512, 3, 3), f2d_dim=1030)
    data = {"f3d": np.ones((2, 4, 3, 3)), "f2d": np.ones((2, 1030))}
    with pytest.raises(InputError, match=r"x\.npz: array 'f3d' has per-box shape \(4, 3, 3\), expected"):
        F.check_source_shapes(src, data, "x.npz")
