"""Reference nuScenes tracking metrics computed by nuscenes-devkit's own code (run in .venv-nusc).

Usage: python nusc_tracking_reference.py CASES.json OUT.json

CASES.json: [{"name", "pred": submission dict, "gt": project GT JSON dict, "fix_interpolation": bool
(optional: swap the devkit 1.2.0 interpolation weights, issue #1141)}, ...].
OUT.json: {name: {"overall": {...}, "per_class": {...}, "seconds", "cpu_seconds": time of the case}} or
{name: {"error": "..."}}.

No dataset is needed: a minimal in-memory stand-in for the ``NuScenes`` object answers the few table
look-ups the devkit makes (sample, sample_data, ego_pose, scene, sample_annotation), and a temporary
``splits.json`` defines a custom split holding the case's scenes. Everything else is the devkit's:
``EvalBoxes.deserialize``, ``add_center_dist``, ``filter_eval_boxes``, ``create_tracks`` and
``TrackingEval.evaluate`` (which runs ``TrackingEvaluation`` per class).
"""

import json
import math
import os
import sys
import tempfile
import time

from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes
from nuscenes.eval.tracking import loaders
from nuscenes.eval.tracking.data_classes import TrackingBox
from nuscenes.eval.tracking.evaluate import TrackingEval
from nuscenes.eval.tracking.loaders import create_tracks

SPLIT = "mmot_eval"


class FakeNuScenes:
    """The NuScenes tables the tracking eval reads, built from the project's GT JSON."""

    def __init__(self, gt, dataroot):
        self.dataroot = dataroot
        self.version = "v1.0-mmot"
        self.tables = {"sample": {}, "sample_data": {}, "ego_pose": {}, "scene": {}, "sample_annotation": {}}
        for scene, frames in gt["frames"].items():
            frames = sorted(frames, key=lambda fr: int(fr["timestamp"]))
            tokens = [fr["sample_token"] for fr in frames]
            self.tables["scene"][scene] = {
                "token": scene, "name": scene,
                "first_sample_token": tokens[0], "last_sample_token": tokens[-1],
            }
            for i, fr in enumerate(frames):
                tok = fr["sample_token"]
                self.tables["sample"][tok] = {
                    "token": tok, "scene_token": scene, "timestamp": int(fr["timestamp"]),
                    "next": tokens[i + 1] if i + 1 < len(tokens) else "",
                    "prev": tokens[i - 1] if i > 0 else "",
                    "data": {"LIDAR_TOP": "sd_" + tok}, "anns": [],
                }
                self.tables["sample_data"]["sd_" + tok] = {"token": "sd_" + tok,
                                                           "ego_pose_token": "ep_" + tok}
                self.tables["ego_pose"]["ep_" + tok] = {"token": "ep_" + tok,
                                                        "translation": list(gt["ego_poses"][tok])}

    def get(self, table, token):
        return self.tables[table][token]


def gt_boxes(gt):
    boxes = EvalBoxes()
    for frames in gt["frames"].values():
        for fr in sorted(frames, key=lambda fr: int(fr["timestamp"])):
            boxes.add_boxes(fr["sample_token"], [])
    for scene_boxes in gt["scenes"].values():
        for b in scene_boxes:
            boxes.add_boxes(b["sample_token"], [TrackingBox(
                sample_token=b["sample_token"], translation=tuple(b["translation"]), size=tuple(b["size"]),
                rotation=tuple(b["rotation"]), velocity=tuple(b["velocity"]),
                num_pts=int(b.get("num_pts", -1)), tracking_id=str(b["tracking_id"]),
                tracking_name=b["tracking_name"], tracking_score=-1.0)])
    return boxes


def clean(d):
    return {k: (None if (isinstance(v, float) and not math.isfinite(v)) else v) for k, v in d.items()}


def swapped_weights(left_box, right_box, right_ratio):
    """The devkit's interpolation with the two weights swapped (the #1141 fix)."""
    return DEVKIT_INTERPOLATE(left_box, right_box, 1.0 - right_ratio)


DEVKIT_INTERPOLATE = loaders.interpolate_tracking_boxes


def evaluate_case(case, cfg, root):
    fix = case.get("fix_interpolation", False)
    loaders.interpolate_tracking_boxes = swapped_weights if fix else DEVKIT_INTERPOLATE
    gt, pred = case["gt"], case["pred"]
    os.makedirs(os.path.join(root, "v1.0-mmot"), exist_ok=True)
    with open(os.path.join(root, "v1.0-mmot", "splits.json"), "w") as f:
        json.dump({SPLIT: list(gt["frames"].keys())}, f)
    nusc = FakeNuScenes(gt, root)
    pred_boxes = EvalBoxes.deserialize(pred["results"], TrackingBox)
    for token in pred_boxes.sample_tokens:
        assert len(pred_boxes.boxes[token]) <= cfg.max_boxes_per_sample
    gtb = gt_boxes(gt)
    assert set(pred_boxes.sample_tokens) == set(gtb.sample_tokens), "Samples in split don't match"
    pred_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, pred_boxes), cfg.class_range)
    gtb = filter_eval_boxes(nusc, add_center_dist(nusc, gtb), cfg.class_range)
    ev = TrackingEval.__new__(TrackingEval)
    ev.cfg, ev.verbose, ev.output_dir, ev.render_classes = cfg, False, root, None
    ev.tracks_gt = create_tracks(gtb, nusc, SPLIT, gt=True)
    ev.tracks_pred = create_tracks(pred_boxes, nusc, SPLIT, gt=False)
    metrics, _ = ev.evaluate()
    summary = metrics.serialize()
    per_class = {c: clean({m: summary["label_metrics"][m][c] for m in summary["label_metrics"]})
                 for c in cfg.class_names}
    overall = clean({m: summary[m] for m in summary["label_metrics"]})
    return {"overall": overall, "per_class": per_class}


def main():
    with open(sys.argv[1]) as f:
        cases = json.load(f)
    cfg = config_factory("tracking_nips_2019")
    out = {}
    for case in cases:
        with tempfile.TemporaryDirectory() as root:
            try:
                start, cpu_start = time.perf_counter(), time.process_time()
                out[case["name"]] = evaluate_case(case, cfg, root)
                out[case["name"]]["seconds"] = time.perf_counter() - start
                out[case["name"]]["cpu_seconds"] = time.process_time() - cpu_start
            except (AssertionError, KeyError, ValueError) as err:
                out[case["name"]] = {"error": f"{type(err).__name__}: {err}"}
    with open(sys.argv[2], "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main()
