"""Formatting of the ablation tables: Markdown for people, CSV for spreadsheets (pure functions).

A nuScenes-layout table (Table I / IV) is ``{row: {"overall": amota, class: amota, ...}}``; a KITTI
table (Table III) is ``{row: {"sAMOTA", "MOTA", <category>: {"sAMOTA", "MOTA"}}}`` where the top-level
pair is the mean over the categories. Missing / undefined values (a class without GT) are None.

An entry (a row, or a KITTI category of a row) may also hold ``"std"`` ({column: std over seeds},
printed as ``mean ± std``), ``"tuned"`` (what the held-out tuning chose) and ``"seeds"`` (the entries of
the single seeds): :data:`META_KEYS`, never columns.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence

OVERALL = "overall"
KITTI_METRICS = ("sAMOTA", "MOTA")
MISSING = "–"  # printed for an undefined value (NaN / None)
META_KEYS = ("std", "tuned", "seeds")  # entry keys that are not columns


def _is_missing(value) -> bool:
    return value is None or (isinstance(value, float) and not math.isfinite(value))


def _cell(value, decimals: int) -> str:
    return MISSING if _is_missing(value) else f"{float(value):.{decimals}f}"


def amota_columns(table: Mapping[str, Mapping]) -> list[str]:
    """Column order of a nuScenes-layout table: overall first, then the classes as stored."""
    cols: list[str] = []
    for entry in table.values():
        cols.extend(k for k in entry if k != OVERALL and k not in META_KEYS and k not in cols)
    return [OVERALL, *cols]


def kitti_categories(table: Mapping[str, Mapping]) -> list[str]:
    """The categories of a KITTI-layout table (nested dict entries), in stored order."""
    cats: list[str] = []
    for entry in table.values():
        cats.extend(k for k, v in entry.items()
                    if isinstance(v, Mapping) and k not in META_KEYS and k not in cats)
    return cats


def _flat_rows(table: Mapping[str, Mapping], kitti: bool) -> tuple[list[str], list[list], list[list]]:
    """(header, rows of raw values, rows of their std over seeds or None); KITTI cells flattened to
    '<cat> <metric>'."""
    if kitti:
        cats = kitti_categories(table)
        header = [f"{c} {m}" for c in cats for m in KITTI_METRICS] + [f"mean {m}" for m in KITTI_METRICS]
        rows, stds = [], []
        for entry in table.values():
            rows.append([*(entry.get(c, {}).get(m) for c in cats for m in KITTI_METRICS),
                         *(entry.get(m) for m in KITTI_METRICS)])
            stds.append([*((entry.get(c, {}).get("std") or {}).get(m) for c in cats for m in KITTI_METRICS),
                         *((entry.get("std") or {}).get(m) for m in KITTI_METRICS)])
        return header, rows, stds
    cols = amota_columns(table)
    rows = [[entry.get(c) for c in cols] for entry in table.values()]
    stds = [[(entry.get("std") or {}).get(c) for c in cols] for entry in table.values()]
    return cols, rows, stds


def _cell_std(value, std, decimals: int) -> str:
    text = _cell(value, decimals)
    return text if _is_missing(std) or _is_missing(value) else f"{text} ± {float(std):.{decimals}f}"


def to_markdown(
    table: Mapping[str, Mapping],
    labels: Mapping[str, str],
    title: str,
    decimals: int,
    kitti: bool = False,
    notes: Mapping[str, Mapping[str | None, str]] | None = None,
    extra: Sequence[str] = (),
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
      extra: more lines printed below the table and its notes (e.g. :func:`ordering_notes`).
    """
    header, rows, stds = _flat_rows(table, kitti)
    lines = [f"**{title}**", "", "| Method | " + " | ".join(header) + " |", "|---|" + "---:|" * len(header)]
    footnotes: list[str] = []

    def mark(row: str, group: str | None) -> str:
        text = (notes or {}).get(row, {}).get(group)
        if text is None:
            return ""
        footnotes.append(text)
        return f" [{len(footnotes)}]"

    cats = kitti_categories(table) if kitti else []
    for key, values, spread in zip(table, rows, stds, strict=True):
        method = labels.get(key, key) + mark(key, None)
        if kitti:  # cells: (category, metric) in category order, then the means over the categories
            marks = [mark(key, c) for c in cats]
            cell_marks = [m for m in marks for _ in KITTI_METRICS] + ["".join(marks)] * len(KITTI_METRICS)
        else:
            cell_marks = [""] * len(values)
        cells = " | ".join(_cell_std(v, sd, decimals) + m
                           for v, sd, m in zip(values, spread, cell_marks, strict=True))
        lines.append(f"| {method} | {cells} |")
    if footnotes:
        lines.append("")
        lines.extend(f"[{i}] {text}" for i, text in enumerate(footnotes, start=1))
    if extra:
        lines.append("")
        lines.extend(f"- {text}" for text in extra)
    return "\n".join(lines) + "\n"


def to_csv(table: Mapping[str, Mapping], labels: Mapping[str, str], kitti: bool = False) -> str:
    """CSV text: row key, label, then the same columns as :func:`to_markdown` (full precision)."""
    header, rows, _ = _flat_rows(table, kitti)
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
    row.update({cat: {m: v.get(m) for m in (*KITTI_METRICS, *META_KEYS) if m in v}
                for cat, v in per_category.items()})
    return row


def mean_std(entries: Sequence[Mapping]) -> dict:
    """One entry from the entries of several seeds: the mean of every numeric column, ``"std"`` (the
    sample standard deviation over seeds, ddof 1) and ``"seeds"`` (the entries themselves)."""
    keys = [k for k, v in entries[0].items() if k not in META_KEYS and not isinstance(v, Mapping)]
    out: dict = {}
    std: dict = {}
    for k in keys:
        values = [float(e[k]) for e in entries if not _is_missing(e.get(k))]
        out[k] = sum(values) / len(values) if values else None
        if len(values) > 1:
            mu = out[k]
            std[k] = math.sqrt(sum((v - mu) ** 2 for v in values) / (len(values) - 1))
    out["std"] = std
    out["seeds"] = [dict(e) for e in entries]
    return out


def ordering_notes(table: Mapping[str, Mapping], labels: Mapping[str, str], baseline: str, column: str,
                   decimals: int) -> list[str]:
    """One line per row with a spread over seeds: its gap to ``baseline`` in ``column``, and whether the
    gap exceeds the spread (the seeds' std of the row and of the baseline, added in quadrature): only then
    is an ordering claimed."""
    if baseline not in table:
        return []
    base = table[baseline]
    base_value, base_std = base.get(column), (base.get("std") or {}).get(column) or 0.0
    lines = []
    for key, entry in table.items():
        std = (entry.get("std") or {}).get(column)
        if key == baseline or std is None or _is_missing(entry.get(column)) or _is_missing(base_value):
            continue
        gap = float(entry[column]) - float(base_value)
        spread = math.hypot(float(std), float(base_std))
        verdict = ("above" if gap > 0 else "below") if abs(gap) > spread else "within the seed spread of"
        lines.append(f"{labels.get(key, key)}: {gap:+.{decimals}f} vs {labels.get(baseline, baseline)} "
                     f"(spread {spread:.{decimals}f}, {len(entry.get('seeds', []))} seeds): {verdict} it")
    return lines


def tuned_notes(table: Mapping[str, Mapping], labels: Mapping[str, str], decimals: int) -> list[str]:
    """One line per row that was tuned: the tuning split, its score and the chosen knobs."""
    lines = []
    for key, entry in table.items():
        groups = {None: entry} if "tuned" in entry else {
            c: v for c, v in entry.items() if isinstance(v, Mapping) and "tuned" in v}
        for group, value in groups.items():
            tuned = value["tuned"]
            where = labels.get(key, key) + ("" if group is None else f", {group}")
            off = ""
            if tuned.get("modules") == "off":
                off = (f" — modules OFF: the baseline's rules scored higher on the tuning data (modules "
                       f"{float(tuned['modules_score']):.{decimals}f})")
            lines.append(f"{where}: tuned on {tuned['split']} (score {float(tuned['score']):.{decimals}f}): "
                         f"{_knobs(tuned['params'])}{off}")
    return lines


def _knobs(params: Mapping) -> str:
    """``T=11 min_hits=1 ...`` of one point, or ``class: knobs; ...`` of per-class points."""
    def one(point: Mapping) -> str:
        return " ".join(f"{k}={v:g}" if isinstance(v, int | float) else f"{k}={v}" for k, v in point.items())

    if params and all(isinstance(v, Mapping) for v in params.values()):
        return "; ".join(f"{c}: {one(p)}" for c, p in params.items())
    return one(params)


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
