"""Formatting of the ablation tables: Markdown for people, CSV for spreadsheets (pure functions).

A nuScenes-layout table (Table I / IV) is ``{row: {"overall": amota, class: amota, ...}}``; a KITTI
table (Table III) is ``{row: {"sAMOTA", "MOTA", <category>: {"sAMOTA", "MOTA"}}}`` where the top-level
pair is the mean over the categories. Missing / undefined values (a class without GT) are None.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence

OVERALL = "overall"
KITTI_METRICS = ("sAMOTA", "MOTA")
MISSING = "–"  # printed for an undefined value (NaN / None)


def _is_missing(value) -> bool:
    return value is None or (isinstance(value, float) and not math.isfinite(value))


def _cell(value, decimals: int) -> str:
    return MISSING if _is_missing(value) else f"{float(value):.{decimals}f}"


def amota_columns(table: Mapping[str, Mapping]) -> list[str]:
    """Column order of a nuScenes-layout table: overall first, then the classes as stored."""
    cols: list[str] = []
    for entry in table.values():
        cols.extend(k for k in entry if k != OVERALL and k not in cols)
    return [OVERALL, *cols]


def kitti_categories(table: Mapping[str, Mapping]) -> list[str]:
    """The categories of a KITTI-layout table (nested dict entries), in stored order."""
    cats: list[str] = []
    for entry in table.values():
        cats.extend(k for k, v in entry.items() if isinstance(v, Mapping) and k not in cats)
    return cats


def _flat_rows(table: Mapping[str, Mapping], kitti: bool) -> tuple[list[str], list[list]]:
    """(header, rows of raw values) with the row key first; KITTI cells flattened to '<cat> <metric>'."""
    if kitti:
        cats = kitti_categories(table)
        header = [f"{c} {m}" for c in cats for m in KITTI_METRICS] + [f"mean {m}" for m in KITTI_METRICS]
        rows = [
            [
                *(entry.get(c, {}).get(m) for c in cats for m in KITTI_METRICS),
                *(entry.get(m) for m in KITTI_METRICS),
            ]
            for entry in table.values()
        ]
        return header, rows
    cols = amota_columns(table)
    return cols, [[entry.get(c) for c in cols] for entry in table.values()]


def to_markdown(
    table: Mapping[str, Mapping],
    labels: Mapping[str, str],
    title: str,
    decimals: int,
    kitti: bool = False,
    notes: Mapping[str, Mapping[str | None, str]] | None = None,
) -> str:
    """A Markdown table (title line, header, one line per row, then the numbered notes).

    Args:
      table: a nuScenes-layout or KITTI-layout table (see the module docstring).
      labels: row key -> printed method name (missing: the key).
      title: a line printed above the table.
      decimals: digits after the point.
      kitti: the KITTI layout.
      notes: {row: {category: text}} marks that category's cells of the row with ``[n]`` (KITTI
        layout), {row: {None: text}} marks the row's method name; the texts are listed below the table
        as ``[n] text`` in row order.
    """
    header, rows = _flat_rows(table, kitti)
    lines = [f"**{title}**", "", "| Method | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    footnotes: list[str] = []

    def mark(row: str, group: str | None) -> str:
        text = (notes or {}).get(row, {}).get(group)
        if text is None:
            return ""
        footnotes.append(text)
        return f" [{len(footnotes)}]"

    cats = kitti_categories(table) if kitti else []
    for key, values in zip(table, rows, strict=True):
        method = labels.get(key, key) + mark(key, None)
        if kitti:  # cells: (category, metric) in category order, then the means over the categories
            marks = [mark(key, c) for c in cats]
            cell_marks = [m for m in marks for _ in KITTI_METRICS] + ["".join(marks)] * len(KITTI_METRICS)
        else:
            cell_marks = [""] * len(values)
        cells = " | ".join(_cell(v, decimals) + m for v, m in zip(values, cell_marks, strict=True))
        lines.append(f"| {method} | {cells} |")
    if footnotes:
        lines.append("")
        lines.extend(f"[{i}] {text}" for i, text in enumerate(footnotes, start=1))
    return "\n".join(lines) + "\n"


def to_csv(table: Mapping[str, Mapping], labels: Mapping[str, str], kitti: bool = False) -> str:
    """CSV text: row key, label, then the same columns as :func:`to_markdown` (full precision)."""
    header, rows = _flat_rows(table, kitti)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["row", "method", *header])
    for key, values in zip(table, rows, strict=True):
        cells = ("" if _is_missing(v) else repr(float(v)) for v in values)
        writer.writerow([key, labels.get(key, key), *cells])
    return buf.getvalue()


def kitti_row(per_category: Mapping[str, Mapping[str, float]]) -> dict:
    """One Table III row: the per-category sAMOTA / MOTA plus their mean over categories."""
    row: dict = {}
    for metric in KITTI_METRICS:
        values = [float(v[metric]) for v in per_category.values() if not _is_missing(v.get(metric))]
        row[metric] = sum(values) / len(values) if values else None
    row.update({cat: {m: v.get(m) for m in KITTI_METRICS} for cat, v in per_category.items()})
    return row


def bar_series(table: Mapping[str, Mapping], kitti: bool) -> tuple[list[str], dict[str, list]]:
    """(group names, {row: values per group}) for a grouped bar chart of a table.

    nuScenes layout: groups overall + classes (AMOTA); KITTI layout: groups = categories (sAMOTA).
    """
    if kitti:
        groups = kitti_categories(table)
        return groups, {r: [e.get(g, {}).get("sAMOTA") for g in groups] for r, e in table.items()}
    groups = amota_columns(table)
    return groups, {r: [e.get(g) for g in groups] for r, e in table.items()}


def select_rows(table: Mapping[str, Mapping], rows: Sequence[str]) -> dict:
    """The rows of ``table`` in the order of ``rows``."""
    return {r: table[r] for r in rows if r in table}
