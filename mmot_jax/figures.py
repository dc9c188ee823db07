"""Figures of the experiments (matplotlib, Agg backend, PNG files of a fixed pixel size).

- :func:`bev_track_plot` — the paper's Fig. 3: input detections, a baseline's tracks, ours and the
  ground truth of one scene and class in bird's-eye view, one colour per track id.
- :func:`ablation_bars` — grouped bars (one group per class, one bar per table row).
- :func:`loss_curves` — training losses per stage and epoch (``train_metrics.json``'s ``epochs``).
- :func:`sweep_heatmap` — a metric over a 2-D grid of hyperparameters (e.g. T x C_contr -> AMOTA).

Every function writes its PNG atomically (rendered in memory, then renamed into place) and returns
the path. The pixel size is ``style.width_in * style.dpi`` x ``style.height_in * style.dpi``: figures
are saved without ``bbox_inches="tight"`` so that the size is predictable.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # no display on the machines this runs on; must precede pyplot
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

# History keys of train_metrics.json's "epochs" entries that are bookkeeping, not losses.
NON_LOSS_KEYS = frozenset({"stage", "epoch", "steps", "examples", "examples_per_s"})


@dataclasses.dataclass(frozen=True)
class FigureStyle:
    """Size and look shared by all figures (conf/ablation.yaml ``figures.style`` sets them)."""

    width_in: float = 8.0
    height_in: float = 5.0
    dpi: int = 100
    id_colormap: str = "tab20"  # colours cycled over track ids
    score_colormap: str = "viridis"  # detection score in the detections panel
    heatmap_colormap: str = "viridis"
    annotate_max_cells: int = 144  # write the value into each heatmap cell up to this many cells
    marker_size: float = 6.0
    line_width: float = 1.2

    @property
    def pixels(self) -> tuple[int, int]:
        """(width, height) of the written PNG in pixels."""
        return round(self.width_in * self.dpi), round(self.height_in * self.dpi)


def style_from(node: Mapping | None) -> FigureStyle:
    """A FigureStyle from a config mapping (unknown keys are an error, missing keys keep defaults)."""
    if not node:
        return FigureStyle()
    names = {f.name for f in dataclasses.fields(FigureStyle)}
    unknown = set(node) - names
    if unknown:
        raise ValueError(f"figures.style: unknown keys {sorted(unknown)}; expected some of {sorted(names)}")
    return FigureStyle(**{k: node[k] for k in node})


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    # mmot_jax.io has text/JSON writers only; the same temp-file + os.replace scheme for bytes.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _new_figure(style: FigureStyle, ncols: int = 1, nrows: int = 1, **kwargs) -> tuple[Any, Any]:
    fig, axes = plt.subplots(
        nrows, ncols, figsize=(style.width_in, style.height_in), dpi=style.dpi, layout="constrained", **kwargs
    )
    return fig, axes


def _save(fig: Any, path: str | os.PathLike, style: FigureStyle) -> Path:
    path = Path(path)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=style.dpi)
    finally:
        plt.close(fig)
    _atomic_write_bytes(path, buf.getvalue())
    return path


def _id_colour(track_id: int, style: FigureStyle) -> Any:
    cmap = plt.get_cmap(style.id_colormap)
    return cmap(int(track_id) % cmap.N)


# ---------------------------------------------------------------------------------------------
# BEV track plots (Fig. 3)


def track_points(box: np.ndarray, ids: np.ndarray, keep: np.ndarray) -> dict[int, np.ndarray]:
    """Centre trajectories per id.

    Args:
      box: [T, K, 7] boxes (x, y first).
      ids: [T, K] integer ids.
      keep: [T, K] bool, which entries to draw.
    Returns:
      {id: [n, 3] (frame, x, y) in frame order}.
    """
    t_idx, k_idx = np.nonzero(keep)
    out: dict[int, list] = {}
    for t, k in zip(t_idx, k_idx, strict=True):
        out.setdefault(int(ids[t, k]), []).append((t, box[t, k, 0], box[t, k, 1]))
    return {i: np.asarray(v, np.float64) for i, v in sorted(out.items())}


def _draw_tracks(ax: Any, tracks: Mapping[int, np.ndarray], style: FigureStyle) -> None:
    for track_id, pts in tracks.items():
        colour = _id_colour(track_id, style)
        ax.plot(pts[:, 1], pts[:, 2], "-", color=colour, lw=style.line_width)
        ax.plot(pts[:, 1], pts[:, 2], "o", color=colour, ms=style.marker_size / 2)


def bev_track_plot(
    det_box: np.ndarray,
    det_score: np.ndarray,
    det_keep: np.ndarray,
    gt_tracks: Mapping[int, np.ndarray],
    track_sets: Mapping[str, Mapping[int, np.ndarray]],
    path: str | os.PathLike,
    title: str = "",
    style: FigureStyle | None = None,
) -> Path:
    """Bird's-eye view of one scene and class: detections | each tracker's tracks | ground truth.

    Args:
      det_box: [T, N, 7] detections of the scene.
      det_score: [T, N] detection scores (colour of the detection dots).
      det_keep: [T, N] bool, the detections to draw (valid and of the class).
      gt_tracks: {id: [n, 3] (frame, x, y)} ground-truth trajectories (:func:`track_points`).
      track_sets: {panel title: {id: [n, 3]}} the trackers' reported trajectories, e.g. baseline, ours.
      path: the PNG to write.
      title: figure title (scene and class).
      style: sizes and colours.
    Returns:
      The written path.
    """
    style = style or FigureStyle()
    panels = 2 + len(track_sets)
    # a near-square grid: equal-aspect BEV panels in one row would be thin slivers
    ncols = math.ceil(math.sqrt(panels))
    nrows = math.ceil(panels / ncols)
    fig, grid = _new_figure(style, ncols=ncols, nrows=nrows, sharex=True, sharey=True)
    grid = np.atleast_1d(grid).ravel()
    for ax in grid[panels:]:
        ax.set_visible(False)
    axes = grid[:panels]
    xy = det_box[..., :2][det_keep]
    order = np.argsort(det_score[det_keep])  # high scores drawn last, on top
    dots = axes[0].scatter(
        xy[order, 0], xy[order, 1], c=det_score[det_keep][order], cmap=style.score_colormap,
        s=style.marker_size, vmin=0.0, vmax=1.0,
    )
    axes[0].set_title(f"detections ({int(det_keep.sum())})")
    fig.colorbar(dots, ax=axes[0], location="right", label="score", shrink=0.8)
    for ax, (name, tracks) in zip(axes[1:-1], track_sets.items(), strict=True):
        _draw_tracks(ax, tracks, style)
        ax.set_title(f"{name} ({len(tracks)} ids)")
    _draw_tracks(axes[-1], gt_tracks, style)
    axes[-1].set_title(f"ground truth ({len(gt_tracks)} ids)")
    for i, ax in enumerate(axes):
        ax.set_aspect("equal", adjustable="box")  # "datalim" is refused on shared axes
        ax.grid(True, alpha=0.3)
        if i % ncols == 0:
            ax.set_ylabel("y [m]")
        if i + ncols >= panels:
            ax.set_xlabel("x [m]")
    if title:
        fig.suptitle(title)
    return _save(fig, path, style)


# ---------------------------------------------------------------------------------------------
# Bars, losses, heatmaps


def ablation_bars(
    groups: Sequence[str],
    series: Mapping[str, Sequence[float | None]],
    path: str | os.PathLike,
    ylabel: str = "AMOTA",
    title: str = "",
    style: FigureStyle | None = None,
) -> Path:
    """Grouped bar chart: one group per class (or 'overall'), one bar per method.

    Args:
      groups: group names (x axis).
      series: {method label: one value per group} (None / NaN: no bar).
      path: the PNG to write.
      ylabel, title: axis label and figure title.
    Returns:
      The written path.
    """
    style = style or FigureStyle()
    fig, ax = _new_figure(style)
    n = max(len(series), 1)
    width = 1.0 / (n + 1)  # one bar-width gap between groups
    x = np.arange(len(groups))
    for i, (label, values) in enumerate(series.items()):
        vals = np.array([np.nan if v is None else float(v) for v in values], np.float64)
        ax.bar(x + (i - (n - 1) / 2) * width, np.nan_to_num(vals, nan=0.0), width, label=label,
               color=plt.get_cmap(style.id_colormap)(i % plt.get_cmap(style.id_colormap).N))
    ax.set_xticks(x, list(groups))
    ax.set_ylabel(ylabel)
    ax.grid(True, axis="y", alpha=0.3)
    # below the axes: inside, the legend of a 7-row table covers the bars
    ax.legend(fontsize="small", ncols=3, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    if title:
        ax.set_title(title)
    return _save(fig, path, style)


def loss_curves(
    histories: Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | os.PathLike,
    title: str = "",
    style: FigureStyle | None = None,
) -> Path:
    """Training losses per epoch, one panel per stage, one line per (model, loss term).

    Args:
      histories: {model label: train_metrics.json's "epochs" list} (entries with "stage", "epoch",
        "loss" and the loss terms).
      path: the PNG to write.
    Returns:
      The written path.
    """
    style = style or FigureStyle()
    stages = sorted({int(h["stage"]) for hist in histories.values() for h in hist}) or [1]
    fig, axes = _new_figure(style, ncols=len(stages))
    axes = np.atleast_1d(axes)
    for ax, stage in zip(axes, stages, strict=True):
        for label, hist in histories.items():
            rows = [h for h in hist if int(h["stage"]) == stage]
            if not rows:
                continue
            epochs = [int(h["epoch"]) for h in rows]
            terms = [k for k in rows[0] if k not in NON_LOSS_KEYS and isinstance(rows[0][k], int | float)]
            for term in terms:
                values = [h.get(term) for h in rows]
                # the total bold and solid, its terms thin and dashed
                kw = {"lw": 2 * style.line_width} if term == "loss" else {"lw": style.line_width, "ls": "--"}
                ax.plot(epochs, values, marker="o", ms=style.marker_size / 2, label=f"{label}: {term}", **kw)
        ax.set_title(f"stage {stage}")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("epoch")
        ax.set_ylabel("loss")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize="x-small")
    if title:
        fig.suptitle(title)
    return _save(fig, path, style)


def _tick_label(value: Any) -> str:
    if isinstance(value, float | np.floating) and math.isfinite(value):
        return f"{value:g}"
    return str(value)


def _grid_image(grid: np.ndarray, values_x: Sequence[Any], values_y: Sequence[Any], xlabel: str, ylabel: str,
                label: str, style: FigureStyle, rotation: float = 0, **imshow: Any) -> tuple[Any, Any]:
    """A new figure with ``grid`` [ny, nx] as an image, its colour bar and the axis values as ticks."""
    fig, ax = _new_figure(style)
    image = ax.imshow(grid, origin="lower", aspect="auto", **imshow)
    fig.colorbar(image, ax=ax, label=label)
    ax.set_xticks(np.arange(len(values_x)), [_tick_label(v) for v in values_x], rotation=rotation)
    ax.set_yticks(np.arange(len(values_y)), [_tick_label(v) for v in values_y])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return fig, ax


def sweep_heatmap(
    values_x: Sequence[Any],
    values_y: Sequence[Any],
    grid: Any,
    xlabel: str,
    ylabel: str,
    path: str | os.PathLike,
    title: str = "",
    style: FigureStyle | None = None,
) -> Path:
    """A metric over a 2-D hyperparameter grid (e.g. T x C_contr -> AMOTA), best cell outlined.

    Args:
      values_x: [nx] values along x (columns of ``grid``).
      values_y: [ny] values along y (rows of ``grid``).
      grid: [ny, nx] metric values (NaN: not evaluated).
      xlabel, ylabel: axis labels (the hyperparameter names).
      path: the PNG to write.
      title: figure title (e.g. the metric name).
    Returns:
      The written path.
    """
    style = style or FigureStyle()
    grid = np.asarray(grid, np.float64)
    if grid.shape != (len(values_y), len(values_x)):
        raise ValueError(f"sweep_heatmap: grid shape {grid.shape} != (len(values_y), len(values_x)) = "
                         f"({len(values_y)}, {len(values_x)})")
    fig, ax = _grid_image(grid, values_x, values_y, xlabel, ylabel, title or "value", style,
                          cmap=style.heatmap_colormap, rotation=45)
    if grid.size <= style.annotate_max_cells:
        for (iy, ix), v in np.ndenumerate(grid):
            if math.isfinite(v):
                ax.text(ix, iy, f"{v:.3f}", ha="center", va="center", fontsize="x-small", color="w")
    if np.isfinite(grid).any():
        iy, ix = np.unravel_index(np.nanargmax(grid), grid.shape)
        ax.add_patch(plt.Rectangle((ix - 0.5, iy - 0.5), 1, 1, fill=False, ec="r", lw=2 * style.line_width))
    if title:
        ax.set_title(title)
    return _save(fig, path, style)


def gap_heatmap(
    values_x: Sequence[Any],
    values_y: Sequence[Any],
    gap: Any,
    spread: Any,
    xlabel: str,
    ylabel: str,
    path: str | os.PathLike,
    title: str = "",
    style: FigureStyle | None = None,
) -> Path:
    """A signed difference over a 2-D grid (diverging colours centred at 0), each cell "gap ± spread".

    Args:
      values_x, values_y: [nx] / [ny] axis values.
      gap: [ny, nx] differences (NaN: not evaluated); spread: [ny, nx] their uncertainty (NaN: none).
    Returns:
      The written path.
    """
    style = style or FigureStyle()
    gap, spread = np.asarray(gap, np.float64), np.asarray(spread, np.float64)
    if gap.shape != (len(values_y), len(values_x)) or spread.shape != gap.shape:
        raise ValueError(f"gap_heatmap: grids {gap.shape} / {spread.shape} != "
                         f"({len(values_y)}, {len(values_x)})")
    limit = float(np.nanmax(np.abs(gap))) if np.isfinite(gap).any() else 1.0
    fig, ax = _grid_image(gap, values_x, values_y, xlabel, ylabel, title or "difference", style,
                          cmap="RdBu", vmin=-limit, vmax=limit)
    for (iy, ix), v in np.ndenumerate(gap):
        if math.isfinite(v):
            sd = spread[iy, ix]
            text = f"{v:+.3f}" + (f"\n± {sd:.3f}" if math.isfinite(sd) else "")
            ax.text(ix, iy, text, ha="center", va="center", fontsize="small")
    if title:
        ax.set_title(title)
    return _save(fig, path, style)
