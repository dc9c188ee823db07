"""KITTI tracking HOTA, CLEAR MOT and IDF1: the leaderboard's 2D protocol, and a 3D variant.

``evaluate_2d`` is TrackEval's ``Kitti2DBox`` (trackeval/datasets/kitti_2d_box.py), the protocol of
the KITTI tracking leaderboard since 2021: image-plane boxes (columns 6-9 of label and result files),
IoU similarity, classes car and pedestrian.  Per sequence and frame, in TrackEval's order:

1. GT rows of the class and of its distractor class (van for car, person = sitting person for
   pedestrian) and tracker rows of the class; rows with a negative track id are dropped (GT DontCare
   rows are the ignore regions).  Types are matched exactly, lower case (TrackEval's class-id table).
2. Hungarian on the IoU (pairs below 0.5 - eps excluded); tracker boxes matched to a distractor, to
   a GT with occlusion > 2 or to a GT with truncation > 0 are removed.
3. Unmatched tracker boxes of height (y2 - y1) <= 25 px, or more than 50 % (intersection over the
   box's own area) inside one DontCare region of the frame, are removed.
4. Distractor, occluded and truncated GT boxes are removed.
Ids are then renumbered and ``mmot_jax.metrics.hota`` computes HOTA / CLEAR / Identity.  (TrackEval's
class filter when reading is a no-op, so a type missing from its table fails to load: here that
is an ``InputError``.)  The number of frames of a sequence is the last field of its seqmap line,
``<seq> empty 000000 <N>``; a row at a frame outside 0..N-1 is an error, as in TrackEval.

``evaluate_3d`` is a **3D variant, not a leaderboard figure**: the same steps and metrics on 3D IoU
(``mmot_jax.geometry``) with the project's AB3DMOT class filter (``mmot_jax.metrics.kitti``: Car
loads Car and Van, Van the distractor; Pedestrian loads Pedestrian only, the sitting class is not
loaded; Cyclist), the 2D boxes still deciding the height and DontCare tests, tracker rows typed as
the distractor removed when unmatched (as AB3DMOT ignores them), and one threshold (default 0.25,
AB3DMOT's) for the step-2 matching and for CLEAR / Identity.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mmot_jax.errors import InputError
from mmot_jax.metrics import hota as hota_lib
from mmot_jax.metrics import kitti
from mmot_jax.metrics.assignment import max_weight_matching
from mmot_jax.metrics.kitti_rows import (
    CLASS_IDS,
    CLASSES_2D,
    DONTCARE_ID,
    EMPTY_ROWS,
    RESULT_COLUMNS,
    KittiRows,
    is_class,
    num_frames,
    read_labels,
    read_rows,
)

MAX_OCCLUSION = 2
MAX_TRUNCATION = 0
MIN_HEIGHT_PX = 25.0
PREPROCESS_IOU = 0.5  # Kitti2DBox's step-2 matching threshold
MAX_IGNORE_FRACTION = 0.5  # share of a tracker box inside a DontCare region beyond which it is removed
THRESHOLD_3D = 0.25  # the 3D variant's matching / CLEAR / Identity threshold (AB3DMOT's primary IoU)
EPS = hota_lib.EPS
_SEQ_ID_SPAN = 1 << 32  # global track id = sequence index * span + track id


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of box pairs [P, 4] x [P, 4] (x1 y1 x2 y2) with TrackEval's operations and eps guards -> [P]."""
    lo, hi = np.maximum(a, b), np.minimum(a, b)
    inter = np.maximum(hi[:, 2] - lo[:, 0], 0) * np.maximum(hi[:, 3] - lo[:, 1], 0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a + area_b - inter
    inter = np.where((area_a <= EPS) | (area_b <= EPS) | (union <= EPS), 0.0, inter)
    return inter / np.where(union <= EPS, 1.0, union)


def box_ioa(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection over the area of ``a`` of box pairs [P, 4] (0 where that area is <= eps) -> [P]."""
    lo, hi = np.maximum(a, b), np.minimum(a, b)
    inter = np.maximum(hi[:, 2] - lo[:, 0], 0) * np.maximum(hi[:, 3] - lo[:, 1], 0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    return np.where(area_a > EPS, inter / np.where(area_a > EPS, area_a, 1.0), 0.0)


@dataclasses.dataclass(frozen=True)
class ProtocolInputs:
    """One class over all sequences before preprocessing (frame keys global: sequence offset + frame).

    GT [G]: gt_frame, gt_seq_id (track id unique over sequences), gt_distractor (bool: distractor
    class, occluded or truncated).  Tracker [K]: trk_frame, trk_seq_id, trk_box2d [K, 4] (the
    height and DontCare tests), trk_removable (bool: removed when unmatched whatever its box, e.g.
    typed as the distractor).  DontCare [D]: dc_frame, dc_box2d [D, 4].  Pairs [P] of the same frame
    with similarity > 0: pair_gt, pair_trk, pair_sim.  seq_bounds [S + 1] frame-key bounds of the
    sequences; where [S]: file names for messages.
    """

    gt_frame: np.ndarray
    gt_seq_id: np.ndarray
    gt_distractor: np.ndarray
    trk_frame: np.ndarray
    trk_seq_id: np.ndarray
    trk_box2d: np.ndarray
    trk_removable: np.ndarray
    dc_frame: np.ndarray
    dc_box2d: np.ndarray
    pair_gt: np.ndarray
    pair_trk: np.ndarray
    pair_sim: np.ndarray
    seq_bounds: np.ndarray
    where: tuple[str, ...]


def _dense_ids(frame: np.ndarray, seq_id: np.ndarray, inputs: ProtocolInputs,
               what: str) -> tuple[np.ndarray, int]:
    """Renumber ids 0..n-1; InputError if an id occurs twice in one frame (TrackEval's check)."""
    ids, dense = np.unique(seq_id, return_inverse=True)
    key = frame * max(ids.size, 1) + dense
    uniq, counts = np.unique(key, return_counts=True)
    if np.any(counts > 1):
        dup = uniq[np.argmax(counts > 1)]
        f = int(dup // max(ids.size, 1))
        seq = int(np.searchsorted(inputs.seq_bounds, f, side="right") - 1)
        raise InputError(f"{inputs.where[seq]}: {what} id {int(ids[dup % max(ids.size, 1)]) % _SEQ_ID_SPAN} "
                         f"occurs more than once in frame {f - int(inputs.seq_bounds[seq])}")
    return dense, int(ids.size)


def preprocess(inputs: ProtocolInputs, match_threshold: float) -> hota_lib.MatchInputs:
    """Kitti2DBox's steps 2-4: the detections the metrics see.

    Args:
      inputs: one class over all sequences (``ProtocolInputs``).
      match_threshold: similarity of the step-2 matching (0.5 for the 2D protocol).
    Returns:
      ``hota.MatchInputs`` of the kept GT and tracker detections, ids renumbered.
    """
    num_gt, num_trk = inputs.gt_frame.size, inputs.trk_frame.size
    edges = np.flatnonzero(inputs.pair_sim >= match_threshold - EPS)
    pg, pt = inputs.pair_gt[edges], inputs.pair_trk[edges]
    matched = max_weight_matching(pg, pt, inputs.pair_sim[edges], num_gt, num_trk)
    is_matched = np.zeros(num_trk, bool)
    is_matched[pt[matched]] = True
    removed = np.zeros(num_trk, bool)
    removed[pt[matched][inputs.gt_distractor[pg[matched]]]] = True
    in_dontcare = np.zeros(num_trk, bool)
    it, idc = kitti.frame_pairs(inputs.trk_frame, inputs.dc_frame)
    ioa = box_ioa(inputs.trk_box2d[it], inputs.dc_box2d[idc])
    in_dontcare[it[ioa > MAX_IGNORE_FRACTION + EPS]] = True
    height = inputs.trk_box2d[:, 3] - inputs.trk_box2d[:, 1]
    removed |= ~is_matched & ((height <= MIN_HEIGHT_PX + EPS) | in_dontcare | inputs.trk_removable)
    gt_keep = ~inputs.gt_distractor
    trk_keep = ~removed
    gt_new = np.cumsum(gt_keep) - 1
    trk_new = np.cumsum(trk_keep) - 1
    pair_keep = gt_keep[inputs.pair_gt] & trk_keep[inputs.pair_trk]
    gt_frame, trk_frame = inputs.gt_frame[gt_keep], inputs.trk_frame[trk_keep]
    gt_id, num_gt_ids = _dense_ids(gt_frame, inputs.gt_seq_id[gt_keep], inputs, "ground-truth")
    trk_id, num_trk_ids = _dense_ids(trk_frame, inputs.trk_seq_id[trk_keep], inputs, "tracker")
    return hota_lib.MatchInputs(
        gt_frame=gt_frame, gt_id=gt_id, trk_frame=trk_frame, trk_id=trk_id,
        pair_gt=gt_new[inputs.pair_gt[pair_keep]], pair_trk=trk_new[inputs.pair_trk[pair_keep]],
        pair_sim=inputs.pair_sim[pair_keep], num_gt_ids=num_gt_ids, num_trk_ids=num_trk_ids,
        seq_bounds=inputs.seq_bounds,
    )


def _check_frames(frame: np.ndarray, frames: int, where: str, line: np.ndarray | None = None) -> None:
    bad = frame >= frames
    if np.any(bad):
        i = int(np.argmax(bad))
        at = f"line {line[i]}: " if line is not None else ""
        raise InputError(f"{where}: {at}frame {frame[i]} outside the sequence's {frames} frames "
                         f"(0..{frames - 1})")


def _cat(parts: list[np.ndarray], shape: tuple[int, ...] = (), dtype=np.float64) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros((0, *shape), dtype)


def _flatten_2d(labels: list[KittiRows], tracks: list[KittiRows], frames: list[int], where: list[str],
                category: str) -> ProtocolInputs:
    cls_name, distractor_name = CLASSES_2D[category]
    cls_id, distractor_id = CLASS_IDS[cls_name], CLASS_IDS[distractor_name]
    bounds = np.concatenate([[0], np.cumsum(frames)]).astype(np.int64)
    gt, trk, dc = [], [], []
    for s, (lab, res) in enumerate(zip(labels, tracks, strict=True)):
        off, span = bounds[s], s * _SEQ_ID_SPAN
        is_dc = lab.class_id == DONTCARE_ID
        g = lab.take(~is_dc & (lab.track_id >= 0) & is_class(lab.class_id, (cls_id, distractor_id)))
        d = lab.take(is_dc & (lab.frame < frames[s]))
        t = res.take((res.track_id >= 0) & (res.class_id == cls_id))
        _check_frames(g.frame, frames[s], f"{where[s]} (labels)")
        _check_frames(t.frame, frames[s], where[s], t.line)
        distractor = (g.class_id != cls_id) | (g.occlusion > MAX_OCCLUSION) | (g.truncation > MAX_TRUNCATION)
        gt.append((g.frame + off, g.track_id + span, distractor, g.box2d))
        trk.append((t.frame + off, t.track_id + span, t.box2d))
        dc.append((d.frame + off, d.box2d))
    gt_frame, gt_seq_id, gt_distractor, gt_box = (_cat([p[i] for p in gt], sh) for i, sh in
                                                  enumerate(((), (), (), (4,))))
    trk_frame, trk_seq_id, trk_box = (_cat([p[i] for p in trk], sh) for i, sh in enumerate(((), (), (4,))))
    ig, it = kitti.frame_pairs(gt_frame.astype(np.int64), trk_frame.astype(np.int64))
    sim = box_iou(gt_box[ig], trk_box[it])
    positive = sim > 0
    return ProtocolInputs(
        gt_frame=gt_frame.astype(np.int64), gt_seq_id=gt_seq_id.astype(np.int64),
        gt_distractor=gt_distractor.astype(bool), trk_frame=trk_frame.astype(np.int64),
        trk_seq_id=trk_seq_id.astype(np.int64), trk_box2d=trk_box,
        trk_removable=np.zeros(trk_frame.size, bool),
        dc_frame=_cat([p[0] for p in dc]).astype(np.int64), dc_box2d=_cat([p[1] for p in dc], (4,)),
        pair_gt=ig[positive], pair_trk=it[positive], pair_sim=sim[positive], seq_bounds=bounds,
        where=tuple(where),
    )


def _load_results(results_dir: str | os.PathLike, seqs: list[str], allow_missing: bool,
                  read) -> tuple[list, list]:
    base = Path(results_dir)
    if not base.is_dir():
        raise InputError(f"{base}: results folder not found")
    out, missing = [], []
    for seq in seqs:
        path = base / f"{seq}.txt"
        if path.is_file():
            out.append(read(path))
        elif allow_missing:
            missing.append(seq)
            out.append(None)
        else:
            raise InputError(f"{path}: result file of sequence {seq} not found")
    if missing:
        warnings.warn(f"KITTI results: no result file for sequences {missing}; evaluated as empty",
                      stacklevel=3)
    return out, missing




def match_inputs_2d(results_dir: str | os.PathLike, root: str | os.PathLike | None = None,
                    seqs: Sequence[str] | str | None = None, category: str = "Car",
                    allow_missing: bool = True) -> tuple[hota_lib.MatchInputs, list[str]]:
    """The detections the metrics see under the 2D protocol, and the sequences without a result file.

    Args as ``evaluate_2d``.
    """
    if category not in CLASSES_2D:
        raise InputError(f"KITTI 2D protocol: category {category!r}; TrackEval's Kitti2DBox evaluates "
                         f"{sorted(CLASSES_2D)}")
    base, seq_list = kitti.resolve_sequences(root, seqs)
    labels = [read_labels(base, s, category) for s in seq_list]
    frames = [num_frames(base, s) for s in seq_list]
    cls_id = (CLASS_IDS[CLASSES_2D[category][0]],)
    tracks, missing = _load_results(results_dir, seq_list, allow_missing,
                                    lambda p: read_rows(p, RESULT_COLUMNS, cls_id))
    tracks = [EMPTY_ROWS if t is None else t for t in tracks]
    where = [str(Path(results_dir) / f"{s}.txt") for s in seq_list]
    return preprocess(_flatten_2d(labels, tracks, frames, where, category), PREPROCESS_IOU), missing


def evaluate_2d(results_dir: str | os.PathLike, root: str | os.PathLike | None = None,
                seqs: Sequence[str] | str | None = None, category: str = "Car",
                allow_missing: bool = True) -> dict:
    """HOTA / CLEAR / Identity of KITTI results with TrackEval's Kitti2DBox protocol.

    Args:
      results_dir: folder of ``<seq>.txt`` result files (KITTI tracking format, 17 or 18 columns).
      root: KITTI data folder (labels/, splits/); None = ``mmot_jax.data.kitti.default_root()``.
      seqs: sequence ids, or a split name ("val", "train", "training"); None = "val".
      category: "Car" or "Pedestrian".
      allow_missing: a missing result file is an empty sequence (listed) instead of an InputError.
    Returns:
      {"HOTA": {...}, "CLEAR": {...}, "Identity": {...}} (``hota.evaluate``, fractions and
      per-alpha arrays) plus "summary" (``hota.summary``, percent) and "missing_sequences".
    """
    data, missing = match_inputs_2d(results_dir, root, seqs, category, allow_missing)
    return _report(hota_lib.evaluate(data, hota_lib.CLEAR_THRESHOLD), missing)


def _report(metrics: dict, missing: list[str]) -> dict:
    return {**metrics, "summary": hota_lib.summary(metrics), "missing_sequences": list(missing)}


def _flatten_3d(labels: list[kitti.SeqLabels], tracks: list[kitti.SeqTracks], frames: list[int],
                where: list[str]) -> ProtocolInputs:
    bounds = np.concatenate([[0], np.cumsum(frames)]).astype(np.int64)
    parts = []
    for s, (lab, trk) in enumerate(zip(labels, tracks, strict=True)):
        _check_frames(lab.frame, frames[s], f"{where[s]} (labels)")
        _check_frames(trk.frame, frames[s], where[s])
        distractor = lab.neighbour | (lab.occluded > MAX_OCCLUSION) | (lab.truncated > MAX_TRUNCATION)
        dc = lab.dc_frame < frames[s]
        parts.append(dict(
            gt_frame=lab.frame + bounds[s], gt_seq_id=lab.track_id + s * _SEQ_ID_SPAN,
            gt_distractor=distractor,
            gt_box=kitti.camera_to_tracking_boxes(lab.hwl, lab.xyz, lab.rot_y),
            trk_frame=trk.frame + bounds[s], trk_seq_id=trk.track_id + s * _SEQ_ID_SPAN,
            trk_box2d=trk.box2d, trk_removable=trk.neighbour,
            trk_box=kitti.camera_to_tracking_boxes(trk.hwl, trk.xyz, trk.rot_y),
            dc_frame=lab.dc_frame[dc] + bounds[s], dc_box2d=lab.dc_box2d[dc],
        ))
    shapes = {"gt_box": (7,), "trk_box": (7,), "trk_box2d": (4,), "dc_box2d": (4,)}
    cat = {k: _cat([p[k] for p in parts], shapes.get(k, ())) for k in (parts[0] if parts else shapes)}
    for key in ("gt_frame", "gt_seq_id", "trk_frame", "trk_seq_id", "dc_frame"):
        cat[key] = cat.get(key, np.zeros(0)).astype(np.int64)
    for key in ("gt_distractor", "trk_removable"):
        cat[key] = cat.get(key, np.zeros(0)).astype(bool)
    ig, it = kitti.frame_pairs(cat["gt_frame"], cat["trk_frame"])
    near = kitti.may_overlap(cat["gt_box"][ig], cat["trk_box"][it])
    ig, it = ig[near], it[near]
    sim = kitti.pair_iou_3d(cat["gt_box"][ig], cat["trk_box"][it])
    positive = sim > 0
    return ProtocolInputs(
        gt_frame=cat["gt_frame"], gt_seq_id=cat["gt_seq_id"], gt_distractor=cat["gt_distractor"],
        trk_frame=cat["trk_frame"], trk_seq_id=cat["trk_seq_id"], trk_box2d=cat["trk_box2d"],
        trk_removable=cat["trk_removable"], dc_frame=cat["dc_frame"], dc_box2d=cat["dc_box2d"],
        pair_gt=ig[positive], pair_trk=it[positive], pair_sim=sim[positive], seq_bounds=bounds,
        where=tuple(where),
    )


def match_inputs_3d(results_dir: str | os.PathLike, root: str | os.PathLike | None = None,
                    seqs: Sequence[str] | str | None = None, category: str = "Car",
                    allow_missing: bool = True,
                    threshold: float = THRESHOLD_3D) -> tuple[hota_lib.MatchInputs, list[str]]:
    """The detections the metrics see under the 3D variant, and the sequences without a result file."""
    base, seq_list = kitti.resolve_sequences(root, seqs)
    labels = [kitti.load_labels(base, s, category) for s in seq_list]
    frames = [num_frames(base, s) for s in seq_list]
    tracks, missing = _load_results(results_dir, seq_list, allow_missing,
                                    lambda p: kitti.load_result_file(p, category))
    tracks = [kitti.SeqTracks.empty() if t is None else t for t in tracks]
    where = [str(Path(results_dir) / f"{s}.txt") for s in seq_list]
    return preprocess(_flatten_3d(labels, tracks, frames, where), threshold), missing


def evaluate_3d(results_dir: str | os.PathLike, root: str | os.PathLike | None = None,
                seqs: Sequence[str] | str | None = None, category: str = "Car",
                allow_missing: bool = True, threshold: float = THRESHOLD_3D) -> dict:
    """The 3D variant (not the leaderboard's figure): Kitti2DBox's steps on 3D IoU, AB3DMOT's classes.

    Args and Returns as ``evaluate_2d`` (category also "Cyclist"); threshold: 3D IoU of the step-2
    matching and of CLEAR / Identity.
    """
    data, missing = match_inputs_3d(results_dir, root, seqs, category, allow_missing, threshold)
    return _report(hota_lib.evaluate(data, threshold), missing)


PROTOCOLS = {"hota2d": evaluate_2d, "hota3d": evaluate_3d}
PROTOCOL_LABELS = {"hota2d": "2D boxes, TrackEval Kitti2DBox",
                   "hota3d": "3D IoU variant, not the leaderboard's"}


def format_summary(summary: dict, title: str) -> str:
    """One table row of ``hota.summary`` output under a title."""
    keys = hota_lib.SUMMARY_KEYS
    header = " ".join(f"{k:>7}" for k in keys)
    cells = " ".join(f"{summary[k]:7d}" if isinstance(summary[k], int) else f"{summary[k]:7.2f}"
                     for k in keys)
    return f"{title}\n{header}\n{cells}"


def evaluate_named(names: Sequence[str], results_dir: str | os.PathLike, root: str | os.PathLike | None,
                   seqs: Sequence[str] | str | None, category: str,
                   allow_missing: bool = True) -> tuple[dict[str, dict], str]:
    """The leaderboard figures of the protocols in ``names`` ("hota2d", "hota3d") and a printable table.

    Returns:
      ({name: ``hota.summary`` dict (percent; IDSW a count)}, text).
    """
    unknown = [n for n in names if n not in PROTOCOLS]
    if unknown:
        raise InputError(f"metrics: unknown KITTI HOTA protocol(s) {unknown}; expected {sorted(PROTOCOLS)}")
    out, lines = {}, []
    for name in names:
        res = PROTOCOLS[name](results_dir, root, seqs, category, allow_missing)
        out[name] = res["summary"]
        label = PROTOCOL_LABELS[name]
        lines.append(format_summary(res["summary"], f"{name} ({label}), {category}"))
        if res["missing_sequences"]:
            lines.append(f"missing result files (evaluated as empty): {res['missing_sequences']}")
    return out, "\n".join(lines)
