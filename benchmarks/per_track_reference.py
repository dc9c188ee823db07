"""The per-track reference for side-by-side timing, over ``tests/reference/numpy_tracker.py``.

The oracle (one Python Kalman object per track, filterpy-style loops, greedy by walking a sorted
Python list, float64) is the equality reference of the tests; it solves S once per detection-track
pair, which no production per-track tracker does. The timed form here (:func:`per_track_class`,
``form="per_track"``) is that oracle with the association written as the PT-2020 / AB3DMOT code
writes it: per track and frame, S = H P H^T + R is formed and inverted ONCE, then every same-class
detection's distance is sqrt(y^T S^-1 y) with that inverse. Everything else (Kalman update, greedy,
life cycle) is the oracle's own code. This module runs either form over a padded batch and lays the
per-frame dictionaries out as ``TrackOutputs`` with NumPy leaves, so the outputs can be compared slot
by slot with ``mmot_jax.tracker.track_batch`` before anything is timed.

``python benchmarks/per_track_reference.py --kitti-car-val`` is the per-track end-to-end command that
``benchmarks/run.py`` times beside ``experiments/track.py`` (load KITTI Car val, track, no JAX call).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
import time
from pathlib import Path

import numpy as np

from mmot_jax.types import NO_DET, NO_ID, Detections, TrackerConfig, TrackOutputs

FORMS = ("per_track", "oracle")  # S inverted once per track and frame | solved per pair (the test oracle)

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


_PER_TRACK_CLASS = None


def per_track_class():
    """The oracle's tracker with S inverted once per track and frame (see the module docstring)."""
    global _PER_TRACK_CLASS
    if _PER_TRACK_CLASS is not None:
        return _PER_TRACK_CLASS
    mod = oracle()

    class PerTrackTracker(mod.NumpyTracker):
        def step(self, *args, **kwargs):
            self._innovation = {}  # track id -> (S^-1, H x) of this frame's prediction
            return super().step(*args, **kwargs)

        def _cost(self, trk, prev_xy, obs):
            if self.distance != "mahalanobis":
                return super()._cost(trk, prev_xy, obs)
            cached = self._innovation.get(trk.id)
            if cached is None:
                R = self.p.R[trk.label][np.ix_(self.rows, self.rows)]
                cached = (np.linalg.inv(trk.innovation_cov(self.H, R)), self.H @ trk.x)
                self._innovation[trk.id] = cached
            s_inv, o_hat = cached
            diff = obs[self.rows] - o_hat
            diff[self.rows.index(3)] = mod.yaw_diff_mod_pi(obs[3], trk.x[3])
            return math.sqrt(diff @ s_inv @ diff)

    _PER_TRACK_CLASS = PerTrackTracker
    return PerTrackTracker


def oracle_params(params):
    """TrackerParams (NumPy or jnp leaves) -> the oracle's float64 ``Params``."""
    mod = oracle()
    return mod.Params(
        P0=np.asarray(params.P0, np.float64), Q=np.asarray(params.Q, np.float64),
        R=np.asarray(params.R, np.float64), obs_mask=np.asarray(params.obs_mask, np.float64),
        threshold=float(params.threshold), centre_gate=np.asarray(params.centre_gate, np.float64),
        max_age=int(params.max_age), min_hits=int(params.min_hits), min_score=float(params.min_score),
    )


def track_batch(params, dets: Detections, config: TrackerConfig, form: str = "per_track") -> TrackOutputs:
    """Run the per-track tracker over every scene of a padded batch.

    Args:
      params: TrackerParams.
      dets: Detections with NumPy leaves [S, T, N, ...].
      config: TrackerConfig (capacity, distance, matcher).
      form: "per_track" (S inverted once per track and frame: the timed reference) or "oracle" (the
        test oracle, S solved per pair).
    Returns:
      TrackOutputs with NumPy leaves [S, T, M, ...]; slots as the oracle assigned them (lowest free slot
      first, the same rule as the JAX tracker). Padded frames report nothing.
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}, got {form!r}")
    tracker_cls = per_track_class() if form == "per_track" else oracle().NumpyTracker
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
        trk = tracker_cls(p, m, config.distance, config.matcher)
        frames = [trk.step(scene["box"][t], scene["vel"][t], scene["score"][t], scene["label"][t],
                           scene["valid"][t], bool(scene["frame_valid"][t]))
                  for t in range(len(scene["frame_valid"]))]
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


def main(argv: list[str] | None = None) -> None:
    """Track what ``experiments/track.py`` tracks, per track (the end-to-end reference command):
    ``--kitti-car-val`` (``data=kitti data.split=val data.category=Car``) or ``--world PRESET``
    (``data=PRESET data.split=val``), with track.py's covariances, tracker settings and capacity."""
    parser = argparse.ArgumentParser(description=main.__doc__)
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--kitti-car-val", action="store_true")
    which.add_argument("--world", help="world preset of conf/data (small, medium, ...)")
    parser.add_argument("--form", choices=FORMS, default="per_track")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import workloads as w

    overrides = ([f"data={args.world}"] if args.world else ["data=kitti", "data.category=Car"]) + [
        "data.split=val"]
    dets, params, config, info = w.track_command_inputs(overrides)
    t0 = time.perf_counter()
    track_batch(params, dets, config, args.form)
    print(f"tracked {info['real_frames']} frames in {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
