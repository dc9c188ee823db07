"""Reading KITTI tracking label and result files as TrackEval's ``Kitti2DBox`` reads them.

Rows are one box per line, whitespace separated: ``frame track_id type truncated occluded alpha x1 y1 x2
y2 h w l x y z rot_y [score]``.  Types are matched exactly, lower case, against TrackEval's class-id
table (``CLASS_IDS``); TrackEval fails on any other type, and so does ``read_rows`` (an
``InputError`` naming the file and line).  The frames of a sequence come from its seqmap line
``<seq> empty 000000 <N>`` (``num_frames``).  Label files are cached per file, modification time
and category.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mmot_jax import text_table
from mmot_jax.errors import InputError

# TrackEval's Kitti2DBox class ids; 'person' is the sitting person, 'car_2' a second car spelling.
CLASS_IDS = {"car": 1, "van": 2, "truck": 3, "pedestrian": 4, "person": 5, "cyclist": 6, "tram": 7,
             "misc": 8, "dontcare": 9, "car_2": 1}
DONTCARE_ID = CLASS_IDS["dontcare"]
CLASSES_2D = {"Car": ("car", "van"), "Pedestrian": ("pedestrian", "person")}  # (class, distractor)
LABEL_COLUMNS = (17,)
RESULT_COLUMNS = (17, 18)  # TrackEval reads the score (column 17) when present; no metric here uses it
SEQMAP_GLOB = "evaluate_tracking.seqmap.*"
# Columns read: frame, id, truncated, occluded, x1, y1, x2, y2 (the type, column 2, separately).
_COLUMNS = (0, 1, 3, 4, 6, 7, 8, 9)
_COL_TYPE = 2


@dataclasses.dataclass(frozen=True)
class KittiRows:
    """The rows of one KITTI tracking file (label or result) as TrackEval's Kitti2DBox reads them.

    frame [R] int, track_id [R] int, class_id [R] int (``CLASS_IDS``), truncation [R] int,
    occlusion [R] int, box2d [R, 4] x1 y1 x2 y2 pixels, line [R] line number in the file.
    """

    frame: np.ndarray
    track_id: np.ndarray
    class_id: np.ndarray
    truncation: np.ndarray
    occlusion: np.ndarray
    box2d: np.ndarray
    line: np.ndarray

    def take(self, keep: np.ndarray) -> KittiRows:
        return KittiRows(*(getattr(self, f.name)[keep] for f in dataclasses.fields(self)))


def is_class(class_id: np.ndarray, class_ids: Sequence[int]) -> np.ndarray:
    """class_id [R] (CLASS_IDS values) in class_ids: one table lookup (np.isin sorts: 10x slower here)."""
    table = np.zeros(max(CLASS_IDS.values()) + 1, bool)
    table[list(class_ids)] = True
    return table[class_id]


def _class_ids(types: Sequence[str], line: np.ndarray, path: Path) -> np.ndarray:
    """``CLASS_IDS`` of type tokens (any case); InputError naming the line of an unknown one."""
    lookup = {name: CLASS_IDS.get(name.lower(), -1) for name in set(types)}
    class_id = np.fromiter(map(lookup.__getitem__, types), np.int64, len(types))
    if np.any(class_id < 0):
        first = int(np.argmax(class_id < 0))
        raise InputError(f"{path}: line {line[first]}: unknown type {types[first]!r}; expected one of "
                         f"{sorted(CLASS_IDS)} (any case)")
    return class_id


_TYPE_NAMES = list(CLASS_IDS)
_TYPE_IDS = np.array(list(CLASS_IDS.values()))


def _rows_bytes(data: bytes, columns: Sequence[int], class_ids: Sequence[int] | None, path: Path):
    """(table [K, len(_COLUMNS)] float64, line [K], class id [K]) of the kept rows, or None.

    The vectorised reader (:mod:`mmot_jax.text_table`) of single-spaced ASCII files, as KITTI's tools
    and the project write them.  None when :func:`text_table.split` does not take the file, or a type
    is unknown: ``_rows_slow`` then reads it or names the bad line.  Only the kept rows' numbers are
    read (as ``_rows_slow`` does).
    """
    table = text_table.split(data, " ", tuple(columns))
    if table is None:
        return None
    found = text_table.lookup(table, slice(None), _COL_TYPE, _TYPE_NAMES)
    if np.any(found < 0):
        return None
    class_id = _TYPE_IDS[found]
    rows = np.arange(table.num_rows) if class_ids is None else np.flatnonzero(is_class(class_id, class_ids))
    values = np.empty((rows.size, len(_COLUMNS)))
    for group in (slice(0, 4), slice(4, None)):  # short integer columns, then the box: fewer passes
        values[:, group], bad = text_table.numbers(table, rows, list(_COLUMNS[group]))
        if bad is not None:
            r, c = bad
            token = table.token(rows[r], _COLUMNS[group][c])
            raise InputError(f"{path}: line {rows[r] + 1}: non-numeric token {token!r}")
    return values, rows + 1, class_id[rows]


def _rows_slow(text: str, columns: Sequence[int], class_ids: Sequence[int] | None, path: Path):
    """The general reader: any whitespace, empty lines, every line checked; InputError naming a bad line.

    Returns (tokens of the kept rows, column count, line numbers, class ids).
    """
    lines = text.splitlines()
    rows = [ln.split() for ln in lines]
    lengths = np.fromiter(map(len, rows), np.int64, len(rows))
    line = np.flatnonzero(lengths > 0) + 1
    lengths = lengths[line - 1]
    ncols = int(lengths[0]) if line.size else columns[0]
    bad = ~np.isin(lengths, columns) | (lengths != ncols)
    if np.any(bad):
        first = int(np.argmax(bad))
        raise InputError(f"{path}: line {line[first]}: expected {' or '.join(map(str, columns))} columns "
                         f"(the same in every line), got {lengths[first]}")
    rows = [r for r in rows if r]
    class_id = _class_ids([r[_COL_TYPE] for r in rows], line, path)
    if class_ids is not None:
        keep = np.flatnonzero(is_class(class_id, class_ids))
        rows, line, class_id = [rows[i] for i in keep.tolist()], line[keep], class_id[keep]
    return list(itertools.chain.from_iterable(rows)), ncols, line, class_id


def _bad_float(tokens: list[str]) -> int:
    for i, tok in enumerate(tokens):
        try:
            float(tok)
        except ValueError:
            return i
    return -1


def _column(tokens: list[str], integer: bool, line: np.ndarray, path: Path) -> np.ndarray:
    """Numbers of one column, float64; integer columns read as integers when every token is one."""
    if integer:
        try:
            return np.array(tokens, dtype=np.int64).astype(np.float64)
        except (ValueError, OverflowError):
            pass  # TrackEval's int(float(token)) of a token like "1.0": read as a float below
    try:
        return np.fromiter(map(float, tokens), np.float64, len(tokens))
    except ValueError:
        first = _bad_float(tokens)
        raise InputError(f"{path}: line {line[first]}: non-numeric token {tokens[first]!r}") from None


def read_rows(path: str | os.PathLike, columns: Sequence[int] = RESULT_COLUMNS,
              class_ids: Sequence[int] | None = None) -> KittiRows:
    """Parse a KITTI tracking label or result file (space separated, one box per line).

    Args:
      path: the file.
      columns: the allowed column counts.
      class_ids: keep only rows of these ``CLASS_IDS`` values (None = all); the other rows need a
        known type only, their numbers are not read.
    Raises InputError (file and line named) on a wrong column count, an unknown type, a non-numeric
    or non-finite value in a column the protocol reads, or a negative frame.
    """
    path = Path(path)
    data = path.read_bytes()
    parsed = _rows_bytes(data, columns, class_ids, path)
    if parsed is None:
        try:
            text = data.decode()
        except UnicodeDecodeError as err:
            raise InputError(f"{path}: not a text file ({err})") from None
        flat, ncols, line, class_id = _rows_slow(text, columns, class_ids, path)
        table = np.empty((line.size, len(_COLUMNS)))
        for j, col in enumerate(_COLUMNS):
            table[:, j] = _column(flat[col::ncols], j < 4, line, path)
    else:
        table, line, class_id = parsed
    finite = np.all(np.isfinite(table), axis=1)
    if not np.all(finite):
        raise InputError(f"{path}: line {line[np.argmin(finite)]}: non-finite value")
    if np.any(table[:, 0] < 0):
        raise InputError(f"{path}: line {line[np.argmax(table[:, 0] < 0)]}: negative frame")
    ints = table[:, :4].astype(np.int64)  # TrackEval's int(float(token)): truncation towards zero
    return KittiRows(ints[:, 0], ints[:, 1], class_id, ints[:, 2], ints[:, 3], table[:, 4:], line)


@functools.lru_cache(maxsize=64)
def _labels_cached(path: str, mtime_ns: int, class_ids: tuple[int, ...] | None) -> KittiRows:
    del mtime_ns  # part of the cache key only: an edited label file is read again
    return read_rows(path, LABEL_COLUMNS, class_ids)


def read_labels(root: Path, seq: str, category: str | None = None) -> KittiRows:
    """``<root>/labels/<seq>.txt`` (cached per file, modification time and category).

    category: "Car" / "Pedestrian" keeps the rows the 2D protocol reads for it (the class, its
    distractor and DontCare); None keeps every row.
    """
    path = root / "labels" / f"{seq}.txt"
    if not path.is_file():
        raise InputError(f"{path}: label file not found (sequence {seq})")
    class_ids = None if category is None else (*(CLASS_IDS[n] for n in CLASSES_2D[category]), DONTCARE_ID)
    return _labels_cached(str(path.resolve()), path.stat().st_mtime_ns, class_ids)


@functools.lru_cache(maxsize=8)
def _seqmap_frames(root: str) -> dict[str, int]:
    frames: dict[str, int] = {}
    for path in sorted((Path(root) / "splits").glob(SEQMAP_GLOB)):
        for number, text in enumerate(path.read_text().splitlines(), start=1):
            tokens = text.split()
            if not tokens:
                continue
            try:
                frames[tokens[0]] = int(tokens[3])
            except (IndexError, ValueError):
                raise InputError(f"{path}: line {number}: expected '<seq> empty <first> <frames>'") from None
    return frames


def num_frames(root: Path, seq: str) -> int:
    """Frames of a sequence: its seqmap line's last field; without one, the last labelled frame + 1."""
    frames = _seqmap_frames(str(root.resolve()))
    if seq in frames:
        return frames[seq]
    labelled = read_labels(root, seq).frame
    return int(labelled.max()) + 1 if labelled.size else 0


EMPTY_ROWS = KittiRows(*(np.zeros(0, np.int64) for _ in range(5)), np.zeros((0, 4)), np.zeros(0, np.int64))
