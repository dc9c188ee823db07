"""Each figure function writes a non-empty PNG of the configured pixel size (tiny inputs)."""

import struct

import numpy as np
import pytest

from mmot_jax import figures

STYLE = figures.FigureStyle(width_in=4.0, height_in=3.0, dpi=50)
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def assert_png(path, style=STYLE):
    assert path.is_file() and path.stat().st_size > 0
    assert png_size(path) == style.pixels
    assert not list(path.parent.glob(".*.tmp"))  # the atomic write left no temp file behind


def test_track_points_groups_by_id_in_frame_order():
    box = np.zeros((3, 2, 7))
    box[:, :, 0] = np.arange(6).reshape(3, 2)
    ids = np.array([[5, 7], [7, 5], [5, -1]])
    keep = ids >= 0
    pts = figures.track_points(box, ids, keep)
    assert sorted(pts) == [5, 7]
    np.testing.assert_array_equal(pts[5][:, 0], [0, 1, 2])  # frames
    np.testing.assert_array_equal(pts[5][:, 1], [0, 3, 4])  # x of id 5 in each frame
    np.testing.assert_array_equal(pts[7][:, 1], [1, 2])


def test_bev_track_plot(tmp_path):
    rng = np.random.default_rng(0)
    t, n = 6, 4
    det_box = rng.normal(size=(t, n, 7)) * 5
    det_score = rng.uniform(size=(t, n))
    keep = rng.uniform(size=(t, n)) > 0.3
    ids = np.tile(np.arange(n), (t, 1))
    tracks = figures.track_points(det_box, ids, keep)
    path = figures.bev_track_plot(det_box, det_score, keep, tracks, {"baseline": tracks, "ours": {}},
                                  tmp_path / "bev.png", "scene x, class car", STYLE)
    assert_png(path)


def test_bev_track_plot_empty_scene(tmp_path):
    path = figures.bev_track_plot(np.zeros((2, 0, 7)), np.zeros((2, 0)), np.zeros((2, 0), bool), {},
                                  {"baseline": {}}, tmp_path / "empty.png", style=STYLE)
    assert_png(path)


def test_ablation_bars_with_missing_values(tmp_path):
    series = {"a": [0.5, 0.6, None], "b": [0.4, float("nan"), 0.2]}
    path = figures.ablation_bars(["overall", "car", "bus"], series, tmp_path / "b.png", style=STYLE)
    assert_png(path)


def test_loss_curves_two_stages(tmp_path):
    book = {"steps": 3, "examples": 9, "examples_per_s": 5.0}  # bookkeeping keys, not plotted
    hist = [
        {"stage": 1, "epoch": 1, "loss": 1.0, "bce_pair": 0.6, **book},
        {"stage": 1, "epoch": 2, "loss": 0.8, "bce_pair": 0.5, **book},
        {"stage": 2, "epoch": 3, "loss": 2.0, "l_contr": 1.5, **book, "examples_per_s": None},
    ]
    path = figures.loss_curves({"3d": hist, "2d3d": hist[:2]}, tmp_path / "loss.png", "losses", STYLE)
    assert_png(path)


@pytest.mark.parametrize("shape", [(1, 1), (3, 4)])
def test_sweep_heatmap(tmp_path, shape):
    ny, nx = shape
    grid = np.arange(ny * nx, dtype=float).reshape(ny, nx) / 10
    path = figures.sweep_heatmap(np.linspace(5, 20, nx), [3.0, 6.0, 9.0][:ny], grid, "T", "C_contr",
                                 tmp_path / f"heat_{ny}x{nx}.png", style=STYLE)
    assert_png(path)


def test_sweep_heatmap_shape_mismatch(tmp_path):
    with pytest.raises(ValueError, match="grid shape"):
        figures.sweep_heatmap([1, 2], [1], np.zeros((2, 2)), "x", "y", tmp_path / "bad.png", style=STYLE)


def test_style_from_rejects_unknown_keys():
    assert figures.style_from({"dpi": 72}).dpi == 72
    with pytest.raises(ValueError, match="unknown"):
        figures.style_from({"dpii": 72})
