"""Convert a nuScenes install into the project's GT JSON (run with the nuscenes-devkit venv).

    .venv-nusc/bin/python mmot_jax/data/nuscenes_export.py --dataroot /data/sets/nuscenes \
        --version v1.0-trainval --split val --out gt_val.json

Standalone on purpose: it imports the devkit and the standard library only (no jax, no mmot_jax), so
it runs in the devkit's numpy<2 venv. Run it as a file path, not with ``-m`` (that would import the
mmot_jax package).

Output, read by ``mmot_jax.data.nuscenes.load_gt``: {"scenes": {scene_token: [box]}, "frames":
{scene_token: [{"sample_token", "timestamp", "frame_index"}]}, "ego_poses": {sample_token: [x, y, z]}}.
It follows the devkit's own tracking GT loader (``nuscenes.eval.common.loaders.load_gt`` with
``TrackingBox``): tracking_name = ``category_to_tracking_name`` (other categories skipped and counted),
tracking_id = instance_token, velocity = ``nusc.box_velocity(...)[:2]`` (NaN written as null),
num_pts = num_lidar_pts + num_radar_pts; the ego pose is that of the sample's LIDAR_TOP sample_data,
as in the devkit's ``add_center_dist``. Scenes are in the order of the devkit's split list; frames
follow the sample linked list from ``first_sample_token``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterable
from typing import Any

EGO_CHANNEL = "LIDAR_TOP"  # the devkit measures ego distance from the LIDAR_TOP ego pose
# Which devkit version each split needs (mirrors nuscenes.eval.common.loaders.load_gt).
SPLIT_VERSION_SUFFIX = {
    "train": "trainval",
    "val": "trainval",
    "train_detect": "trainval",
    "train_track": "trainval",
    "mini_train": "mini",
    "mini_val": "mini",
    "test": "test",
}


def _finite_or_none(values: Iterable[float]) -> list[float | None]:
    return [float(v) if math.isfinite(float(v)) else None for v in values]


def export_scenes(
    nusc: Any, scene_names: Iterable[str], tracking_name: Callable[[str], str | None]
) -> tuple[dict, dict]:
    """Build the GT JSON dict for the given scenes.

    Args:
      nusc: a ``nuscenes.NuScenes`` (uses ``scene``, ``get`` and ``box_velocity``).
      scene_names: scene names (e.g. "scene-0103") in output order.
      tracking_name: category name -> tracking class or None (the devkit's category_to_tracking_name).

    Returns:
      (gt_json, counts) with counts {"scenes", "frames", "boxes", "skipped_category": {name: n},
      "nan_velocity"}.
    """
    by_name = {s["name"]: s for s in nusc.scene}
    scenes, frames, ego_poses = {}, {}, {}
    counts: dict[str, Any] = {"scenes": 0, "frames": 0, "boxes": 0, "skipped_category": {}, "nan_velocity": 0}
    for name in scene_names:
        if name not in by_name:
            raise SystemExit(f"error: scene {name!r} of the split is not in this nuScenes version")
        scene = by_name[name]
        boxes, scene_frames = [], []
        token = scene["first_sample_token"]
        while token:
            sample = nusc.get("sample", token)
            index = len(scene_frames)
            stamp = int(sample["timestamp"])
            scene_frames.append({"sample_token": token, "timestamp": stamp, "frame_index": index})
            lidar = nusc.get("sample_data", sample["data"][EGO_CHANNEL])
            pose = nusc.get("ego_pose", lidar["ego_pose_token"])
            ego_poses[token] = [float(v) for v in pose["translation"]]
            for ann_token in sample["anns"]:
                ann = nusc.get("sample_annotation", ann_token)
                cls = tracking_name(ann["category_name"])
                if cls is None:
                    skipped = counts["skipped_category"]
                    skipped[ann["category_name"]] = skipped.get(ann["category_name"], 0) + 1
                    continue
                velocity = _finite_or_none(nusc.box_velocity(ann_token)[:2])
                counts["nan_velocity"] += velocity.count(None) > 0
                boxes.append({
                    "sample_token": token,
                    "timestamp": stamp,
                    "frame_index": index,
                    "translation": [float(v) for v in ann["translation"]],
                    "size": [float(v) for v in ann["size"]],
                    "rotation": [float(v) for v in ann["rotation"]],
                    "velocity": velocity,
                    "tracking_id": ann["instance_token"],
                    "tracking_name": cls,
                    "num_pts": int(ann["num_lidar_pts"] + ann["num_radar_pts"]),
                })
            token = sample["next"]
        scenes[scene["token"]] = boxes
        frames[scene["token"]] = scene_frames
        counts["scenes"] += 1
        counts["frames"] += len(scene_frames)
        counts["boxes"] += len(boxes)
    return {"scenes": scenes, "frames": frames, "ego_poses": ego_poses}, counts


def write_json_atomic(path: str, obj: Any) -> None:
    """Write JSON via a temporary file in the same folder and ``os.replace`` (never a partial file)."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".gt.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, allow_nan=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def main(argv: list[str] | None = None) -> int:
    """Command line: --dataroot, --version, --split, --out. Prints the counts as JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataroot", required=True)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--split", default="val", choices=sorted(SPLIT_VERSION_SUFFIX))
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    if not args.version.endswith(SPLIT_VERSION_SUFFIX[args.split]):
        need = SPLIT_VERSION_SUFFIX[args.split]
        parser.error(f"split {args.split!r} needs a *{need} version, got {args.version}")
    if not os.path.isdir(args.dataroot):
        parser.error(f"--dataroot {args.dataroot} is not a folder")

    from nuscenes import NuScenes
    from nuscenes.eval.tracking.utils import category_to_tracking_name
    from nuscenes.utils.splits import create_splits_scenes

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    names = create_splits_scenes()[args.split]
    gt, counts = export_scenes(nusc, names, category_to_tracking_name)
    write_json_atomic(args.out, gt)
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
