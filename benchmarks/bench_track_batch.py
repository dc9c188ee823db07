"""Frames/s of the tracker on a 150-scene x 40-frame padded batch built from KITTI Car val, and on the
11 KITTI val sequences as they are. Compile time reported apart; steady state after block_until_ready.

    JAX_PLATFORMS=cpu OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_track_batch.py \
        [--scenes 150] [--frames 40] [--repeat 3] [--batch-mode map|vmap] [--json OUT.json]

The batch: 40-frame windows cut from the 11 val sequences (PointRCNN Car detections, stride 40),
repeated cyclically with a small Gaussian jitter of the box centres (``--jitter`` m) until there are
``--scenes`` scenes, so every scene is a realistic but distinct workload. Covariances are estimated on
the 10 train sequences (the defaults of conf/covariance/estimate.yaml), tracker conf/tracker/mahalanobis.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from hydra import compose, initialize_config_dir

from mmot_jax import covariance_source, datasets, runner
from mmot_jax.config import to_settings
from mmot_jax.settings import BATCH_MODES, RunSettings, TrackOutput
from mmot_jax.types import Detections, tracker_config, tracker_params

REPO = Path(__file__).resolve().parents[1]


def windows(dets: Detections, metas, frames: int, scenes: int, jitter: float, seed: int) -> Detections:
    """[scenes, frames, N] batch of ``frames``-long windows of ``dets`` (jittered repeats)."""
    rng = np.random.default_rng(seed)
    starts = [(s, t) for s, m in enumerate(metas) for t in range(0, m.num_frames - frames + 1, frames)]
    leaves = {f: [] for f in ("box", "vel", "score", "label", "valid", "frame_valid")}
    for i in range(scenes):
        s, t = starts[i % len(starts)]
        for f in leaves:
            leaves[f].append(np.asarray(getattr(dets, f))[s, t : t + frames])
        if i >= len(starts):  # a repeat: move the centres a little so no two scenes are identical
            box = leaves["box"][-1].copy()
            box[..., :3] += rng.normal(0.0, jitter, box[..., :3].shape).astype(box.dtype)
            leaves["box"][-1] = box
    return Detections(**{f: np.stack(v) for f, v in leaves.items()})


def bench(params, dets: Detections, config, batch_mode: str, repeat: int) -> dict:
    """Compile once, then ``repeat`` timed calls; frames/s over the real (valid) frames."""
    dj = jax.tree.map(jax.numpy.asarray, dets)
    inputs = runner.baseline_inputs(config)
    fn = runner.batched(inputs, RunSettings(batch_mode=batch_mode))
    args = (params, dj, inputs.scene_aux, inputs.shared_aux)
    compiled, compile_s = runner.compile_timed(fn, *args)
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    best = min(times)
    s, t = np.asarray(dets.box).shape[:2]
    frames = int(np.asarray(dets.frame_valid).sum())
    return {
        "batch": f"S={s} x T={t} x N={np.asarray(dets.box).shape[2]}, M={config.capacity}",
        "batch_mode": batch_mode,
        "device": f"{jax.devices()[0].platform} ({jax.devices()[0].device_kind})",
        "compile_s": compile_s,
        "run_s": times,
        "frames": frames,
        "frames_per_s": frames / best,
        "padded_scene_frames_per_s": s * t / best,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=150)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--jitter", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batch-mode", default="map", choices=BATCH_MODES)
    ap.add_argument("--skip-full", action="store_true", help="skip the 11-sequence KITTI val run")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("track", overrides=["data=kitti", "covariance=estimate", "tracker=mahalanobis"])
    s = to_settings(cfg, output=TrackOutput)
    val = datasets.load_data(s.data)
    cov, _ = covariance_source.resolve(s.covariance, s.data, val.classes)
    params = tracker_params(cov, s.tracker)
    config = tracker_config(s.tracker, len(val.classes), val.dets, cov=cov)
    report = {}
    batch = windows(val.dets, val.metas, args.frames, args.scenes, args.jitter, args.seed)
    report["batch"] = bench(params, batch, config, args.batch_mode, args.repeat)
    if not args.skip_full:
        report["kitti_car_val"] = bench(params, val.dets, config, args.batch_mode, args.repeat)
    text = json.dumps(report, indent=1)
    sys.stdout.write(text + "\n")
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
