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
