"""The one-command ablation job: the paper's Table I / IV (synthetic world, nuScenes format) or
Table III (KITTI) from conf/ablation.yaml and one conf/experiment/<row>.yaml per row.

For every distinct row (a row shared by two tables runs once; KITTI: once per category):
compose the row's config -> load the tracked split and covariances (both cached in memory across rows
with the same data / covariance config) -> for a learned row, the trained modules of its
``model.mode`` from the checkpoint cache (:mod:`.ablation_cache`, training through
:func:`mmot_jax.experiments_lib.learned.run_train` on a miss) switched to the row's ``use_dc`` /
``use_ti`` -> one
compiled tracking call -> results in the dataset's own format -> metrics (nuScenes AMOTA per class,
or KITTI sAMOTA / MOTA) -> the tables, Markdown + CSV + ``tables.json``, and the figures.

A learned switch whose module had too few positive training examples (``train.min_positive_pairs``
/ ``train.min_positive_births``, :func:`mmot_jax.nn.train.data_guard`) is switched off for that row
(one warning line); the row's ``summary.json`` records ``data_guard`` (counts, thresholds, requested
and used switches) and the Markdown table marks the cell with a note saying what tracked instead.

The DC-only and TI-only rows reuse the DC+TI checkpoint with a module switched off at tracking time
(the modules are trained once per mode): G2/G4 train in stage 1 and G3 in stage 2 from the same
recorded pairs either way, so only G1's shared training signal differs from separate trainings.

The row functions use exactly the library calls of ``experiments/track.py`` (``mmot_jax.datasets``,
``mmot_jax.covariance``, ``mmot_jax.runner``) and ``experiments/evaluate.py`` (``mmot_jax.metrics``), so
a row equals running those commands with the row's groups (tests/test_ablation.py checks one row that
way).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from mmot_jax import covariance_source, datasets, runner, tracklet_filter
from mmot_jax.config import Settings, as_dict
from mmot_jax.errors import InputError
from mmot_jax.experiments_lib import ablation_cache as cache
from mmot_jax.experiments_lib import ablation_figures, learned, sweep_grid
from mmot_jax.experiments_lib import ablation_tables as tables_lib
from mmot_jax.experiments_lib import ablation_tune as tune_lib
from mmot_jax.io import atomic_write_json, atomic_write_text
from mmot_jax.metrics import kitti as kitti_metrics
from mmot_jax.metrics import nuscenes as nusc_metrics
from mmot_jax.nn import guard as guard_lib
from mmot_jax.nn import learned_tracker as lt
from mmot_jax.nn import pair_lists
from mmot_jax.nn import train as train_lib
from mmot_jax.types import tracker_config, tracker_params

# compose_row(row name, extra overrides) -> the row's settings (ablation.yaml + the row's file).
ComposeRow = Callable[[str, Sequence[str]], Settings]
log = logging.getLogger(__name__)

TABLE_TITLES = {
    "table1": "Table I: AMOTA on the {split} split (overall and per class)",
    "table4": "Table IV: ablation of distance combination (DC) and track initialisation (TI), AMOTA",
    "table3": "Table III: KITTI {split}, sAMOTA / MOTA (%) at 3D IoU {iou}",
}


@dataclasses.dataclass(frozen=True)
class RowSpec:
    """What a row's ``row`` block says (conf/ablation.yaml documents the keys)."""

    name: str
    label: str
    learned: bool
    use_dc: bool
    use_ti: bool


def row_spec(name: str, s: Settings) -> RowSpec:
    row = s.job.row
    return RowSpec(name, row.label or name, row.learned, row.use_dc, row.use_ti)


def is_kitti(s: Settings) -> bool:
    return s.data.name == datasets.KITTI


def table_layout(s: Settings) -> dict[str, list[str]]:
    """{table: [row, ...]} of the dataset: ``kitti.tables`` for KITTI, else ``tables``."""
    tables = s.job.kitti.tables if is_kitti(s) else s.job.tables
    layout = {str(t): [str(r) for r in rows] for t, rows in tables.items()}
    if not layout or not any(layout.values()):
        raise InputError("ablation: no table rows configured (tables / kitti.tables)")
    return layout


def distinct_rows(layout: dict[str, list[str]]) -> list[str]:
    """Every row once, in first-appearance order."""
    seen: list[str] = []
    for rows in layout.values():
        seen.extend(r for r in rows if r not in seen)
    return seen


def _key(*values: Any) -> str:
    return json.dumps([as_dict(v) for v in values], sort_keys=True, default=str)


class Session:
    """What rows share: loaded splits, covariances, prepared GT and restored models (in memory)."""

    def __init__(self) -> None:
        self._datasets: dict[str, datasets.Dataset] = {}
        self._covariances: dict[str, tuple[Any, dict]] = {}
        self._gt: dict[str, Any] = {}
        self._models: dict[str, Any] = {}
        self._tuned: dict[str, Any] = {}
        self._training: cache.BackgroundTraining | None = None

    def dataset(self, data: Any) -> datasets.Dataset:
        key = _key(data)
        if key not in self._datasets:
            ds = datasets.load_data(data)
            if not ds.metas:
                raise InputError(f"{ds.split}: no scenes to track")
            self._datasets[key] = ds
        return self._datasets[key]

    def covariances(self, s: Settings, classes: tuple[str, ...]) -> tuple[Any, dict]:
        key = _key(s.data, s.covariance)
        if key not in self._covariances:
            self._covariances[key] = covariance_source.resolve(s.covariance, s.data, classes)
        return self._covariances[key]

    def prepared_gt(self, gt_path: Path) -> Any:
        key = str(gt_path)
        if key not in self._gt:
            self._gt[key] = nusc_metrics.prepare_gt(nusc_metrics.read_json(gt_path, "GT"))
        return self._gt[key]

    def tuned_baseline(self, s: Settings, make: Callable[[], Any]) -> Any:
        """The tuning of the baseline's rules for the data, covariances and tracker of ``s`` (once)."""
        key = _key(s.data, s.covariance, s.tracker, s.job.tuning)
        if key not in self._tuned:
            self._tuned[key] = make()
        return self._tuned[key]

    def trained(self, s: Settings, progress: bool) -> tuple[Path, bool]:
        """The cache entry of the modules of ``s`` (:func:`.ablation_cache.ensure_trained`), from the
        background trainings when they were started (:meth:`train_in_background`)."""
        if self._training is None:
            return cache.ensure_trained(s, s.job.cache_dir, progress)
        return self._training.result(s, progress)

    def train_in_background(self, cache_dir: str, rows: Sequence[Settings]) -> None:
        self._training = cache.BackgroundTraining(cache_dir, rows)

    def model(self, checkpoint_dir: Path) -> Any:
        key = str(checkpoint_dir)
        if key not in self._models:
            self._models[key] = lt.load_for_tracking(checkpoint_dir)
        return self._models[key]


def evaluate_row(s: Settings, ds: datasets.Dataset, row_dir: Path, session: Session) -> tuple[dict, dict]:
    """Metrics of the results written in ``row_dir`` (as experiments/evaluate.py computes them).

    Returns:
      (table entry, full metrics for ``metrics.json``). nuScenes layout: {"overall": amota, class:
      amota}; KITTI: {"sAMOTA", "MOTA"} at ``kitti.iou_threshold``.
    """
    if ds.name == datasets.KITTI:
        metrics = kitti_metrics.evaluate(
            row_dir / "results", root=s.data.root, seqs=ds.extra["sequences"], category=ds.extra["category"],
        )
        at = metrics[s.job.kitti.iou_threshold]
        return {m: at[m] for m in tables_lib.KITTI_METRICS}, metrics
    pred = nusc_metrics.read_json(row_dir / "results.json", "results")
    table = nusc_metrics.evaluate(pred, session.prepared_gt(datasets.gt_path(s.data)))
    entry = {tables_lib.OVERALL: table.overall["amota"]}
    entry.update({c: table.per_class[c]["amota"] for c in ds.classes})
    # reach vs quality of each row's AMOTA (recall points reached, mean MOTAR there): what explains
    # a learned row that tracks better yet scores lower (README, "what Table IV shows")
    return entry, {**table.to_json(), "recall_points": nusc_metrics.recall_points(table)}


def row_model(s: Settings, spec: RowSpec, session: Session, progress: bool) -> tuple[Any, dict]:
    """The trained modules of a learned row (trained on a cache miss), with the row's switches less
    those the data guard turns off: (model, info for the row's summary)."""
    entry, hit = session.trained(s, progress)
    model = session.model(entry / cache.CHECKPOINTS)
    model = model.with_switches(spec.use_dc, spec.use_ti, s.model.ti_mode)
    category = getattr(s.data, "category", None)
    if s.job.ablation.tune and s.job.tuning.module_switch:
        # the held-out module switch of the tuning decides instead of the guard's count thresholds
        data_guard = {**guard_lib.checkpoint_guard(model), "replaced_by": "tuning.module_switch",
                      "warning": None}
    else:
        model, data_guard = guard_lib.apply_data_guard(model, spec.name if category is None else
                                                       f"{spec.name} {category}")
    info = {
        "checkpoint": str(entry / cache.CHECKPOINTS),
        "checkpoint_cached": hit,
        "mode": s.model.mode,
        "use_dc": bool(model.cfg.use_dc),  # what tracked: the row's switches less the guard's
        "use_ti": bool(model.cfg.use_ti),
        "ti_mode": model.cfg.ti_mode,
        "data_guard": data_guard,
    }
    return model, info


def tune(s: Settings, spec: RowSpec | None, model: Any, session: Session, progress: bool, row_dir: Path,
         params: Any, config: Any, ds: datasets.Dataset) -> tune_lib.Choice:
    """The row's knobs from its tuning data (``spec`` / ``model`` None: the baseline's rules, no modules).

    ``model`` is the row's loaded model (trained on the whole train split: what the world's tuning split
    tracks with); KITTI's folds fit their own from ``spec``."""
    def fitted_model(data: Any) -> Any:
        if spec is None:
            return None
        return row_model(s.replace(data=data), spec, session, progress)[0]

    if ds.name == datasets.KITTI:
        def setup(fold_data: Any) -> tuple:
            fold_ds = datasets.load_data(fold_data)
            fold_cov, _ = covariance_source.resolve(s.covariance, fold_data, fold_ds.classes)
            # the modules too are fitted on the other folds only
            fold_inputs = learned.tracker_inputs(fitted_model(fold_data), fold_data, fold_ds, config,
                                                 pair_request(s))
            return tracker_params(fold_cov, s.tracker), config, fold_inputs, fold_ds

        scratch = row_dir / ("tuning" if spec is not None else "tuning_baseline")
        return tune_lib.tune_kitti(s, setup, s.run, s.job.kitti.iou_threshold, scratch)
    return tune_lib.tune_world(s, params, config, lambda d, split_ds: learned.tracker_inputs(
        model, d, split_ds, config, pair_request(s)), s.run, ds.classes)


def pair_request(s: Settings) -> learned.PairRequest:
    """The learned rows' pair list, sized for every tuning point the row may track at (the tuning
    grid's largest max_age and lowest score floor)."""
    if not s.job.ablation.tune:
        return learned.pair_request(s)
    grid = tune_lib.row_grid(s, kitti=is_kitti(s))
    return learned.pair_request(s, **sweep_grid.capacity_extremes(grid, s.tracker))


def track_row(
    s: Settings, spec: RowSpec, session: Session, progress: bool, row_dir: Path
) -> tuple[datasets.Dataset, Any, dict]:
    """Track the row's split with its tracker (and trained modules), at its tuned knobs when
    ``ablation.tune``: (dataset, TrackOutputs, info)."""
    ds = session.dataset(s.data)
    cov, cov_info = session.covariances(s, ds.classes)
    config = tracker_config(s.tracker, len(ds.classes), ds.dets, cov=cov)
    params = tracker_params(cov, s.tracker)
    info: dict = {"covariance": cov_info.get("source"), "tracker": as_dict(s.tracker)}
    model = None
    if spec.learned:
        model, model_info = row_model(s, spec, session, progress)
        info.update(model_info)
    inputs = learned.tracker_inputs(model, s.data, ds, config, pair_request(s))
    if not s.job.ablation.tune:
        outputs, timing = runner.track(params, ds.dets, config, inputs, s.run)
    else:
        # the baseline's rules on this data, covariance and tracker are tuned once (shared by the
        # baseline row and the learned rows' module switch)
        base_choice = session.tuned_baseline(
            s, lambda: tune(s, None, None, session, progress, row_dir, params, config, ds))
        choice = base_choice
        if model is not None:
            choice = tune(s, spec, model, session, progress, row_dir, params, config, ds)
        if model is not None and s.job.tuning.module_switch:
            # the held-out form of the data guard: the modules only where they beat the baseline's rules
            if base_choice.score > choice.score:
                choice = dataclasses.replace(base_choice, record={
                    **base_choice.record, "modules": "off", "modules_score": choice.score})
                inputs = runner.baseline_inputs(config)
                info.update(use_dc=False, use_ti=False)
        outputs, timing = tune_lib.track_choice(choice, params, ds.dets, config, inputs, s.run)
        outputs, info["tracklets_filtered"] = tracklet_filter.filter_tracklets(
            outputs, choice.tracklet_min_score)
        info["tuned"] = choice.record
    info.update(timing)
    info["overflow"] = int(np.asarray(outputs.overflow).sum())
    info["pair_overflow"] = pair_lists.overflow_total(outputs)  # None: no pair list (baseline, dense)
    if info["pair_overflow"]:
        log.warning("row %s: %d candidate pairs did not fit model.pair_budget (summary.json 'pair_overflow')",
                    spec.name, info["pair_overflow"])
    info["tracker_capacity"] = config.capacity
    return ds, outputs, info


MAX_CAPACITY = 4096  # track slots: past this an overflow is reported, not grown


def _overflow(info: dict) -> int:
    """Tracks that did not fit, on the reported split and (when tuned) on the tuning data."""
    return int(info["overflow"]) + int(info.get("tuned", {}).get("overflow", 0))


def track_row_without_overflow(
    s: Settings, spec: RowSpec, session: Session, progress: bool, row_dir: Path
) -> tuple[datasets.Dataset, Any, dict]:
    """:func:`track_row`, again at twice ``tracker.capacity`` while any new track did not fit.

    A track that does not fit is a lost detection stream: a row whose tuned knobs keep many tentative
    tracks alive (min_hits = 1, a long max_age, no score floor) would otherwise be scored with part
    of its output dropped, which is not the row's own result. The capacity used (and the ones
    outgrown) go into the row's summary; past :data:`MAX_CAPACITY` the overflow is reported.
    """
    grown: list[int] = []
    while True:
        ds, outputs, info = track_row(s, spec, session, progress, row_dir)
        used = info.pop("tracker_capacity")  # tracker.capacity, or the size from the data when null
        if _overflow(info) == 0 or used * 2 > MAX_CAPACITY:
            break
        grown.append(used)
        log.warning("row %s: %d new tracks did not fit tracker.capacity=%d: tracking it again at %d",
                    spec.name, _overflow(info), used, 2 * used)
        s = s.replace(tracker=dataclasses.replace(s.tracker, capacity=2 * used))
    info["capacity"] = {"used": used, "outgrown": grown}
    if _overflow(info):
        log.warning("row %s: %d new tracks did not fit even tracker.capacity=%d (summary.json 'overflow')",
                    spec.name, _overflow(info), used)
    return ds, outputs, info


@dataclasses.dataclass
class RowResult:
    spec: RowSpec
    category: str | None
    entry: dict
    info: dict
    dataset: datasets.Dataset
    outputs: Any


def run_row(s: Settings, spec: RowSpec, session: Session, row_dir: Path, progress: bool) -> RowResult:
    """One row: track, write results, evaluate; writes summary.json, metrics.json, config.yaml."""
    t0 = time.perf_counter()
    if spec.learned and s.tracker.distance != "mahalanobis":
        raise InputError(f"row {spec.name}: the learned rows track with tracker=mahalanobis")
    ds, outputs, info = track_row_without_overflow(s, spec, session, progress, row_dir)
    info["written"] = datasets.write_outputs(ds, outputs, row_dir)
    entry, metrics = evaluate_row(s, ds, row_dir, session)
    if "tuned" in info:
        keep = ("split", "params", "score", "modules", "modules_score")
        entry["tuned"] = {k: info["tuned"][k] for k in keep if k in info["tuned"]}
    info["seconds"] = time.perf_counter() - t0
    category = ds.extra.get("category")
    atomic_write_json(row_dir / "metrics.json", metrics)
    atomic_write_json(row_dir / "summary.json", {"row": spec.name, "label": spec.label, "category": category,
                                                 "entry": entry, **info})
    atomic_write_text(row_dir / "config.yaml", settings_yaml(s))
    return RowResult(spec, category, entry, info, ds, outputs)


def with_seed(s: Settings, k: int) -> Settings:
    """The settings of a learned row's k-th training seed (``train.seed + k``)."""
    return s.replace(train=dataclasses.replace(s.train, seed=s.train.seed + k))


def run_seeds(s: Settings, spec: RowSpec, session: Session, row_dir: Path, progress: bool,
              seeds: int) -> RowResult:
    """A row once, or a learned row once per training seed (``train.seed``, ``train.seed + 1``, ...,
    each under ``row_dir/seed<k>``): the entry is then the mean over seeds with ``"std"`` and
    ``"seeds"`` (:func:`.ablation_tables.mean_std`); every seed is tuned on its own."""
    if not spec.learned or seeds == 1:
        return run_row(s, spec, session, row_dir, progress)
    runs = [run_row(with_seed(s, k), spec, session, row_dir / f"seed{k}", progress) for k in range(seeds)]
    entry = tables_lib.mean_std([{k: v for k, v in r.entry.items() if k != "tuned"} for r in runs])
    if "tuned" in runs[0].entry:
        entry["tuned"] = {**runs[0].entry["tuned"], "seeds": [r.entry["tuned"] for r in runs]}
        entry["tuned"]["score"] = float(np.mean([r.entry["tuned"]["score"] for r in runs]))
    info = {**runs[0].info, "seeds": [r.info for r in runs]}
    return RowResult(spec, runs[0].category, entry, info, runs[0].dataset, runs[0].outputs)


def settings_yaml(s: Settings) -> str:
    """The settings a run used, as YAML (every group, resolved)."""
    return yaml.safe_dump(as_dict(s), sort_keys=False, default_flow_style=None, width=110)


def guard_notes(results: dict[tuple[str, str | None], RowResult]) -> dict[str, dict[str | None, str]]:
    """{row: {category (None: the whole row): note}} for the rows whose switches the data guard cut.

    The note says what tracked instead, so a table never shows a guarded cell as the learned model's.
    """
    notes: dict[str, dict[str | None, str]] = {}
    for (name, category), r in results.items():
        data_guard = r.info.get("data_guard")
        if not data_guard or not data_guard.get("warning"):
            continue
        req, used = data_guard["requested"], data_guard["used"]
        reasons = "; ".join(train_lib.guard_reasons(data_guard, req["use_dc"], req["use_ti"]))
        if used["use_dc"] or used["use_ti"]:
            ran = "DC only, baseline births" if used["use_dc"] else "TI only, Mahalanobis cost"
        else:
            ran = "the baseline tracker's rules"
        where = r.spec.label if category is None else f"{r.spec.label}, {category}"
        notes.setdefault(name, {})[category] = f"{where}: {reasons}; tracked with {ran}."
    return notes


def _title(table: str, s: Settings) -> str:
    template = TABLE_TITLES.get(table, table)
    return template.format(split=getattr(s.data, "split", ""), iou=s.job.kitti.iou_threshold)


def category_overrides(job: Any, row: str, category: str) -> list[str]:
    """``kitti.category_overrides[row][category]``: the Hydra overrides of one KITTI (row, category) cell."""
    return list(job.kitti.category_overrides.get(row, {}).get(category, []))


def run_ablation(s: Settings, compose_row: ComposeRow, out_dir: str | Path) -> dict:
    """The ablation job (see the module docstring).

    Args:
      s: settings of conf/ablation.yaml (job: AblationJob).
      compose_row: one row's settings (ablation.yaml + the command line's overrides +
        ``+experiment=<row>`` + the extra overrides given, e.g. ``data.category=Car``).
      out_dir: the run directory.
    Returns:
      {"tables": tables.json's content, "markdown": {table: text}, "summary": ablation_summary.json}.
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    job = s.job
    kitti = is_kitti(s)
    layout = table_layout(s)
    rows = distinct_rows(layout)
    units = [(r, c) for r in rows for c in job.kitti.categories] if kitti else [(r, None) for r in rows]
    # every row composed up front: the run follows the config files as they were when it started
    row_cfgs = {(n, c): compose_row(n, [] if c is None
                                    else [f"data.category={c}", *category_overrides(job, n, c)])
                for n, c in units}
    session = Session()
    # every (learned row, seed) model trains on a background thread while the rows before it track
    seeded = [with_seed(row_cfgs[u], k) for u in units if row_spec(u[0], row_cfgs[u]).learned
              for k in range(job.ablation.seeds)]
    session.train_in_background(job.cache_dir, seeded)
    results: dict[tuple[str, str | None], RowResult] = {}
    bar = tqdm(units, desc="ablation rows", disable=not job.progress, unit="row")
    for name, category in bar:
        bar.set_postfix_str(name if category is None else f"{name} {category}")
        row_cfg = row_cfgs[(name, category)]
        spec = row_spec(name, row_cfg)
        row_dir = out_dir / s.output.rows / (name if category is None else f"{name}/{category}")
        result = run_seeds(row_cfg, spec, session, row_dir, job.progress, job.ablation.seeds)
        if name not in (job.figures.bev.baseline_row, job.figures.bev.ours_row):
            result.outputs = None  # only the BEV figure's rows need their tracks after evaluation
        results[(name, category)] = result
    bar.close()

    labels = {r.spec.name: r.spec.label for r in results.values()}
    tables: dict[str, dict] = {}
    for table, table_rows in layout.items():
        if kitti:
            tables[table] = {
                r: tables_lib.kitti_row({c: results[(r, c)].entry for c in job.kitti.categories})
                for r in table_rows
            }
        else:
            tables[table] = {r: results[(r, None)].entry for r in table_rows}
    notes = guard_notes(results)
    markdown = {}
    decimals = job.format.kitti_decimals if kitti else job.format.amota_decimals
    column = "sAMOTA" if kitti else tables_lib.OVERALL
    for table, content in tables.items():
        table_notes = {r: notes[r] for r in content if r in notes}
        extra = [*tables_lib.ordering_notes(content, labels, job.ablation.baseline, column, decimals),
                 *tables_lib.tuned_notes(content, labels, decimals)]
        markdown[table] = tables_lib.to_markdown(
            content, labels, _title(table, s), decimals, kitti, notes=table_notes, extra=extra
        )
        atomic_write_text(out_dir / f"{table}.md", markdown[table])
        atomic_write_text(out_dir / f"{table}.csv", tables_lib.to_csv(content, labels, kitti))
    atomic_write_json(out_dir / s.output.tables, tables)
    atomic_write_text(out_dir / s.output.config, settings_yaml(s))

    figures: list[str] = []
    if job.figures.enabled:
        figures = ablation_figures.make_figures(s, tables, labels, results, out_dir / job.figures.dir)
    summary = {
        "dataset": s.data.name,
        "preset": getattr(s.data, "preset", None),
        "tables": layout,
        "labels": labels,
        "rows": {
            (n if c is None else f"{n}/{c}"): {k: v for k, v in r.info.items() if k != "tracker"}
            for (n, c), r in results.items()
        },
        "figures": figures,
        # {row: {category or "all": note}}: cells whose learned switches the data guard turned off
        "notes": {r: {str(c or "all"): t for c, t in v.items()} for r, v in notes.items()},
        "total_s": time.perf_counter() - t_start,
        "device": runner.device_name(),
    }
    atomic_write_json(out_dir / s.output.summary, summary)
    return {"tables": tables, "markdown": markdown, "summary": summary}
