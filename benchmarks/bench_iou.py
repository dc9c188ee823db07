"""Gated 3D IoU matrix against the dense pairwise clipping, side by side in one run.

    JAX_PLATFORMS=cpu OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_iou.py [--record]

The dense reference is what the tracker computed before (``iou_3d_pairs`` broadcast over every
detection-track pair, one jitted call); the gated form is ``geometry.iou_3d_matrix``. Boxes are
tracker-sized sets spread over 100 m (a frame's detections and track slots). Compile time is
reported apart; steady state is the median of repeats. The two results are checked equal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402  (environment before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mmot_jax import geometry  # noqa: E402

SIZES = ((64, 128), (64, 256))


def boxes(rng: np.random.Generator, n: int) -> jax.Array:
    b = np.zeros((n, 7), np.float32)
    b[:, :2] = rng.uniform(-50, 50, (n, 2))
    b[:, 3] = rng.uniform(-3, 3, n)
    b[:, 4:7] = rng.uniform(1, 5, (n, 3))
    return jnp.asarray(b)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--record", action="store_true", help="append the records to RESULTS.md")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    dense = jax.jit(lambda a, b: geometry.iou_3d_pairs(a[:, None], b[None]))
    records = []
    for n, m in SIZES:
        a, b = boxes(rng, n), boxes(rng, m)
        ref = common.time_jitted(dense, (a, b), repeats=args.repeats)
        got = common.time_jitted(geometry.iou_3d_matrix, (a, b), repeats=args.repeats)
        diff = float(np.max(np.abs(np.asarray(ref["out"]) - np.asarray(got["out"]))))
        assert diff < 1e-6, diff
        overlapping = int(np.asarray(geometry.may_overlap_3d(a, b)).sum())
        for label, t in (("dense", ref), ("gated", got)):
            rec = common.record(f"iou_matrix/{label}", 1.0 / t["steady_s"], t["compile_s"],
                                reference=None if label == "dense" else "dense pairwise clipping",
                                ratio=None if label == "dense" else ref["steady_s"] / t["steady_s"],
                                rate_key="matrices_per_s", N=n, M=m, steady_ms=1e3 * t["steady_s"],
                                pairs_clipped=n * m if label == "dense" else overlapping,
                                max_abs_difference=diff)
            records.append(common.emit(rec))
    if args.record:
        common.append_results(records, common.machine_description(), "bench_iou.py (gated 3D IoU matrix)")


if __name__ == "__main__":
    main()
