"""Vectorised reading of plain numeric text tables (KITTI label, result and detection files).

A file of ASCII lines, each with the same number of tokens separated by exactly one separator byte
(a space or a comma) and ended by "\\n", is read with numpy over its raw bytes: token bounds from the
separator and newline positions (:func:`split`), numbers by Horner's rule per byte position with
Clinger's exact fast path (:func:`decimals`), names as two unaligned uint64 words
(:func:`name_words`).  The readers above this module fall back to their general (per-line Python)
reader for any file :func:`split` does not take and for any token :func:`decimals` does not read
exactly, so every value is Python's ``float()`` of its token and every error names its line.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MAX_EXACT_DIGITS = 15  # a mantissa of <= 15 digits is an exact float64; so is 10**k for k <= 22
MAX_EXACT_LENGTH = MAX_EXACT_DIGITS + 2  # the longest such token: with a sign and a dot
NAME_WIDTH = 16  # bytes of a name token compared: two uint64 words
_POWERS_OF_TEN = 10.0 ** np.arange(MAX_EXACT_DIGITS + 1)
_SPACE, _NEWLINE, _DOT, _MINUS, _PLUS, _ZERO = (ord(c) for c in " \n.-+0")
_ONES = np.uint64(0x0101010101010101)
_HIGH_BITS = np.uint64(0x8080808080808080)
_BYTE_MASKS = np.array([(1 << (8 * k)) - 1 for k in range(8)] + [2**64 - 1], np.uint64)  # k low bytes


@dataclasses.dataclass(frozen=True)
class Table:
    """The tokens of a single-separator file.

    data: the file's bytes (one "\n" at the end); buf: them as uint8, padded with NAME_WIDTH zero
    bytes past ``len(data)``; line_start / line_end [R]: where line r starts and its newline;
    gap [R, C - 1]: its separators.  Line r is line r + 1 of the file (no blank lines).
    """

    data: bytes
    buf: np.ndarray
    line_start: np.ndarray
    line_end: np.ndarray
    gap: np.ndarray

    @property
    def num_rows(self) -> int:
        return self.line_start.size

    def bounds(self, rows: np.ndarray | slice, cols: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(start, end) [len(rows), len(cols)]: token c of line r is data[start:end]; end is the byte
        after it (its separator or newline).  Only the asked columns are located."""
        gap, last = self.gap[rows], self.gap.shape[1]
        start = np.stack([self.line_start[rows] if c == 0 else gap[:, c - 1] + 1 for c in cols], axis=1)
        end = np.stack([self.line_end[rows] if c == last else gap[:, c] for c in cols], axis=1)
        return start, end

    def token(self, row: int, col: int) -> str:
        start, end = self.bounds(np.array([row]), [col])
        return self.data[start[0, 0]:end[0, 0]].decode()


def split(data: bytes, sep: str, columns: tuple[int, ...]) -> Table | None:
    """The tokens of ``data`` when every line has one of ``columns`` tokens (the same in all)
    separated by single ``sep`` bytes, lines ended by "\n" or "\r\n"; None for anything else
    (non-ASCII, other whitespace or control bytes, a blank line before the end, a leading, trailing
    or doubled separator, ragged lines)."""
    if b"\r" in data:  # Windows line ends (the RRC files): read as "\n"
        if data.count(b"\r") != data.count(b"\r\n"):
            return None
        data = data.replace(b"\r\n", b"\n")
    data = data.rstrip(b"\n") + b"\n"
    padded = np.frombuffer(data + bytes(NAME_WIDTH), np.uint8)
    buf = padded[:len(data)]
    line_end = np.flatnonzero(buf == _NEWLINE)
    gap = np.flatnonzero(buf == ord(sep))
    other_space = sep != " " and np.any(buf == _SPACE)
    if buf.max() > 127 or np.count_nonzero(buf < _SPACE) != line_end.size or other_space:
        return None
    if np.any(np.diff(gap) == 1):
        return None  # a doubled separator
    per_line = np.diff(np.searchsorted(gap, line_end), prepend=0)
    ncols = int(per_line[0]) + 1
    if ncols not in columns or ncols < 2 or np.any(per_line != ncols - 1):
        return None
    gap = gap.reshape(-1, ncols - 1)
    line_start = np.concatenate(([0], line_end[:-1] + 1))
    if np.any(gap[:, 0] == line_start) or np.any(gap[:, -1] == line_end - 1):
        return None  # a leading or trailing separator, or an empty line
    return Table(data, padded, line_start, line_end, gap)


def decimals(buf: np.ndarray, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(value, exact) of the tokens buf[start:end] (any shape) read as ``[+-]digits[.digits]``.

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
    for _ in range(min(int(length.max(initial=0)), MAX_EXACT_LENGTH)):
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
    exact = (digits + dots + signed == length) & (dots <= 1) & (digits >= 1) & (digits <= MAX_EXACT_DIGITS)
    exact &= length <= MAX_EXACT_LENGTH
    value = mantissa / _POWERS_OF_TEN[np.where(dots > 0, digits - int_digits, 0)]
    return np.where(first == _MINUS, -value, value), exact


def numbers(table: Table, rows: np.ndarray | slice, cols: list[int]) -> tuple[np.ndarray, tuple | None]:
    """(values [len(rows), len(cols)] float64, None) of those tokens, each Python's float() of it; or
    (partial values, (row, col)) of the first token float() refuses (row indexes ``rows``)."""
    first, last = table.bounds(rows, cols)
    value, exact = decimals(table.buf, first, last)
    for r, c in zip(*np.nonzero(~exact), strict=True):  # a rare other token ("1e-3", "nan")
        try:
            value[r, c] = float(table.data[first[r, c]:last[r, c]].decode())
        except ValueError:
            return value, (int(r), int(c))
    return value, None


def strings(table: Table, rows: np.ndarray | slice, col: int) -> np.ndarray:
    """The tokens of column ``col`` as a numpy str array [len(rows)]."""
    start, end = (b[:, 0] for b in table.bounds(rows, [col]))
    width = int((end - start).max(initial=1))
    window = table.buf[np.minimum(start[:, None] + np.arange(width), table.buf.size - 1)]
    window[np.arange(width) >= (end - start)[:, None]] = 0  # 'S' strings end at their first zero byte
    return np.ascontiguousarray(window).view(f"S{width}")[:, 0].astype(str)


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


def name_words(buf: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """[..., 2] uint64: the first 16 bytes of each token buf[start:end], zero padded and lower-cased;
    buf is padded with NAME_WIDTH bytes.  Tokens longer than 16 bytes: see :func:`lookup`."""
    length = end - start
    words = np.stack([_words_at(buf, start) & _BYTE_MASKS[np.clip(length, 0, 8)],
                      _words_at(buf, start + 8) & _BYTE_MASKS[np.clip(length - 8, 0, 8)]], axis=-1)
    return _lower_ascii(words)


def names_as_words(names: list[str]) -> np.ndarray:
    """[N, 2] uint64 words of names of at most 16 ASCII bytes (as :func:`name_words` reads them)."""
    raw = np.zeros((len(names), NAME_WIDTH), np.uint8)
    for i, name in enumerate(names):
        raw[i, :len(name)] = np.frombuffer(name.encode("ascii"), np.uint8)
    return raw.view("<u8")


def lookup(table: Table, rows: np.ndarray | slice, col: int, names: list[str]) -> np.ndarray:
    """Index into ``names`` of each token of column ``col``, in any case (-1: not one of them).

    The names must differ in their first 8 bytes: one sorted search on that word finds the candidate
    and both words confirm it (names longer than 16 bytes are never found).
    """
    keys = names_as_words([n.lower() for n in names])
    assert np.unique(keys[:, 0]).size == len(names), "names must differ in their first 8 bytes"
    order = np.argsort(keys[:, 0])
    start, end = (b[:, 0] for b in table.bounds(rows, [col]))
    words = name_words(table.buf, start, end)
    candidate = order[np.minimum(np.searchsorted(keys[order, 0], words[:, 0]), len(names) - 1)]
    known = np.all(words == keys[candidate], axis=1) & (end - start <= NAME_WIDTH)
    return np.where(known, candidate, -1)
