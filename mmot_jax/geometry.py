"""Rotated-box geometry: yaw wrapping, BEV corners, exact rotated BEV / 3D IoU and AB3DMOT's 3D GIoU.

Boxes are ``(x, y, z, yaw, l, w, h)`` in the tracking frame (``types.py``): centre, z up, ``yaw`` the
heading of the length axis from +x towards +y.  Everything is ``jax.numpy``, jit-able and batched by
broadcasting; it runs in the dtype of its inputs (float64 under ``jax.enable_x64(True)``).

The BEV intersection of two rectangles is exact (up to rounding): Sutherland–Hodgman clipping of one
rectangle by the four half-planes of the other, in a fixed-size vertex buffer.  Degenerate inputs
(identical, touching, disjoint, parallel boxes, zero-size padding boxes) give finite values, no NaN.

Letters: N, M boxes of the two sets; P pairs; K vertex-buffer slots.
"""

from __future__ import annotations

import functools
import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

# A convex polygon clipped by one half-plane gains at most one vertex (4 -> 8 after four clips);
# the spare slots absorb the extra sign changes rounding can create on nearly collinear edges.
MAX_CLIP_VERTICES = 12
# Rectangle corners in the box frame, counter-clockwise: front-left, rear-left, rear-right, front-right
# (units of the half length / half width).
_CORNER_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
# Tolerance of the convex-hull tests, in units of machine epsilon times the squared coordinate scale.
_HULL_TOL_ULPS = 64.0
# Relative slack of the IoU pre-gate's circle test: far above float32 rounding, far below any box size.
_GATE_MARGIN = 1e-3


def wrap_angle(a: jax.Array) -> jax.Array:
    """Wrap angles to [-pi, pi).

    Args:
      a: [...] angles in radians (any finite value).
    Returns:
      [...] the same angles wrapped to [-pi, pi).
    """
    a = jnp.asarray(a)
    wrapped = jnp.mod(a + math.pi, 2.0 * math.pi) - math.pi
    # mod can round up to exactly 2*pi for tiny negative arguments, which would give +pi.
    return jnp.where(wrapped >= math.pi, wrapped - 2.0 * math.pi, wrapped)


def wrap_angle_np(a: np.ndarray) -> np.ndarray:
    """:func:`wrap_angle` for NumPy arrays (host code: loaders, the world generator, estimation)."""
    a = np.asarray(a)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)


def _rotated_corners(box: jax.Array) -> jax.Array:
    """[..., 7] boxes -> [..., 4, 2] BEV corners relative to the box centre (counter-clockwise)."""
    signs = jnp.asarray(_CORNER_SIGNS, dtype=box.dtype)  # [4, 2]
    half = 0.5 * box[..., None, 4:6]  # [..., 1, 2] (l/2, w/2)
    local = signs * half  # [..., 4, 2]
    cos = jnp.cos(box[..., 3])[..., None]
    sin = jnp.sin(box[..., 3])[..., None]
    rx = local[..., 0] * cos - local[..., 1] * sin
    ry = local[..., 0] * sin + local[..., 1] * cos
    return jnp.stack([rx, ry], axis=-1)


@jax.jit
def box_corners_bev(box: jax.Array) -> jax.Array:
    """Bird's-eye-view corners of boxes.

    Args:
      box: [..., 7] boxes (x, y, z, yaw, l, w, h).
    Returns:
      [..., 4, 2] (x, y) corners, counter-clockwise: front-left, rear-left, rear-right, front-right.
    """
    box = jnp.asarray(box)
    return _rotated_corners(box) + box[..., None, 0:2]


def _cross(u: jax.Array, v: jax.Array) -> jax.Array:
    """z component of the cross product of [..., 2] vectors."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def _clip_by_halfplane(
    poly: jax.Array, count: jax.Array, start: jax.Array, end: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One Sutherland–Hodgman step: keep the part of a convex polygon left of the line start->end.

    Args:
      poly: [..., K, 2] vertices; slots >= count are padding.
      count: [...] int number of vertices.
      start, end: [..., 2] the clipping edge (the clip polygon is counter-clockwise).
    Returns:
      (poly [..., K, 2], count [...]) of the clipped polygon.
    """
    slots = poly.shape[-2]
    index = jnp.arange(slots)
    in_poly = index < count[..., None]  # [..., K]
    nxt = jnp.where(index + 1 < count[..., None], index + 1, 0)  # [..., K]
    poly_next = jnp.take_along_axis(poly, nxt[..., None], axis=-2)
    edge = (end - start)[..., None, :]
    side = _cross(edge, poly - start[..., None, :])  # [..., K] >= 0: inside
    side_next = jnp.take_along_axis(side, nxt, axis=-1)
    inside = side >= 0
    crosses = in_poly & (inside != (side_next >= 0))
    # Where the edge crosses the line the two sides have opposite signs: the denominator is non-zero.
    denom = jnp.where(crosses, side - side_next, 1.0)
    t = jnp.where(crosses, side / denom, 0.0)[..., None]
    hit = poly + t * (poly_next - poly)
    # Candidates interleaved (vertex_k, crossing_k) keep the polygon's vertex order.
    cand = jnp.stack([poly, hit], axis=-2).reshape(poly.shape[:-2] + (2 * slots, 2))
    keep = jnp.stack([in_poly & inside, crosses], axis=-1).reshape(poly.shape[:-2] + (2 * slots,))
    kept_before = jnp.cumsum(keep, axis=-1)  # [..., 2K]
    # Compaction as a gather: output slot k takes the first candidate with k + 1 kept up to it.
    source = jnp.sum(kept_before[..., :, None] <= index, axis=-2)  # [..., K]
    source = jnp.minimum(source, 2 * slots - 1)
    new_poly = jnp.take_along_axis(cand, source[..., None], axis=-2)
    new_count = jnp.minimum(kept_before[..., -1], slots).astype(count.dtype)
    return new_poly, new_count


def _polygon_area(poly: jax.Array, count: jax.Array) -> jax.Array:
    """Unsigned shoelace area of [..., K, 2] polygons with ``count`` valid vertices -> [...]."""
    index = jnp.arange(poly.shape[-2])
    nxt = jnp.where(index + 1 < count[..., None], index + 1, 0)
    poly_next = jnp.take_along_axis(poly, nxt[..., None], axis=-2)
    terms = jnp.where(index < count[..., None], _cross(poly, poly_next), 0.0)
    return 0.5 * jnp.abs(jnp.sum(terms, axis=-1))


def _rect_intersection_area(corners_a: jax.Array, corners_b: jax.Array) -> jax.Array:
    """Exact intersection area of counter-clockwise rectangles [..., 4, 2] (broadcast) -> [...]."""
    shape = jnp.broadcast_shapes(corners_a.shape, corners_b.shape)
    corners_a = jnp.broadcast_to(corners_a, shape)
    corners_b = jnp.broadcast_to(corners_b, shape)
    pad = jnp.zeros(shape[:-2] + (MAX_CLIP_VERTICES - 4, 2), corners_a.dtype)
    poly = jnp.concatenate([corners_a, pad], axis=-2)
    count = jnp.full(shape[:-2], 4, dtype=jnp.int32)
    # A scan over the four clipping edges keeps the compiled program (and compile time) small.
    starts = jnp.moveaxis(corners_b, -2, 0)  # [4, ..., 2]
    ends = jnp.moveaxis(jnp.roll(corners_b, -1, axis=-2), -2, 0)

    def clip(carry, edge):
        return _clip_by_halfplane(*carry, *edge), None

    (poly, count), _ = jax.lax.scan(clip, (poly, count), (starts, ends))
    return _polygon_area(poly, count)


def _pair_frames(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """BEV corners of broadcast box pairs in a frame centred on the pair's midpoint.

    Centring keeps float32 cross products small for boxes far from the origin.
    Returns corners_a, corners_b: [..., 4, 2] (broadcast shape of a[..., :1] and b[..., :1]).
    """
    offset = 0.5 * (a[..., 0:2] - b[..., 0:2])
    corners_a = _rotated_corners(a) + offset[..., None, :]
    corners_b = _rotated_corners(b) - offset[..., None, :]
    return corners_a, corners_b


def _safe_ratio(num: jax.Array, den: jax.Array) -> jax.Array:
    """num / den, 0 where den <= 0 (degenerate, zero-size boxes)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), 0.0)


def _bev_terms(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(intersection, area_a, area_b) in BEV for broadcast box pairs."""
    corners_a, corners_b = _pair_frames(a, b)
    area_a = a[..., 4] * a[..., 5]
    area_b = b[..., 4] * b[..., 5]
    inter = _rect_intersection_area(corners_a, corners_b)
    # A zero-size rectangle has no half-planes to clip with; the intersection cannot exceed either area.
    inter = jnp.minimum(inter, jnp.minimum(area_a, area_b))
    return inter, area_a, area_b


def _height_overlap(a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(overlap, enclosing extent) of the vertical intervals z -+ h/2 of broadcast box pairs."""
    top = jnp.minimum(a[..., 2] + 0.5 * a[..., 6], b[..., 2] + 0.5 * b[..., 6])
    bottom = jnp.maximum(a[..., 2] - 0.5 * a[..., 6], b[..., 2] - 0.5 * b[..., 6])
    enc_top = jnp.maximum(a[..., 2] + 0.5 * a[..., 6], b[..., 2] + 0.5 * b[..., 6])
    enc_bottom = jnp.minimum(a[..., 2] - 0.5 * a[..., 6], b[..., 2] - 0.5 * b[..., 6])
    return jnp.maximum(top - bottom, 0.0), jnp.maximum(enc_top - enc_bottom, 0.0)


@jax.jit
def iou_bev_pairs(a: jax.Array, b: jax.Array) -> jax.Array:
    """Rotated BEV IoU of box pairs (broadcasting).

    Args:
      a, b: [..., 7] boxes with broadcast-compatible leading shapes.
    Returns:
      [...] intersection area / union area, 0 for degenerate pairs.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    inter, area_a, area_b = _bev_terms(a, b)
    return _safe_ratio(inter, area_a + area_b - inter)


@jax.jit
def iou_3d_pairs(a: jax.Array, b: jax.Array) -> jax.Array:
    """Rotated 3D IoU of box pairs (broadcasting): BEV intersection x vertical overlap / union volume.

    Args:
      a, b: [..., 7] boxes with broadcast-compatible leading shapes.
    Returns:
      [...] 3D IoU in [0, 1], 0 for degenerate pairs.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    inter_bev, area_a, area_b = _bev_terms(a, b)
    overlap, _ = _height_overlap(a, b)
    inter = inter_bev * overlap
    union = area_a * a[..., 6] + area_b * b[..., 6] - inter
    return _safe_ratio(inter, union)


def _hull_area(points: jax.Array) -> jax.Array:
    """Area of the convex hull of [..., V, 2] points (V small, e.g. 8) -> [...].

    A point is a hull vertex unless it lies in a triangle of three other points (Caratheodory).  The
    test has a small tolerance, so points within rounding of the hull boundary may go either way,
    which changes the area only by rounding; coincident points are never used to exclude each other.
    The hull vertices, sorted by angle around their mean, give the area by the shoelace formula.
    """
    num = points.shape[-2]
    scale = jnp.max(jnp.abs(points), axis=(-2, -1)) + jnp.finfo(points.dtype).tiny
    tol = (_HULL_TOL_ULPS * jnp.finfo(points.dtype).eps * scale**2)[..., None, None]  # area units
    rel = points[..., None, :, :] - points[..., :, None, :]  # [..., p, q, 2]: q - p
    same = jnp.sum(rel**2, axis=-1) <= tol  # [..., p, q] q coincides with p (p itself included)
    signed = _cross(rel[..., :, :, None, :], rel[..., :, None, :, :])  # [..., p, a, b]
    tri = np.asarray(list(itertools.combinations(range(num), 3)))  # [T, 3] static triangle list
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    s_ab, s_bc, s_ca = signed[..., a, b], signed[..., b, c], signed[..., c, a]  # [..., p, T]
    left = (s_ab >= -tol) & (s_bc >= -tol) & (s_ca >= -tol)
    right = (s_ab <= tol) & (s_bc <= tol) & (s_ca <= tol)
    touches = same[..., :, a] | same[..., :, b] | same[..., :, c]
    # A degenerate (collinear) triangle has zero signed areas for every point on its line: only its
    # span may contain a point, so also require the point inside the triangle's bounding box.
    margin = jnp.sqrt(tol)[..., None]  # [..., 1, 1, 1]
    lower = jnp.minimum(jnp.minimum(points[..., a, :], points[..., b, :]), points[..., c, :])  # [..., T, 2]
    upper = jnp.maximum(jnp.maximum(points[..., a, :], points[..., b, :]), points[..., c, :])
    in_box = jnp.all(
        (points[..., :, None, :] >= lower[..., None, :, :] - margin)
        & (points[..., :, None, :] <= upper[..., None, :, :] + margin),
        axis=-1,
    )  # [..., p, T]
    extreme = ~jnp.any((left | right) & in_box & ~touches, axis=-1)  # [..., p]
    count = jnp.sum(extreme, axis=-1)
    weight = extreme[..., None].astype(points.dtype)
    centre = jnp.sum(points * weight, axis=-2) / jnp.maximum(count, 1)[..., None]
    offset = points - centre[..., None, :]
    angle = jnp.where(extreme, jnp.arctan2(offset[..., 1], offset[..., 0]), jnp.inf)
    order = jnp.argsort(angle, axis=-1)
    ordered = jnp.take_along_axis(points, order[..., None], axis=-2)
    return _polygon_area(ordered, count)


@jax.jit
def giou_3d_pairs(a: jax.Array, b: jax.Array) -> jax.Array:
    """AB3DMOT's 3D GIoU of box pairs (broadcasting).

    GIoU = I / U - (C - U) / C with I, U the intersection / union volumes and C the volume of the
    enclosing shape: the convex hull of the two BEV rectangles times the enclosing vertical extent.

    Args:
      a, b: [..., 7] boxes with broadcast-compatible leading shapes.
    Returns:
      [...] GIoU in [-1, 1]; 0 where both boxes are degenerate.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    corners_a, corners_b = _pair_frames(a, b)
    shape = jnp.broadcast_shapes(corners_a.shape, corners_b.shape)
    corners_a = jnp.broadcast_to(corners_a, shape)
    corners_b = jnp.broadcast_to(corners_b, shape)
    area_a = a[..., 4] * a[..., 5]
    area_b = b[..., 4] * b[..., 5]
    inter_bev = jnp.minimum(
        _rect_intersection_area(corners_a, corners_b), jnp.minimum(area_a, area_b)
    )
    overlap, enclosing_height = _height_overlap(a, b)
    inter = inter_bev * overlap
    union = area_a * a[..., 6] + area_b * b[..., 6] - inter
    hull = _hull_area(jnp.concatenate([corners_a, corners_b], axis=-2))
    enclosing = hull * enclosing_height
    return _safe_ratio(inter, union) - _safe_ratio(enclosing - union, enclosing)


@jax.jit
def iou_bev_matrix(a: jax.Array, b: jax.Array) -> jax.Array:
    """Rotated BEV IoU between two box sets.

    Args:
      a: [N, 7] boxes; b: [M, 7] boxes.
    Returns:
      [N, M] IoU.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    return iou_bev_pairs(a[:, None, :], b[None, :, :])


def may_overlap_3d(a: jax.Array, b: jax.Array) -> jax.Array:
    """Conservative [N, M] mask of box pairs whose 3D intersection can be non-zero.

    A pair is kept when the BEV circumscribed circles meet (with a relative margin far above float
    rounding) and the vertical intervals overlap; every other pair has an intersection of exactly 0.
    Zero-size (padding) boxes have zero area, so they are never kept.

    Args:
      a: [N, 7] boxes; b: [M, 7] boxes.
    Returns:
      [N, M] bool.
    """
    radius_a = 0.5 * jnp.hypot(a[:, 4], a[:, 5])  # [N]
    radius_b = 0.5 * jnp.hypot(b[:, 4], b[:, 5])  # [M]
    d2 = jnp.sum((a[:, None, 0:2] - b[None, :, 0:2]) ** 2, axis=-1)  # [N, M]
    reach = (radius_a[:, None] + radius_b[None, :]) * (1.0 + _GATE_MARGIN)
    overlap, _ = _height_overlap(a[:, None, :], b[None, :, :])
    area = (a[:, 4] * a[:, 5])[:, None] * (b[:, 4] * b[:, 5])[None, :]
    return (d2 <= reach * reach) & (overlap > 0) & (area > 0)


def _pairs_on_mask(fn, a: jax.Array, b: jax.Array, keep: jax.Array, chunk: int) -> jax.Array:
    """fn(a_i, b_j) on the pairs where ``keep`` holds, 0 elsewhere, in chunks of ``chunk`` pairs.

    The kept pairs are gathered to the front (a fixed-size nonzero), then evaluated ``chunk`` at a
    time in a while loop that runs ceil(count / chunk) rounds: exact for any count, and under vmap
    the rounds follow the largest count in the batch.

    Args:
      fn: broadcasting pair function ([P, 7], [P, 7]) -> [P].
      a: [N, 7]; b: [M, 7]; keep: [N, M] bool; chunk: static pairs per round.
    Returns:
      [N, M] values.
    """
    n, m = keep.shape
    total = n * m
    rounds_max = -(-total // chunk)
    flat = keep.reshape(total)
    count = jnp.sum(flat, dtype=jnp.int32)
    # Index of every kept pair first; the tail (fill) is masked out by ``count``.
    index = jnp.nonzero(flat, size=rounds_max * chunk, fill_value=0)[0].astype(jnp.int32)
    slot = jnp.arange(chunk, dtype=jnp.int32)
    dtype = jnp.result_type(a.dtype, b.dtype)

    def body(state):
        k, out = state
        pair = jax.lax.dynamic_slice(index, (k * chunk,), (chunk,))
        live = k * chunk + slot < count
        value = fn(a[pair // m], b[pair % m]).astype(dtype)
        # Dead slots are routed to an out-of-range index, which ``mode="drop"`` discards.
        return k + 1, out.at[jnp.where(live, pair, total)].set(value, mode="drop")

    def more(state):
        return state[0] * chunk < count

    _, out = jax.lax.while_loop(more, body, (jnp.int32(0), jnp.zeros((total,), dtype)))
    return out.reshape(n, m)


@functools.partial(jax.jit, static_argnames=("chunk",))
def iou_3d_matrix(
    a: jax.Array, b: jax.Array, chunk: int | None = None, keep: jax.Array | None = None
) -> jax.Array:
    """Rotated 3D IoU between two box sets.

    Only the pairs :func:`may_overlap_3d` keeps are clipped (every other pair's IoU is exactly 0):
    a tracker's track-detection matrix is mostly far-apart pairs, so this skips most of the polygon
    work (64 x 128 boxes spread over 100 m: 21x faster than the dense clipping, 64 x 256: 14.5x,
    ``benchmarks/bench_iou.py`` in benchmarks/RESULTS.md; the AB3DMOT-style row's small/val tracking
    16.5 -> 5.0 s with identical results).

    Args:
      a: [N, 7] boxes; b: [M, 7] boxes.
      chunk: static pairs clipped per round (default max(N, M)); any number of overlapping pairs is
        handled, in more rounds.
      keep: optional [N, M] bool: only these pairs are wanted (a tracker passes its same-class pairs of
        valid tracks and active detections); the others come back 0.
    Returns:
      [N, M] IoU.
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    n, m = a.shape[0], b.shape[0]
    if n == 0 or m == 0:
        return jnp.zeros((n, m), jnp.result_type(a.dtype, b.dtype))
    chunk = max(n, m) if chunk is None else chunk
    gate = may_overlap_3d(a, b) if keep is None else may_overlap_3d(a, b) & keep
    return _pairs_on_mask(iou_3d_pairs, a, b, gate, min(chunk, n * m))


@jax.jit
def giou_3d_matrix(a: jax.Array, b: jax.Array, keep: jax.Array | None = None) -> jax.Array:
    """AB3DMOT 3D GIoU between two box sets (see ``giou_3d_pairs``).

    GIoU is non-zero for far-apart boxes too, so there is no overlap gate; with ``keep`` only the wanted
    pairs are computed (a tracker's same-class pairs of live tracks: most of its slots are empty).

    Args:
      a: [N, 7] boxes; b: [M, 7] boxes.
      keep: optional [N, M] bool: only these pairs are computed; the others come back 0.
    Returns:
      [N, M] GIoU in [-1, 1].
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    n, m = a.shape[0], b.shape[0]
    if keep is None or n == 0 or m == 0:
        return giou_3d_pairs(a[:, None, :], b[None, :, :])
    return _pairs_on_mask(giou_3d_pairs, a, b, keep, min(max(n, m), n * m))
