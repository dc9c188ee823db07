"""Datasets as the tracker sees them: load a split into padded scenes, and write results back.

``load_data(data, train)`` reads the tracked split (or the training split used for estimation and
training) of the dataset that ``data`` (:mod:`mmot_jax.settings`) describes:

- :class:`~mmot_jax.settings.KittiData`: PointRCNN detections of ``split`` (or ``sequences``),
  category ``category``; training split ``train_split``.
- :class:`~mmot_jax.settings.NuscenesJsonData`: ``detections`` + ``gt`` (the project's GT JSON);
  training files ``train_detections`` + ``train_gt`` (optional).
- :class:`~mmot_jax.settings.WorldData`: a synthetic nuScenes-like world, generated and cached by
  :func:`mmot_jax.data.world.ensure_split`, then read through the nuScenes JSON path.

``write_outputs`` writes tracker outputs in the dataset's own format (KITTI ``results/<seq>.txt``,
else a nuScenes tracking submission ``results.json``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from mmot_jax import settings as st
from mmot_jax.data import kitti, nuscenes, world
from mmot_jax.errors import InputError
from mmot_jax.types import Detections, SceneGT, SceneMeta, TrackOutputs

KITTI, NUSCENES_JSON, WORLD = st.KITTI, st.NUSCENES_JSON, st.WORLD


@dataclasses.dataclass
class Dataset:
    """A loaded split: padded detections (NumPy leaves [S, T, N, ...]) and host records."""

    dets: Detections
    metas: list[SceneMeta]
    gts: list[SceneGT]
    classes: tuple[str, ...]
    name: str  # dataset kind (kitti | nuscenes_json | world)
    split: str  # human-readable split / file description
    extra: dict = dataclasses.field(default_factory=dict)  # e.g. the detection file's meta header


def _required(value: str | None, key: str) -> str:
    if not value:
        raise InputError(f"data.{key} is required (e.g. data.{key}=/path/to/file.json)")
    return str(value)


def kitti_sequences(data: st.KittiData, split: str, explicit: bool = True) -> list[str]:
    """The sequences of ``split``, or ``data.sequences`` when given and ``explicit``."""
    if explicit and data.sequences:
        return [str(s).zfill(4) if str(s).isdigit() else str(s) for s in data.sequences]
    return kitti.read_split(data.root, split)


def load_kitti(data: st.KittiData, split: str, explicit_sequences: bool = True) -> Dataset:
    """KITTI PointRCNN detections + GT of ``split`` (or ``data.sequences``) for ``data.category``."""
    seqs = kitti_sequences(data, split, explicit_sequences)
    subset = "testing" if split == "test" else "training"
    dets, metas, gts = kitti.load_sequences(data.root, seqs, data.category, subset=subset)
    classes = tuple(metas[0].classes) if metas else (data.category,)
    return Dataset(dets, metas, gts, classes, KITTI, split, {"category": data.category, "sequences": seqs})


def load_nuscenes_json(det_path: str, gt_path: str, name: str = NUSCENES_JSON) -> Dataset:
    """Detection results JSON + the project's GT JSON -> padded scenes (nuScenes class order)."""
    for path in (det_path, gt_path):
        if not Path(path).is_file():
            raise FileNotFoundError(f"file not found: {path}")
    det_results = nuscenes.load_detection_results(det_path)
    gt = nuscenes.load_gt(gt_path)
    dets, metas, gts = nuscenes.scenes_from_json(det_results, gt)
    classes = tuple(metas[0].classes) if metas else ()
    meta_header = det_results.get("meta") if isinstance(det_results, dict) else None
    extra = {"meta": meta_header, "detections": det_path}
    return Dataset(dets, metas, gts, classes, name, f"{det_path}", extra)


def load_data(data: st.DataSettings, train: bool = False) -> Dataset | None:
    """Load the tracked split (``train=False``) or the training split used for estimation / training.

    Returns:
      Dataset, or None (train only) when the dataset has no training split configured.
    """
    if isinstance(data, st.KittiData):
        if train and data.train_sequences:
            return load_kitti(dataclasses.replace(data, sequences=data.train_sequences), data.train_split)
        if train:
            return load_kitti(data, data.train_split, explicit_sequences=False)
        return load_kitti(data, data.split)
    if isinstance(data, st.NuscenesJsonData):
        if train:
            if not data.train_detections or not data.train_gt:
                return None
            return load_nuscenes_json(data.train_detections, data.train_gt)
        return load_nuscenes_json(_required(data.detections, "detections"), _required(data.gt, "gt"))
    split = data.train_split if train else data.split
    paths = world.ensure_split(data, split)
    ds = load_nuscenes_json(str(paths["detections"]), str(paths["gt"]), name=WORLD)
    ds.split = split
    return ds


def train_inputs(data: st.DataSettings) -> list[Path] | None:
    """The files (or folders) ``load_data(data, train=True)`` reads, for keying results derived from
    them (:mod:`mmot_jax.derived_cache`); None when they cannot be told (then nothing is cached)."""
    if isinstance(data, st.KittiData):
        root = kitti.default_root() if data.root is None else Path(data.root)
        return [root / "labels", root / "detections", root / "calib", root / "splits"]
    if isinstance(data, st.NuscenesJsonData):
        if not data.train_detections or not data.train_gt:
            return None
        return [Path(data.train_detections), Path(data.train_gt)]
    paths = world.ensure_split(data, data.train_split)
    return [paths["detections"], paths["gt"]]


def gt_path(data: st.DataSettings) -> Path:
    """The GT JSON of the tracked split of a nuScenes-format dataset (world: its cached split)."""
    if isinstance(data, st.WorldData):
        return Path(world.ensure_split(data, data.split)["gt"])
    if isinstance(data, st.NuscenesJsonData):
        return Path(_required(data.gt, "gt"))
    raise InputError(f"data.name={data.name!r}: expected a nuScenes-format dataset (data=<world preset> or "
                     "data=nuscenes_json)")


def write_outputs(ds: Dataset, outputs: TrackOutputs, out_dir: Path) -> dict:
    """Write results in the dataset's format: KITTI ``results/<seq>.txt``, else ``results.json``."""
    out_dir = Path(out_dir)
    if ds.name == KITTI:
        info = kitti.write_results(out_dir / "results", outputs, ds.metas, ds.extra["category"])
        return {"results": str(out_dir / "results"), **info}
    # None: the writer copies the detection file's meta header
    info = nuscenes.write_submission(out_dir / "results.json", outputs, ds.metas, ds.extra.get("meta"))
    return {"results": str(out_dir / "results.json"), **(info if isinstance(info, dict) else {})}
