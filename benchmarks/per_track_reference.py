"""The per-track reference for side-by-side timing: a thin adapter over ``tests/reference/numpy_tracker.py``.

The oracle (one Python Kalman object per track, filterpy-style loops, greedy by walking a sorted
Python list, float64) is written the way the original research code works; this module only runs it over
a padded batch and lays its per-frame dictionaries out as ``TrackOutputs`` with NumPy leaves, so its
outputs can be compared slot by slot with ``mmot_jax.tracker.track_batch`` before anything is timed.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from mmot_jax.types import NO_DET, NO_ID, Detections, TrackerConfig, TrackOutputs

ORACLE_PATH = Path(__file__).resolve().parents[1] / "tests" / "reference" / "numpy_tracker.py"


def load_oracle():
    """Import the oracle module by path (``tests/`` is not a package)."""
    spec = importlib.util.spec_from_file_location("mmot_bench_numpy_tracker", ORACLE_PATH)
    module = importlib.util.module_from_spec(spec)
    # Registered before exec: its dataclasses resolve their annotations through sys.modules.
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


_ORACLE = None


def oracle():
    """The oracle module, imported once."""
    global _ORACLE
    if _ORACLE is None:
        _ORACLE = load_oracle()
    return _ORACLE


def oracle_params(params):
    """TrackerParams (NumPy or jnp leaves) -> the oracle's float64 ``Params``."""
    mod = oracle()
    return mod.Params(
        P0=np.asarray(params.P0, np.float64), Q=np.asarray(params.Q, np.float64),
        R=np.asarray(params.R, np.float64), obs_mask=np.asarray(params.obs_mask, np.float64),
        threshold=float(params.threshold), centre_gate=np.asarray(params.centre_gate, np.float64),
        max_age=int(params.max_age), min_hits=int(params.min_hits), min_score=float(params.min_score),
    )


def track_batch(params, dets: Detections, config: TrackerConfig) -> TrackOutputs:
    """Run the per-track oracle over every scene of a padded batch.

    Args:
      params: TrackerParams.
      dets: Detections with NumPy leaves [S, T, N, ...].
      config: TrackerConfig (capacity, distance, matcher).
    Returns:
      TrackOutputs with NumPy leaves [S, T, M, ...]; slots as the oracle assigned them (lowest free slot
      first, the same rule as the JAX tracker). Padded frames report nothing.
    """
    mod = oracle()
    p = oracle_params(params)
    keys = ("box", "vel", "score", "label", "valid", "frame_valid")
    arrays = {k: np.asarray(getattr(dets, k)) for k in keys}
    s_n, t_n = arrays["frame_valid"].shape
    m = config.capacity
    out = {
        "box": np.zeros((s_n, t_n, m, 7)), "vel": np.zeros((s_n, t_n, m, 2)),
        "track_id": np.full((s_n, t_n, m), NO_ID, np.int64), "score": np.zeros((s_n, t_n, m)),
        "label": np.zeros((s_n, t_n, m), np.int64), "reported": np.zeros((s_n, t_n, m), bool),
        "det_index": np.full((s_n, t_n, m), NO_DET, np.int64), "overflow": np.zeros((s_n, t_n), np.int64),
    }
    for s in range(s_n):
        scene = {k: v[s] for k, v in arrays.items()}
        frames = mod.track_scene(p, scene, m, config.distance, config.matcher)
        for t, res in enumerate(frames):
            out["overflow"][s, t] = res.overflow
            for tid, tr in res.tracks.items():
                slot = tr["slot"]
                out["box"][s, t, slot] = tr["x"][:7]
                out["vel"][s, t, slot] = tr["x"][7:9]
                out["track_id"][s, t, slot] = tid
                out["score"][s, t, slot] = tr["score"]
                out["label"][s, t, slot] = tr["label"]
                out["reported"][s, t, slot] = tr["reported"]
                out["det_index"][s, t, slot] = tr["det"]
    return TrackOutputs(**out)


def agreement(a: TrackOutputs, b: TrackOutputs, frame_valid: np.ndarray, box_atol: float = 1e-3) -> dict:
    """How far two trackers' outputs agree on the real frames.

    Args:
      a, b: TrackOutputs with leaves [S, T, M, ...] (NumPy or jnp).
      frame_valid: [S, T] bool real frames.
      box_atol: tolerance (metres / radians) of a box entry counted as equal.
    Returns:
      dict(ids, reported, det_index: fraction of slots equal; box: fraction of live slots within
      box_atol; box_max_abs: largest difference on live slots; exact: all discrete fields equal).
    """
    fv = np.asarray(frame_valid, bool)
    res = {}
    for key, name in (("track_id", "ids"), ("reported", "reported"), ("det_index", "det_index")):
        res[name] = float((np.asarray(getattr(a, key))[fv] == np.asarray(getattr(b, key))[fv]).mean())
    live = (np.asarray(a.track_id)[fv] != NO_ID) & (np.asarray(b.track_id)[fv] != NO_ID)
    diff = np.abs(np.asarray(a.box, np.float64)[fv] - np.asarray(b.box, np.float64)[fv])[live]
    # Heading differences of 2 pi are the same angle.
    diff[:, 3] = np.minimum(diff[:, 3], np.abs(diff[:, 3] - 2 * np.pi))
    res["box"] = float((diff.max(-1, initial=0.0) <= box_atol).mean()) if diff.size else 1.0
    res["box_max_abs"] = float(diff.max()) if diff.size else 0.0
    res["exact"] = res["ids"] == 1.0 and res["reported"] == 1.0 and res["det_index"] == 1.0
    return res
