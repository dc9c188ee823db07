"""Rotated-box geometry against shapely polygons and hand-computed cases."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from shapely.geometry import Polygon

from mmot_jax import geometry

NUM_RANDOM_PAIRS = 3000
ATOL_F32 = 1e-5
ATOL_F64 = 1e-9


def _corners_np(box: np.ndarray) -> np.ndarray:
    """Independent float64 BEV corners of one box (x, y, z, yaw, l, w, h) -> [4, 2]."""
    c, s = math.cos(box[3]), math.sin(box[3])
    hl, hw = box[4] / 2, box[5] / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    return local @ np.array([[c, s], [-s, c]]) + box[:2]


def _reference(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """(BEV IoU, 3D IoU, AB3DMOT 3D GIoU) of one pair from shapely polygons."""
    pa, pb = Polygon(_corners_np(a)), Polygon(_corners_np(b))
    inter = pa.intersection(pb).area
    lo_a, hi_a = a[2] - a[6] / 2, a[2] + a[6] / 2
    lo_b, hi_b = b[2] - b[6] / 2, b[2] + b[6] / 2
    overlap = max(0.0, min(hi_a, hi_b) - max(lo_a, lo_b))
    enclosing = max(hi_a, hi_b) - min(lo_a, lo_b)
    i3 = inter * overlap
    u3 = a[4] * a[5] * a[6] + b[4] * b[5] * b[6] - i3
    c3 = pa.union(pb).convex_hull.area * enclosing
    return inter / (pa.area + pb.area - inter), i3 / u3, i3 / u3 - (c3 - u3) / c3


def _random_pairs(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random overlapping-ish pairs, with identical, parallel and perpendicular subsets."""
    rng = np.random.default_rng(seed)

    def boxes() -> np.ndarray:
        b = np.zeros((n, 7))
        b[:, 0:2] = rng.uniform(-3, 3, (n, 2))
        b[:, 2] = rng.uniform(-1, 1, n)
        b[:, 3] = rng.uniform(-4, 4, n)
        b[:, 4:7] = rng.uniform(0.3, 5, (n, 3))
        return b

    a, b = boxes(), boxes()
    k = n // 10
    b[:k] = a[:k]  # identical
    b[k : 2 * k, 3] = a[k : 2 * k, 3]  # parallel
    b[2 * k : 3 * k, 3] = a[2 * k : 3 * k, 3] + np.pi / 2  # perpendicular
    b[3 * k : 4 * k, :2] = a[3 * k : 4 * k, :2]  # same centre, other yaw/size
    return a, b


@pytest.fixture(scope="module")
def random_case() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a, b = _random_pairs(0, NUM_RANDOM_PAIRS)
    ref = np.array([_reference(x, y) for x, y in zip(a, b, strict=True)])
    return a, b, ref


PAIR_FUNCS = (geometry.iou_bev_pairs, geometry.iou_3d_pairs, geometry.giou_3d_pairs)


@pytest.mark.parametrize("which", [0, 1, 2], ids=["bev", "iou3d", "giou3d"])
def test_random_pairs_float32_match_shapely(random_case, which):
    a, b, ref = random_case
    got = np.asarray(jax.jit(PAIR_FUNCS[which])(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, ref[:, which], atol=ATOL_F32)


@pytest.mark.parametrize("which", [0, 1, 2], ids=["bev", "iou3d", "giou3d"])
def test_random_pairs_float64_match_shapely(random_case, which):
    a, b, ref = random_case
    with jax.enable_x64(True):
        got = np.asarray(PAIR_FUNCS[which](jnp.asarray(a), jnp.asarray(b)))
        assert got.dtype == np.float64
    np.testing.assert_allclose(got, ref[:, which], atol=ATOL_F64)


def test_matrices_equal_pairs_and_shapely():
    rng = np.random.default_rng(1)

    def boxes(n: int) -> np.ndarray:
        parts = [rng.uniform(-2, 2, (n, 3)), rng.uniform(-4, 4, (n, 1)), rng.uniform(0.5, 4, (n, 3))]
        return np.concatenate(parts, axis=1)

    a, b = boxes(7), boxes(5)
    ref = np.array([[_reference(x, y) for y in b] for x in a])  # [7, 5, 3]
    mats = (geometry.iou_bev_matrix, geometry.iou_3d_matrix, geometry.giou_3d_matrix)
    for k, fn in enumerate(mats):
        got = np.asarray(fn(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
        assert got.shape == (7, 5)
        np.testing.assert_allclose(got, ref[..., k], atol=ATOL_F32)


@pytest.mark.parametrize("n,m", [(0, 0), (0, 3), (3, 0), (1, 1), (1, 4)])
def test_matrix_shapes_including_empty(n, m):
    a = jnp.ones((n, 7))
    b = jnp.ones((m, 7))
    for fn in (geometry.iou_bev_matrix, geometry.iou_3d_matrix, geometry.giou_3d_matrix):
        assert fn(a, b).shape == (n, m)


def _box(x=0.0, y=0.0, z=0.0, yaw=0.0, l=2.0, w=2.0, h=2.0):  # noqa: E741
    return np.array([x, y, z, yaw, l, w, h], np.float32)


# Hand-computed cases: (box a, box b, BEV IoU, 3D IoU, GIoU).
HAND_CASES = {
    "identical": (_box(), _box(), 1.0, 1.0, 1.0),
    # Unit overlap of two 2x2 squares shifted by 1 in x: I = 2, U = 6, hull = 3 x 2 = 6.
    "half_shift": (_box(), _box(x=1.0), 2 / 6, 2 / 6, 2 / 6),
    # Touching along an edge: I = 0, hull = 4 x 2 = 8 = union.
    "touching": (_box(), _box(x=2.0), 0.0, 0.0, 0.0),
    # Disjoint by a gap of 2: hull 6 x 2 = 12, union 8 -> GIoU = -4/12.
    "disjoint": (_box(), _box(x=4.0), 0.0, 0.0, -4 / 12),
    # Square rotated by 45 deg on a square of the same centre: octagon area 8(sqrt2 - 1).
    "rot45": (
        _box(),
        _box(yaw=math.pi / 4),
        8 * (math.sqrt(2) - 1) / (8 - 8 * (math.sqrt(2) - 1)),
        8 * (math.sqrt(2) - 1) / (8 - 8 * (math.sqrt(2) - 1)),
        None,
    ),
    # Contained: 1x1 inside 2x2, heights equal: I = 1*2, U = 8.
    "contained": (_box(), _box(l=1.0, w=1.0), 0.25, 0.25, 0.25),
    # Same BEV box, vertical shift of half the height: overlap 1 of 2 -> 3D IoU = 4 / (16 - 4).
    "vertical_shift": (_box(), _box(z=1.0), 1.0, 4 / 12, 4 / 12 - (12 - 12) / 12),
    # Yaw by pi is the same rectangle.
    "yaw_pi": (_box(l=4.0, w=1.0), _box(l=4.0, w=1.0, yaw=math.pi), 1.0, 1.0, 1.0),
}


@pytest.mark.parametrize("name", sorted(HAND_CASES))
def test_hand_cases(name):
    a, b, bev, iou3d, giou = HAND_CASES[name]
    a, b = jnp.asarray(a), jnp.asarray(b)
    np.testing.assert_allclose(geometry.iou_bev_pairs(a, b), bev, atol=ATOL_F32)
    np.testing.assert_allclose(geometry.iou_3d_pairs(a, b), iou3d, atol=ATOL_F32)
    if giou is not None:
        np.testing.assert_allclose(geometry.giou_3d_pairs(a, b), giou, atol=ATOL_F32)
    # Symmetry.
    np.testing.assert_allclose(geometry.iou_3d_pairs(b, a), iou3d, atol=ATOL_F32)


def test_zero_size_padding_boxes_are_finite_zero():
    pad = jnp.zeros((3, 7))
    real = jnp.asarray(np.stack([_box(), _box(x=0.5), _box(yaw=1.0)]))
    for fn in (geometry.iou_bev_matrix, geometry.iou_3d_matrix):
        for x, y in ((pad, pad), (pad, real), (real, pad)):
            out = np.asarray(fn(x, y))
            assert np.all(np.isfinite(out)) and np.all(out == 0.0)
    out = np.asarray(geometry.giou_3d_matrix(pad, real))
    assert np.all(np.isfinite(out))
    # A zero-size box inside another box: intersection 0, enclosing = union = the real box -> 0.
    np.testing.assert_allclose(out, 0.0, atol=ATOL_F32)


def test_far_from_origin_float32():
    # Pair-centred arithmetic keeps float32 exact enough at kilometre offsets.
    a = _box(x=2000.0, y=-1500.0, yaw=0.3, l=4.5, w=1.9, h=1.6)
    b = _box(x=2000.7, y=-1500.2, yaw=0.35, l=4.4, w=1.8, h=1.5)
    ref = _reference(a.astype(np.float64), b.astype(np.float64))
    got = [float(f(jnp.asarray(a), jnp.asarray(b))) for f in PAIR_FUNCS]
    np.testing.assert_allclose(got, ref, atol=1e-4)


def test_jit_vmap_consistent():
    a, b = _random_pairs(2, 40)
    a = jnp.asarray(a.reshape(4, 10, 7), jnp.float32)
    b = jnp.asarray(b.reshape(4, 10, 7), jnp.float32)
    batched = jax.vmap(geometry.iou_3d_matrix)(a, b)  # [4, 10, 10]
    for s in range(4):
        np.testing.assert_allclose(batched[s], geometry.iou_3d_matrix(a[s], b[s]), atol=1e-6)


def test_box_corners_bev():
    box = jnp.asarray(_box(x=1.0, y=2.0, yaw=math.pi / 2, l=4.0, w=2.0))
    corners = np.asarray(geometry.box_corners_bev(box))
    # Length axis along +y after a quarter turn: front-left corner at (x - w/2, y + l/2).
    np.testing.assert_allclose(corners, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-6)
    # Counter-clockwise: positive shoelace area.
    x, y = corners[:, 0], corners[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0


def test_box_corners_batched_shape():
    assert geometry.box_corners_bev(jnp.zeros((2, 3, 7))).shape == (2, 3, 4, 2)


@pytest.mark.parametrize(
    "angle,expected",
    [(0.0, 0.0), (math.pi, -math.pi), (-math.pi, -math.pi), (3 * math.pi, -math.pi), (7.0, 7.0 - 2 * math.pi),
     (-3.9, -3.9 + 2 * math.pi), (1.0, 1.0)],
)
def test_wrap_angle(angle, expected):
    with jax.enable_x64(True):
        got = float(geometry.wrap_angle(jnp.asarray(angle)))
    assert -math.pi <= got < math.pi
    assert got == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_range_float32():
    a = jnp.linspace(-50.0, 50.0, 10001, dtype=jnp.float32)
    w = np.asarray(geometry.wrap_angle(a))
    assert np.all(w >= -np.float32(math.pi)) and np.all(w < np.float32(math.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(np.asarray(a)), atol=1e-4)


@pytest.mark.parametrize(
    "angle,expected",
    [(0.0, 0.0), (math.pi, -math.pi), (-math.pi, -math.pi), (3 * math.pi, -math.pi), (7.0, 7.0 - 2 * math.pi),
     (-3.9, -3.9 + 2 * math.pi), (1.0, 1.0)],
)
def test_wrap_angle_np(angle, expected):
    """The NumPy twin (host code) on the hand cases of the JAX form."""
    got = float(geometry.wrap_angle_np(np.float64(angle)))
    assert -math.pi <= got < math.pi
    assert got == pytest.approx(expected, abs=1e-12)


def test_wrap_angle_np_mod_rounding_up_stays_half_open():
    a = np.nextafter(-math.pi, -4.0)  # a + pi = -4e-16: np.mod rounds it up to exactly 2 pi
    got = float(geometry.wrap_angle_np(a))
    assert -math.pi <= got < math.pi
    assert math.sin(got) == pytest.approx(math.sin(a), abs=1e-12)
    assert math.cos(got) == pytest.approx(math.cos(a), abs=1e-12)


def test_wrap_angle_np_equals_the_jax_form_float32():
    a = np.linspace(-50.0, 50.0, 10001, dtype=np.float32)
    np.testing.assert_array_equal(geometry.wrap_angle_np(a), np.asarray(geometry.wrap_angle(jnp.asarray(a))))


@pytest.mark.parametrize("chunk", [None, 1, 7])
def test_gated_iou_matrix_equals_dense_pairs_in_a_crowd(chunk):
    # A crowd with many overlapping pairs (more than one round of every chunk size), far-apart
    # pairs, zero-size padding and vertically disjoint pairs: the gated matrix equals the dense
    # pairwise evaluation, and under vmap too (the rounds follow the largest count in the batch).
    rng = np.random.default_rng(7)

    def boxes(n: int, spread: float) -> np.ndarray:
        parts = [rng.uniform(-spread, spread, (n, 2)), rng.uniform(-1, 1, (n, 1)),
                 rng.uniform(-4, 4, (n, 1)), rng.uniform(0.5, 5, (n, 3))]
        return np.concatenate(parts, axis=1).astype(np.float32)

    a = np.stack([boxes(9, 3.0), boxes(9, 40.0)])  # [2, 9, 7]: crowded scene, sparse scene
    b = np.stack([boxes(13, 3.0), boxes(13, 40.0)])
    a[:, -2:] = 0.0  # padding rows
    b[1, 0, 2] = 50.0  # vertically far from everything
    for s in range(2):
        dense = np.asarray(geometry.iou_3d_pairs(jnp.asarray(a[s])[:, None], jnp.asarray(b[s])[None]))
        got = np.asarray(geometry.iou_3d_matrix(jnp.asarray(a[s]), jnp.asarray(b[s]), chunk=chunk))
        np.testing.assert_allclose(got, dense, atol=1e-6)
        # Every pair the gate drops has IoU 0 (the gate is conservative).
        dropped = ~np.asarray(geometry.may_overlap_3d(jnp.asarray(a[s]), jnp.asarray(b[s])))
        assert np.all(dense[dropped] == 0.0)
    assert int(np.asarray(geometry.may_overlap_3d(jnp.asarray(a[0]), jnp.asarray(b[0]))).sum()) > 13
    gated = jax.vmap(lambda x, y: geometry.iou_3d_matrix(x, y, chunk=chunk))
    batched = gated(jnp.asarray(a), jnp.asarray(b))
    for s in range(2):
        single = geometry.iou_3d_matrix(jnp.asarray(a[s]), jnp.asarray(b[s]))
        np.testing.assert_allclose(batched[s], single, atol=1e-6)


def test_iou_and_giou_matrices_with_a_keep_mask_compute_only_the_kept_pairs():
    # A tracker passes its same-class pairs of live tracks: the kept pairs equal the dense pairwise
    # values (checked against shapely above), every other pair is 0.
    rng = np.random.default_rng(11)
    a = np.concatenate([rng.uniform(-3, 3, (8, 2)), rng.uniform(-1, 1, (8, 1)), rng.uniform(-4, 4, (8, 1)),
                        rng.uniform(0.5, 5, (8, 3))], axis=1).astype(np.float32)
    b = np.concatenate([rng.uniform(-3, 3, (11, 2)), rng.uniform(-1, 1, (11, 1)), rng.uniform(-4, 4, (11, 1)),
                        rng.uniform(0.5, 5, (11, 3))], axis=1).astype(np.float32)
    keep = rng.random((8, 11)) < 0.4
    for matrix, pairs in ((geometry.iou_3d_matrix, geometry.iou_3d_pairs),
                          (geometry.giou_3d_matrix, geometry.giou_3d_pairs)):
        dense = np.asarray(pairs(jnp.asarray(a)[:, None], jnp.asarray(b)[None]))
        got = np.asarray(matrix(jnp.asarray(a), jnp.asarray(b), keep=jnp.asarray(keep)))
        np.testing.assert_allclose(got[keep], dense[keep], atol=1e-6)
        assert np.all(got[~keep] == 0.0)
        assert np.abs(dense[keep]).max() > 0.05  # the kept pairs include real overlaps / GIoU values
