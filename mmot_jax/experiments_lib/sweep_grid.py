"""Hyperparameter grids of the tracker: one compiled call over G traced parameter points x S scenes.

``TrackerParams`` leaves are traced, so a grid of G parameter points (thresholds T, centre gates, min
score, max age / min hits) and the S scenes run in ONE compiled call, in one of two layouts
(``run.grid_layout``):

- "points" (:func:`points_layout`): the whole-batch tracker of :func:`mmot_jax.runner.batched`
  over the grid axis in chunks of ``sweep.chunk_size`` points (:func:`mmot_jax.tracker.map_scenes`,
  the same layout helper as for scenes; ``null`` vmaps all G points at once).
- "items" (:func:`items_layout`): the G x S (point, scene) pairs scanned one by one in
  ``run.grid_lanes`` independent scans, each item the pointwise run's own per-scene scan.

:func:`run_pointwise` is the independent path (one call per point) the equality check compares
against (:func:`compare_outputs`). Their measured costs are in benchmarks/RESULTS.md.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import runner, tracker
from mmot_jax.errors import InputError
from mmot_jax.settings import RunSettings
from mmot_jax.types import TrackerParams, TrackOutputs

# Traced TrackerParams leaves a grid axis may set, with their dtype. ``centre_gate`` ([C]) is set to
# the same value for every class; ``centre_gate_scale`` multiplies the per-class gates of the config.
SCALAR_LEAVES = {
    "threshold": jnp.float32, "min_score": jnp.float32, "max_age": jnp.int32, "min_hits": jnp.int32,
}
CLASS_LEAVES = ("centre_gate",)
SCALE_AXES = {"centre_gate_scale": "centre_gate"}
AXIS_NAMES = (*SCALAR_LEAVES, *CLASS_LEAVES, *SCALE_AXES)
OVERALL = "overall"



@dataclasses.dataclass(frozen=True)
class Grid:
    """A Cartesian grid of parameter values, flattened in C order (the last axis varies fastest).

    Attributes:
      names: axis names (``AXIS_NAMES``), one per axis.
      values: per axis, the [n_a] values.
    """

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.values)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.values else 0

    def points(self) -> list[dict[str, float]]:
        """[G] dicts {axis name: value} in flattened (C) order."""
        return [
            {n: _scalar(v) for n, v in zip(self.names, combo, strict=True)}
            for combo in itertools.product(*self.values)
        ]


def _scalar(v: Any) -> float | int:
    return int(v) if isinstance(v, np.integer | int) else float(v)


def axis_values(name: str, spec: Any) -> np.ndarray:
    """The values of one grid axis: a list, or ``{start, stop, num}`` (inclusive linspace).

    Raises:
      InputError: unknown axis name, empty or non-finite values, or a bad spec.
    """
    where = f"sweep.axes.{name}"
    if name not in AXIS_NAMES:
        raise InputError(f"{where}: unknown sweep axis; expected one of {list(AXIS_NAMES)}")
    if isinstance(spec, Mapping):
        keys = set(spec)
        if keys != {"start", "stop", "num"}:
            raise InputError(f"{where}: a range needs exactly start, stop, num; got {sorted(keys)}")
        values = np.linspace(float(spec["start"]), float(spec["stop"]), int(spec["num"]))
    elif isinstance(spec, Sequence) and not isinstance(spec, str):
        values = np.asarray([float(v) for v in spec])
    else:
        raise InputError(f"{where}: expected a list of values or {{start, stop, num}}, got {spec!r}")
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise InputError(f"{where}: needs at least one finite value, got {values.tolist()}")
    if name in ("max_age", "min_hits"):
        if not np.all(values == np.round(values)):
            raise InputError(f"{where}: integer parameter, got {values.tolist()}")
        values = values.astype(np.int64)
    return values


def make_grid(axes: Mapping[str, Any]) -> Grid:
    """Grid from ``{axis name: values spec}`` (config order = axis order)."""
    if not axes:
        raise InputError("sweep.axes: at least one axis is needed, e.g. "
                         "{threshold: {start: 2, stop: 20, num: 64}}")
    names = tuple(str(k) for k in axes)
    return Grid(names, tuple(axis_values(n, axes[n]) for n in names))


def capacity_extremes(grid: Grid, tracker: Any) -> dict[str, Any]:
    """The grid's largest max_age and lowest score floor (each the tracker's own when not an axis): the
    settings a track table sized from the data must hold at every point (:func:`tracker_config`)."""
    values = dict(zip(grid.names, grid.values, strict=True))
    max_age = int(np.max(values["max_age"])) if "max_age" in values else tracker.max_age
    min_score = float(np.min(values["min_score"])) if "min_score" in values else tracker.min_score
    return {"max_age": max_age, "min_score": min_score}


def point_params(base: TrackerParams, point: Mapping[str, float]) -> TrackerParams:
    """The scalar TrackerParams of one grid point (the config's params with the point's values set)."""
    updates: dict[str, jax.Array] = {}
    for name, value in point.items():
        if name in SCALAR_LEAVES:
            updates[name] = jnp.asarray(value, SCALAR_LEAVES[name])
        elif name in CLASS_LEAVES:
            updates[name] = jnp.full_like(getattr(base, name), value)
        else:
            leaf = SCALE_AXES[name]
            updates[leaf] = getattr(base, leaf) * jnp.float32(value)
    return base.replace(**updates)


def stack_params(base: TrackerParams, grid: Grid) -> TrackerParams:
    """TrackerParams with a leading grid axis G on every leaf (shared leaves broadcast)."""
    points = [point_params(base, p) for p in grid.points()]
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *points)


def points_layout(inputs: runner.TrackerInputs, run: RunSettings, chunk_size: int | None) -> Callable:
    """``(stacked params [G], dets [S], scene aux, shared aux) -> TrackOutputs[G, S, ...]``: the
    whole-batch tracker (scenes in ``run.batch_mode``) over the grid axis, ``chunk_size`` points
    vectorised together (None: all G; 1: a plain scan over the points)."""
    batch = runner.batched(inputs, run)

    def fn(stacked, dets, scene_aux, shared_aux):
        return tracker.map_scenes(lambda p: batch(p, dets, scene_aux, shared_aux), stacked, chunk_size)

    return fn


def items_layout(inputs: runner.TrackerInputs, lanes: int = 1) -> Callable:
    """``(stacked params [G], dets [S], scene aux [S], shared aux) -> TrackOutputs[G, S, ...]``.

    The G x S (point, scene) pairs are scanned one by one (no vmap), each item the same per-scene scan
    as the pointwise run's, with no extra loop level around it; ``lanes`` independent scans over
    disjoint item ranges, which XLA's CPU runtime may run on different cores at the same time.
    """

    def fn(stacked, dets, scene_aux, shared_aux):
        num_g = jax.tree.leaves(stacked)[0].shape[0]
        num_s = jax.tree.leaves(dets)[0].shape[0]
        take = lambda tree, j: jax.tree.map(lambda x: x[j], tree)  # noqa: E731

        def item(i):
            g, s = i // num_s, i % num_s
            return inputs.scene_fn(take(stacked, g), take(dets, s), take(scene_aux, s), shared_aux)

        ranges = [r for r in np.array_split(np.arange(num_g * num_s), int(lanes)) if r.size]
        outs = [tracker.map_scenes(item, jnp.asarray(r, jnp.int32), 1) for r in ranges]
        out = outs[0] if len(outs) == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *outs)
        return jax.tree.map(lambda x: x.reshape((num_g, num_s) + x.shape[1:]), out)

    return fn


def run_grid(
    inputs: runner.TrackerInputs, stacked: TrackerParams, dets: Any, run: RunSettings,
    chunk_size: int | None = None,
) -> tuple[TrackOutputs, dict[str, float]]:
    """The grid sweep: ONE compiled call over all grid points and scenes, in ``run.grid_layout``.

    Args:
      inputs: the per-scene tracker (:func:`mmot_jax.runner.baseline_inputs` / ``learned_inputs``).
      stacked: TrackerParams with a leading G axis (:func:`stack_params`).
      dets: Detections [S, T, N, ...] (NumPy or jnp).
      run: the layouts (grid_layout, grid_lanes; batch_mode for "points").
      chunk_size: "points" only: see :func:`points_layout`.
    Returns:
      (TrackOutputs with NumPy leaves [G, S, T, M, ...], {"compile_s", "run_s"}).
    """
    if run.grid_layout == "items":
        fn = items_layout(inputs, run.grid_lanes)
    else:
        fn = points_layout(inputs, run, chunk_size)
    dets = jax.tree.map(jnp.asarray, dets)
    return runner.timed_call(fn, stacked, dets, inputs.scene_aux, inputs.shared_aux)


def run_pointwise(
    inputs: runner.TrackerInputs, points: Sequence[TrackerParams], dets: Any, run: RunSettings
) -> tuple[list[TrackOutputs], dict[str, float]]:
    """The independent path: one whole-batch tracker call per grid point with its scalar params.

    The tracker is compiled once (the points share shapes) and called G times.

    Returns:
      ([G] TrackOutputs with NumPy leaves [S, T, M, ...], {"compile_s", "run_s"} (run_s: the whole loop)).
    """
    dets = jax.tree.map(jnp.asarray, dets)
    args = (dets, inputs.scene_aux, inputs.shared_aux)
    compiled, compile_s = runner.compile_timed(runner.batched(inputs, run), points[0], *args)
    outs = []
    t0 = time.perf_counter()
    for p in points:
        outs.append(jax.device_get(jax.block_until_ready(compiled(p, *args))))
    return outs, {"compile_s": compile_s, "run_s": time.perf_counter() - t0}


def take_point(outputs: TrackOutputs, g: int) -> TrackOutputs:
    """Grid point ``g`` of sweep outputs [G, S, ...] -> [S, ...]."""
    return jax.tree.map(lambda x: np.asarray(x)[g], outputs)


# Leaves that carry the tracker's decisions (compared bitwise) and the continuous state (compared to
# float32 rounding: XLA vectorises a batched grid axis with other kernels than the scalar call, which
# moves the Kalman algebra by an ulp, measured <= 1e-5 m on the tiny preset).
DISCRETE_LEAVES = ("track_id", "score", "label", "reported", "det_index", "overflow")
CONTINUOUS_LEAVES = ("box", "vel")


def compare_outputs(a: TrackOutputs, b: TrackOutputs, atol: float) -> dict:
    """Compare two TrackOutputs: decisions bitwise, boxes / velocities within ``atol``.

    Returns:
      {"equal": bool, "decisions_identical": bool, "mismatched_leaves": [...],
       "max_abs_diff": {leaf: float} (continuous leaves)}.
    """
    def leaf(tree: TrackOutputs, name: str, dtype: Any = None) -> np.ndarray:
        return np.asarray(getattr(tree, name), dtype)

    bad = [n for n in DISCRETE_LEAVES if not np.array_equal(leaf(a, n), leaf(b, n))]
    diff = {n: float(np.max(np.abs(leaf(a, n, np.float64) - leaf(b, n, np.float64)), initial=0.0))
            for n in CONTINUOUS_LEAVES}
    close = [n for n in CONTINUOUS_LEAVES if not diff[n] <= atol]
    return {"equal": not bad and not close, "decisions_identical": not bad, "mismatched_leaves": bad + close,
            "max_abs_diff": diff}


