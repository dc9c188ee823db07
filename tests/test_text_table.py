"""The vectorised table reader (mmot_jax.text_table) against Python's own parsing, and the pytree
dataclasses (mmot_jax.pytree) against jax.tree_util's contract.

The readers built on text_table (KITTI label / result / detection files) are checked against their
general per-line readers and TrackEval in test_metrics_kitti_rows.py and test_data_kitti.py.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmot_jax import pytree, text_table
from mmot_jax.data import kitti


def _python_split(text: str, sep: str) -> list[list[str]]:
    return [line.split(sep) for line in text.splitlines()]


@pytest.mark.parametrize("sep", [" ", ","])
@pytest.mark.parametrize("seed", range(3))
def test_numbers_equal_float_of_each_token(seed, sep):
    rng = np.random.default_rng(seed)
    formats = ["{:.6f}", "{:.0f}", "{:e}", "{!r}", "{:.3f}", "{:+.2f}", "{:.15g}", "{:.17g}"]
    scales = 10.0 ** rng.integers(-3, 9, size=200)
    rows = [[formats[rng.integers(len(formats))].format(float(v)) for v in rng.normal(0, scale, 7)]
            for scale in scales]
    rows[3][2] = "-0.000000"
    rows[4][5] = ".5"
    rows[5][6] = "7."
    text = "".join(sep.join(r) + "\n" for r in rows)
    table = text_table.split(text.encode(), sep, (7,))
    assert table is not None and table.num_rows == 200
    values, bad = text_table.numbers(table, slice(None), list(range(7)))
    assert bad is None
    expected = np.array([[float(t) for t in r] for r in _python_split(text, sep)])
    np.testing.assert_array_equal(values, expected)  # bit-equal, the sign of zero included
    np.testing.assert_array_equal(np.signbit(values), np.signbit(expected))


@pytest.mark.parametrize("text", [
    "1 2 3\n4  5 6\n",  # doubled separator
    "1 2 3\n 4 5 6\n",  # leading
    "1 2 3 \n4 5 6\n",  # trailing
    "1 2 3\n\n4 5 6\n",  # blank line inside
    "1 2 3\n4 5\n",  # ragged
    "1\t2 3\n",  # other whitespace
    "1 2 3\r4 5 6\n",  # a lone CR
    "1 2 \u00e9\n",  # non-ASCII
])
def test_split_refuses_what_it_cannot_read_exactly(text):
    assert text_table.split(text.encode(), " ", (3,)) is None


def test_split_takes_crlf_and_trailing_blank_lines():
    table = text_table.split(b"1 2 3\r\n4 5 6\r\n\n\n", " ", (3,))
    values, bad = text_table.numbers(table, slice(None), [0, 1, 2])
    assert bad is None
    np.testing.assert_array_equal(values, [[1, 2, 3], [4, 5, 6]])


def test_a_refused_token_is_reported_by_row_and_column():
    table = text_table.split(b"1 2 3\n4 x5 6\n", " ", (3,))
    _, bad = text_table.numbers(table, np.array([0, 1]), [0, 1, 2])
    assert bad == (1, 1) and table.token(1, 1) == "x5"


def test_lookup_is_case_insensitive_and_exact():
    names = ["car", "pedestrian", "car_2", "dontcare"]
    tokens = ["Car", "PEDESTRIAN", "car_2", "DontCare", "cars", "ca", "pedestrians", "Car_2", "car@2"]
    table = text_table.split("".join(f"0 {t} 1\n" for t in tokens).encode(), " ", (3,))
    found = text_table.lookup(table, slice(None), 1, names)
    expected = [names.index(t.lower()) if t.lower() in names else -1 for t in tokens]
    np.testing.assert_array_equal(found, expected)
    np.testing.assert_array_equal(text_table.strings(table, slice(None), 1), tokens)


def test_kitti_tables_equal_the_line_reader_on_odd_files(tmp_path):
    """The detection / label readers give the per-line reader's values, fast path or not."""
    rows = ["0,2,786.7492,180.1760,1241.0000,374.0000,12.2286,1.5206,1.6824,4.4501,2.9312,1.6089,6.4281,"
            "-1.5828,-2.0107",
            "1,2,718.1009,178.6554,858.6496,280.5958,1e1,1.5622,1.6099,3.8266,3.0233,1.6841,13.1890,"
            "-1.5741,-1.7995"]
    plain, spaced = tmp_path / "plain.txt", tmp_path / "spaced.txt"
    plain.write_text("\r\n".join(rows) + "\r\n")
    spaced.write_text("\n" + "\n".join(r.replace(",", ", ") for r in rows) + "\n")
    fast = kitti._parse_table(plain, kitti.POINTRCNN_FIELDS, ",")
    general = kitti._parse_table_lines(spaced, kitti.POINTRCNN_FIELDS, ",", ())
    np.testing.assert_array_equal(fast[0], general[0])
    np.testing.assert_array_equal(fast[0], [[float(t) for t in r.split(",")] for r in rows])


@pytree.dataclass
class _State:
    x: jax.Array
    y: jax.Array
    size: int = pytree.field(static=True, default=3)


def test_pytree_dataclass_leaves_static_fields_and_replace():
    s = _State(jnp.ones(2), jnp.zeros(3), size=5)
    leaves, treedef = jax.tree.flatten(s)
    assert len(leaves) == 2 and treedef.unflatten(leaves).size == 5
    doubled = jax.jit(lambda t: jax.tree.map(lambda v: 2 * v, t))(s)
    assert isinstance(doubled, _State) and doubled.size == 5
    np.testing.assert_array_equal(doubled.x, [2, 2])
    assert s.replace(size=7).size == 7 and s.size == 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.size = 1
    batched = jax.vmap(lambda t: t.x.sum() + t.y.sum())(_State(jnp.ones((4, 2)), jnp.ones((4, 3))))
    np.testing.assert_array_equal(batched, [5, 5, 5, 5])
