"""Compile time and steady-state throughput of one compiled ``track_batch`` call.

Synthetic padded batch of S scenes x T frames with N detection slots (64..N valid per frame, 7 classes,
constant-velocity objects plus false positives), capacity M. Prints one JSON line.

    JAX_PLATFORMS=cpu OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_core_tracker.py \
        --scenes 150 --frames 40 --dets 128 --capacity 128
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mmot_jax import tracker  # noqa: E402
from mmot_jax.types import Detections, TrackerConfig, TrackerParams  # noqa: E402


def synthetic_batch(rng, s, t, n, c, min_valid):
    """Padded Detections [S, T, N] of moving objects (about 80 % of the slots) and false positives."""
    n_obj = int(0.8 * n)
    pos = rng.uniform(-50, 50, (s, 1, n_obj, 2))
    vel = rng.uniform(-1.5, 1.5, (s, 1, n_obj, 2))
    steps = np.arange(t)[None, :, None, None]
    xy = pos + vel * steps + rng.normal(0, 0.2, (s, t, n_obj, 2))
    fp = rng.uniform(-50, 50, (s, t, n - n_obj, 2))
    xy = np.concatenate([xy, fp], axis=2)
    box = np.zeros((s, t, n, 7), np.float32)
    box[..., :2] = xy
    box[..., 3] = rng.uniform(-np.pi, np.pi, (s, 1, n)) + rng.normal(0, 0.05, (s, t, n))
    box[..., 4:7] = rng.uniform(0.5, 5.0, (s, 1, n, 3))
    dvel = np.concatenate([np.broadcast_to(vel, (s, t, n_obj, 2)), rng.normal(0, 1, (s, t, n - n_obj, 2))], 2)
    n_valid = rng.integers(min_valid, n + 1, (s, t))
    valid = np.arange(n)[None, None, :] < n_valid[..., None]
    label = np.broadcast_to(rng.integers(0, c, (s, 1, n)), (s, t, n))
    return Detections(
        box=jnp.asarray(box),
        vel=jnp.asarray(dvel, jnp.float32),
        score=jnp.asarray(rng.uniform(0, 1, (s, t, n)), jnp.float32),
        label=jnp.asarray(label, jnp.int32),
        valid=jnp.asarray(valid),
        frame_valid=jnp.ones((s, t), bool),
    )


def default_params(c):
    eye = lambda d, v: jnp.broadcast_to(jnp.eye(d, dtype=jnp.float32) * v, (c, d, d))
    return TrackerParams(
        P0=eye(11, 1.0),
        Q=eye(11, 0.1),
        R=eye(9, 0.2),
        obs_mask=jnp.ones(9),
        threshold=jnp.float32(11.0),
        centre_gate=jnp.full((c,), 2.0),
        max_age=jnp.int32(2),
        min_hits=jnp.int32(3),
        min_score=jnp.float32(0.0),
    )


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=150)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--dets", type=int, default=128)
    ap.add_argument("--min-valid", type=int, default=64)
    ap.add_argument("--capacity", type=int, default=128)
    ap.add_argument("--classes", type=int, default=7)
    ap.add_argument("--distance", default="mahalanobis")
    ap.add_argument("--matcher", default="greedy")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    dets = synthetic_batch(rng, a.scenes, a.frames, a.dets, a.classes, min(a.min_valid, a.dets))
    params = default_params(a.classes)
    config = TrackerConfig(capacity=a.capacity, num_classes=a.classes, distance=a.distance, matcher=a.matcher)
    t0 = time.perf_counter()
    out = tracker.track_batch(params, dets, config)
    jax.block_until_ready(out)
    first = time.perf_counter() - t0
    times = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(tracker.track_batch(params, dets, config))
        times.append(time.perf_counter() - t0)
    steady = min(times)
    frames = a.scenes * a.frames
    print(
        json.dumps(
            {
                "name": "core_tracker",
                "device": str(jax.devices()[0]),
                "scenes": a.scenes,
                "frames_per_scene": a.frames,
                "dets": a.dets,
                "capacity": a.capacity,
                "distance": a.distance,
                "matcher": a.matcher,
                "frames_per_s": round(frames / steady, 1),
                "steady_s": round(steady, 3),
                "compile_s": round(first - steady, 2),
                "overflow": int(np.asarray(out.overflow).sum()),
                "reported_per_frame": round(float(np.asarray(out.reported).sum()) / frames, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
