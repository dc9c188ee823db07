"""Cold compile time of the tracker programs, with the number of XLA kernels each compiles to.

XLA's CPU compile time is close to proportional to the number of kernels (fusions) of the optimised
program: each is one LLVM module, ~40 ms of CPU each on the 2-core development machine. This script
traces, lowers and compiles each program with the compilation cache off and counts the fusions of the
optimised HLO. ``--repo`` times another checkout of the project (its ``mmot_jax`` imported first), so a
before / after pair runs the same script in one window:

    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/bench_compile.py
    JAX_PLATFORMS=cpu .venv/bin/python benchmarks/bench_compile.py --repo /path/to/old/checkout

Programs: ``kitti_lanes`` (track.py's KITTI Car val program over packed lanes, time-major: 4 lanes
x 1,059 frames, N = 24, M = 64, one class, lane resets), ``nuscenes_batch`` (16 scenes x 40 frames,
N = 128, M = 256, 7 classes) and ``step`` (one tracker step at the nuScenes size). One JSON line each.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

os.environ["MMOT_JAX_CACHE"] = "off"  # every program compiled cold (read by mmot_jax.compile_cache)


def _args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repo", default=None, help="checkout whose mmot_jax is timed (default: this one)")
    ap.add_argument("--only", nargs="*", default=None, help="programs to compile (default: all)")
    return ap.parse_args(argv)


ARGS = _args() if __name__ == "__main__" else None
if ARGS is not None and ARGS.repo:
    sys.path.insert(0, os.path.abspath(ARGS.repo))

import common  # noqa: E402  (pins the environment, before jax)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mmot_jax import runner, tracker  # noqa: E402
from mmot_jax.settings import RunSettings  # noqa: E402
from mmot_jax.types import Detections, TrackerConfig, TrackerParams  # noqa: E402


def _params(classes: int, obs_rows: int) -> TrackerParams:
    f32 = jnp.float32
    eye = lambda d: jnp.asarray(np.tile(np.eye(d), (classes, 1, 1)), f32)  # noqa: E731
    return TrackerParams(P0=eye(11), Q=0.1 * eye(11), R=0.5 * eye(9),
                         obs_mask=jnp.asarray([1.0] * obs_rows + [0.0] * (9 - obs_rows), f32),
                         threshold=f32(11), centre_gate=jnp.ones(classes, f32), max_age=jnp.int32(2),
                         min_hits=jnp.int32(3), min_score=f32(-1e9))


def _dets(lead: tuple[int, ...], n: int, classes: int) -> Detections:
    rng = np.random.default_rng(0)
    shape = lead + (n,)
    box = rng.normal(size=shape + (7,)) * [3, 3, 0.2, 1, 0.1, 0.1, 0.1] + [0, 0, 0, 0, 4, 2, 1.5]
    return Detections(box=jnp.asarray(box, jnp.float32), vel=jnp.zeros(shape + (2,), jnp.float32),
                      score=jnp.ones(shape, jnp.float32),
                      label=jnp.asarray(rng.integers(0, classes, shape), jnp.int32),
                      valid=jnp.asarray(rng.uniform(size=shape) < 0.3),
                      frame_valid=jnp.ones(lead, bool))


def _lane_program(config: TrackerConfig, params: TrackerParams, lanes: int, frames: int) -> tuple:
    """track.py's program for packed lanes, (jitted function, args): the baseline's time-major lane
    function (``runner.TrackerInputs.lanes``), or in a checkout from before it (``--repo``) the
    lane-major ``runner.batched`` over the baseline's lane inputs."""
    inputs = runner.baseline_inputs(config)
    if not hasattr(tracker, "track_lanes"):  # a checkout before the time-major lanes: reset -> inputs
        lane_inputs = inputs.lanes(jnp.zeros((lanes, frames), bool))
        return (jax.jit(runner.batched(lane_inputs, RunSettings())),
                (params, _dets((lanes, frames), 24, 1), lane_inputs.scene_aux, None))
    reset = jnp.zeros((frames, lanes), bool)
    options = getattr(runner, "LANE_COMPILER_OPTIONS", None)  # absent in a checkout from before them
    program = jax.jit(inputs.lanes, compiler_options=options)
    return program, (params, _dets((frames, lanes), 24, 1), reset, None)


def _config(**fields) -> TrackerConfig:
    """The config ``types.tracker_config`` makes for these (diagonal) params: the axis-block covariance
    form, in a checkout that has it (``--repo`` may be older)."""
    if "covariance" in {f.name for f in dataclasses.fields(TrackerConfig)}:
        fields["covariance"] = "axes"
    return TrackerConfig(**fields)


def programs() -> dict:
    """name -> (jitted function, args, shape description). The tracker parameters are arguments (traced,
    as in the commands), never constants folded into the program."""
    kitti_p, kitti_c = _params(1, 7), _config(capacity=64, num_classes=1)
    lanes, frames = 4, 1059
    kitti, kitti_args = _lane_program(kitti_c, kitti_p, lanes, frames)
    nus_p, nus_c = _params(7, 9), _config(capacity=256, num_classes=7)
    nus = jax.jit(lambda p, d: tracker.track_batch(p, d, nus_c))
    state = tracker.init_state(nus_p, nus_c)
    one = jax.tree.map(lambda x: x[0, 0], _dets((1, 1), 128, 7))
    step = jax.jit(lambda p, s, f: tracker.step(p, s, f, nus_c))
    return {
        "kitti_lanes": (kitti, kitti_args, {"S": lanes, "T": frames, "N": 24, "M": 64, "C": 1}),
        "nuscenes_batch": (nus, (nus_p, _dets((16, 40), 128, 7)),
                           {"S": 16, "T": 40, "N": 128, "M": 256, "C": 7}),
        "step": (step, (nus_p, state, one), {"S": 1, "T": 1, "N": 128, "M": 256, "C": 7}),
    }


def kernel_count(hlo_text: str) -> int:
    """Fusions (kernels) of an optimised HLO module's text."""
    return sum(" fusion(" in line for line in hlo_text.splitlines())


def main() -> None:
    args = ARGS or _args([])
    for name, (fn, fargs, shape) in programs().items():
        if args.only and name not in args.only:
            continue
        t0 = time.perf_counter()
        lowered = fn.lower(*fargs)
        t1 = time.perf_counter()
        c0 = time.process_time()
        compiled = lowered.compile()
        t2, c1 = time.perf_counter(), time.process_time()
        common.emit(common.record(
            f"compile/{name}", None, t2 - t0, reference=None, ratio=None, trace_lower_s=t1 - t0,
            xla_compile_s=t2 - t1, xla_compile_cpu_s=c1 - c0, kernels=kernel_count(compiled.as_text()),
            repo=os.path.abspath(args.repo) if args.repo else str(common.REPO), **shape))


if __name__ == "__main__":
    main()
