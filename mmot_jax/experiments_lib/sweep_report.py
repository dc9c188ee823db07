"""What a sweep reports: nuScenes metrics of every grid point, the best point, tables, figures, and the
summary of a Hydra multirun.

Every grid point is evaluated with the nuScenes metrics straight from the tracker outputs
(:func:`prediction_arrays` -> ``metrics.nuscenes.evaluate_arrays``, GT prepared once): no JSON.

- :func:`evaluate_grid`, :func:`best_points`, :func:`write_report`: metrics, the best point, and
  ``sweep.json`` + ``sweep.md`` + ``sweep.csv`` + a figure (curve for 1-D grids, heatmap for 2-D).
- :func:`summarize_multirun`: the per-job ``sweep.json`` of a Hydra multirun (e.g. over the margin
  C_contr, each job retraining G3) collected into one table + heatmap (e.g. T x C_contr -> AMOTA).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from mmot_jax import figures
from mmot_jax.data.batch import top_rows
from mmot_jax.data.nuscenes import DEVKIT_MAX_BOXES_PER_SAMPLE, JSON_DECIMALS
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib.sweep_grid import OVERALL, Grid
from mmot_jax.io import atomic_write_json, atomic_write_text
from mmot_jax.metrics import nuscenes as nusc_metrics
from mmot_jax.types import TrackOutputs

# Metrics kept per grid point (devkit names); AMOTA picks the best point.
POINT_METRICS = ("amota", "amotp", "recall", "motar", "mota", "motp", "ids", "frag", "fp", "fn")
COUNT_METRICS = frozenset({"ids", "frag", "fp", "fn"})  # printed as integers in the tables


def prediction_arrays(outputs: TrackOutputs, metas: Sequence[Any], prepared: Any) -> dict[str, np.ndarray]:
    """Reported boxes of one grid point as the flat arrays of ``metrics.nuscenes.evaluate_arrays``.

    Equal to what ``data.nuscenes.write_submission`` writes and ``evaluate`` reads back: reported
    boxes only, in (scene, frame, slot) order, centres + scene origin rounded to the JSON decimals,
    at most ``max_boxes_per_sample`` per sample (highest scores kept, as the writer does).

    Args:
      outputs: TrackOutputs [S, T, M, ...] (NumPy).
      metas: the S SceneMeta of the tracked split (scene tokens, frame tokens, origin, classes).
      prepared: ``metrics.nuscenes.prepare_gt`` of the split's GT.
    Returns:
      {"scene", "frame", "xy", "cls", "track_id", "score"} ([n] / [n, 2]).
    """
    frames, names = prepared.frames, tuple(prepared.config.class_names)
    scene_index = {tok: i for i, tok in enumerate(frames.scene_tokens)}
    reported = np.asarray(outputs.reported, bool)
    parts: dict[str, list] = {k: [] for k in ("scene", "frame", "xy", "cls", "track_id", "score")}
    for s, meta in enumerate(metas):
        if meta.name not in scene_index:
            raise InputError(f"scene {meta.name}: not in the GT JSON of the sweep's split")
        cls_map = np.array([names.index(c) if c in names else -1 for c in meta.classes], np.int64)
        t_len = meta.num_frames
        t, m = np.nonzero(reported[s, :t_len])
        if t.size and np.bincount(t).max() > DEVKIT_MAX_BOXES_PER_SAMPLE:
            keep = np.concatenate([
                np.flatnonzero(t == f)[top_rows(np.asarray(outputs.score)[s, f, m[t == f]],
                                                DEVKIT_MAX_BOXES_PER_SAMPLE)]
                for f in np.unique(t)
            ])
            t, m = t[keep], m[keep]
        frame_pos = np.array([frames.sample_frame[tok] for tok in meta.frame_tokens], np.int64)
        xy = np.asarray(outputs.box, np.float64)[s, t, m, :2] + np.asarray(meta.origin, np.float64)[:2]
        label = np.asarray(outputs.label)[s, t, m]
        parts["scene"].append(np.full(t.size, scene_index[meta.name], np.int64))
        parts["frame"].append(frame_pos[t])
        parts["xy"].append(np.round(xy, JSON_DECIMALS))
        parts["cls"].append(cls_map[label])
        parts["track_id"].append(np.asarray(outputs.track_id)[s, t, m].astype(np.int64))
        parts["score"].append(np.asarray(outputs.score)[s, t, m].astype(np.float64))
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in parts.items()}
    out["xy"] = out["xy"].reshape(-1, 2)
    if (out["cls"] < 0).any():
        raise InputError(f"sweep: tracked classes {metas[0].classes} are not all nuScenes tracking classes")
    return out


def point_record(table: Any, classes: Sequence[str]) -> dict:
    """{"overall": {metric: value}, "per_class": {class: {"amota": value}}} of one MetricsTable."""
    return {
        OVERALL: {m: float(table.overall[m]) for m in POINT_METRICS},
        "per_class": {c: {"amota": float(table.per_class[c]["amota"])} for c in classes},
    }


def evaluate_grid(
    outputs_per_point: Callable[[int], TrackOutputs], num_points: int, metas: Sequence[Any], prepared: Any,
    classes: Sequence[str], progress: bool = False,
) -> tuple[list[dict], list[Any]]:
    """nuScenes metrics of every grid point.

    Args:
      outputs_per_point: g -> TrackOutputs [S, T, M, ...] of grid point g.
      num_points: G.
      metas, prepared: as :func:`prediction_arrays`.
      classes: the classes reported per class.
      progress: a tqdm bar over the points.
    Returns:
      ([G] point records (:func:`point_record`), [G] MetricsTables).
    """
    records, tables = [], []
    points = range(num_points)
    if progress:
        points = tqdm(points, desc="evaluate grid", unit="point")
    for g in points:
        arr = prediction_arrays(outputs_per_point(g), metas, prepared)
        table = nusc_metrics.evaluate_arrays(
            prepared, arr["scene"], arr["frame"], arr["xy"], arr["cls"], arr["track_id"], arr["score"]
        )
        records.append(point_record(table, classes))
        tables.append(table)
    return records, tables


def _nan_argmax(values: np.ndarray) -> int | None:
    values = np.asarray(values, np.float64)
    if not np.isfinite(values).any():
        return None
    return int(np.nanargmax(np.where(np.isfinite(values), values, np.nan)))


def best_points(points: Sequence[Mapping], records: Sequence[Mapping], classes: Sequence[str]) -> dict:
    """The best grid point by overall AMOTA and, per class, by the class's AMOTA (first of ties)."""
    best: dict[str, Any] = {}
    overall = [r[OVERALL]["amota"] for r in records]
    g = _nan_argmax(np.asarray(overall))
    best[OVERALL] = None if g is None else {"index": g, "point": dict(points[g]), **records[g][OVERALL]}
    per_class = {}
    for c in classes:
        g = _nan_argmax(np.asarray([r["per_class"][c]["amota"] for r in records]))
        per_class[c] = None if g is None else {
            "index": g, "point": dict(points[g]), "amota": records[g]["per_class"][c]["amota"]
        }
    best["per_class"] = per_class
    return best


# ---------------------------------------------------------------------------------------------
# Report


def _cell(value: Any, decimals: int) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return "nan"
    if isinstance(value, float):
        return f"{value:.{decimals}f}"
    return str(value)


def _count(value: float) -> int | float:
    return int(value) if math.isfinite(value) else value


def table_rows(grid_names: Sequence[str], points: Sequence[Mapping], records: Sequence[Mapping],
               classes: Sequence[str]) -> tuple[list[str], list[list]]:
    """Header and rows (one per grid point): axis values, overall metrics, per-class AMOTA."""
    header = [*grid_names, *POINT_METRICS, *(f"amota_{c}" for c in classes)]
    rows = []
    for p, r in zip(points, records, strict=True):
        overall = [_count(r[OVERALL][m]) if m in COUNT_METRICS else r[OVERALL][m] for m in POINT_METRICS]
        rows.append([*(p[n] for n in grid_names), *overall,
                     *(r["per_class"][c]["amota"] for c in classes)])
    return header, rows


def to_markdown(
    header: Sequence[str], rows: Sequence[Sequence], decimals: int, best: int | None = None
) -> str:
    """Markdown table; the best row (index) marked with a trailing ``*`` in its first cell."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for i, row in enumerate(rows):
        cells = [_cell(v, decimals) for v in row]
        if i == best:
            cells[0] += " *"
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def to_csv(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow(["" if isinstance(v, float) and not math.isfinite(v) else v for v in row])
    return buf.getvalue()


def curve_figure(values: Sequence[float], series: Mapping[str, Sequence[float]], xlabel: str, ylabel: str,
                 path: str | Path, title: str = "", style: Any = None) -> Path:
    """A metric against one swept parameter: one line per series (overall thick, classes thin)."""
    style = style or figures.FigureStyle()
    fig, ax = figures._new_figure(style)  # the shared look and atomic save of mmot_jax.figures
    for name, ys in series.items():
        width = 2 * style.line_width if name == OVERALL else style.line_width
        ax.plot(values, ys, label=name, lw=width, marker="." if name == OVERALL else None)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="x-small", ncols=2)
    if title:
        ax.set_title(title)
    return figures._save(fig, path, style)


def write_figure(grid: Grid, records: Sequence[Mapping], classes: Sequence[str], path: Path,
                 style: Any = None) -> Path | None:
    """AMOTA vs the parameter (1-D grid) or a heatmap over the first two axes (2-D grid)."""
    overall = np.asarray([r[OVERALL]["amota"] for r in records], np.float64)
    if len(grid.names) == 1:
        series = {OVERALL: overall.tolist()}
        series.update({c: [r["per_class"][c]["amota"] for r in records] for c in classes})
        return curve_figure(grid.values[0].tolist(), series, grid.names[0], "AMOTA", path, "AMOTA", style)
    if len(grid.names) == 2:
        # rows = first axis (y), columns = second axis (x): the C-order reshape of the flat grid
        return figures.sweep_heatmap(grid.values[1].tolist(), grid.values[0].tolist(),
                                     overall.reshape(grid.shape), grid.names[1], grid.names[0], path,
                                     title="AMOTA", style=style)
    return None


def write_report(out_dir: str | Path, report: Mapping, grid: Grid, records: Sequence[Mapping],
                 classes: Sequence[str], files: Mapping[str, str], decimals: int, style: Any = None) -> dict:
    """Write ``sweep.json`` (``report``), the Markdown + CSV table and the figure into ``out_dir``.

    Returns:
      {kind: path} of the written files.
    """
    out_dir = Path(out_dir)
    points = grid.points()
    header, rows = table_rows(grid.names, points, records, classes)
    best = report.get("best", {}).get(OVERALL)
    written = {"json": out_dir / files["json"], "markdown": out_dir / files["markdown"],
               "csv": out_dir / files["csv"]}
    atomic_write_text(written["markdown"], to_markdown(header, rows, decimals, best and best["index"]))
    atomic_write_text(written["csv"], to_csv(header, rows))
    fig = write_figure(grid, records, classes, out_dir / files["figure"], style)
    if fig is not None:
        written["figure"] = fig
    atomic_write_json(written["json"], {**report, "files": {k: str(v) for k, v in written.items()}})
    return {k: str(v) for k, v in written.items()}


# ---------------------------------------------------------------------------------------------
# Multirun summary


def load_job_reports(multirun_dir: str | Path, report_name: str) -> list[dict]:
    """The ``report_name`` (sweep.json) of every job folder of a Hydra multirun, in job order.

    Raises:
      FileNotFoundError: no job report under ``multirun_dir``.
    """
    root = Path(multirun_dir)
    def job_order(path: Path) -> tuple:
        name = path.parent.name  # Hydra numbers the job folders 0, 1, ...
        return (not name.isdigit(), int(name) if name.isdigit() else 0, name)

    paths = sorted(root.glob(f"*/{report_name}"), key=job_order)
    if not paths:
        raise FileNotFoundError(f"no {report_name} in the job folders of {root} (a Hydra multirun dir)")
    return [json.loads(p.read_text()) | {"job_dir": str(p.parent)} for p in paths]


def summarize_multirun(reports: Sequence[Mapping], job_key: str, metric: str = "amota") -> dict:
    """Collect per-job sweeps into one grid: rows = the job parameter, columns = the in-job grid.

    Args:
      reports: job ``sweep.json`` dicts (:func:`load_job_reports`); each holds ``job.overrides`` (the
        multirun's choices, e.g. {"train.c_contr": 3.0}), ``grid`` ({"names", "values"}) and ``points``.
      job_key: the override along the rows (e.g. ``train.c_contr``); jobs lacking it are an error.
      metric: overall metric of the cells.
    Returns:
      {"row_key", "row_values" [ny], "col_key", "col_values" [nx], "grid" [ny][nx], "best": {...}}.
    """
    rows: dict[float, dict] = {}
    col_key, col_values = None, None
    for rep in reports:
        overrides = rep.get("job", {}).get("overrides", {})
        if job_key not in overrides:
            raise InputError(
                f"{rep.get('job_dir')}: job has no override {job_key!r} (has {sorted(overrides)})"
            )
        names, values = rep["grid"]["names"], rep["grid"]["values"]
        if len(names) != 1:
            raise InputError(f"{rep.get('job_dir')}: a summary needs a 1-D in-job grid, got axes {names}")
        if col_values is not None and (names[0] != col_key or values[0] != col_values):
            raise InputError(f"{rep.get('job_dir')}: in-job grid differs from the other jobs'")
        col_key, col_values = names[0], values[0]
        rows[float(overrides[job_key])] = rep
    row_values = sorted(rows)
    grid = [[float(p[OVERALL][metric]) for p in rows[v]["points"]] for v in row_values]
    arr = np.asarray(grid, np.float64)
    best = None
    if np.isfinite(arr).any():
        iy, ix = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(arr), arr, np.nan))), arr.shape)
        best = {job_key: row_values[iy], col_key: col_values[ix], metric: float(arr[iy, ix])}
    return {"row_key": job_key, "row_values": row_values, "col_key": col_key, "col_values": col_values,
            "metric": metric, "grid": grid, "best": best, "jobs": [rows[v]["job_dir"] for v in row_values]}


def write_summary(out_dir: str | Path, summary: Mapping, files: Mapping[str, str], decimals: int,
                  style: Any = None) -> dict:
    """Write the multirun summary: JSON, Markdown + CSV (rows = job parameter) and the heatmap."""
    out_dir = Path(out_dir)
    header = [summary["row_key"], *(f"{summary['col_key']}={v:g}" for v in summary["col_values"])]
    rows = [[rv, *cells] for rv, cells in zip(summary["row_values"], summary["grid"], strict=True)]
    written = {"json": out_dir / files["json"], "markdown": out_dir / files["markdown"],
               "csv": out_dir / files["csv"], "figure": out_dir / files["figure"]}
    atomic_write_text(written["markdown"], to_markdown(header, rows, decimals))
    atomic_write_text(written["csv"], to_csv(header, rows))
    figures.sweep_heatmap(summary["col_values"], summary["row_values"], summary["grid"], summary["col_key"],
                          summary["row_key"], written["figure"], title=summary["metric"].upper(), style=style)
    atomic_write_json(written["json"], {**summary, "files": {k: str(v) for k, v in written.items()}})
    return {k: str(v) for k, v in written.items()}


