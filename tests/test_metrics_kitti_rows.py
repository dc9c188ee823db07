"""Reading KITTI tracking files the way TrackEval's Kitti2DBox does (mmot_jax.metrics.kitti_rows).

The files-to-metrics cross-checks against TrackEval are in test_metrics_kitti_hota.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from mmot_jax.errors import InputError
from mmot_jax.metrics import kitti_rows


@pytest.mark.parametrize("class_ids", [None, (1,)])
def test_any_whitespace_reads_as_single_spaces(tmp_path, class_ids):
    rows = ["0 7 Car 0 0 0 10 200 300 340 1 1 1 1 1 1 1 0.5",
            "0 8 Pedestrian 0 0 0 1 2 3 40 1 1 1 1 1 1 1 0.5",
            "1 7 car 0 0 0 12 201 302 341 1 1 1 1 1 1 1 0.5"]
    spaced = tmp_path / "spaced.txt"
    spaced.write_text("\n".join(rows) + "\n")
    odd = tmp_path / "odd.txt"  # tabs, blank lines, leading / trailing / double spaces, CRLF
    odd.write_text("\n\n" + rows[0].replace(" ", "\t", 3) + "\n  \n " + rows[1].replace(" ", "  ", 2)
                   + "\r\n" + rows[2] + "  \n")
    got = [kitti_rows.read_rows(p, kitti_rows.RESULT_COLUMNS, class_ids) for p in (spaced, odd)]
    for field in ("frame", "track_id", "class_id", "box2d"):
        np.testing.assert_array_equal(getattr(got[0], field), getattr(got[1], field))
    np.testing.assert_array_equal(got[1].line, [3, 5, 6] if class_ids is None else [3, 6])
    np.testing.assert_array_equal(got[0].class_id, [1, 4, 1] if class_ids is None else [1, 1])


def test_types_are_trackevals_table(tmp_path):
    path = tmp_path / "0000.txt"
    row = "0 7 {} 0 0 0 10 200 300 340 1 1 1 1 1 1 1"
    path.write_text("\n".join(row.format(t) for t in ("Car", "VAN", "person", "car_2", "DontCare")) + "\n")
    got = kitti_rows.read_rows(path, kitti_rows.LABEL_COLUMNS)
    np.testing.assert_array_equal(got.class_id, [1, 2, 5, 1, 9])
    path.write_text(row.format("Car") + "\n" + row.format("Person_sitting") + "\n")
    with pytest.raises(InputError, match="0000.txt: line 2: unknown type 'Person_sitting'"):
        kitti_rows.read_rows(path, kitti_rows.LABEL_COLUMNS)


def test_integer_columns_accept_float_tokens(tmp_path):
    path = tmp_path / "0000.txt"
    path.write_text("3.0 7.9 Car 1.0 2.0 0 10 200 300 340 1 1 1 1 1 1 1\n")
    got = kitti_rows.read_rows(path, kitti_rows.LABEL_COLUMNS)
    # TrackEval's int(float(token)): truncation towards zero
    assert (got.frame[0], got.track_id[0], got.truncation[0], got.occlusion[0]) == (3, 7, 1, 2)


def _random_token(rng: np.random.Generator) -> str:
    """A numeric token as KITTI tools, other trackers or a hand edit may write it."""
    value = rng.uniform(-2000, 2000)
    kind = rng.integers(8)
    if kind == 0:
        return f"{value:.{rng.integers(0, 12)}f}"
    if kind == 1:
        return f"{value:e}"
    if kind == 2:
        return repr(value)  # up to 17 significant digits
    if kind == 3:
        return f"{int(value)}"
    if kind == 4:
        return f"+{abs(value):.3f}" if rng.random() < 0.5 else f".{rng.integers(1, 10**6)}"
    if kind == 5:
        return f"{rng.integers(0, 10**15)}.{rng.integers(0, 10**6)}"  # past 15 digits
    if kind == 6:
        return f"{value:.6f}".rstrip("0")  # "12." style
    return f"{value:.6f}"


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("class_ids", [None, (1, 9)])
def test_numbers_are_pythons_float_of_each_token(tmp_path, seed, class_ids):
    """Every read column equals float() of its token (int(float()) for the integer columns), the
    reference TrackEval applies, for single-spaced files and the same rows written with odd spacing."""
    rng = np.random.default_rng(seed)
    types = np.array(["Car", "DontCare", "Pedestrian", "van", "CYCLIST"])
    rows, expected = [], []
    for _ in range(300):
        tokens = [_random_token(rng) for _ in range(18)]
        tokens[0] = str(rng.integers(0, 500)) if rng.random() < 0.9 else f"{rng.integers(0, 500)}.0"
        tokens[2] = str(rng.choice(types))
        rows.append(tokens)
        if class_ids is None or kitti_rows.CLASS_IDS[tokens[2].lower()] in class_ids:
            expected.append([float(tokens[c]) for c in (0, 1, 3, 4, 6, 7, 8, 9)])
    expected = np.array(expected)
    plain = tmp_path / "plain.txt"
    plain.write_text("".join(" ".join(r) + "\n" for r in rows))
    odd = tmp_path / "odd.txt"  # the general reader's input: tabs and a blank line
    odd.write_text("\n" + "".join("\t".join(r) + "\n" for r in rows))
    for path in (plain, odd):
        got = kitti_rows.read_rows(path, kitti_rows.RESULT_COLUMNS, class_ids)
        ints = np.stack([got.frame, got.track_id, got.truncation, got.occlusion], axis=1)
        np.testing.assert_array_equal(ints, np.trunc(expected[:, :4]).astype(np.int64))
        np.testing.assert_array_equal(got.box2d, expected[:, 4:])  # bit-equal floats
        np.testing.assert_array_equal(np.signbit(got.box2d), np.signbit(expected[:, 4:]))


@pytest.mark.parametrize("token", ["1-2", "1.2.3", "-", ".", "--1", "12a", "0x10"])
def test_a_malformed_number_names_its_line_in_either_reader(tmp_path, token):
    good = "0 7 Car 0 0 0 10 200 300 340 1 1 1 1 1 1 1"
    bad = f"1 7 Car 0 0 0 10 {token} 300 340 1 1 1 1 1 1 1"
    for sep in (" ", "\t"):
        path = tmp_path / "0000.txt"
        path.write_text(good.replace(" ", sep) + "\n" + bad.replace(" ", sep) + "\n")
        with pytest.raises(InputError, match=f"0000.txt: line 2: non-numeric token '{token}'"):
            kitti_rows.read_rows(path, kitti_rows.LABEL_COLUMNS)
