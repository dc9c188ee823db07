"""Evaluate tracking results and write metrics.json (KITTI 3D-MOT or nuScenes tracking metrics).

    python experiments/evaluate.py data=kitti data.split=val data.category=Car results_dir=RES \
        hydra.run.dir=OUT
        -> OUT/metrics.json {"0.25": {sAMOTA, AMOTA, AMOTP, MOTA, MOTP, IDS, FRAG, FP, FN, ...}, "0.5": ...,
           "0.7": ...} (AB3DMOT protocol, percentages in [0, 100])
    python experiments/evaluate.py data=nuscenes_json data.gt=GT.json results=PRED.json hydra.run.dir=OUT
        -> OUT/metrics.json {"overall": {...}, "per_class": {class: {...}}} (nuscenes-devkit names)
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import to_absolute_path
from omegaconf import DictConfig

import mmot_jax.config  # noqa: F401  (registers the Hydra schemas before composing)
from mmot_jax.errors import InputError, clean_exit, run
from mmot_jax.io import atomic_write_json


def _required_path(value: str | None, key: str) -> Path:
    if not value:
        raise InputError(f"missing {key}=PATH on the command line")
    return Path(to_absolute_path(str(value)))


def _evaluate_kitti(cfg: DictConfig) -> tuple[dict, str]:
    from mmot_jax.metrics import kitti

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


def _read_json(path: Path, what: str) -> dict:
    if not path.is_file():
        raise InputError(f"{what} {path}: file not found")
    try:
        with open(path) as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{what} {path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise InputError(f"{what} {path}: expected a JSON object at the top level")
    return data


def _evaluate_nuscenes(cfg: DictConfig) -> tuple[dict, str]:
    from mmot_jax.metrics import nuscenes  # lazy: only this branch needs it

    pred = _read_json(_required_path(cfg.results, "results"), "results")
    gt = _read_json(_required_path(cfg.data.gt, "data.gt"), "GT")
    table = nuscenes.evaluate(pred, gt)
    return table.to_json(), table.to_text()


EVALUATORS = {"kitti": _evaluate_kitti, "nuscenes_json": _evaluate_nuscenes}


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
@clean_exit
def main(cfg: DictConfig) -> None:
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
