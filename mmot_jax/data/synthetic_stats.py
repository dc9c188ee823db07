"""Statistics of a generated world split, computed from the files it wrote (acceptance report).

Everything is read back through the public readers (``nuscenes.scenes_from_json``,
``features.load_inputs``), so the report describes exactly what the tracker sees. Detections are
matched to GT per frame and class by Hungarian assignment on BEV centre distance, accepted below
``MATCH_DISTANCE`` (the PT-2020 R estimation and the nuScenes tracking eval's 2 m): the detector
figures do not use the generator's own bookkeeping. The feature figures use the generator's
per-detection source (``kind``/``source`` in features.npz) to know which detections share an object.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from scipy.optimize import linear_sum_assignment, minimize

from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.data import features as feat_lib
from mmot_jax.data import nuscenes
from mmot_jax.data.synthetic import class_range_array
from mmot_jax.data.synthetic_config import PT2020_R_STD, WorldConfig
from mmot_jax.data.synthetic_detector import (
    KIND_CLUTTER,
    KIND_CONFUSED,
    KIND_DUPLICATE,
    KIND_GHOST,
    KIND_TRUE,
)
from mmot_jax.geometry import wrap_angle_np

MATCH_DISTANCE = 2.0  # metres
SCORE_THRESHOLDS = (0.0, 0.1, 0.3)
RANGE_BANDS = ((0.0, 20.0), (20.0, 35.0), (35.0, 60.0))
GAP_LAG = 4  # frames (2 s): re-association after an occlusion
AMBIGUITY_DISTANCE = 2.0  # two same-class objects closer than this: motion alone is ambiguous
PROBE_L2 = 1e-2  # ridge of the logistic probe
PROBE_STEPS = 300
MAX_FEATURE_ROWS = 40_000  # expanded features of at most this many detections (memory)


@dataclasses.dataclass
class _Split:
    dets: object  # Detections (NumPy) [S, T, N]
    metas: list
    gts: list
    eval_gt: np.ndarray  # [S, T, G] bool: valid, num_pts > 0, within the class range
    gt_range: np.ndarray  # [S, T, G]
    det_range: np.ndarray  # [S, T, N]
    inputs: dict  # aligned feature inputs [S, T, N, ...] + kind, source
    source: object  # FeatureSource


def _pad_gt(gts, t, g):
    def pad(a, fill):
        out = np.full((len(gts), t, g, *a[0].shape[2:]), fill, a[0].dtype)
        for s, x in enumerate(a):
            out[s, : x.shape[0], : x.shape[1]] = x
        return out

    return (pad([x.box for x in gts], 0), pad([x.track_id for x in gts], -1), pad([x.label for x in gts], 0),
            pad([x.valid for x in gts], False))


def load_split(files: dict) -> _Split:
    """Read a split's files (``world.split_files`` / ``ensure_split`` output)."""
    dets, metas, gts = nuscenes.scenes_from_json(str(files["detections"]), str(files["gt"]))
    t, n = dets.box.shape[-3], dets.box.shape[-2]
    src, inputs = feat_lib.load_inputs(files["features"], metas, t, n, files.get("feature_model"))
    data = feat_lib.read_feature_file(files["features"])
    inputs.update(feat_lib.align(data, metas, t, n, ("kind", "source")))
    g = max(x.box.shape[1] for x in gts)
    box, tid, lab, valid = _pad_gt(gts, t, g)
    num_pts = np.zeros(valid.shape, np.int64)
    ego = np.zeros((len(metas), t, 3))
    for s, m in enumerate(metas):
        p = m.extra["gt_num_pts"]
        num_pts[s, : p.shape[0], : p.shape[1]] = p
        ego[s, : len(m.frame_tokens)] = np.asarray(m.extra["ego_poses"]) - np.asarray(m.origin)
    cr = class_range_array()
    gt_range = np.hypot(box[..., 0] - ego[:, :, None, 0], box[..., 1] - ego[:, :, None, 1])
    det_range = np.hypot(dets.box[..., 0] - ego[:, :, None, 0], dets.box[..., 1] - ego[:, :, None, 1])
    eval_gt = valid & (num_pts > 0) & (gt_range < cr[lab])
    gts_padded = dict(box=box, track_id=tid, label=lab)
    return _Split(dets, metas, gts_padded, eval_gt, gt_range, det_range, inputs, src)


def _match(split: _Split, min_score: float):
    """Per-detection matched GT index (-1: false positive) and per-GT matched flag."""
    d, g = split.dets, split.gts
    det_gt = np.full(d.score.shape, -1, np.int64)
    gt_hit = np.zeros(split.eval_gt.shape, bool)
    s_n, t_n = d.score.shape[:2]
    for s in range(s_n):
        for t in range(t_n):
            dv = np.flatnonzero(d.valid[s, t] & (d.score[s, t] >= min_score))
            gv = np.flatnonzero(split.eval_gt[s, t])
            for c in range(len(NUSCENES_CLASSES)):
                di = dv[d.label[s, t, dv] == c]
                gi = gv[g["label"][s, t, gv] == c]
                if len(di) == 0 or len(gi) == 0:
                    continue
                diff = d.box[s, t, di, :2][:, None] - g["box"][s, t, gi, :2][None]
                cost = np.hypot(diff[..., 0], diff[..., 1])
                r, k = linear_sum_assignment(cost)
                ok = cost[r, k] < MATCH_DISTANCE
                det_gt[s, t, di[r[ok]]] = gi[k[ok]]
                gt_hit[s, t, gi[k[ok]]] = True
    return det_gt, gt_hit


def _in_range(split: _Split) -> np.ndarray:
    """[S, T, N] detections within their class's evaluation range (the others never count)."""
    return split.dets.valid & (split.det_range < class_range_array()[split.dets.label])


def detector_stats(cfg: WorldConfig, split: _Split) -> dict:
    """Box counts, recall/precision at score thresholds, FP share, error std vs R, ambiguity."""
    d, g = split.dets, split.gts
    frames = sum(len(m.frame_tokens) for m in split.metas)
    in_range = _in_range(split)
    out = {"frames": frames, "per_class": {}}
    matches = {thr: _match(split, thr) for thr in SCORE_THRESHOLDS}
    det_gt0 = matches[0.0][0]
    for c, name in enumerate(NUSCENES_CLASSES):
        gt_c = split.eval_gt & (g["label"] == c)
        det_c = in_range & (d.label == c)
        row = {"gt_per_frame": float(gt_c.sum() / frames), "det_per_frame": float(det_c.sum() / frames)}
        for thr, (det_gt, gt_hit) in matches.items():
            sel = det_c & (d.score >= thr)
            tp = int((sel & (det_gt >= 0)).sum())
            row[f"recall@{thr}"] = float((gt_hit & gt_c).sum() / max(gt_c.sum(), 1))
            row[f"precision@{thr}"] = float(tp / max(sel.sum(), 1))
        row["fp_share"] = 1.0 - row["precision@0.0"]
        m = det_c & (det_gt0 >= 0)
        s_i, t_i, n_i = np.nonzero(m)
        gi = det_gt0[s_i, t_i, n_i]
        err = d.box[s_i, t_i, n_i] - g["box"][s_i, t_i, gi]
        yaw = wrap_angle_np(err[:, 3])
        flipped = np.abs(yaw) > np.pi / 2
        r_std = np.array(PT2020_R_STD[name])
        row.update({
            "matched": int(m.sum()),
            "pos_err_std": [float(v) for v in err[:, :2].std(0)] if len(err) else [np.nan, np.nan],
            "pos_err_std_configured_base": float(cfg.detector.r_scale * r_std[0]),
            "pos_err_std_pt2020_megvii": [float(r_std[0]), float(r_std[1])],
            "yaw_err_std_with_flips": float(yaw.std()) if len(yaw) else np.nan,
            "yaw_err_std_configured": float(cfg.detector.r_scale * r_std[3]),
            "yaw_err_std_pt2020_megvii": float(r_std[3]),
            "yaw_flip_rate": float(flipped.mean()) if len(yaw) else np.nan,
            "yaw_err_std_without_flips": float(yaw[~flipped].std()) if (~flipped).any() else np.nan,
        })
        ambiguous = np.zeros(gt_c.shape[:2], bool)
        for s in range(gt_c.shape[0]):
            for t in range(gt_c.shape[1]):
                xy = g["box"][s, t, gt_c[s, t], :2]
                if len(xy) > 1:
                    dist = np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1))
                    ambiguous[s, t] = (dist[np.triu_indices(len(xy), 1)] < AMBIGUITY_DISTANCE).any()
        row["frames_with_close_pair"] = float(ambiguous.sum() / frames)
        out["per_class"][name] = row
    tot_gt = split.eval_gt.sum()
    out["gt_per_frame"] = float(tot_gt / frames)
    for thr, (det_gt, gt_hit) in matches.items():
        sel = in_range & (d.score >= thr)
        out[f"recall@{thr}"] = float(gt_hit.sum() / max(tot_gt, 1))
        out[f"precision@{thr}"] = float((sel & (det_gt >= 0)).sum() / max(sel.sum(), 1))
    out["fp_share"] = 1.0 - out["precision@0.0"]
    out["det_per_frame"] = float(in_range.sum() / frames)
    return out


def _expanded(split: _Split, rows: tuple[np.ndarray, ...]):
    """Flattened F3D and F2D of the given detections (the world's own feature expansion)."""
    inp = {k: split.inputs[k][rows] for k in split.source.input_keys}
    f3d, f2d = jax.jit(lambda s, i: s.expand(i))(split.source, inp)
    return np.asarray(f3d).reshape(len(rows[0]), -1), np.asarray(f2d)


def _auc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(pos > neg) (ties count half), by ranks."""
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    allv = np.concatenate([pos, neg])
    ranks = np.argsort(np.argsort(allv, kind="stable"), kind="stable").astype(np.float64) + 1
    _, inv, counts = np.unique(allv, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, ranks)
    ranks = (sums / counts)[inv]
    return float((ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def feature_stats(split: _Split, rng: np.random.Generator, lag: int = 1) -> dict:
    """Same-object vs different-object feature distances, per class and range band.

    Pairs: a real object's detection at t with (same) its detection at t + lag and (different) the
    detection at t + lag of the nearest other real object of the same class (lag > 1: re-association
    after a gap, where identity drift matters). Distances are Euclidean on
    F3D and F2D, each divided by sqrt(dim). ``auc`` = P(d_same < d_different).
    """
    d = split.dets
    kind, source = split.inputs["kind"], split.inputs["source"]
    real = d.valid & ((kind == KIND_TRUE) | (kind == KIND_CONFUSED))
    s_n, t_n = d.score.shape[:2]
    same, diff, cls, rng_band = [], [], [], []
    for s in range(s_n):
        for t in range(t_n - lag):
            a = np.flatnonzero(real[s, t])
            b = np.flatnonzero(real[s, t + lag])
            if len(a) == 0 or len(b) < 2:
                continue
            src_b = source[s, t + lag, b]
            for i in a:
                j = b[src_b == source[s, t, i]]
                if len(j) != 1:
                    continue
                others = b[(src_b != source[s, t, i]) & (d.label[s, t + lag, b] == d.label[s, t, i])]
                if len(others) == 0:
                    continue
                dist = np.hypot(*(d.box[s, t + lag, others, :2] - d.box[s, t + lag, j[0], :2]).T)
                k = others[np.argmin(dist)]
                same.append((s, t, i, t + lag, j[0]))
                diff.append((s, t, i, t + lag, k))
                cls.append(d.label[s, t, i])
                rng_band.append(split.det_range[s, t, i])
    if not same:
        return {}
    pairs = np.arange(len(same))
    if len(pairs) > MAX_FEATURE_ROWS // 3:
        pairs = np.sort(rng.choice(len(pairs), MAX_FEATURE_ROWS // 3, replace=False))
    same, diff = np.array(same)[pairs], np.array(diff)[pairs]
    cls, rng_band = np.array(cls)[pairs], np.array(rng_band)[pairs]

    def rows(idx, tcol, ncol):
        return (idx[:, 0], idx[:, tcol], idx[:, ncol])

    f_a = _expanded(split, rows(same, 1, 2))
    f_same = _expanded(split, rows(same, 3, 4))
    f_diff = _expanded(split, rows(diff, 3, 4))
    out = {"pairs": int(len(same)), "lag": lag, "per_class": {}, "per_range": {}}
    for name, k in (("f3d", 0), ("f2d", 1)):
        scale = np.sqrt(f_a[k].shape[1])
        # pairs where the image branch sees both boxes only
        ok = (np.abs(f_a[k]).sum(1) > 0) & (np.abs(f_same[k]).sum(1) > 0) & (np.abs(f_diff[k]).sum(1) > 0)
        ds = np.linalg.norm(f_a[k] - f_same[k], axis=1) / scale
        dd = np.linalg.norm(f_a[k] - f_diff[k], axis=1) / scale

        def summary(m, ok=ok, ds=ds, dd=dd):
            m = m & ok
            return {"n": int(m.sum()), "same_median": float(np.median(ds[m])) if m.any() else np.nan,
                    "same_p90": float(np.percentile(ds[m], 90)) if m.any() else np.nan,
                    "diff_median": float(np.median(dd[m])) if m.any() else np.nan,
                    "diff_p10": float(np.percentile(dd[m], 10)) if m.any() else np.nan,
                    "auc": _auc(dd[m], ds[m])}

        out[name] = summary(np.ones(len(ds), bool))
        for c, cname in enumerate(NUSCENES_CLASSES):
            out["per_class"].setdefault(cname, {})[name] = summary(cls == c)
        for lo, hi in RANGE_BANDS:
            out["per_range"].setdefault(f"{lo:.0f}-{hi:.0f}m", {})[name] = summary(
                (rng_band >= lo) & (rng_band < hi))
    return out


def _logistic_probe(x_tr, y_tr, x_te, y_te) -> float:
    """Test AUC of a class-balanced, L2-regularised logistic regression (L-BFGS on standardised inputs)."""
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    x_tr, x_te = (x_tr - mu) / sd, (x_te - mu) / sd
    wt = np.where(y_tr > 0, 0.5 / max(y_tr.mean(), 1e-6), 0.5 / max(1 - y_tr.mean(), 1e-6))

    def loss(theta):
        w, b = theta[:-1], theta[-1]
        z = x_tr @ w + b
        nll = wt * (np.logaddexp(0.0, z) - y_tr * z)
        g = wt * (1.0 / (1.0 + np.exp(-z)) - y_tr)
        grad = np.concatenate([x_tr.T @ g / len(y_tr) + PROBE_L2 * w, [g.mean()]])
        return nll.mean() + 0.5 * PROBE_L2 * w @ w, grad

    theta = minimize(loss, np.zeros(x_tr.shape[1] + 1), jac=True, method="L-BFGS-B",
                     options={"maxiter": PROBE_STEPS}).x
    z = x_te @ theta[:-1] + theta[-1]
    return _auc(z[y_te > 0], z[y_te == 0])


def probe_stats(split: _Split, rng: np.random.Generator) -> dict:
    """Real-vs-false-positive separability: AUC of a linear probe on F3D, F2D, both; and of the score."""
    d = split.dets
    kind = split.inputs["kind"]
    valid = _in_range(split)
    s_i, t_i, n_i = np.nonzero(valid)
    if len(s_i) > MAX_FEATURE_ROWS:
        pick = np.sort(rng.choice(len(s_i), MAX_FEATURE_ROWS, replace=False))
        s_i, t_i, n_i = s_i[pick], t_i[pick], n_i[pick]
    y = np.isin(kind[s_i, t_i, n_i], (KIND_TRUE, KIND_CONFUSED)).astype(np.float64)
    f3d, f2d = _expanded(split, (s_i, t_i, n_i))
    train = s_i % 2 == 0  # split by scene: no object appears on both sides
    out = {"rows": int(len(y)), "real_share": float(y.mean())}
    for name, x in (("f3d", f3d), ("f2d", f2d), ("f3d+f2d", np.concatenate([f3d, f2d], 1))):
        out[f"auc_{name}"] = _logistic_probe(x[train], y[train], x[~train], y[~train])
    score = d.score[s_i, t_i, n_i]
    out["auc_score"] = _auc(score[y > 0], score[y == 0])
    kinds = kind[s_i, t_i, n_i]
    fp_kinds = (("duplicate", KIND_DUPLICATE), ("ghost", KIND_GHOST), ("clutter", KIND_CLUTTER))
    out["fp_kinds"] = {n: int((kinds == k).sum()) for n, k in fp_kinds}
    return out


def world_statistics(cfg: WorldConfig, files: dict, seed: int = 0) -> dict:
    """All statistics of one split (see module docstring)."""
    split = load_split(files)
    rng = np.random.default_rng(seed)
    return {"detector": detector_stats(cfg, split), "features": feature_stats(split, rng),
            "features_lag": feature_stats(split, rng, lag=GAP_LAG), "probe": probe_stats(split, rng)}


def _f(v, digits=3):
    return "nan" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def markdown_report(stats: dict, title: str) -> str:
    """A Markdown rendering of ``world_statistics`` output."""
    det, fe, pr = stats["detector"], stats["features"], stats["probe"]
    lines = [f"# {title}", "", f"Frames: {det['frames']}; evaluated GT boxes per frame (in class range, "
             f"num_pts > 0): {_f(det['gt_per_frame'], 2)}; detections per frame in range: "
             f"{_f(det['det_per_frame'], 2)}; FP share (all scores): {_f(det['fp_share'])}.", "",
             "## Detector", "",
             "| class | GT/frame | det/frame | recall@0 | recall@0.1 | prec@0.1 | recall@0.3 | prec@0.3 | "
             "FP share | pos err std x,y (cfg base / MEGVII R) | yaw std w/ flips (cfg / MEGVII) | "
             "flip rate | yaw std w/o flips | frames with close pair |",
             "|" + "---|" * 14]
    for name, r in det["per_class"].items():
        lines.append(
            f"| {name} | {_f(r['gt_per_frame'], 2)} | {_f(r['det_per_frame'], 2)} | {_f(r['recall@0.0'])} | "
            f"{_f(r['recall@0.1'])} | {_f(r['precision@0.1'])} | {_f(r['recall@0.3'])} | "
            f"{_f(r['precision@0.3'])} | {_f(r['fp_share'])} | {_f(r['pos_err_std'][0])}, "
            f"{_f(r['pos_err_std'][1])} ({_f(r['pos_err_std_configured_base'])} / "
            f"{_f(r['pos_err_std_pt2020_megvii'][0])}) | {_f(r['yaw_err_std_with_flips'])} "
            f"({_f(r['yaw_err_std_configured'])} / {_f(r['yaw_err_std_pt2020_megvii'])}) | "
            f"{_f(r['yaw_flip_rate'])} | {_f(r['yaw_err_std_without_flips'])} | "
            f"{_f(r['frames_with_close_pair'])} |")
    lines += ["", f"Overall: recall@0 {_f(det['recall@0.0'])}, recall@0.1 {_f(det['recall@0.1'])} / "
              "precision "
              f"{_f(det['precision@0.1'])}, recall@0.3 {_f(det['recall@0.3'])} / precision "
              f"{_f(det['precision@0.3'])}.", "",
              "Position error std grows with range and occlusion (factor a + b r/range times "
              "1 + g (1 - visibility)), so the measured std exceeds the configured base.", ""]
    if fe:
        lines += ["## Features: same object (t, t+1) vs nearest other same-class object", "",
                  f"Pairs: {fe['pairs']}. Distances / sqrt(dim); AUC = P(d_same < d_diff).", "",
                  "| group | F3D same median | F3D diff median | F3D AUC | F2D same median | F2D diff median "
                  "| F2D AUC |", "|" + "---|" * 7]
        groups = [("all", fe)] + list(fe["per_class"].items()) + list(fe["per_range"].items())
        for gname, g in groups:
            a, b = g["f3d"], g["f2d"]
            lines.append(f"| {gname} (n={a['n']}) | {_f(a['same_median'])} | {_f(a['diff_median'])} | "
                         f"{_f(a['auc'])} | {_f(b['same_median'])} | {_f(b['diff_median'])} | "
                         f"{_f(b['auc'])} |")
    lag = stats.get("features_lag")
    if lag:
        k = lag["lag"]
        lines += ["", f"Same object {k} frames apart (re-association after a gap), AUC per class:", "",
                  f"| class | F3D AUC (lag 1) | F3D AUC (lag {k}) | F2D AUC (lag 1) | F2D AUC (lag {k}) |",
                  "|---|---|---|---|---|"]
        for cname, g in lag["per_class"].items():
            one = fe["per_class"][cname]
            lines.append(f"| {cname} | {_f(one['f3d']['auc'])} | {_f(g['f3d']['auc'])} | "
                         f"{_f(one['f2d']['auc'])} | {_f(g['f2d']['auc'])} |")
    lines += ["", "## Real vs false-positive separability (linear probe, test AUC)", "",
              f"Rows {pr['rows']} (real share {_f(pr['real_share'])}; FP kinds {pr['fp_kinds']}): "
              f"F3D {_f(pr['auc_f3d'])}, F2D {_f(pr['auc_f2d'])}, F3D+F2D {_f(pr['auc_f3d+f2d'])}; "
              f"detection score alone {_f(pr['auc_score'])}.", ""]
    return "\n".join(lines)
