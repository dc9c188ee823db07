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
assert max(_COLUMNS) < min(LABEL_COLUMNS + RESULT_COLUMNS) - 1  # the fast reader never reads a last column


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


def _class_ids(types: Sequence[str], line: np.ndarray, path: Path, strict: bool = True) -> np.ndarray | None:
    """``CLASS_IDS`` of type tokens (any case); if one is unknown: InputError naming its line, or None."""
    lookup = {name: CLASS_IDS.get(name.lower(), -1) for name in set(types)}
    class_id = np.fromiter(map(lookup.__getitem__, types), np.int64, len(types))
    if np.any(class_id < 0):
        if not strict:
            return None
        first = int(np.argmax(class_id < 0))
        raise InputError(f"{path}: line {line[first]}: unknown type {types[first]!r}; expected one of "
                         f"{sorted(CLASS_IDS)} (any case)")
    return class_id


# The vectorised reader (``_rows_bytes``) takes ASCII files whose tokens are separated by single
# spaces and whose lines end in "\n" (as KITTI's tools and the project write them); anything else
# goes to the general reader (``_rows_slow``), which also names a bad line.
_NAME_WIDTH = 16  # bytes compared per type token: two uint64 words (the longest name has 10)
_MAX_EXACT_DIGITS = 15  # a mantissa of <= 15 digits is an exact float64; so is 10**k for k <= 22
_MAX_EXACT_LENGTH = _MAX_EXACT_DIGITS + 2  # the longest such token: with a sign and a dot
_POWERS_OF_TEN = 10.0 ** np.arange(_MAX_EXACT_DIGITS + 1)
_SPACE, _NEWLINE, _DOT, _MINUS, _PLUS, _ZERO = (ord(c) for c in " \n.-+0")


_ONES = np.uint64(0x0101010101010101)
_HIGH_BITS = np.uint64(0x8080808080808080)
_BYTE_MASKS = np.array([(1 << (8 * k)) - 1 for k in range(8)] + [2**64 - 1], np.uint64)  # k low bytes


def _words_at(buf: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The 8 bytes buf[offset : offset + 8] of each offset as one little-endian uint64 (unaligned)."""
    view = np.ndarray((buf.size - 7,), "<u8", buffer=buf, strides=(1,))
    return view[offset]


def _lower_ascii(word: np.ndarray) -> np.ndarray:
    """uint64 words of 8 ASCII bytes, 'A'-'Z' lower-cased (SWAR: no byte carries into the next)."""
    at_least_a = word + np.uint64(0x80 - ord("A")) * _ONES
    past_z = word + np.uint64(0x80 - ord("Z") - 1) * _ONES
    upper = at_least_a & ~past_z & _HIGH_BITS
    return word | (upper >> np.uint64(2))


def _name_words(names: Sequence[str]) -> np.ndarray:
    """[N, 2] uint64: the first 16 bytes of each name, zero padded."""
    raw = np.zeros((len(names), _NAME_WIDTH), np.uint8)
    for i, name in enumerate(names):
        raw[i, :len(name)] = np.frombuffer(name.encode(), np.uint8)
    return raw.view("<u8")


_NAME_KEYS = _name_words(list(CLASS_IDS))
_NAME_IDS = np.array(list(CLASS_IDS.values()))
_NAME_ORDER = np.argsort(_NAME_KEYS[:, 0])
assert np.unique(_NAME_KEYS[:, 0]).size == len(CLASS_IDS), "type names must differ in their first 8 bytes"


def _type_ids(buf: np.ndarray, start: np.ndarray, length: np.ndarray) -> np.ndarray:
    """CLASS_IDS value of each type token buf[start : start + length] (any case); -1 if unknown.

    buf is ASCII, padded with _NAME_WIDTH zero bytes past its end.  Each token is read as two
    uint64 words; the names differ in their first word, so one sorted search on it finds the
    candidate and both words confirm it.
    """
    first = _lower_ascii(_words_at(buf, start) & _BYTE_MASKS[np.minimum(length, 8)])
    second = _lower_ascii(_words_at(buf, start + 8) & _BYTE_MASKS[np.clip(length - 8, 0, 8)])
    found = np.minimum(np.searchsorted(_NAME_KEYS[_NAME_ORDER, 0], first), len(_NAME_ORDER) - 1)
    candidate = _NAME_ORDER[found]
    known = (first == _NAME_KEYS[candidate, 0]) & (second == _NAME_KEYS[candidate, 1])
    known &= length <= _NAME_WIDTH
    return np.where(known, _NAME_IDS[candidate], -1)


def _decimals(buf: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(value, exact) of the tokens buf[start:end] read as ``[+-]digits[.digits]``.

    A mantissa of at most 15 digits and a power of ten up to 10**22 are exact in float64, so their
    quotient is the correctly rounded value, the same as Python's float() of the token (Clinger's
    fast path).  ``exact`` is False for any other token (exponents, more digits, "nan", ...).  One
    pass per byte position (Horner's rule), never a [tokens, width] array; past its end a token
    reads its separator (buf[end]), which is neither digit nor dot.
    """
    length = end - start
    first = buf[start]
    mantissa = np.zeros(start.shape)
    digits = np.zeros(start.shape, np.int8)
    int_digits = np.zeros(start.shape, np.int8)  # digits before the dot
    dots = np.zeros(start.shape, np.int8)
    pos = start.copy()
    for _ in range(min(int(length.max(initial=0)), _MAX_EXACT_LENGTH)):
        byte = buf[pos]
        np.minimum(pos + 1, end, out=pos)
        value = byte - np.uint8(_ZERO)  # wraps below '0'
        digit = value <= 9
        mantissa = np.where(digit, mantissa * 10 + value, mantissa)
        digits += digit
        dot = byte == _DOT
        np.copyto(int_digits, digits, where=dot)
        dots += dot
    signed = (first == _MINUS) | (first == _PLUS)
    # every byte a digit, the one dot or a leading sign
    exact = ((digits + dots + signed == length) & (dots <= 1) & (digits >= 1) & (digits <= _MAX_EXACT_DIGITS)
             & (length <= _MAX_EXACT_LENGTH))
    value = mantissa / _POWERS_OF_TEN[np.where(dots > 0, digits - int_digits, 0)]
    return np.where(first == _MINUS, -value, value), exact


def _rows_bytes(data: bytes, columns: Sequence[int], class_ids: Sequence[int] | None, path: Path):
    """(table [K, len(_COLUMNS)] float64, line [K], class id [K]) of the kept rows, or None.

    None when the file is not single-spaced ASCII with "\n" line ends and no empty line before the
    last, has a line of another column count, or an unknown type: ``_rows_slow`` then reads it or
    names the bad line.  Only the kept rows' numbers are read (as ``_rows_slow`` does).
    """
    data = data.rstrip(b"\n") + b"\n"
    padded = np.frombuffer(data + bytes(_NAME_WIDTH), np.uint8)  # for the type windows
    buf = padded[:len(data)]
    line_end = np.flatnonzero(buf == _NEWLINE)
    space = np.flatnonzero(buf == _SPACE)
    if buf.max() > 127 or np.count_nonzero(buf < _SPACE) != line_end.size or np.any(np.diff(space) == 1):
        return None  # non-ASCII, other whitespace (tabs, CR, ...), a double space
    per_line = np.diff(np.searchsorted(space, line_end), prepend=0)
    ncols = int(per_line[0]) + 1
    if ncols not in columns or np.any(per_line != ncols - 1):
        return None
    space = space.reshape(-1, ncols - 1)
    line_start = np.concatenate(([0], line_end[:-1] + 1))
    if np.any(space[:, 0] == line_start) or np.any(space[:, -1] == line_end - 1):
        return None  # a leading or trailing space, or an empty line
    # token c of a line spans (space c-1) + 1 .. space c (line start / end at the ends); only the
    # read columns are located
    type_start = space[:, _COL_TYPE - 1] + 1
    class_id = _type_ids(padded, type_start, space[:, _COL_TYPE] - type_start)
    if np.any(class_id < 0):
        return None
    rows = np.arange(class_id.size) if class_ids is None else np.flatnonzero(is_class(class_id, class_ids))
    table = np.empty((rows.size, len(_COLUMNS)))
    kept = space[rows]
    for group in (slice(0, 4), slice(4, None)):  # short integer columns, then the box: fewer passes
        cols = np.array(_COLUMNS[group])
        first = kept[:, np.maximum(cols - 1, 0)] + 1
        first[:, cols == 0] = line_start[rows, None]
        last = kept[:, cols]  # no read column is the last one
        value, exact = _decimals(buf, first, last)
        for r, c in zip(*np.nonzero(~exact), strict=True):  # a rare other token: float(), as TrackEval
            token = data[first[r, c]:last[r, c]].decode()
            try:
                value[r, c] = float(token)
            except ValueError:
                raise InputError(f"{path}: line {rows[r] + 1}: non-numeric token {token!r}") from None
        table[:, group] = value
    return table, rows + 1, class_id[rows]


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
