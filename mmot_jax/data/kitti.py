"""KITTI tracking: PointRCNN detections, labels and calibration in, KITTI tracking results out.

Files (see ``<root>/README.md``): ``labels/<seq>.txt`` (17 columns, space separated),
``detections/pointrcnn/<Class>_{val,test}/<seq>.txt`` (15 columns, comma separated; the ``_val``
folders hold all 21 training sequences), ``detections/rrc_2d/<Class>_{val,test}/<seq>.txt``,
``calib/{training,testing}/<seq>.txt`` and ``splits/``.

Coordinates. KITTI boxes are in camera-rect coordinates (x right, y down, z forward) with (x, y, z) the
BOTTOM centre and rot_y about the camera Y axis. The tracking frame (right-handed, z up) is
    x_t = x_cam,  y_t = z_cam,  z_t = -(y_cam - h / 2) = h / 2 - y_cam (box centre),  yaw_t = -rot_y,
so the length axis (cos rot_y, 0, -sin rot_y) of the camera frame becomes (cos yaw_t, sin yaw_t) in
BEV. The inverse (``tracking_to_camera``) is x_cam = x_t, z_cam = y_t, y_cam = h / 2 - z_t,
rot_y = -yaw_t; both wrap the angle to [-pi, pi).

Detections keep the raw PointRCNN score (a logit, range about -0.85..16): thresholds in the configs
are on that scale. PointRCNN has no velocity: ``vel`` is 0 and the pipeline switches the two velocity
rows off with ``TrackerParams.obs_mask``. The origin is (0, 0, 0): camera coordinates are small.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mmot_jax import text_table
from mmot_jax.classes import KITTI_CLASSES, KITTI_DONTCARE, KITTI_LABEL_TYPES, KITTI_TYPE_ID
from mmot_jax.data.batch import FrameDets, FrameGT, pad_gt, pad_scenes, resolve_capacity, top_rows
from mmot_jax.errors import InputError
from mmot_jax.geometry import wrap_angle_np
from mmot_jax.io import atomic_write_text
from mmot_jax.types import Detections, SceneGT, SceneMeta

ROOT_ENV = "MMOT_KITTI_ROOT"
FRAME_INTERVAL_US = 100_000  # KITTI tracking is recorded at 10 Hz
US_PER_S = 1e6
IMAGE_WIDTH = 1242  # image_02 size used by the evaluator to clip 2D boxes
IMAGE_HEIGHT = 375
NEAR_PLANE_M = 0.1  # box corners closer than this to the camera plane are clipped before projecting

LABEL_FIELDS = (
    "frame", "track_id", "type", "truncated", "occluded", "alpha", "x1", "y1", "x2", "y2", "h", "w", "l",
    "x", "y", "z", "rot_y",
)
POINTRCNN_FIELDS = (
    "frame", "type_id", "x1", "y1", "x2", "y2", "score", "h", "w", "l", "x", "y", "z", "rot_y", "alpha",
)
RRC_FIELDS = ("frame", "x1", "y1", "x2", "y2", "score")
LABEL_COLUMNS = len(LABEL_FIELDS)
POINTRCNN_COLUMNS = len(POINTRCNN_FIELDS)
RRC_COLUMNS = len(RRC_FIELDS)
# Values are tracked in float32: a finite number beyond its range would become inf there.
FLOAT32_MAX = float(np.finfo(np.float32).max)
CALIB_SHAPES = {
    "P0": (3, 4),
    "P1": (3, 4),
    "P2": (3, 4),
    "P3": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
    "Tr_imu_to_velo": (3, 4),
}
REQUIRED_CALIB = ("P2", "R0_rect", "Tr_velo_to_cam")
SUBSETS = ("training", "testing")
SPLIT_SUBSET = {"train": "training", "val": "training", "training": "training", "test": "testing"}
DET_FOLDER_SUFFIX = {"training": "val", "testing": "test"}  # AB3DMOT's folder names
SEQMAP = {"training": "evaluate_tracking.seqmap.training", "testing": "evaluate_tracking.seqmap.test"}

# Unit box corners in the KITTI object frame (x along l, y down along h from the bottom, z along w):
# bottom face then top face, the order used by the KITTI devkit.
_CORNER_SIGNS = np.array(
    [
        [1, 1, -1, -1, 1, 1, -1, -1],
        [0, 0, 0, 0, -1, -1, -1, -1],
        [1, -1, -1, 1, 1, -1, -1, 1],
    ],
    dtype=np.float64,
)
_CORNER_SCALE = np.array([0.5, 1.0, 0.5])  # l/2, h, w/2
_BOX_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]]
)


@dataclasses.dataclass(frozen=True)
class LabelRows:
    """Raw rows of a KITTI tracking label file (all types, DontCare included)."""

    frame: np.ndarray  # [n] int64
    track_id: np.ndarray  # [n] int64 (-1 for DontCare)
    type: np.ndarray  # [n] str
    truncated: np.ndarray  # [n] float64 (0, 1, 2 in the tracking labels; -1 DontCare)
    occluded: np.ndarray  # [n] int64
    alpha: np.ndarray  # [n] float64
    bbox: np.ndarray  # [n, 4] x1, y1, x2, y2 pixels
    hwl: np.ndarray  # [n, 3] h, w, l metres
    xyz: np.ndarray  # [n, 3] bottom centre, camera-rect
    rot_y: np.ndarray  # [n]
    line: np.ndarray  # [n] 1-based line number in the file


@dataclasses.dataclass(frozen=True)
class DetRows:
    """Raw rows of a PointRCNN detection file (one class)."""

    frame: np.ndarray  # [n] int64
    type_id: np.ndarray  # [n] int64 (1 Pedestrian, 2 Car, 3 Cyclist)
    bbox: np.ndarray  # [n, 4] x1, y1, x2, y2 pixels (P2 projection of the 3D box, clipped)
    score: np.ndarray  # [n] raw logit
    hwl: np.ndarray  # [n, 3]
    xyz: np.ndarray  # [n, 3] bottom centre, camera-rect
    rot_y: np.ndarray  # [n] as written (can lie outside [-pi, pi])
    alpha: np.ndarray  # [n]
    line: np.ndarray  # [n] 1-based line number


@dataclasses.dataclass(frozen=True)
class Det2DRows:
    """Raw rows of an RRC 2D detection file."""

    frame: np.ndarray  # [n] int64
    bbox: np.ndarray  # [n, 4]
    score: np.ndarray  # [n] in [0, 1]
    line: np.ndarray  # [n]


# ---------------------------------------------------------------------------------------------
# Paths and small files


def default_root() -> Path:
    """The KITTI data folder: ``$MMOT_KITTI_ROOT``, else ``<repo>/../shared/data/kitti``."""
    env = os.environ.get(ROOT_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti"


def _root(root: str | os.PathLike | None) -> Path:
    path = default_root() if root is None else Path(root)
    if not path.is_dir():
        raise InputError(
            f"KITTI data folder {path} not found (set {ROOT_ENV} to the folder holding labels/ and calib/)"
        )
    return path


def _open_lines(path: Path) -> list[str]:
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    with open(path) as f:
        return f.read().splitlines()


def _subset_of(split: str) -> str:
    if split not in SPLIT_SUBSET:
        raise InputError(f"unknown KITTI split {split!r}; expected one of {sorted(SPLIT_SUBSET)}")
    return SPLIT_SUBSET[split]


def read_split(root: str | os.PathLike | None, split: str) -> list[str]:
    """Sequence ids of a split.

    Args:
      root: KITTI data folder (None = ``default_root()``).
      split: "train" / "val" (AB3DMOT protocol, ``splits/<split>.txt``), "training" (all 21 labelled
        sequences) or "test" (the 29 test sequences).

    Returns:
      Sequence ids as 4-digit strings, in file order.
    """
    base = _root(root)
    subset = _subset_of(split)
    if split in ("train", "val"):
        path = base / "splits" / f"{split}.txt"
        seqs = [ln.strip() for ln in _open_lines(path) if ln.strip()]
    else:
        seqs = list(_num_frames(base, subset))
    for seq in seqs:
        if not (len(seq) == 4 and seq.isdigit()):
            raise InputError(f"split {split!r}: bad sequence id {seq!r} (expected 4 digits)")
    return seqs


def _num_frames(base: Path, subset: str) -> dict[str, int]:
    """Frames per sequence from the seqmap (``<seq> empty 000000 <N>``)."""
    path = base / "splits" / SEQMAP[subset]
    out = {}
    for i, ln in enumerate(_open_lines(path), start=1):
        tok = ln.split()
        if not tok:
            continue
        if len(tok) != 4 or not tok[3].isdigit():
            raise InputError(f"{path}: line {i}: expected '<seq> empty 000000 <num_frames>', got {ln!r}")
        out[tok[0]] = int(tok[3])
    return out


def load_calib(
    root: str | os.PathLike | None, seq: str, subset: str | None = None
) -> dict[str, np.ndarray]:
    """Calibration of one sequence.

    Also accepts the order ``load_calib(root, subset, seq)`` of docs/DESIGN.md.

    Args:
      root: KITTI data folder (None = ``default_root()``).
      seq: sequence id, e.g. "0001".
      subset: "training" (default) or "testing".

    Returns:
      {"P0".."P3": [3, 4], "R0_rect": [3, 3], "Tr_velo_to_cam": [3, 4], "Tr_imu_to_velo": [3, 4]}
      float64 (the keys present in the file; P2, R0_rect and Tr_velo_to_cam are required).
    """
    if seq in SUBSETS and subset is not None and subset not in SUBSETS:
        seq, subset = subset, seq
    subset = subset or "training"
    if subset not in SUBSETS:
        raise InputError(f"unknown KITTI subset {subset!r}; expected one of {SUBSETS}")
    path = _root(root) / "calib" / subset / f"{seq}.txt"
    calib = {}
    for i, ln in enumerate(_open_lines(path), start=1):
        if not ln.strip():
            continue
        key, sep, values = ln.partition(":")
        key = key.strip()
        if not sep or key not in CALIB_SHAPES:
            raise InputError(f"{path}: line {i}: unknown calibration entry {key!r}")
        shape = CALIB_SHAPES[key]
        try:
            arr = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError as err:
            raise InputError(f"{path}: line {i} ({key}): non-numeric value ({err})") from None
        if arr.size != shape[0] * shape[1] or not np.isfinite(arr).all():
            raise InputError(f"{path}: line {i} ({key}): expected {shape[0] * shape[1]} finite numbers")
        calib[key] = arr.reshape(shape)
    missing = [k for k in REQUIRED_CALIB if k not in calib]
    if missing:
        raise InputError(f"{path}: missing calibration entries {missing}")
    return calib


# ---------------------------------------------------------------------------------------------
# Row readers


def _parse_table(path: Path, fields: Sequence[str], sep: str | None, text_cols: Sequence[int] = ()) -> tuple:
    """Split and convert a whitespace/comma table, naming the file and line on any bad row.

    A value beyond the float32 range (finite in float64, inf once tracked) is an error naming the
    file, line and field.

    Returns:
      (numeric [n, ncols] float64 with NaN in text columns, texts {col: [n] str}, lines [n] int64).
    """
    fast = _parse_table_fast(path, fields, sep, text_cols)
    table, text_arrays, lines = fast if fast is not None else _parse_table_lines(path, fields, sep, text_cols)
    with np.errstate(invalid="ignore"):
        huge = np.isfinite(table) & (np.abs(table) > FLOAT32_MAX)
    if huge.any():
        r, c = (int(v[0]) for v in np.nonzero(huge))
        raise InputError(
            f"{path}: line {lines[r]}, column {c + 1} ({fields[c]}): value {table[r, c]:g} overflows float32"
        )
    return table, text_arrays, lines


def _parse_table_fast(path: Path, fields: Sequence[str], sep: str | None, text_cols: Sequence[int]):
    """``_parse_table_lines``'s output read with numpy (:mod:`mmot_jax.text_table`), for a file of
    single separators (one space for ``sep=None``); None for any other file, or when a token is not a
    number, for ``_parse_table_lines`` to name the line."""
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    parsed = text_table.split(path.read_bytes(), sep or " ", (len(fields),))
    if parsed is None:
        return None
    numeric_cols = [c for c in range(len(fields)) if c not in text_cols]
    table = np.full((parsed.num_rows, len(fields)), np.nan)
    table[:, numeric_cols], bad = text_table.numbers(parsed, slice(None), numeric_cols)
    if bad is not None:
        return None
    texts = {c: text_table.strings(parsed, slice(None), c) for c in text_cols}
    return table, texts, np.arange(1, parsed.num_rows + 1, dtype=np.int64)


def _parse_table_lines(path: Path, fields: Sequence[str], sep: str | None, text_cols: Sequence[int]):
    """The general reader of ``_parse_table``: any whitespace around tokens, blank lines skipped."""
    ncols = len(fields)
    numeric, texts, lines = [], {c: [] for c in text_cols}, []
    for i, ln in enumerate(_open_lines(path), start=1):
        if not ln.strip():
            continue
        tok = ln.split(sep)
        if len(tok) != ncols:
            raise InputError(f"{path}: line {i}: expected {ncols} columns, got {len(tok)}")
        row = []
        for c, t in enumerate(tok):
            if c in texts:
                texts[c].append(t.strip())
                row.append(np.nan)
                continue
            try:
                row.append(float(t))
            except ValueError:
                msg = f"{path}: line {i}, column {c + 1}: non-numeric value {t.strip()!r}"
                raise InputError(msg) from None
        numeric.append(row)
        lines.append(i)
    table = np.array(numeric, dtype=np.float64).reshape(-1, ncols)
    text_arrays = {c: np.array(v, dtype=str) for c, v in texts.items()}
    return table, text_arrays, np.array(lines, dtype=np.int64)


def _int_column(path: Path, values: np.ndarray, lines: np.ndarray, name: str) -> np.ndarray:
    bad = ~np.isfinite(values) | (values != np.round(values))
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{path}: line {lines[i]}: {name} must be an integer, got {values[i]}")
    return values.astype(np.int64)


def _check_frames(path: Path, frame: np.ndarray, lines: np.ndarray, num_frames: int | None) -> None:
    bad = (frame < 0) if num_frames is None else (frame < 0) | (frame >= num_frames)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{path}: line {lines[i]}: frame {frame[i]} outside 0..{(num_frames or 1) - 1}")


def load_labels(root: str | os.PathLike | None, seq: str) -> LabelRows:
    """All rows of ``labels/<seq>.txt`` (official KITTI label_02, 17 columns).

    Args:
      root: KITTI data folder (None = ``default_root()``).
      seq: sequence id.

    Returns:
      ``LabelRows`` (every type, DontCare included, file order).
    """
    path = _root(root) / "labels" / f"{seq}.txt"
    table, texts, lines = _parse_table(path, LABEL_FIELDS, None, text_cols=(2,))
    _check_label_rows(path, table, texts[2], lines)
    return LabelRows(
        frame=_int_column(path, table[:, 0], lines, "frame"),
        track_id=_int_column(path, table[:, 1], lines, "track_id"),
        type=texts[2],
        truncated=table[:, 3],
        occluded=_int_column(path, table[:, 4], lines, "occluded"),
        alpha=table[:, 5],
        bbox=table[:, 6:10],
        hwl=table[:, 10:13],
        xyz=table[:, 13:16],
        rot_y=table[:, 16],
        line=lines,
    )


def _check_label_rows(path: Path, table: np.ndarray, types: np.ndarray, lines: np.ndarray) -> None:
    """Every label row has a KITTI type; object rows (not DontCare) a finite box of positive size."""
    known = np.isin(types, KITTI_LABEL_TYPES)
    if not known.all():
        i = int(np.argmin(known))
        raise InputError(
            f"{path}: line {lines[i]}, field type: unknown object type {str(types[i])!r}"
            f" (expected one of {list(KITTI_LABEL_TYPES)})"
        )
    obj = types != KITTI_DONTCARE
    box = table[:, 10:17]  # h w l x y z rot_y
    bad = obj & ~np.isfinite(box).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: line {lines[int(np.argmax(bad))]}: non-finite 3D box value")
    bad = obj & (box[:, :3] <= 0).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{path}: line {lines[i]}: non-positive size h, w, l = {box[i, :3].tolist()}")


def _det_folder(base: Path, detector: str, category: str, subset: str) -> Path:
    if category not in KITTI_CLASSES:
        raise InputError(f"unknown KITTI category {category!r}; expected one of {list(KITTI_CLASSES)}")
    return base / "detections" / detector / f"{category}_{DET_FOLDER_SUFFIX[subset]}"


def load_pointrcnn(
    root: str | os.PathLike | None, seq: str, category: str, subset: str = "training"
) -> DetRows:
    """All rows of a PointRCNN detection file (15 comma-separated columns).

    Args:
      root: KITTI data folder (None = ``default_root()``).
      seq: sequence id.
      category: "Car", "Pedestrian" or "Cyclist".
      subset: "training" (the ``<Class>_val`` folder) or "testing" (``<Class>_test``).

    Returns:
      ``DetRows`` in file order; ``type_id`` is checked against ``category`` and sizes are checked
      positive and finite (``InputError`` naming the line otherwise).
    """
    path = _det_folder(_root(root), "pointrcnn", category, subset) / f"{seq}.txt"
    table, _, lines = _parse_table(path, POINTRCNN_FIELDS, ",")
    rows = DetRows(
        frame=_int_column(path, table[:, 0], lines, "frame"),
        type_id=_int_column(path, table[:, 1], lines, "type_id"),
        bbox=table[:, 2:6],
        score=table[:, 6],
        hwl=table[:, 7:10],
        xyz=table[:, 10:13],
        rot_y=table[:, 13],
        alpha=table[:, 14],
        line=lines,
    )
    wrong = np.array([KITTI_TYPE_ID.get(int(t)) != category for t in rows.type_id], dtype=bool)
    if wrong.any():
        i = int(np.argmax(wrong))
        raise InputError(f"{path}: line {lines[i]}: type_id {rows.type_id[i]} is not {category}")
    bad = ~np.isfinite(table).all(axis=1)
    if bad.any():
        raise InputError(f"{path}: line {lines[int(np.argmax(bad))]}: non-finite value")
    bad = (rows.hwl <= 0).any(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{path}: line {lines[i]}: non-positive size h, w, l = {rows.hwl[i].tolist()}")
    return rows


def load_rrc(
    root: str | os.PathLike | None, seq: str, category: str, subset: str = "training"
) -> Det2DRows:
    """All rows of an RRC 2D detection file (``frame, x1, y1, x2, y2, score``).

    Args:
      root: KITTI data folder (None = ``default_root()``).
      seq: sequence id.
      category: "Car" or "Pedestrian" (the classes RRC files exist for).
      subset: "training" or "testing".

    Returns:
      ``Det2DRows`` in file order.
    """
    path = _det_folder(_root(root), "rrc_2d", category, subset) / f"{seq}.txt"
    table, _, lines = _parse_table(path, RRC_FIELDS, ",")
    return Det2DRows(
        frame=_int_column(path, table[:, 0], lines, "frame"),
        bbox=table[:, 1:5],
        score=table[:, 5],
        line=lines,
    )


# ---------------------------------------------------------------------------------------------
# Coordinates


def camera_to_tracking(hwl: np.ndarray, xyz: np.ndarray, rot_y: np.ndarray) -> np.ndarray:
    """KITTI camera-rect boxes to tracking-frame boxes.

    Args:
      hwl: [..., 3] h, w, l.
      xyz: [..., 3] bottom centre (x right, y down, z forward).
      rot_y: [...] yaw about camera Y (any range).

    Returns:
      [..., 7] (x, y, z, yaw, l, w, h): box centre, z up, yaw wrapped to [-pi, pi).
    """
    h, w, ln = hwl[..., 0], hwl[..., 1], hwl[..., 2]
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    return np.stack([x, z, h / 2 - y, wrap_angle_np(-rot_y), ln, w, h], axis=-1)


def tracking_to_camera(box: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of ``camera_to_tracking``.

    Args:
      box: [..., 7] tracking-frame boxes (x, y, z, yaw, l, w, h).

    Returns:
      (hwl [..., 3], xyz [..., 3] bottom centre camera-rect, rot_y [...] in [-pi, pi)).
    """
    box = np.asarray(box, dtype=np.float64)
    h = box[..., 6]
    hwl = np.stack([h, box[..., 5], box[..., 4]], axis=-1)
    xyz = np.stack([box[..., 0], h / 2 - box[..., 2], box[..., 1]], axis=-1)
    return hwl, xyz, wrap_angle_np(-box[..., 3])


def observation_angle(xyz: np.ndarray, rot_y: np.ndarray) -> np.ndarray:
    """KITTI alpha = rot_y - arctan2(x, z), wrapped to [-pi, pi). Shapes [..., 3], [...] -> [...]."""
    return wrap_angle_np(rot_y - np.arctan2(xyz[..., 0], xyz[..., 2]))


def box_corners_camera(hwl: np.ndarray, xyz: np.ndarray, rot_y: np.ndarray) -> np.ndarray:
    """The 8 corners of camera-rect boxes. Shapes [n, 3], [n, 3], [n] -> [n, 8, 3]."""
    hwl, xyz, rot_y = np.asarray(hwl, float), np.asarray(xyz, float), np.asarray(rot_y, float)
    scale = np.stack([hwl[:, 2], hwl[:, 0], hwl[:, 1]], axis=-1) * _CORNER_SCALE  # [n, 3]
    local = _CORNER_SIGNS[None] * scale[:, :, None]  # [n, 3, 8]
    c, s = np.cos(rot_y), np.sin(rot_y)
    zero, one = np.zeros_like(c), np.ones_like(c)
    rows = [np.stack([c, zero, s], -1), np.stack([zero, one, zero], -1), np.stack([-s, zero, c], -1)]
    rot = np.stack(rows, 1)  # [n, 3, 3] rotation about camera Y
    return np.einsum("nij,njk->nki", rot, local) + xyz[:, None, :]


def project_boxes(
    hwl: np.ndarray, xyz: np.ndarray, rot_y: np.ndarray, P2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """2D boxes of camera-rect 3D boxes: the P2 projection of the corners, clipped to the image.

    Corners behind the near plane (z < ``NEAR_PLANE_M``) are replaced by the points where the box edges
    cross that plane, so a box that straddles the camera still gets the image region it covers.

    Args:
      hwl, xyz, rot_y: [n, 3], [n, 3], [n] KITTI boxes (bottom centre).
      P2: [3, 4] projection matrix.

    Returns:
      (bbox [n, 4] x1, y1, x2, y2 clipped to [0, W-1] x [0, H-1]; in_front [n] bool, False when the
      whole box lies behind the near plane (its bbox is then NaN)).
    """
    corners = box_corners_camera(hwl, xyz, rot_y)  # [n, 8, 3]
    a, b = corners[:, _BOX_EDGES[:, 0]], corners[:, _BOX_EDGES[:, 1]]  # [n, 12, 3]
    za, zb = a[..., 2], b[..., 2]
    crosses = (za < NEAR_PLANE_M) != (zb < NEAR_PLANE_M)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(crosses, (NEAR_PLANE_M - za) / (zb - za), 0.0)
    cut = a + frac[..., None] * (b - a)
    points = np.concatenate([corners, cut], axis=1)  # [n, 20, 3]
    usable = np.concatenate([corners[..., 2] >= NEAR_PLANE_M, crosses], axis=1)
    homog = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], axis=-1) @ np.asarray(P2).T
    depth = np.where(usable, homog[..., 2], 1.0)
    u, v = homog[..., 0] / depth, homog[..., 1] / depth
    in_front = usable.any(axis=1)
    big = np.inf
    x1 = np.where(usable, u, big).min(1)
    y1 = np.where(usable, v, big).min(1)
    x2 = np.where(usable, u, -big).max(1)
    y2 = np.where(usable, v, -big).max(1)
    bbox = np.stack([x1, y1, x2, y2], axis=-1)
    bbox = np.clip(bbox, 0.0, [IMAGE_WIDTH - 1, IMAGE_HEIGHT - 1, IMAGE_WIDTH - 1, IMAGE_HEIGHT - 1])
    bbox[~in_front] = np.nan
    return bbox, in_front


# ---------------------------------------------------------------------------------------------
# Scenes


def load_sequences(
    root: str | os.PathLike | None,
    seqs: Sequence[str],
    category: str,
    subset: str = "training",
    capacity: int | None = None,
    overflow: str = "raise",
) -> tuple[Detections, list[SceneMeta], list[SceneGT]]:
    """PointRCNN detections and GT of several sequences, padded into one batch (tracking frame).

    Frames run 0..N-1 with N from the seqmap; a frame without detections is an empty frame.
    Timestamps are frame x ``FRAME_INTERVAL_US``. GT holds the rows of ``category`` only (the raw
    label rows, Van / DontCare included, are in ``meta.extra["labels"]`` for the evaluator).

    Args:
      root: KITTI data folder (None = ``default_root()``).
      seqs: sequence ids, e.g. ``read_split(root, "val")``.
      category: "Car", "Pedestrian" or "Cyclist".
      subset: "training" (labelled) or "testing" (no labels: GT is empty).
      capacity: static N (None = max detections per frame rounded up to a multiple of 8).
      overflow: "raise" or "drop" (keep the highest scores; counts in ``meta.extra["dropped"]``).

    Returns:
      (dets [S, T, N] NumPy ``Detections``, metas, gts). ``meta.extra`` holds: "subset", "category",
      "calib" (arrays), "det_rows" (``DetRows``), "det_row_index" [T_s, N] (file row of each slot, -1
      empty), "dropped" [T_s], "wrapped_yaw" (detections whose |rot_y| exceeded pi),
      "frame_interval_s" [T_s] (0.1 s), "input_drops" {file: {reason: rows}} (detections over the
      capacity; label rows of DontCare and of the other types, which are not ``category`` GT),
      "empty_files" (the detection file when it has no row), and (training) "labels" (``LabelRows``).
    """
    base = _root(root)
    if subset not in SUBSETS:
        raise InputError(f"unknown KITTI subset {subset!r}; expected one of {SUBSETS}")
    label = KITTI_CLASSES.index(category) if category in KITTI_CLASSES else None
    if label is None:
        raise InputError(f"unknown KITTI category {category!r}; expected one of {list(KITTI_CLASSES)}")
    lengths = _num_frames(base, subset)
    per_scene = []
    for seq in seqs:
        if seq not in lengths:
            raise InputError(f"sequence {seq!r} is not in {base / 'splits' / SEQMAP[subset]}")
        n_frames = lengths[seq]
        rows = load_pointrcnn(base, seq, category, subset)
        det_path = _det_folder(base, "pointrcnn", category, subset) / f"{seq}.txt"
        _check_frames(det_path, rows.frame, rows.line, n_frames)
        by_frame = [np.flatnonzero(rows.frame == t) for t in range(n_frames)]
        per_scene.append((seq, n_frames, rows, by_frame))

    counts = [[idx.shape[0] for idx in by_frame] for _, _, _, by_frame in per_scene]
    n_cap = resolve_capacity(counts, capacity, overflow, f"KITTI {category} detections")
    frames_all, metas, gt_frames = [], [], []
    for seq, n_frames, rows, by_frame in per_scene:
        box_all = camera_to_tracking(rows.hwl, rows.xyz, rows.rot_y).astype(np.float32)
        row_index = np.full((n_frames, n_cap), -1, np.int64)
        dropped = np.zeros(n_frames, np.int64)
        frames = []
        for t, idx in enumerate(by_frame):
            keep = idx[top_rows(rows.score[idx], n_cap)]
            dropped[t] = idx.shape[0] - keep.shape[0]
            row_index[t, : keep.shape[0]] = keep
            frames.append(
                FrameDets(
                    box=box_all[keep],
                    vel=np.zeros((keep.shape[0], 2), np.float32),
                    score=rows.score[keep].astype(np.float32),
                    label=np.full(keep.shape[0], label, np.int32),
                )
            )
        frames_all.append(frames)
        det_path = _det_folder(base, "pointrcnn", category, subset) / f"{seq}.txt"
        extra = {
            "subset": subset,
            "category": category,
            "calib": load_calib(base, seq, subset),
            "det_rows": rows,
            "det_row_index": row_index,
            "dropped": dropped,
            "wrapped_yaw": int((np.abs(rows.rot_y) > np.pi).sum()),
            "frame_interval_s": np.full(n_frames, FRAME_INTERVAL_US / US_PER_S),
            # mmot_jax.data.report: rows left out per file, and input files without a row
            "input_drops": {str(det_path): {"over capacity": int(dropped.sum())} if dropped.sum() else {}},
            "empty_files": [] if rows.frame.size else [str(det_path)],
        }
        if subset == "training":
            gt_frames.append(_gt_frames(base, seq, category, label, n_frames, extra))
        else:
            gt_frames.append([_empty_gt() for _ in range(n_frames)])
        metas.append(
            SceneMeta(
                name=seq,
                frame_tokens=[str(t) for t in range(n_frames)],
                timestamps=[t * FRAME_INTERVAL_US for t in range(n_frames)],
                origin=(0.0, 0.0, 0.0),
                classes=KITTI_CLASSES,
                extra=extra,
            )
        )
    dets = pad_scenes(frames_all, capacity=n_cap)
    return dets, metas, pad_gt(gt_frames)


def _empty_gt() -> FrameGT:
    return FrameGT(
        box=np.zeros((0, 7), np.float32),
        vel=np.zeros((0, 2), np.float32),
        track_id=np.zeros(0, np.int64),
        label=np.zeros(0, np.int32),
    )


def _gt_frames(base: Path, seq: str, category: str, label: int, n_frames: int, extra: dict) -> list[FrameGT]:
    """GT rows of ``category`` per frame (tracking frame, zero velocity: KITTI has none)."""
    labels = load_labels(base, seq)
    path = base / "labels" / f"{seq}.txt"
    _check_frames(path, labels.frame, labels.line, n_frames)
    extra["labels"] = labels
    mine = np.flatnonzero(labels.type == category)
    other, n_other = np.unique(labels.type[labels.type != category], return_counts=True)
    extra["input_drops"][str(path)] = {
        (KITTI_DONTCARE if ty == KITTI_DONTCARE else f"type {ty}"): int(n)
        for ty, n in zip(other.tolist(), n_other.tolist(), strict=True)
    }
    bad = mine[~(labels.hwl[mine] > 0).all(axis=1) | ~np.isfinite(labels.xyz[mine]).all(axis=1)]
    if bad.size:
        raise InputError(f"{path}: line {labels.line[bad[0]]}: {category} row with a bad size/position")
    box = camera_to_tracking(labels.hwl, labels.xyz, labels.rot_y).astype(np.float32)
    frames = []
    for t in range(n_frames):
        idx = mine[labels.frame[mine] == t]
        ids = labels.track_id[idx]
        if np.unique(ids).size != ids.size:
            raise InputError(f"{path}: frame {t}: duplicate {category} track_id")
        frames.append(
            FrameGT(
                box=box[idx],
                vel=np.zeros((idx.size, 2), np.float32),
                track_id=ids,
                label=np.full(idx.size, label, np.int32),
            )
        )
    return frames


# ---------------------------------------------------------------------------------------------
# Writer


def format_rows(
    frame: np.ndarray,
    track_id: np.ndarray,
    category: str,
    box: np.ndarray,
    score: np.ndarray,
    P2: np.ndarray,
) -> tuple[list[str], int]:
    """KITTI tracking result lines (18 columns) for tracking-frame boxes.

    Args:
      frame: [n] frame indices; track_id: [n] non-negative ids; category: type written;
      box: [n, 7] tracking-frame boxes; score: [n]; P2: [3, 4].

    Returns:
      (lines, behind): one line per box in front of the camera; ``behind`` counts boxes entirely
      behind the near plane, which have no image projection and are not written.
    """
    if (np.asarray(track_id) < 0).any():
        raise ValueError("reported boxes must have non-negative track ids")
    hwl, xyz, rot_y = tracking_to_camera(box)
    bbox, in_front = project_boxes(hwl, xyz, rot_y, P2)
    alpha = observation_angle(xyz, rot_y)
    keep = np.flatnonzero(in_front)
    nums = np.column_stack([alpha, bbox, hwl, xyz, rot_y, score])[keep].astype(np.float64).tolist()
    ids = np.column_stack([frame, track_id])[keep].astype(np.int64).tolist()
    # one %-format per line (13 floats at %.6f): the same text as formatting each value, 3x faster
    fmt = f"%d %d {category.replace('%', '%%')} 0 0 " + " ".join(["%.6f"] * 13)
    lines = [fmt % (*head, *row) for head, row in zip(ids, nums, strict=True)]
    return lines, int((~in_front).sum())


def write_results(
    out_dir: str | os.PathLike, outputs, metas: Sequence[SceneMeta], category: str | None = None
) -> dict:
    """Write ``<out_dir>/<seq>.txt`` per scene in KITTI tracking format + score (18 columns).

    Only ``reported`` boxes are written: ``frame track_id type 0 0 alpha x1 y1 x2 y2 h w l x y z rot_y
    score`` in camera-rect coordinates (bottom centre); the 2D box is the P2 projection clipped to
    1242 x 375. Each file is written atomically; a scene with no reported box gets an empty file.

    Args:
      out_dir: output folder (created).
      outputs: ``TrackOutputs`` with NumPy-convertible leaves [S, T, M, ...].
      metas: S ``SceneMeta`` from ``load_sequences`` (calib in ``extra``).
      category: type name written (None = ``meta.extra["category"]``).

    Returns:
      {"files": S, "boxes": written, "behind_camera": boxes skipped for lying behind the camera}.
    """
    out_dir = Path(out_dir)
    reported = np.asarray(outputs.reported)
    if reported.shape[0] != len(metas):
        raise ValueError(f"outputs hold {reported.shape[0]} scenes but {len(metas)} metas were given")
    if reported.shape[1] < max((m.num_frames for m in metas), default=0):
        raise ValueError(f"outputs hold {reported.shape[1]} frames, fewer than the longest sequence")
    box, ids, score = np.asarray(outputs.box), np.asarray(outputs.track_id), np.asarray(outputs.score)
    written = behind = 0
    for s, meta in enumerate(metas):
        name = category or meta.extra["category"]
        t_idx, m_idx = np.nonzero(reported[s, : meta.num_frames])
        frame_ids = np.array([int(meta.frame_tokens[t]) for t in t_idx], dtype=np.int64)
        lines, n_behind = format_rows(
            frame_ids, ids[s, t_idx, m_idx], name, box[s, t_idx, m_idx], score[s, t_idx, m_idx],
            meta.extra["calib"]["P2"],
        )
        atomic_write_text(out_dir / f"{meta.name}.txt", "".join(ln + "\n" for ln in lines))
        written += len(lines)
        behind += n_behind
    return {"files": len(metas), "boxes": written, "behind_camera": behind}
