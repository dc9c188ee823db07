"""Evaluate tracking results and write metrics.json (KITTI 3D-MOT or nuScenes tracking metrics).

    python experiments/evaluate.py data=kitti data.split=val data.category=Car results_dir=RES \
        hydra.run.dir=OUT
        -> OUT/metrics.json {"0.25": {sAMOTA, AMOTA, AMOTP, MOTA, MOTP, IDS, FRAG, FP, FN, ...}, "0.5": ...,
           "0.7": ...} (AB3DMOT protocol, percentages in [0, 100])
    python experiments/evaluate.py data=kitti ... metrics=[clear3d,hota2d,hota3d]
        -> the same plus "hota2d" (TrackEval's Kitti2DBox: the leaderboard's HOTA) and "hota3d" (its
           steps on 3D IoU): {HOTA, DetA, AssA, DetRe, DetPr, AssRe, AssPr, LocA, MOTA, MOTP, IDSW, IDF1}
    python experiments/evaluate.py data=nuscenes_json data.gt=GT.json results=PRED.json hydra.run.dir=OUT
        -> OUT/metrics.json {"overall": {...}, "per_class": {class: {...}}} (nuscenes-devkit names)
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

import mmot_jax.config  # noqa: F401  (registers the Hydra schemas before composing)
from mmot_jax.console import start_command
from mmot_jax.errors import InputError, clean_exit, run
from mmot_jax.io import atomic_write_json
from mmot_jax.metrics import kitti, kitti_hota, nuscenes


def _required_path(value: str | None, key: str) -> Path:
    if not value:
        raise InputError(f"missing {key}=PATH on the command line")
    return Path(to_absolute_path(str(value)))


def _evaluate_kitti_clear3d(cfg: DictConfig) -> tuple[dict, str]:
    results_dir = _required_path(cfg.results_dir, "results_dir")
    root = to_absolute_path(str(cfg.data.root)) if cfg.data.get("root") else None
    sequences = cfg.data.get("sequences")
    seqs = [str(s) for s in sequences] if sequences else str(cfg.data.split)
    metrics = kitti.evaluate(
        results_dir,
        root=root,
        seqs=seqs,
        category=str(cfg.data.category),
        iou_thresholds=tuple(float(t) for t in cfg.iou_thresholds),
        allow_missing=bool(cfg.allow_missing),
    )
    title = f"KITTI {cfg.data.split} {cfg.data.category} ({results_dir})"
    text = kitti.format_table(metrics, title)
    missing = next(iter(metrics.values()))["missing_sequences"] if metrics else []
    if missing:
        text += f"\nmissing result files (evaluated as empty): {missing}"
    dropped = next(iter(metrics.values()))["dropped"] if metrics else {}
    if kitti.drop_message(dropped):
        text += "\n" + kitti.drop_message(dropped)
    # metrics.json holds numbers per threshold (the missing sequences are reported on stdout) and
    # the rows the protocol left out, per file.
    numeric = {
        thr: {k: v for k, v in row.items() if k not in ("missing_sequences", "dropped")}
        for thr, row in metrics.items()
    }
    return {**numeric, "dropped": dropped}, text


KITTI_METRICS = ("clear3d", "hota2d", "hota3d")


def _evaluate_kitti(cfg: DictConfig) -> tuple[dict, str]:
    """The KITTI metrics listed in ``cfg.metrics``: clear3d at the top level, HOTA protocols by name."""
    names = [str(m) for m in cfg.metrics]
    if not names or any(m not in KITTI_METRICS for m in names):
        raise InputError(f"metrics={names}: expected a non-empty list of {list(KITTI_METRICS)}")
    numeric, texts = {}, []
    if "clear3d" in names:
        numeric, text = _evaluate_kitti_clear3d(cfg)
        texts.append(text)
    hota_names = [m for m in names if m != "clear3d"]
    if hota_names:
        results_dir = _required_path(cfg.results_dir, "results_dir")
        root = to_absolute_path(str(cfg.data.root)) if cfg.data.get("root") else None
        seqs = [str(s) for s in cfg.data.sequences] if cfg.data.get("sequences") else str(cfg.data.split)
        rows, text = kitti_hota.evaluate_named(hota_names, results_dir, root, seqs, str(cfg.data.category),
                                               bool(cfg.allow_missing))
        numeric.update(rows)
        texts.append(text)
    return numeric, "\n".join(texts)


def _evaluate_nuscenes(cfg: DictConfig) -> tuple[dict, str]:
    results = _required_path(cfg.results, "results")
    table = nuscenes.evaluate_files(results, _required_path(cfg.data.gt, "data.gt"))
    return table.to_json(), table.to_text()


EVALUATORS = {"kitti": _evaluate_kitti, "nuscenes_json": _evaluate_nuscenes}


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
@clean_exit
def main(cfg: DictConfig) -> None:
    start_command(cfg)
    name = str(cfg.data.name)
    if name not in EVALUATORS:
        raise InputError(f"data={name}: no evaluator; expected one of {sorted(EVALUATORS)}")
    metrics, text = EVALUATORS[name](cfg)
    out = Path(HydraConfig.get().runtime.output_dir) / str(cfg.output)
    atomic_write_json(out, metrics)
    print(text)
    print(f"wrote {out}")


if __name__ == "__main__":
    run(main)
