"""KITTI 3D-MOT metrics with the AB3DMOT / GNN3DMOT protocol: sAMOTA, AMOTA, AMOTP, MOTA, MOTP, ...

``evaluate(results, root, seqs, category)`` scores a tracker's KITTI results (a folder of
``<seq>.txt`` files in KITTI tracking + score format, or in-memory ``SeqTracks``) against the KITTI
tracking labels, at 3D IoU thresholds 0.25 / 0.5 / 0.7.  The steps are parse -> flat per-box arrays
-> one batched 3D IoU of every same-frame GT/tracker pair (float64, ``mmot_jax.geometry``) ->
the vectorised metric passes of ``mmot_jax.metrics.kitti_clear``.  The protocol details (ignored GT
and tracker boxes, the devkit's ID-switch / fragmentation rules, recall-sampled score thresholds)
are documented there and in ``<KITTI root>/README.md``.

Class filter (the devkit's substring rule on the ``type`` column): Car loads Car and Van (Van the
ignored neighbour class); Pedestrian loads Pedestrian (the sitting class is spelled ``Person`` in
these labels, so none is loaded); Cyclist loads Cyclist.  DontCare rows of the labels are the
DontCare regions.

Coordinates: label / result boxes are KITTI camera-rect (bottom centre, y down, rot_y about camera
Y); they are mapped to the tracking frame of ``docs/DESIGN.md`` (x_t = x, y_t = z,
z_t = h/2 - y, yaw_t = -rot_y), where the rotated 3D IoU is the same number.

Missing result files: a sequence without ``<seq>.txt`` is evaluated as an empty sequence (all its
GT missed); its name is listed under ``missing_sequences`` in every threshold's dict and a warning
is issued.  Pass ``allow_missing=False`` to raise ``InputError`` instead.

Rows the protocol leaves out are counted, never silently skipped: rows of the other KITTI types (a
results file may hold every class), DontCare rows of a results file and rows with track id -1 are
listed per file and reason under ``dropped`` in every threshold's dict.  A type that is not a KITTI
type (a misspelt ``Cra``), a frame beyond the sequence, a non-positive size or a value beyond the
float32 range is an ``InputError`` naming the file, line and field.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import geometry
from mmot_jax.classes import KITTI_CLASSES, KITTI_LABEL_TYPES
from mmot_jax.data import kitti as kitti_data
from mmot_jax.errors import InputError
from mmot_jax.metrics.kitti_clear import KittiEvalInputs, evaluate_class

IOU_THRESHOLDS = (0.25, 0.5, 0.7)
LABEL_COLUMNS = 17
RESULT_COLUMNS = 18
MAX_TRUNCATION = 0  # GT with truncated > this is ignored
MAX_OCCLUSION = 2  # GT with occluded > this is ignored
MIN_HEIGHT_PX = 25.0  # unmatched tracker boxes with 2D height <= this are ignored
MAX_DONTCARE_FRACTION = 0.5  # unmatched tracker boxes more than this inside a DontCare region are ignored
DONTCARE = "dontcare"
DONTCARE_REASON = "DontCare"  # a results file's DontCare rows: not tracker boxes
INVALID_TRACK_ID = -1  # rows with this id (other than DontCare) are not loaded, as in the devkit
KNOWN_TYPES = frozenset(t.lower() for t in KITTI_LABEL_TYPES)
FLOAT32_MAX = float(np.finfo(np.float32).max)  # tracked boxes are float32: a larger value is no box
# Loaded types per category (lower case substrings, the devkit's rule) and the ignored neighbour.
CLASS_TYPES = {"Car": ("car", "van"), "Pedestrian": ("pedestrian", "person_sitting"), "Cyclist": ("cyclist",)}
NEIGHBOUR_TYPE = {"Car": "van", "Pedestrian": "person_sitting", "Cyclist": None}
SEQMAP_FILES = ("evaluate_tracking.seqmap.val", "evaluate_tracking.seqmap.training")
# Column indices of the KITTI tracking format.
_COL_FRAME, _COL_ID, _COL_TYPE, _COL_TRUNC, _COL_OCCL = 0, 1, 2, 3, 4
_COL_BOX2D = slice(6, 10)  # x1 y1 x2 y2
_COL_HWL = slice(10, 13)
_COL_XYZ = slice(13, 16)
_COL_ROTY = 16
_COL_SCORE = 17
_FIELD_NAMES = (
    "frame", "track_id", "type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l",
    "x", "y", "z", "rot_y", "score",
)
# Pairs are evaluated in padded chunks of one fixed size: one compilation, bounded memory.
_PAIR_CHUNK = 8192


@dataclasses.dataclass(frozen=True)
class SeqTracks:
    """Tracker boxes of one sequence (one row per box), KITTI camera-rect conventions.

    frame: [K] int; track_id: [K] int; box2d: [K, 4] x1 y1 x2 y2 pixels; hwl: [K, 3]; xyz: [K, 3]
    bottom centre; rot_y: [K]; score: [K]; neighbour: [K] bool box typed as the neighbour class.
    """

    frame: np.ndarray
    track_id: np.ndarray
    box2d: np.ndarray
    hwl: np.ndarray
    xyz: np.ndarray
    rot_y: np.ndarray
    score: np.ndarray
    neighbour: np.ndarray

    @staticmethod
    def empty() -> SeqTracks:
        z = np.zeros(0)
        return SeqTracks(
            z.astype(np.int64), z.astype(np.int64), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros((0, 3)),
            z, z, z.astype(bool),
        )


@dataclasses.dataclass(frozen=True)
class SeqLabels:
    """GT of one sequence for one category, and its DontCare regions.

    GT rows: frame [G], track_id [G], truncated [G], occluded [G], neighbour [G] bool, hwl [G, 3],
    xyz [G, 3], rot_y [G].  DontCare: dc_frame [D], dc_box2d [D, 4].
    """

    frame: np.ndarray
    track_id: np.ndarray
    truncated: np.ndarray
    occluded: np.ndarray
    neighbour: np.ndarray
    hwl: np.ndarray
    xyz: np.ndarray
    rot_y: np.ndarray
    dc_frame: np.ndarray
    dc_box2d: np.ndarray
    dropped: dict = dataclasses.field(default_factory=dict)  # {reason: rows} left out by the protocol


def _check_category(category: str) -> str:
    if category not in CLASS_TYPES:
        raise InputError(f"unknown KITTI category {category!r}; expected one of {list(KITTI_CLASSES)}")
    return category


def _type_of(token: str, category: str) -> str | None:
    """'class' / 'neighbour' / 'dontcare' / None (not loaded), with the devkit's substring rule."""
    low = token.lower()
    if DONTCARE in low:
        return DONTCARE
    wanted = CLASS_TYPES[category]
    if not any(t in low for t in wanted):
        return None
    neighbour = NEIGHBOUR_TYPE[category]
    return "neighbour" if neighbour is not None and low == neighbour else "class"


def _parse_rows(
    path: Path, ncols: int, category: str, num_frames: int | None = None
) -> tuple[np.ndarray, list[str], dict[str, int]]:
    """Parse the rows of a KITTI tracking file that the category loads.

    Returns (numeric table [R, ncols] with the type column set to 0, kinds 'class' / 'neighbour' /
    'dontcare' per row, {reason: rows} of the rows the protocol leaves out: other KITTI types and
    track id -1).  Raises InputError naming the file and line for a wrong column count, an unknown
    type, a non-numeric token, a non-finite or float32-overflowing value, a frame outside
    0..num_frames-1 or a non-positive size of an object row.
    """
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not a text file ({err})") from None
    numbered = [(n, ln.split()) for n, ln in enumerate(lines, start=1)]
    numbered = [(n, tok) for n, tok in numbered if tok]
    for number, tokens in numbered:
        if len(tokens) != ncols:
            raise InputError(f"{path}: line {number}: expected {ncols} columns, got {len(tokens)}")
        if tokens[_COL_TYPE].lower() not in KNOWN_TYPES:
            raise InputError(
                f"{path}: line {number}, field type: unknown object type {tokens[_COL_TYPE]!r}"
                f" (expected one of {list(KITTI_LABEL_TYPES)})"
            )
    kind_of = {ty: _type_of(ty, category) for ty in {tok[_COL_TYPE] for _, tok in numbered}}
    dropped: dict[str, int] = {}
    for _, tok in numbered:
        if kind_of[tok[_COL_TYPE]] is None:
            reason = f"type {tok[_COL_TYPE]}"
            dropped[reason] = dropped.get(reason, 0) + 1
    loaded = [(n, tok) for n, tok in numbered if kind_of[tok[_COL_TYPE]] is not None]
    numbers = np.asarray([n for n, _ in loaded], np.int64)
    text = [tok[:_COL_TYPE] + ["0"] + tok[_COL_TYPE + 1 :] for _, tok in loaded]
    try:
        table = np.asarray(text, dtype=str).astype(np.float64).reshape(len(loaded), ncols)
    except ValueError:
        for number, tokens in loaded:
            bad = [t for i, t in enumerate(tokens) if i != _COL_TYPE and not _is_number(t)]
            if bad:
                raise InputError(f"{path}: line {number}: non-numeric token {bad[0]!r}") from None
        raise
    finite = np.all(np.isfinite(table), axis=1)
    if not np.all(finite):
        raise InputError(f"{path}: line {numbers[np.argmin(finite)]}: non-finite value")
    huge = np.abs(table) > FLOAT32_MAX
    if huge.any():
        r, c = (int(v[0]) for v in np.nonzero(huge))
        raise InputError(
            f"{path}: line {numbers[r]}, field {_FIELD_NAMES[c]}: value {table[r, c]:g} overflows float32"
        )
    if np.any(table[:, _COL_FRAME] < 0):
        raise InputError(f"{path}: line {numbers[np.argmax(table[:, _COL_FRAME] < 0)]}: negative frame")
    if num_frames is not None and np.any(table[:, _COL_FRAME] >= num_frames):
        i = int(np.argmax(table[:, _COL_FRAME] >= num_frames))
        raise InputError(
            f"{path}: line {numbers[i]}, field frame: frame {int(table[i, _COL_FRAME])} is beyond the"
            f" sequence (frames 0..{num_frames - 1})"
        )
    kinds = [kind_of[tok[_COL_TYPE]] for _, tok in loaded]
    is_dc = np.asarray([k == DONTCARE for k in kinds], bool).reshape(-1)
    small = ~is_dc & np.any(table[:, _COL_HWL] <= 0, axis=1)
    if small.any():
        i = int(np.argmax(small))
        raise InputError(
            f"{path}: line {numbers[i]}, fields h w l: non-positive size {table[i, _COL_HWL].tolist()}"
        )
    # The devkit skips rows with track id -1 unless they are DontCare regions.
    keep = (table[:, _COL_ID].astype(np.int64) != INVALID_TRACK_ID) | is_dc
    if not keep.all():
        dropped[f"track_id {INVALID_TRACK_ID}"] = int((~keep).sum())
    return table[keep], [k for k, ok in zip(kinds, keep.tolist(), strict=True) if ok], dropped


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def load_result_file(path: str | os.PathLike, category: str, num_frames: int | None = None) -> SeqTracks:
    """Read one ``<seq>.txt`` of tracking results (18 columns: KITTI tracking + score).

    DontCare rows of a result file are not tracker boxes and are skipped (counted by
    :func:`read_result_file`).  Raises InputError (file and line named) on a bad line, a frame
    beyond ``num_frames`` or a duplicate (frame, track id).
    """
    return read_result_file(path, category, num_frames)[0]


def read_result_file(
    path: str | os.PathLike, category: str, num_frames: int | None = None
) -> tuple[SeqTracks, dict[str, int]]:
    """:func:`load_result_file` and the {reason: rows} the protocol left out of it."""
    path = Path(path)
    category = _check_category(category)
    table, kinds, dropped = _parse_rows(path, RESULT_COLUMNS, category, num_frames)
    keep = np.asarray([k != DONTCARE for k in kinds], bool).reshape(-1)
    if not keep.all():
        dropped[DONTCARE_REASON] = int((~keep).sum())
    table = table[keep]
    kinds = [k for k in kinds if k != DONTCARE]
    tracks = SeqTracks(
        frame=table[:, _COL_FRAME].astype(np.int64),
        track_id=table[:, _COL_ID].astype(np.int64),
        box2d=table[:, _COL_BOX2D],
        hwl=table[:, _COL_HWL],
        xyz=table[:, _COL_XYZ],
        rot_y=table[:, _COL_ROTY],
        score=table[:, _COL_SCORE],
        neighbour=np.asarray([k == "neighbour" for k in kinds], bool),
    )
    _check_unique_ids(tracks, str(path))
    return tracks, dropped


def _check_unique_ids(tracks: SeqTracks, where: str) -> None:
    """The devkit refuses a file with a track id twice in one frame; so do we."""
    if tracks.frame.size == 0:
        return
    pairs = np.stack([tracks.frame, tracks.track_id], axis=1)
    uniq, counts = np.unique(pairs, axis=0, return_counts=True)
    if np.any(counts > 1):
        frame, tid = uniq[np.argmax(counts > 1)]
        raise InputError(f"{where}: track id {tid} occurs more than once in frame {frame}")


@functools.lru_cache(maxsize=64)
def _load_labels_cached(path: str, mtime_ns: int, category: str, num_frames: int | None) -> SeqLabels:
    del mtime_ns  # part of the cache key only: an edited label file is read again
    table, kinds, dropped = _parse_rows(Path(path), LABEL_COLUMNS, category, num_frames)
    kinds_arr = np.asarray(kinds, dtype=object)
    obj = kinds_arr != DONTCARE
    dc = ~obj
    gt = table[obj]
    return SeqLabels(
        frame=gt[:, _COL_FRAME].astype(np.int64),
        track_id=gt[:, _COL_ID].astype(np.int64),
        truncated=gt[:, _COL_TRUNC],
        occluded=gt[:, _COL_OCCL],
        neighbour=kinds_arr[obj] == "neighbour",
        hwl=gt[:, _COL_HWL],
        xyz=gt[:, _COL_XYZ],
        rot_y=gt[:, _COL_ROTY],
        dc_frame=table[dc, _COL_FRAME].astype(np.int64),
        dc_box2d=table[dc, _COL_BOX2D],
        dropped=dropped,
    )


def load_labels(root: str | os.PathLike, seq: str, category: str, num_frames: int | None = None) -> SeqLabels:
    """GT rows of ``<root>/labels/<seq>.txt`` loaded for ``category`` (cached per file).

    ``num_frames`` (the seqmap's length, None = unchecked) bounds the frame column.
    """
    path = Path(root) / "labels" / f"{seq}.txt"
    if not path.is_file():
        raise InputError(f"{path}: label file not found (sequence {seq})")
    return _load_labels_cached(
        str(path.resolve()), path.stat().st_mtime_ns, _check_category(category), num_frames
    )


@functools.lru_cache(maxsize=8)
def _seqmap_slots(root: str) -> dict[str, int]:
    """Frame slots per sequence: N + 1 for a seqmap line ``<seq> empty 000000 <N>`` (the devkit's)."""
    slots: dict[str, int] = {}
    for name in SEQMAP_FILES:
        path = Path(root) / "splits" / name
        if not path.is_file():
            continue
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            tokens = line.split()
            if not tokens:
                continue
            try:
                slots[tokens[0]] = int(tokens[3]) - int(tokens[2]) + 1
            except (IndexError, ValueError):
                raise InputError(f"{path}: line {number}: expected '<seq> empty <first> <last>'") from None
    return slots


def camera_to_tracking_boxes(hwl: np.ndarray, xyz: np.ndarray, rot_y: np.ndarray) -> np.ndarray:
    """KITTI camera-rect boxes -> tracking-frame boxes [K, 7] (x, y, z, yaw, l, w, h), float64."""
    h, w, length = hwl[:, 0], hwl[:, 1], hwl[:, 2]
    return np.stack([xyz[:, 0], xyz[:, 2], 0.5 * h - xyz[:, 1], -rot_y, length, w, h], axis=1)


def frame_pairs(frame_a: np.ndarray, frame_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (i, j) with frame_a[i] == frame_b[j] (vectorised). Returns index arrays [P], [P]."""
    order_b = np.argsort(frame_b, kind="stable")
    sorted_b = frame_b[order_b]
    start = np.searchsorted(sorted_b, frame_a, side="left")
    count = np.searchsorted(sorted_b, frame_a, side="right") - start
    idx_a = np.repeat(np.arange(frame_a.size), count)
    offset = np.arange(idx_a.size) - np.repeat(np.cumsum(count) - count, count)
    idx_b = order_b[np.repeat(start, count) + offset]
    return idx_a, idx_b


def pair_iou_3d(box_a: np.ndarray, box_b: np.ndarray) -> np.ndarray:
    """3D IoU of box pairs [P, 7] x [P, 7] -> [P], float64, in fixed-size padded chunks."""
    num = box_a.shape[0]
    out = np.zeros(num)
    if num == 0:
        return out
    size = _PAIR_CHUNK
    with jax.enable_x64(True):
        for lo in range(0, num, size):
            a = np.zeros((size, 7))
            b = np.zeros((size, 7))
            n = min(size, num - lo)
            a[:n], b[:n] = box_a[lo : lo + n], box_b[lo : lo + n]
            out[lo : lo + n] = np.asarray(geometry.iou_3d_pairs(jnp.asarray(a), jnp.asarray(b)))[:n]
    return out


def may_overlap(box_a: np.ndarray, box_b: np.ndarray) -> np.ndarray:
    """[P] False where the BEV circumcircles are disjoint (IoU certainly 0), to skip exact geometry."""
    radius_a = 0.5 * np.hypot(box_a[:, 4], box_a[:, 5])
    radius_b = 0.5 * np.hypot(box_b[:, 4], box_b[:, 5])
    dist = np.hypot(box_a[:, 0] - box_b[:, 0], box_a[:, 1] - box_b[:, 1])
    return dist <= radius_a + radius_b


def _dontcare_covered(trk_key: np.ndarray, trk_box2d: np.ndarray, dc_key: np.ndarray, dc_box2d: np.ndarray):
    """[K] True where a tracker box is more than half inside some DontCare region of its frame."""
    covered = np.zeros(trk_key.size, bool)
    it, idc = frame_pairs(trk_key, dc_key)
    if it.size == 0:
        return covered
    a, d = trk_box2d[it], dc_box2d[idc]
    w = np.minimum(a[:, 2], d[:, 2]) - np.maximum(a[:, 0], d[:, 0])
    h = np.minimum(a[:, 3], d[:, 3]) - np.maximum(a[:, 1], d[:, 1])
    inter = np.where((w > 0) & (h > 0), w * h, 0.0)
    area = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    frac = np.where(inter > 0, inter / np.where(inter > 0, area, 1.0), 0.0)
    np.logical_or.at(covered, it, frac > MAX_DONTCARE_FRACTION)
    return covered


@dataclasses.dataclass(frozen=True)
class _Flat:
    """One category's boxes over all sequences, threshold-independent (IoU of candidate pairs)."""

    gt_traj: np.ndarray  # [G] sorted by trajectory then frame
    gt_ignored: np.ndarray  # [G]
    trk_track: np.ndarray  # [K] global track index
    trk_ignorable: np.ndarray  # [K]
    track_mean: np.ndarray  # [T] mean score (summed in frame order)
    track_count: np.ndarray  # [T] rows of the track
    pair_gt: np.ndarray  # [P] candidate pairs (same frame, circumcircles overlap)
    pair_trk: np.ndarray
    pair_iou: np.ndarray


def _flatten(labels: list[SeqLabels], tracks: list[SeqTracks], slots: list[int]) -> _Flat:
    """Concatenate sequences with global frame keys and compute the candidate-pair IoUs."""
    offsets = np.concatenate([[0], np.cumsum(slots)[:-1]]).astype(np.int64)
    gt_key, gt_traj, gt_ign, gt_box = [], [], [], []
    dc_key, dc_box = [], []
    trk_key, trk_track, trk_ign, trk_box, trk_box2d = [], [], [], [], []
    track_mean, track_count = [], []
    traj_base = track_base = 0
    for lab, trk, off, n_slots in zip(labels, tracks, offsets, slots, strict=True):
        _, traj = np.unique(lab.track_id, return_inverse=True)
        gt_key.append(lab.frame + off)
        gt_traj.append(traj + traj_base)
        traj_base += int(traj.max()) + 1 if traj.size else 0
        gt_ign.append((lab.truncated > MAX_TRUNCATION) | (lab.occluded > MAX_OCCLUSION) | lab.neighbour)
        gt_box.append(camera_to_tracking_boxes(lab.hwl, lab.xyz, lab.rot_y))
        dc_key.append(lab.dc_frame + off)
        dc_box.append(lab.dc_box2d)
        # Track scores: the mean over all of the track's rows (frames past the slots included),
        # summed in frame order (bincount adds in input order), as the devkit's Python sum does.
        ids, track = np.unique(trk.track_id, return_inverse=True)
        by_frame = np.argsort(trk.frame, kind="stable")
        count = np.bincount(track, minlength=ids.size)
        total = np.bincount(track[by_frame], weights=trk.score[by_frame], minlength=ids.size)
        track_mean.append(total / np.maximum(count, 1))
        track_count.append(count)
        keep = trk.frame < n_slots  # the devkit evaluates N + 1 frame slots per sequence
        trk_key.append(trk.frame[keep] + off)
        trk_track.append(track[keep] + track_base)
        track_base += ids.size
        height = np.abs(trk.box2d[keep, 1] - trk.box2d[keep, 3])
        trk_ign.append(trk.neighbour[keep] | (height <= MIN_HEIGHT_PX))
        trk_box.append(camera_to_tracking_boxes(trk.hwl[keep], trk.xyz[keep], trk.rot_y[keep]))
        trk_box2d.append(trk.box2d[keep])

    def cat(parts, shape=()):
        return np.concatenate(parts) if parts else np.zeros((0, *shape))

    gt_key, gt_traj, gt_ign, gt_box = cat(gt_key), cat(gt_traj), cat(gt_ign), cat(gt_box, (7,))
    trk_key, trk_box, trk_box2d = cat(trk_key), cat(trk_box, (7,)), cat(trk_box2d, (4,))
    in_dontcare = _dontcare_covered(trk_key, trk_box2d, cat(dc_key), cat(dc_box, (4,)))
    trk_ign = cat(trk_ign).astype(bool) | in_dontcare
    order = np.lexsort((gt_key, gt_traj))  # trajectory-major, frame-minor: the devkit's per-GT lists
    gt_key, gt_traj, gt_ign, gt_box = gt_key[order], gt_traj[order], gt_ign[order], gt_box[order]
    ig, it = frame_pairs(gt_key, trk_key)
    near = may_overlap(gt_box[ig], trk_box[it])
    ig, it = ig[near], it[near]
    return _Flat(
        gt_traj=gt_traj.astype(np.int64),
        gt_ignored=gt_ign.astype(bool),
        trk_track=cat(trk_track).astype(np.int64),
        trk_ignorable=trk_ign,
        track_mean=cat(track_mean).astype(np.float64),
        track_count=cat(track_count).astype(np.int64),
        pair_gt=ig,
        pair_trk=it,
        pair_iou=pair_iou_3d(gt_box[ig], trk_box[it]),
    )


def _inputs_at(flat: _Flat, threshold: float) -> KittiEvalInputs:
    """Keep the pairs the devkit allows: cost 1 - IoU <= 1 - threshold."""
    allowed = (1.0 - flat.pair_iou) <= (1.0 - threshold)
    return KittiEvalInputs(
        gt_traj=flat.gt_traj,
        gt_ignored=flat.gt_ignored,
        trk_track=flat.trk_track,
        trk_ignorable=flat.trk_ignorable,
        track_mean=flat.track_mean,
        track_count=flat.track_count,
        pair_gt=flat.pair_gt[allowed],
        pair_trk=flat.pair_trk[allowed],
        pair_iou=flat.pair_iou[allowed],
    )


# Per-row trailing shape of each SeqTracks field.
_TRACK_SHAPES = {
    "frame": (), "track_id": (), "box2d": (4,), "hwl": (3,), "xyz": (3,), "rot_y": (), "score": (),
    "neighbour": (),
}


def _checked_tracks(tracks: SeqTracks, seq: str, num_frames: int | None = None) -> SeqTracks:
    """In-memory tracks as NumPy arrays of consistent shapes and frames in 0..num_frames-1
    (InputError naming the field otherwise)."""
    where = f"in-memory results of sequence {seq}"
    fields = {name: np.asarray(getattr(tracks, name)) for name in _TRACK_SHAPES}
    num = fields["frame"].shape[0] if fields["frame"].ndim else -1
    for name, tail in _TRACK_SHAPES.items():
        if fields[name].shape != (num, *tail):
            raise InputError(f"{where}: field {name} has shape {fields[name].shape}, expected {(num, *tail)}")
    fields["frame"] = fields["frame"].astype(np.int64)
    fields["track_id"] = fields["track_id"].astype(np.int64)
    fields["neighbour"] = fields["neighbour"].astype(bool)
    frame = fields["frame"]
    if frame.size and (frame.min() < 0 or (num_frames is not None and frame.max() >= num_frames)):
        bad = int(frame.min()) if frame.min() < 0 else int(frame.max())
        span = "frames >= 0" if num_frames is None else f"frames 0..{num_frames - 1}"
        raise InputError(f"{where}: field frame: frame {bad} is outside the sequence ({span})")
    out = SeqTracks(**fields)
    _check_unique_ids(out, where)
    return out


def load_results(
    results_dir: str | os.PathLike,
    seqs: Sequence[str],
    category: str,
    allow_missing: bool = True,
    num_frames: Mapping[str, int] | None = None,
    dropped: dict[str, dict[str, int]] | None = None,
) -> tuple[dict[str, SeqTracks], list[str]]:
    """Read ``<results_dir>/<seq>.txt`` for each sequence -> ({seq: SeqTracks}, missing seqs).

    ``num_frames`` ({seq: N}) bounds each file's frames; ``dropped``, when given, receives
    {file: {reason: rows}} for the files with rows the protocol left out.
    """
    base = Path(results_dir)
    if not base.is_dir():
        raise InputError(f"{base}: results folder not found")
    out, missing = {}, []
    for seq in seqs:
        path = base / f"{seq}.txt"
        if path.is_file():
            out[seq], drops = read_result_file(path, category, (num_frames or {}).get(seq))
            if drops and dropped is not None:
                dropped[str(path)] = drops
        elif allow_missing:
            missing.append(seq)
            out[seq] = SeqTracks.empty()
        else:
            raise InputError(f"{path}: result file of sequence {seq} not found")
    return out, missing


def resolve_sequences(
    root: str | os.PathLike | None, seqs: Sequence[str] | str | None
) -> tuple[Path, list[str]]:
    """(KITTI folder, sequence ids) from a root (None = default) and ids or a split name (None = val)."""
    base = kitti_data.default_root() if root is None else Path(root)
    if not (base / "labels").is_dir():
        raise InputError(f"{base}: KITTI folder without labels/ (set MMOT_KITTI_ROOT or data.root)")
    if seqs is None or isinstance(seqs, str):
        seqs = kitti_data.read_split(base, seqs or "val")
    return base, [str(s) for s in seqs]


def evaluate(
    results: str | os.PathLike | Mapping[str, SeqTracks],
    root: str | os.PathLike | None = None,
    seqs: Sequence[str] | str | None = None,
    category: str = "Car",
    iou_thresholds: Sequence[float] = IOU_THRESHOLDS,
    allow_missing: bool = True,
) -> dict[str, dict]:
    """KITTI 3D-MOT metrics of tracking results (AB3DMOT protocol).

    Args:
      results: a folder of ``<seq>.txt`` result files, or a mapping {seq: SeqTracks} (in-memory
        tracks, e.g. for sweeps; a sequence absent from the mapping counts as missing).
      root: KITTI data folder (labels/, splits/); None = ``mmot_jax.data.kitti.default_root()``.
      seqs: sequence ids, or a split name ("val", "train", "training"); None = "val".
      category: "Car", "Pedestrian" or "Cyclist".
      iou_thresholds: 3D IoU thresholds of a true positive.
      allow_missing: evaluate a missing sequence as empty (listed in ``missing_sequences``) instead
        of raising InputError.
    Returns:
      {str(threshold): {"sAMOTA", "AMOTA", "AMOTP", "MOTA", "MOTP" (percent), "IDS", "FRAG", "FP",
      "FN", "TP" (counts), "MT", "ML", "recall", "precision" (percent), "nGT", "best_threshold",
      "num_thresholds", "missing_sequences", "dropped" ({file: {reason: rows}} left out by the
      protocol, results and label files)}}.
    """
    category = _check_category(category)
    base, seq_list = resolve_sequences(root, seqs)
    seqmap = _seqmap_slots(str(base.resolve()))
    # The seqmap's N + 1 slots hold frames 0..N-1 (and the devkit's spare slot): a frame >= N is beyond
    # the sequence. Without a seqmap line the frames are not bounded.
    lengths = {s: seqmap[s] - 1 for s in seq_list if s in seqmap}
    labels = [load_labels(base, s, category, lengths.get(s)) for s in seq_list]
    dropped: dict[str, dict[str, int]] = {}
    if isinstance(results, Mapping):
        missing = [s for s in seq_list if s not in results]
        if missing and not allow_missing:
            raise InputError(f"in-memory results: no tracks for sequences {missing}")
        tracks = {s: _checked_tracks(results.get(s, SeqTracks.empty()), s, lengths.get(s)) for s in seq_list}
    else:
        tracks, missing = load_results(results, seq_list, category, allow_missing, lengths, dropped)
    if missing:
        message = f"KITTI results: no result file for sequences {missing}; evaluated as empty"
        warnings.warn(message, stacklevel=2)
    for seq, lab in zip(seq_list, labels, strict=True):
        if lab.dropped:
            dropped[str(base / "labels" / f"{seq}.txt")] = dict(lab.dropped)
    slots = []
    for seq, lab in zip(seq_list, labels, strict=True):
        # Without a seqmap line: last labelled frame + 2, i.e. N + 1 slots for frames 0..N-1.
        fallback = int(lab.frame.max()) + 2 if lab.frame.size else 1
        slots.append(seqmap.get(seq, fallback))
    flat = _flatten(labels, [tracks[s] for s in seq_list], slots)
    out = {}
    for thr in iou_thresholds:
        metrics = evaluate_class(_inputs_at(flat, float(thr)))
        metrics["missing_sequences"] = list(missing)
        metrics["dropped"] = {f: dict(r) for f, r in dropped.items()}
        out[str(thr)] = metrics
    return out


def drop_message(dropped: Mapping[str, Mapping[str, int]]) -> str | None:
    """One line for the rows the protocol left out (``evaluate``'s ``dropped``), None if none."""
    parts = []
    for what, test in (("results", lambda f: Path(f).parent.name != "labels"),
                       ("labels", lambda f: Path(f).parent.name == "labels")):
        by_reason: dict[str, int] = {}
        for f, reasons in dropped.items():
            if test(f):
                for reason, n in reasons.items():
                    by_reason[reason] = by_reason.get(reason, 0) + n
        if by_reason:
            detail = ", ".join(f"{r} {n}" for r, n in sorted(by_reason.items()))
            parts.append(f"{what}: {sum(by_reason.values())} rows ({detail})")
    if not parts:
        return None
    return "rows left out by the protocol: " + "; ".join(parts) + " (per file in metrics.json)"


METRIC_COLUMNS = ("sAMOTA", "AMOTA", "AMOTP", "MOTA", "MOTP", "IDS", "FRAG", "FP", "FN")


def format_table(metrics: Mapping[str, Mapping], title: str = "") -> str:
    """A plain-text table of ``evaluate``'s output (one row per IoU threshold)."""
    header = f"{'IoU thr':>8} " + " ".join(f"{c:>7}" for c in METRIC_COLUMNS)
    lines = [title, header] if title else [header]
    for thr, row in metrics.items():
        cells = [f"{row[c]:7.2f}" if isinstance(row[c], float) else f"{row[c]:7d}" for c in METRIC_COLUMNS]
        lines.append(f"{thr:>8} " + " ".join(cells))
    return "\n".join(lines)
