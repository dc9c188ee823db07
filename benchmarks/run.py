"""Benchmark harness of mmot_jax: runs every benchmark, prints JSON lines, ``--record`` appends RESULTS.md.

Usage (from the repository root)::

    OPENBLAS_NUM_THREADS=1 JAX_PLATFORMS=cpu .venv/bin/python benchmarks/run.py --quick   # <= ~2 min
    OPENBLAS_NUM_THREADS=1 JAX_PLATFORMS=cpu .venv/bin/python benchmarks/run.py           # full
    .venv/bin/python benchmarks/run.py --only tracker_3d,stages                          # a subset
    .venv/bin/python benchmarks/run.py --quick --record   # ... and append the section to RESULTS.md
    .venv/bin/python benchmarks/run.py --list

Each suite runs in its own subprocess with a timeout (a hung XLA call — FACTS.md reports deadlocked
sharded scans, and jaxlib 0.10.2's LAPACK kernels deadlocked the unsharded tracker here until
mmot_jax.kalman switched to an unrolled Cholesky — costs that suite, not the run) and prints one JSON
object per line: ``name``, ``frames_per_s`` (or the relevant rate),
``compile_s``, ``reference``, ``ratio`` and sizes. The other owners' ``benchmarks/bench_*.py`` scripts
are run the same way and their JSON lines collected. With ``--record`` the records are appended as a
dated section (machine description + one table per group) to ``benchmarks/RESULTS.md``.

Units: a "frame" is one real scene-frame (frame_valid); frames/s = real scene-frames / steady seconds.
The ``e2e`` suite times whole commands in fresh processes instead (``e2e_cold_s``: empty compilation
cache, ``e2e_warm_s``: the same command again). The other workers use the persistent compilation cache
(``mmot_jax.compile_cache``), so their ``compile_s`` is a cache load on a rerun unless
``MMOT_JAX_CACHE=off``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402  (sets OPENBLAS_NUM_THREADS / JAX_PLATFORMS before jax is imported)

RUN_PY = Path(__file__).resolve()
PER_TRACK_NAME = "per_track_reference (S inverted once per track and frame, float64)"
NUMPY_NAME = "numpy_vectorised (benchmarks/numpy_vectorised.py, float64)"


@dataclasses.dataclass(frozen=True)
class Sizes:
    """Sizes of one mode (smoke: seconds in the test suite; quick: <= ~2 min; full: the issue's sizes)."""

    scenes: int  # S of the headline 150 x 40 workload
    frames: int  # T
    n: int  # detection slots N
    m: int  # track capacity M
    per_track_scenes: int  # scenes through the per-track oracle (its rate does not depend on S)
    numpy_scenes: int  # scenes through the vectorised NumPy tracker
    repeats: int
    batch_sweep: tuple[int, ...]
    n_sweep: tuple[int, ...]
    m_sweep: tuple[int, ...]
    sweep_scenes: int  # S of the N and M sweeps
    grid: int  # T-sweep grid points
    grid_scenes: int
    learned_scenes: int
    shard_scenes: tuple[int, ...]
    rss_sizes: tuple[tuple[int, int], ...]  # (S, N) for the peak-RSS subprocesses
    kitti: bool


MODES = {
    "smoke": Sizes(2, 6, 16, 32, 1, 2, 1, (1, 2), (16,), (32,), 2, 2, 2, 1, (2,), (), False),
    # quick: the NumPy references' rates do not depend on S (one and eight scenes keep it under 2 min)
    "quick": Sizes(16, 40, 128, 256, 1, 8, 3, (1, 8, 32), (32, 128), (128, 256), 8, 4, 8, 1, (8,),
                   ((8, 128),), True),
    # full: the learned suite on 32 scenes (five variants, three as slow as the dense form: ~7 min)
    "full": Sizes(150, 40, 128, 256, 10, 150, 5, (1, 8, 32, 150, 700), (16, 32, 64, 128, 256, 512),
                  (64, 128, 256, 512), 32, 8, 32, 32, (8, 32, 150), ((8, 128), (32, 128), (150, 128),
                                                                (32, 64), (32, 256)), True),
}


@dataclasses.dataclass
class Ctx:
    mode: str
    sizes: Sizes
    sink: list


# ---------------------------------------------------------------------------------------------
# Shared pieces


def _jax_tracker(cfg):
    """jit of the public ``track_batch`` for a fixed static config (validation skipped under jit)."""
    import jax

    from mmot_jax import tracker

    return jax.jit(lambda p, d: tracker.track_batch(p, d, cfg))


def _jax_lanes_tracker(cfg):
    """jit of ``track.py``'s program over packed lanes (the baseline's time-major lane function):
    ``(params, lane dets [T_lane, K, ...], reset [T_lane, K]) -> PackedOutputs [T_lane, K, ...]``."""
    import jax

    from mmot_jax import runner

    fn = runner.baseline_inputs(cfg).lanes
    return jax.jit(lambda p, d, r: fn(p, d, r, None), compiler_options=runner.LANE_COMPILER_OPTIONS)


def _time_jax(cfg, params, dets, repeats, pack: bool = False):
    """Compile + steady-state timing of the JAX tracker; returns the timing dict (``out`` as NumPy, in
    the scene layout). ``pack``: scenes of unequal length run packed into lanes (:mod:`mmot_jax.lanes`,
    ``run.pack_lanes`` of track.py), ``lanes`` = K in the result."""
    import jax
    import numpy as np
    import workloads as w

    from mmot_jax import lanes, tracker

    pj = w.to_device(params)
    layout = lanes.plan(np.asarray(dets.frame_valid)) if pack else None
    if layout is not None and layout.saves_frames:
        lane_dets, reset = lanes.pack(dets, layout)
        reset = w.to_device(reset)
        t = common.time_jitted(_jax_lanes_tracker(cfg), (pj, w.to_device(lane_dets), reset),
                               repeats=repeats)
        t["out"] = lanes.unpack(tracker.unpack_outputs(jax.tree.map(np.asarray, t["out"])), layout)
        t["lanes"] = layout.num_lanes
    else:
        t = common.time_jitted(_jax_tracker(cfg), (pj, w.to_device(dets)), repeats=repeats)
        t["out"] = jax.tree.map(np.asarray, t["out"])
        t["lanes"] = None
    t["memory"] = _memory(t["compiled"])
    return t


def _memory(compiled) -> dict:
    """XLA's buffer accounting of a compiled call (arguments, outputs, temporaries), bytes."""
    try:
        stats = compiled.memory_analysis()
    except Exception:  # noqa: BLE001  (not every backend implements it)
        return {}
    if stats is None:
        return {}
    return {"argument_bytes": int(stats.argument_size_in_bytes),
            "output_bytes": int(stats.output_size_in_bytes), "temp_bytes": int(stats.temp_size_in_bytes)}


def _assert_agree(name: str, agree: dict) -> None:
    """Same outputs before any ratio is reported: ids, reported flags and matched detections equal."""
    if not agree["exact"]:
        raise AssertionError(f"{name}: outputs differ from the JAX tracker: {agree}")


def _side_by_side(ctx: Ctx, group: str, params, dets, cfg, info: dict, numpy_scenes: int,
                  per_track_scenes: int, pack: bool = False) -> Iterator[dict]:
    """JAX vs the vectorised NumPy tracker vs the per-track oracle on the same detections and params."""
    import numpy as np
    import numpy_vectorised
    import per_track_reference as ptr
    import workloads as w

    s = ctx.sizes
    jx = _time_jax(cfg, params, dets, s.repeats, pack)
    frames = w.valid_frames(dets)
    jax_fps = frames / jx["steady_s"]
    shape = dict(S=int(dets.box.shape[0]), T=int(dets.box.shape[1]), N=int(dets.box.shape[2]), M=cfg.capacity)

    sub_np = w.scene_slice(dets, 0, numpy_scenes)
    t_np = common.time_host(lambda: numpy_vectorised.track_batch(params, sub_np, cfg), repeats=1)
    jax_sub = w.scene_slice(jx["out"], 0, numpy_scenes)
    agree_np = ptr.agreement(jax_sub, t_np["out"], sub_np.frame_valid)
    _assert_agree("numpy_vectorised", agree_np)
    np_fps = w.valid_frames(sub_np) / t_np["steady_s"]

    sub_pt = w.scene_slice(dets, 0, per_track_scenes)
    t_pt = common.time_host(lambda: ptr.track_batch(params, sub_pt, cfg), repeats=1)
    agree_pt = ptr.agreement(w.scene_slice(jx["out"], 0, per_track_scenes), t_pt["out"], sub_pt.frame_valid)
    _assert_agree("per_track_reference", agree_pt)
    pt_fps = w.valid_frames(sub_pt) / t_pt["steady_s"]

    dev = common.device_name()
    mem = jx["memory"]
    yield common.record(
        f"{group}/jax_f32", jax_fps, jx["compile_s"], reference=PER_TRACK_NAME, ratio=jax_fps / pt_fps,
        ratio_vs_numpy_vectorised=jax_fps / np_fps, steady_s=jx["steady_s"], frames=frames, device=dev,
        dtype="float32", **shape, **info, overflow=int(np.asarray(jx["out"].overflow).sum()),
        device_bytes_per_scene=sum(mem.values()) / shape["S"] if mem else None,
        box_max_abs_vs_per_track=agree_pt["box_max_abs"], lanes=jx["lanes"])
    yield common.record(
        f"{group}/numpy_vectorised", np_fps, 0.0, reference="jax_f32 (same run)", ratio=np_fps / jax_fps,
        steady_s=t_np["steady_s"], frames=w.valid_frames(sub_np), device="cpu:numpy", dtype="float64",
        **{**shape, "S": numpy_scenes}, agree_ids=agree_np["ids"], box_max_abs=agree_np["box_max_abs"])
    yield common.record(
        f"{group}/per_track", pt_fps, 0.0, reference="jax_f32 (same run)", ratio=pt_fps / jax_fps,
        steady_s=t_pt["steady_s"], frames=w.valid_frames(sub_pt), device="cpu:python", dtype="float64",
        **{**shape, "S": per_track_scenes}, agree_ids=agree_pt["ids"], box_max_abs=agree_pt["box_max_abs"])


# ---------------------------------------------------------------------------------------------
# Suites (each runs in its own subprocess; see SUITES)


def suite_tracker_3d(ctx: Ctx) -> Iterator[dict]:
    """Headline: the nuScenes-val-sized batch (150 x 40, N = 128, M = 256), side by side."""
    import workloads as w

    s = ctx.sizes
    dets, info = w.synthetic_nuscenes(s.scenes, s.frames, capacity=s.n, density=1.0 if s.n >= 64 else None)
    rows = list(_side_by_side(ctx, "tracker_3d", w.nuscenes_params(), dets, w.config_for(s.m), info,
                              min(s.numpy_scenes, s.scenes), min(s.per_track_scenes, s.scenes)))
    yield from rows
    yield _full_covariance_row(ctx, dets, rows[0])
    yield _class_blocks(dets, w.nuscenes_params(), s.m)


def _full_covariance_row(ctx: Ctx, dets, axes: dict) -> dict:
    """The same JAX tracker with full 11 x 11 covariances (``covariance="full"``, the form of both
    references) on the same batch: how much of the ratio the factored filter accounts for."""
    import numpy as np
    import workloads as w

    cfg = w.config_for(ctx.sizes.m, covariance="full")
    jx = _time_jax(cfg, w.nuscenes_params(), dets, ctx.sizes.repeats)
    fps = w.valid_frames(dets) / jx["steady_s"]
    return common.record(
        "tracker_3d/jax_f32_full_cov", fps, jx["compile_s"], reference="jax_f32 (axis-block form, same run)",
        ratio=fps / axes["frames_per_s"], steady_s=jx["steady_s"], device=common.device_name(),
        dtype="float32", S=int(dets.box.shape[0]), M=cfg.capacity,
        overflow=int(np.asarray(jx["out"].overflow).sum()),
        note="full 11 x 11 covariances, as the per-track and vectorised NumPy references keep them")


def _class_blocks(dets, params, m: int) -> dict:
    """What class-partitioned slot blocks would size to on this workload (host arithmetic, no run).

    Each class c would get its own detection block N_c (its most detections in a frame) and slot block
    M_c (its own live-track bound, ``lifecycle.sized_capacity`` on its detections). The pairwise work
    becomes sum_c N_c M_c instead of N M, but the per-track work (predict, innovation factors,
    update, birth) runs over sum_c M_c slots instead of the joint table's M: the classes' worst frames
    do not coincide, so their bounds add up to more than the joint bound.
    """
    import numpy as np

    from mmot_jax import lifecycle

    label, valid, fv = np.asarray(dets.label), np.asarray(dets.valid, bool), np.asarray(dets.frame_valid)
    active = lifecycle.active_detections(dets, float(np.asarray(params.min_score)))
    max_age = int(np.max(np.asarray(params.max_age)))
    n_c, m_c = [], []
    for c in range(int(label[valid].max(initial=-1)) + 1):
        n_c.append(int((valid & (label == c)).sum(-1).max()))
        m_c.append(lifecycle.sized_capacity(active & (label == c), fv, max_age))
    n = int(valid.shape[-1])
    pairs = sum(a * b for a, b in zip(n_c, m_c, strict=True))
    return common.record(
        "tracker_3d/class_blocks", None, None, N=n, M=m,
        joint_capacity=lifecycle.sized_capacity(active, fv, max_age),
        class_N=n_c, class_M=m_c, sum_class_N=sum(n_c), sum_class_M=sum(m_c),
        pairwise_work_vs_joint=pairs / (n * m), per_track_work_vs_joint=sum(m_c) / m,
        note="class-partitioned blocks sized from the data, per class with the joint table's rule: "
             "pairwise work sum N_c M_c / (N M), per-track work sum M_c / M")


def suite_kitti_car(ctx: Ctx) -> Iterator[dict]:
    """KITTI Car val (PointRCNN, 11 sequences, no detector velocity), side by side."""
    import workloads as w

    if not ctx.sizes.kitti:
        return
    loaded = w.kitti_car_val()
    if loaded is None:
        yield common.record("kitti_car/skipped", None, None, note="mmot_jax.data.kitti or the data missing")
        return
    dets, info = loaded
    info = {k: v for k, v in info.items() if k != "classes"}
    s_n = dets.box.shape[0]
    # Quick mode: the NumPy and per-track trackers see the first two sequences only (their rates do
    # not depend on how many sequences run); the full run sends all 11 through every tracker.
    sub = s_n if ctx.mode == "full" else min(2, s_n)
    # packed into lanes as track.py runs them (run.pack_lanes: 4 lanes of 1,059 frames for val)
    yield from _side_by_side(ctx, "kitti_car", w.kitti_params(), dets, w.config_for(64, num_classes=3), info,
                             sub, sub, pack=True)


def _scaling_point(ctx: Ctx, group: str, s_n: int, n: int, m: int, **extra) -> dict:
    import numpy as np
    import workloads as w

    dets, info = w.synthetic_nuscenes(s_n, ctx.sizes.frames, capacity=n, seed=1)
    jx = _time_jax(w.config_for(m), w.nuscenes_params(), dets, max(1, ctx.sizes.repeats - 2))
    frames = w.valid_frames(dets)
    mem = jx["memory"]
    return common.record(
        group, frames / jx["steady_s"], jx["compile_s"], steady_s=jx["steady_s"], S=s_n, T=ctx.sizes.frames,
        N=n, M=m, device=common.device_name(), dtype="float32",
        dets_per_frame_mean=info["dets_per_frame_mean"],
        overflow=int(np.asarray(jx["out"].overflow).sum()), **extra,
        device_bytes_per_scene=sum(mem.values()) / s_n if mem else None,
        temp_bytes=mem.get("temp_bytes"))


def suite_scale_batch(ctx: Ctx) -> Iterator[dict]:
    """Throughput vs the number of scenes S (N = 128, M = 256)."""
    s = ctx.sizes
    for s_n in s.batch_sweep:
        yield _scaling_point(ctx, f"scale_batch/S={s_n}", s_n, s.n, s.m)


def suite_scale_n(ctx: Ctx) -> Iterator[dict]:
    """Throughput vs detections per frame N (density scaled so ~70 % of the slots are used; M = 2 N)."""
    s = ctx.sizes
    for n in s.n_sweep:
        yield _scaling_point(ctx, f"scale_n/N={n}", s.sweep_scenes, n, 2 * n)


def suite_scale_m(ctx: Ctx) -> Iterator[dict]:
    """Throughput vs track capacity M at N = 128 (overflow = births that did not fit)."""
    s = ctx.sizes
    for m in s.m_sweep:
        yield _scaling_point(ctx, f"scale_m/M={m}", s.sweep_scenes, s.n, m)


STAGE_WARMUP_FRAMES = 10  # frames tracked before the timed step, so the table holds a mid-scene load


def suite_stages(ctx: Ctx) -> Iterator[dict]:
    """Where the time of one step goes: each stage jitted alone, vmapped over S scenes, mid-scene state.

    Stages (one scene each, vmapped over S, fed the real intermediate values of the same frame):
    predict (Kalman predict of all M slots), distance (innovation covariances + Mahalanobis [N, M] by
    whitening), matching (gating + greedy top_k walk), update (Joseph update of the matched slots),
    birth (deletion, slot allocation, new tracks, reporting), and the whole ``tracker.step`` for scale.
    """
    import jax
    import jax.numpy as jnp
    import workloads as w

    from mmot_jax import distances, lifecycle, matching, tracker

    s = ctx.sizes
    k = min(STAGE_WARMUP_FRAMES, s.frames - 1)
    dets, _ = w.synthetic_nuscenes(s.scenes, s.frames, capacity=s.n, density=1.0 if s.n >= 64 else None)
    cfg = w.config_for(s.m)
    p = w.to_device(w.nuscenes_params())
    dj = w.to_device(dets)

    def after(prm, d):
        st = tracker.init_state(prm, cfg)
        st, _ = jax.lax.scan(lambda c, f: tracker.step(prm, c, f, cfg), st, jax.tree.map(lambda x: x[:k], d))
        return st

    state = jax.jit(jax.vmap(after, in_axes=(None, 0)))(p, dj)
    frame = jax.tree.map(lambda x: x[:, k], dj)

    def predict(prm, st):
        return lifecycle.predict_tracks(st, prm.Q)

    def distance(prm, st, fr):
        obs = jnp.concatenate([fr.box, fr.vel], -1)
        o_hat, cov, linv = lifecycle.innovation_factors(st, prm.R, prm.obs_mask)
        return distances.mahalanobis_matrix_table(obs, o_hat, linv, prm.obs_mask), linv

    def match(prm, st, fr, cost):
        active = fr.valid & (fr.score >= prm.min_score)
        gate = distances.gate_for(cfg.distance, prm.threshold, prm.centre_gate, st.label)
        adm = distances.admissible_pairs(cost, gate, fr.label, active, st.label, st.valid)
        return matching.match(cfg.matcher, cost, adm)  # as tracker.step: no INF_COST mask

    def update(prm, st, fr, t2d, linv):
        obs = jnp.concatenate([fr.box, fr.vel], -1)
        return lifecycle.update_matched(st, t2d, obs, fr.score, linv, prm.obs_mask)

    def birth(prm, st, fr, d2t):
        obs = jnp.concatenate([fr.box, fr.vel], -1)
        st = lifecycle.delete_dead(st, prm.max_age)
        want = fr.valid & (fr.score >= prm.min_score) & (d2t == matching.UNMATCHED)
        st, born, overflow = lifecycle.birth(st, want, obs, fr.score, fr.label, prm.P0, prm.obs_mask)
        return st, lifecycle.reported(st, prm.max_age, prm.min_hits), born

    def whole(prm, st, fr):
        return tracker.step(prm, st, fr, cfg)

    def batched(fn, n_args):
        return jax.jit(jax.vmap(fn, in_axes=(None,) + (0,) * n_args))

    repeats = max(3, s.repeats)
    timings = {}
    t = common.time_jitted(batched(predict, 1), (p, state), repeats=repeats)
    timings["predict"], pred = t, t["out"]
    t = common.time_jitted(batched(distance, 2), (p, pred, frame), repeats=repeats)
    timings["distance"], (cost, linv) = t, t["out"]
    t = common.time_jitted(batched(match, 3), (p, pred, frame, cost), repeats=repeats)
    timings["matching"], (d2t, t2d) = t, t["out"]
    t = common.time_jitted(batched(update, 4), (p, pred, frame, t2d, linv), repeats=repeats)
    timings["update"], upd = t, t["out"]
    timings["birth"] = common.time_jitted(batched(birth, 3), (p, upd, frame, d2t), repeats=repeats)
    timings["step"] = common.time_jitted(batched(whole, 2), (p, state, frame), repeats=repeats)
    total = sum(v["steady_s"] for key, v in timings.items() if key != "step")
    live = float(jnp.mean(jnp.sum(state.valid, -1)))
    admissible = float(jnp.mean(jnp.sum(cost < p.threshold, axis=(-1, -2))))
    for key, v in timings.items():
        yield common.record(
            f"stages/{key}", s.scenes / v["steady_s"], v["compile_s"],
            reference="sum of the five stages" if key != "step" else "sum of the five stages",
            ratio=v["steady_s"] / total, ms_per_batch_step=1e3 * v["steady_s"],
            us_per_scene_frame=1e6 * v["steady_s"] / s.scenes, S=s.scenes, N=s.n, M=s.m,
            live_tracks_mean=live, pairs_below_T_mean=admissible, device=common.device_name())


def suite_tsweep(ctx: Ctx) -> Iterator[dict]:
    """The vmapped threshold sweep: G grid points x S scenes in one compiled call."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import workloads as w

    from mmot_jax import tracker

    s = ctx.sizes
    dets, info = w.synthetic_nuscenes(s.grid_scenes, s.frames, capacity=s.n, seed=2)
    cfg = w.config_for(s.m)
    base = w.to_device(w.nuscenes_params())
    grid = jnp.linspace(3.0, 15.0, s.grid)
    stacked = jax.vmap(lambda t: base.replace(threshold=t))(grid)
    fn = jax.jit(lambda ps, d: jax.vmap(lambda p: tracker.track_batch(p, d, cfg).reported.sum())(ps))
    dj = w.to_device(dets)
    t = common.time_jitted(fn, (stacked, dj), repeats=max(1, s.repeats - 2))
    one = common.time_jitted(_jax_tracker(cfg), (base, dj), repeats=max(1, s.repeats - 2))
    points = s.grid * s.grid_scenes
    rate = points / t["steady_s"]
    single = s.grid_scenes / one["steady_s"]
    yield common.record(
        "tsweep/vmap", rate, t["compile_s"], rate_key="grid_scenes_per_s",
        reference="one threshold, same scenes (same run), grid_scenes/s", ratio=rate / single,
        frames_per_s_equiv=points * s.frames / t["steady_s"], G=s.grid, S=s.grid_scenes, T=s.frames, N=s.n,
        M=s.m, steady_s=t["steady_s"], device=common.device_name(),
        reported_per_point=np.asarray(t["out"]).tolist())


LATENT_DIM = 32  # compact per-detection latents lifted to F3D / F2D by the synthetic feature source


def learned_flops_per_frame(cfg, n: int, m: int) -> dict[str, float]:
    """Analytic multiply-add count x 2 of the learned path per frame (dominant terms).

    Per detection: G1 (F2D -> hidden -> C*S*S), the det- and track-side 3x3-conv projections of G2 and G3
    and G4's conv (each C*S*S*K); per (detection, track) pair: the MLP after the broadcast add of G2 and
    G3 (K -> hidden -> 1, two of them).
    """
    c, sp, k, h = cfg.f3d_channels, cfg.f3d_size, cfg.conv_channels, cfg.mlp_hidden
    flat = c * sp * sp
    per_det = 0.0
    if cfg.mode == "2d3d":
        per_det += cfg.f2d_dim * cfg.g1_hidden + cfg.g1_hidden * flat
    per_det += (4 * cfg.use_dc + cfg.use_ti) * flat * k + cfg.use_ti * (k * h + h)
    per_pair = 2 * cfg.use_dc * (k * h + h)
    return {"per_detection": 2 * per_det * n, "pairwise": 2 * per_pair * n * m,
            "total": 2 * (per_det * n + per_pair * n * m)}


def learned_flops_listed(cfg, n: int, pairs: int) -> dict[str, float]:
    """As :func:`learned_flops_per_frame` for the tracking form: the folded encoder (G1's hidden layer,
    then one [H1 + C S S] x [J K] product per detection, ``mmot_jax.nn.modules.fold_encoder``) and the
    pairwise MLPs on a list of ``pairs`` candidate pairs."""
    c, sp, k, h = cfg.f3d_channels, cfg.f3d_size, cfg.conv_channels, cfg.mlp_hidden
    flat = c * sp * sp
    width = (4 * cfg.use_dc + cfg.use_ti) * k
    per_det = (cfg.f2d_dim * cfg.g1_hidden + cfg.g1_hidden * width if cfg.mode == "2d3d" else 0)
    per_det += flat * width + cfg.use_ti * (k * h + h)
    per_pair = 2 * cfg.use_dc * (k * h + h)
    return {"per_detection": 2 * per_det * n, "pairwise": 2 * per_pair * pairs,
            "total": 2 * (per_det * n + per_pair * pairs)}


def _candidate_pairs(dets, out, min_score: float):
    """[S, T] same-class (active detection, live track) pairs of each frame: the detections of class c
    times the class-c tracks live after the previous frame (what the cost hook lists)."""
    import numpy as np

    active = np.asarray(dets.valid, bool) & (np.asarray(dets.score) >= np.float32(min_score))
    label, live, trk_label = np.asarray(dets.label), np.asarray(out.track_id) >= 0, np.asarray(out.label)
    counts = np.zeros(active.shape[:2], np.int64)
    for c in np.unique(label[active]):
        before = (live & (trk_label == c)).sum(-1)
        before = np.concatenate([np.zeros_like(before[:, :1]), before[:, :-1]], axis=1)
        counts += (active & (label == c)).sum(-1) * before
    return counts


def _pooled_blocks(counts, block: int, size: int, chunk: int):
    """Rows per scene computed by ``pair_lists.map_gathered_prefix`` for ``counts`` [S, T] used rows of
    per-scene lists of ``size`` rows, ``chunk`` scenes vectorised together: each chunk pools its scenes'
    prefixes and runs ceil(sum / block) blocks (``map_prefix`` over the pooled list). [chunks, T]."""
    import numpy as np

    counts = np.asarray(counts)
    out = []
    for i in range(0, len(counts), chunk):
        group = counts[i:i + chunk]
        pooled = group.shape[0] * size
        b = min(block, pooled)
        rows = np.minimum(-(-group.sum(axis=0) // b) * b, pooled)
        out.append(rows / group.shape[0])
    return np.stack(out)


def suite_learned(ctx: Ctx) -> Iterator[dict]:
    """Learned path (G1-G4 at the paper's feature sizes) inside the tracker, as track.py runs it
    (``runner.learned_inputs`` + ``runner.batched``): the dense form of the previous release (every
    N x M pair, the modules' own encoder) against the default (the folded encoder, G2 / G3 on the
    candidate pairs of a budget sized from the data) and a D_mah-gated list with a small budget, whose
    audit counts the admissible pairs it loses; FLOPs per frame; outputs compared with the dense form."""
    import jax
    import numpy as np
    import workloads as w

    from mmot_jax import runner
    from mmot_jax.data.features import SyntheticFeatureSource
    from mmot_jax.nn import learned_tracker as lt
    from mmot_jax.nn import modules as mod
    from mmot_jax.nn import pair_lists as pl
    from mmot_jax.nn import train as train_lib
    from mmot_jax.nn.inputs import FeatureInputs
    from mmot_jax.settings import RunSettings

    s = ctx.sizes
    s_n = s.learned_scenes
    paper = mod.ModelConfig() if ctx.mode != "smoke" else mod.ModelConfig(
        f3d_channels=16, f2d_dim=38, g1_hidden=32, conv_channels=8, mlp_hidden=8)
    # ~3-8 GFLOP per frame at the paper's sizes: quick mode tracks 10 frames (the rate is per frame).
    frames = s.frames if ctx.mode == "full" else min(s.frames, 10)
    dets, info = w.synthetic_nuscenes(s_n, frames, capacity=s.n, density=1.0 if s.n >= 64 else None, seed=6)
    cfg = w.config_for(s.m)
    rng = np.random.default_rng(6)
    lead = dets.valid.shape
    latents = {"latent3d": rng.normal(size=lead + (LATENT_DIM,)).astype(np.float32),
               "latent2d": rng.normal(size=lead + (LATENT_DIM,)).astype(np.float32),
               "camera": rng.integers(-1, 6, size=lead).astype(np.int32)}
    source = SyntheticFeatureSource.create(0, LATENT_DIM, LATENT_DIM, paper.f3d_channels, paper.f3d_size,
                                           paper.f2d_dim - 6, 6)
    model_params = mod.init_params(jax.random.PRNGKey(0), paper)
    # G3's output layer starts at zero (alpha = beta = 0: D = D_mah exactly); random output weights make
    # the learned cost depart from D_mah, so that "equal to the dense form" is a real check.
    g3_out = model_params["g3"]["trunk"]["out"]
    g3_out["kernel"] = 0.3 * jax.random.normal(jax.random.PRNGKey(3), g3_out["kernel"].shape)
    feats = FeatureInputs(latents, train_lib.SourceFeatures(), source, paper.f3d_shape, paper.f2d_dim,
                          "synthetic latents")
    params = w.to_device(w.nuscenes_params())
    base = lt.LearnedModel(model_params, paper, {})
    t0 = time.perf_counter()
    common.block(base.tracking_params)  # formed once per model (a user's load), outside the timed call
    fold_s = time.perf_counter() - t0
    # what track.py's learned path does (experiments_lib.learned.sized_for_data): the valid detections
    # encoded before each scene's scan, the pair budget sized from the data
    sized = base.sized_encoder(dets)
    exact = sized.sized_pairs(dets, cfg, int(params.max_age), float(params.min_score))
    gated = pl.PairPlan(budget=1024, gate_scale=2.0)
    variants = [("learned/dense_previous", pl.DENSE, False,
                 "every N x M pair, the modules' own encoder (the previous release)"),
                ("learned/dense_folded", pl.DENSE, True,
                 "every N x M pair, the folded encoder on the valid detections (the pair lists' reference)"),
                ("learned/g1_g4_paper_sizes", exact.pairs, True,
                 "default: folded encoder on the valid detections, every candidate pair (sized budget)"),
                ("learned/gated_list", gated, True, "folded encoder, D_mah < 2T, 1,024 pairs per frame"),
                ("learned/gated_list_audit", dataclasses.replace(gated, audit=True), True,
                 "the gated list's check: the dense form computed too, its lost admissible pairs counted "
                 "(not a speed figure)")]
    n_frames = w.valid_frames(dets)
    base_3d = common.time_jitted(_jax_tracker(cfg), (params, w.to_device(dets)), repeats=1)
    base_fps = n_frames / base_3d["steady_s"]
    outs: dict = {}

    def differing(a, b) -> int:
        """Entries of det_index and track_id that differ between two runs."""
        return sum(int((np.asarray(getattr(a, f)) != np.asarray(getattr(b, f))).sum())
                   for f in ("det_index", "track_id"))

    for name, plan, folded, what in variants:
        model = (sized if folded else base).with_pairs(plan)
        inputs = runner.learned_inputs(model, feats, cfg)
        shared = inputs.shared_aux if folded else (model_params, source)
        fn = jax.jit(runner.batched(inputs, RunSettings()))
        args = (params, w.to_device(dets), w.to_device(inputs.scene_aux), shared)
        # The full 150-scene batch runs minutes per call: no untimed warm-up call there.
        t = common.time_jitted(fn, args, repeats=1, warmup=ctx.mode != "full")
        out = t["out"]
        fps = n_frames / t["steady_s"]
        outs[name] = out
        # the pair lists against the dense form with the same encoder; the folded encoder against the
        # previous release (float32 rounding of the fold can flip a near-tie)
        reference = "learned/dense_folded" if folded and name != "learned/dense_folded" else None
        same = None if reference is None else differing(outs[reference], out) == 0
        previous = outs["learned/dense_previous"]
        vs_previous = None if name == "learned/dense_previous" else differing(previous, out)
        # the work the program really does per frame: every N x M pair, or the blocks of pairs that a
        # vectorised chunk's pooled candidate pairs fill; the N slots encoded in the scan, or the blocks
        # of a chunk's valid detections before it
        candidates = _candidate_pairs(dets, out, float(params.min_score))
        chunk = runner.scene_chunk(inputs, RunSettings()) or s_n  # the chunk the timed program ran
        listed = (s.n * s.m if plan.budget is None
                  else _pooled_blocks(candidates, plan.block, plan.budget, chunk).mean())
        if model.encode_rows is None:
            rows = s.n
        else:  # a chunk's valid detections are encoded together (learned_tracker.track_chunk)
            valid_s = np.asarray(dets.valid).reshape(s_n, -1).sum(-1)
            totals = np.array([valid_s[i:i + chunk].sum() for i in range(0, s_n, chunk)])
            rows = (-(-totals // lt.ENCODE_BLOCK) * lt.ENCODE_BLOCK).sum() / (s_n * frames)
        est = (learned_flops_listed(paper, rows, listed) if folded
               else learned_flops_per_frame(paper, s.n, s.m))
        yield common.record(
            name, fps, t["compile_s"], reference="3D path, same detections (same run)",
            ratio=fps / base_fps, baseline_frames_per_s=base_fps, steady_s=t["steady_s"], S=s_n, T=frames,
            scene_chunk=chunk, real_frames=n_frames, N=s.n, M=s.m, variant=what,
            pair_budget=plan.budget, pair_gate_scale=plan.gate_scale, fold_s=fold_s if folded else None,
            encode_rows=model.encode_rows, valid_detections=int(np.asarray(dets.valid).sum()),
            pair_overflow=pl.overflow_total(out), lost_admissible_pairs=(
                pl.overflow_total(out) if plan.audit else None),
            ids_equal_dense=same, differing_ids_vs_previous=vs_previous,
            candidate_pairs_per_frame_mean=float(candidates.mean()), pairs_computed_per_frame=float(listed),
            rows_encoded_per_frame=float(rows),
            device=common.device_name(), params=mod.count_params(model_params),
            gflop_per_frame_analytic=est["total"] / 1e9, gflop_per_frame_pairwise=est["pairwise"] / 1e9,
            achieved_gflop_per_s=est["total"] * fps / 1e9, mode=paper.mode)


def suite_dtype(ctx: Ctx) -> Iterator[dict]:
    """float32 vs float64 (needs x64: the parent runs this suite with JAX_ENABLE_X64=1)."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import workloads as w

    s = ctx.sizes
    if not jax.config.jax_enable_x64:
        raise RuntimeError("suite dtype needs JAX_ENABLE_X64=1")
    s_n = min(s.scenes, 32)
    dets, _ = w.synthetic_nuscenes(s_n, s.frames, capacity=s.n, seed=3)
    cfg = w.config_for(s.m)
    res = {}
    for dtype in (jnp.float32, jnp.float64):
        params = w.nuscenes_params(dtype=np.dtype(dtype))
        fn = _jax_tracker(cfg)
        pj, dj = w.to_device(params), w.to_device(dets, dtype=np.dtype(dtype))
        res[dtype] = common.time_jitted(fn, (pj, dj), repeats=max(1, s.repeats - 2))
    frames = w.valid_frames(dets)
    o32, o64 = (jax.tree.map(np.asarray, res[d]["out"]) for d in (jnp.float32, jnp.float64))
    same_ids = float((o32.track_id == o64.track_id)[np.asarray(dets.frame_valid)].mean())
    f32 = frames / res[jnp.float32]["steady_s"]
    for dtype, name in ((jnp.float32, "float32"), (jnp.float64, "float64")):
        fps = frames / res[dtype]["steady_s"]
        yield common.record(f"dtype/{name}", fps, res[dtype]["compile_s"], reference="float32 (same run)",
                            ratio=fps / f32, S=s_n, T=s.frames, N=s.n, M=s.m, device=common.device_name(),
                            ids_equal_to_float32=same_ids)


def suite_memory(ctx: Ctx) -> Iterator[dict]:
    """Peak RSS of a fresh process per (S, N) — each point its own subprocess (ru_maxrss is monotone)."""
    for s_n, n in ctx.sizes.rss_sizes:
        recs = _run_worker("rss_point", ctx.mode, timeout=600, extra=[f"--S={s_n}", f"--N={n}"])
        yield from recs


def worker_rss_point(ctx: Ctx, s_n: int, n: int) -> Iterator[dict]:
    """One peak-RSS point: import, build, compile and run the tracker once (no repeats)."""
    import jax
    import workloads as w

    rss0 = common.peak_rss_mib()
    dets, _ = w.synthetic_nuscenes(s_n, ctx.sizes.frames, capacity=n, seed=4)
    m = 2 * n
    fn = _jax_tracker(w.config_for(m))
    pj, dj = w.to_device(w.nuscenes_params()), w.to_device(dets)
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(pj, dj))
    first = time.perf_counter() - t0
    yield common.record(
        f"memory/S={s_n},N={n}", common.peak_rss_mib(), None, rate_key="peak_rss_mib",
        rss_mib_after_import=rss0, first_call_s=first, S=s_n, T=ctx.sizes.frames, N=n, M=m,
        input_bytes_per_scene=common.tree_nbytes(dj) / s_n,
        output_bytes_per_scene=common.tree_nbytes(out) / s_n,
        **_memory(fn.lower(pj, dj).compile()))


def suite_sharding(ctx: Ctx) -> Iterator[dict]:
    """Scenes sharded over 2 forced host devices (XLA_FLAGS); each size its own subprocess with a timeout."""
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = {"XLA_FLAGS": flags.strip()}
    for s_n in ctx.sizes.shard_scenes:
        timeout = 400 if ctx.mode != "full" else 900  # a hang guard; compiles take minutes under load
        recs = _run_worker("shard_point", ctx.mode, timeout=timeout, extra=[f"--S={s_n}"], env=env)
        yield from recs


def worker_shard_point(ctx: Ctx, s_n: int) -> Iterator[dict]:
    """One sharding point: the same batch on one device and sharded over all (forced) host devices."""
    import jax
    import numpy as np
    import workloads as w
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    s = ctx.sizes
    devices = jax.devices()
    dets, _ = w.synthetic_nuscenes(s_n, s.frames, capacity=s.n, seed=5)
    cfg = w.config_for(s.m)
    params = w.to_device(w.nuscenes_params())
    frames = w.valid_frames(dets)
    single = common.time_jitted(_jax_tracker(cfg), (params, w.to_device(dets)), repeats=max(1, s.repeats - 2))
    mesh = Mesh(np.array(devices), ("scenes",))
    shard = NamedSharding(mesh, PartitionSpec("scenes"))
    repl = NamedSharding(mesh, PartitionSpec())
    dj = jax.device_put(w.to_device(dets), shard)
    pj = jax.device_put(params, repl)
    sharded = common.time_jitted(_jax_tracker(cfg), (pj, dj), repeats=max(1, s.repeats - 2))
    same = bool(np.array_equal(np.asarray(single["out"].track_id), np.asarray(sharded["out"].track_id)))
    one_fps = frames / single["steady_s"]
    for name, t in (("one_device", single), (f"sharded_{len(devices)}", sharded)):
        fps = frames / t["steady_s"]
        yield common.record(f"sharding/S={s_n},{name}", fps, t["compile_s"],
                            reference="one_device (same run)", ratio=fps / one_fps, S=s_n, T=s.frames,
                            N=s.n, M=s.m, devices=len(devices), outputs_equal=same, status="ok")


def suite_xla_flags(ctx: Ctx) -> Iterator[dict]:
    """The tracker with XLA's multi-threaded Eigen pool on (the default) and off (MMOT_BENCH_EIGEN_THREADS=0).

    Each arm is a fresh subprocess with a timeout: with the pool on, executions were seen to hang.
    """
    base = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split() if "multi_thread_eigen" not in f)
    arms = (("eigen_threads_on", {"XLA_FLAGS": base, "MMOT_BENCH_EIGEN_THREADS": "1"}),
            ("eigen_threads_off", {"XLA_FLAGS": (base + " " + common.EIGEN_OFF_FLAG).strip()}))
    s_n = min(ctx.sizes.scenes, 32)
    for label, env in arms:
        yield from _run_worker("jax_point", ctx.mode, timeout=SUITE_TIMEOUT_S[ctx.mode] / 2,
                               extra=[f"--S={s_n}", f"--N={ctx.sizes.n}", f"--label={label}"], env=env)


def worker_jax_point(ctx: Ctx, s_n: int, n: int, label: str) -> Iterator[dict]:
    """One JAX tracker point (M = 2 N) in this process's XLA settings."""
    rec = _scaling_point(ctx, f"xla_flags/{label}", s_n, n, 2 * n, xla_flags=os.environ.get("XLA_FLAGS", ""))
    yield rec


# ---------------------------------------------------------------------------------------------
# End to end: whole commands as a user runs them, with an empty and a warm compilation cache

E2E_KITTI = ["data=kitti", "data.split=val", "data.category=Car"]


def _timed_command(cmd: list[str], env: dict, timeout: float) -> tuple[float, str]:
    """Wall seconds of one command in a fresh process (raises with its stderr tail on failure)."""
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=common.REPO,
                          env={**os.environ, **env})
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[1:3])}: exit {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return wall, proc.stdout


def suite_e2e(ctx: Ctx) -> Iterator[dict]:
    """KITTI Car val end to end: experiments/track.py (cold, warm cache) vs the NumPy trackers' commands."""
    import json
    import tempfile

    import workloads as w

    if not ctx.sizes.kitti:
        return
    if w.kitti_car_val() is None:
        yield common.record("e2e/skipped", None, None, note="KITTI data missing")
        return
    timeout = SUITE_TIMEOUT_S[ctx.mode] / 4
    with tempfile.TemporaryDirectory(prefix="mmot_e2e_") as tmp:
        env = {"MMOT_JAX_CACHE": str(Path(tmp) / "jax")}  # empty: the first run compiles everything
        runs = {}
        for label in ("cold", "warm"):
            out = Path(tmp) / label
            cmd = [sys.executable, "experiments/track.py", *E2E_KITTI, f"hydra.run.dir={out}"]
            wall, _ = _timed_command(cmd, env, timeout)
            runs[label] = (wall, json.loads((out / "summary.json").read_text()))
        refs = {}
        # quick: the per-track command only (the vectorised one is slower on KITTI's small frames)
        for form in ("per_track",) if ctx.mode == "quick" else ("per_track", "numpy_vectorised"):
            script = "per_track_reference.py" if form == "per_track" else "numpy_vectorised.py"
            cmd = [sys.executable, str(common.BENCH_DIR / script), "--kitti-car-val"]
            refs[form], _ = _timed_command(cmd, env, timeout)  # the caches of the warm run (the estimate)
    (cold, cold_sum), (warm, warm_sum) = runs["cold"], runs["warm"]
    frames = cold_sum["frames"]
    yield common.record(
        "e2e/kitti_car_val/track.py", frames / warm, cold_sum["compile_s"],
        reference="per_track_reference --kitti-car-val (same run)", ratio=refs["per_track"] / warm,
        e2e_cold_s=cold, e2e_warm_s=warm, compile_warm_s=warm_sum["compile_s"],
        startup_s=warm_sum["startup_s"], cache_hit_warm=warm_sum["cache_hit"],
        cache_hit_cold=cold_sum["cache_hit"], run_s=warm_sum["run_s"],
        load_and_covariance_s=warm_sum["load_and_covariance_s"], frames=frames,
        ratio_cold=refs["per_track"] / cold,
        ratio_vs_numpy_vectorised=refs["numpy_vectorised"] / warm if "numpy_vectorised" in refs else None,
        note="frames_per_s = frames / warm end-to-end seconds; ratio = reference seconds / ours (warm)")
    for form, wall in refs.items():
        yield common.record(
            f"e2e/kitti_car_val/{form}", frames / wall, 0.0, reference="track.py warm (same run)",
            ratio=warm / wall, e2e_cold_s=wall, e2e_warm_s=wall, frames=frames,
            note="no compilation: cold = warm; tracks what track.py tracks (covariances, settings, capacity)")


def suite_external(ctx: Ctx) -> Iterator[dict]:
    """The other owners' benchmarks/bench_*.py scripts, each a subprocess; their JSON lines collected."""
    yield from external_benchmarks(ctx.mode)


SUITES: dict[str, Callable[[Ctx], Iterator[dict]]] = {
    "tracker_3d": suite_tracker_3d,
    "kitti_car": suite_kitti_car,
    "scale_batch": suite_scale_batch,
    "scale_n": suite_scale_n,
    "scale_m": suite_scale_m,
    "stages": suite_stages,
    "dtype": suite_dtype,
    "tsweep": suite_tsweep,
    "learned": suite_learned,
    "memory": suite_memory,
    "sharding": suite_sharding,
    "xla_flags": suite_xla_flags,
    "e2e": suite_e2e,
    "external": suite_external,
}
SUITE_ENV = {"dtype": {"JAX_ENABLE_X64": "1"}}
# Suites that only orchestrate subprocesses themselves (no jax in the parent).
ORCHESTRATING = {"memory", "sharding", "xla_flags", "external", "e2e"}
# --quick runs these by default (the hang studies and the slow external scripts are left to the full run).
# --quick (<= 2 min): the side-by-side comparisons, the stage profile and the learned path; the full run
# adds the scaling, T-sweep, dtype, memory, sharding and XLA-flag suites and the owners' scripts.
QUICK_SUITES = ("e2e", "tracker_3d", "kitti_car", "stages", "learned")
SUITE_TIMEOUT_S = {"smoke": 300, "quick": 600, "full": 3600}  # hang guards, not budgets


# ---------------------------------------------------------------------------------------------
# External benchmark scripts


# Arguments for the known scripts; an unknown bench_*.py gets "--quick" in quick mode only if its
# source mentions "--quick", and no arguments otherwise.
EXTERNAL_ARGS = {
    "bench_nuscenes_metrics.py": {"quick": ["--scenes", "10", "--devkit-scenes", "1", "--repeat", "1"],
                                  "full": []},
    "bench_core_tracker.py": {"quick": ["--scenes", "16", "--repeat", "1"], "full": []},
    "bench_track_batch.py": {"quick": ["--scenes", "16", "--repeat", "1", "--skip-full"], "full": []},
}
EXTERNAL_TIMEOUT_S = {"smoke": 60, "quick": 120, "full": 5400}


def external_benchmarks(mode: str) -> Iterator[dict]:
    """Run every other ``benchmarks/bench_*.py`` (quick/full), yielding their JSON records (normalised)."""
    for script in sorted(common.BENCH_DIR.glob("bench_*.py")):
        known = EXTERNAL_ARGS.get(script.name)
        if known is not None:
            args = known.get(mode, known.get("quick", []))
        else:
            args = ["--quick"] if mode != "full" and "--quick" in script.read_text() else []
        yield from _subprocess_records(f"external/{script.stem}", [sys.executable, str(script), *args],
                                       EXTERNAL_TIMEOUT_S[mode], {})


def _normalise(rec: dict, source: str) -> dict:
    """Give an external record the required keys (their own rate key kept)."""
    rec = dict(rec)
    rec.setdefault("frames_per_s", None)
    rec.setdefault("compile_s", None)
    rec.setdefault("reference", None)
    rec.setdefault("ratio", None)
    rec["source"] = source
    return {k: rec[k] for k in (*common.REQUIRED_KEYS, *[k for k in rec if k not in common.REQUIRED_KEYS])}


def _subprocess_records(label: str, cmd: list[str], timeout: float, env: dict) -> list[dict]:
    """Run ``cmd``; return its JSON lines, or one record saying why there are none (timeout, error)."""
    full_env = {**os.environ, **env}
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=full_env,
                              cwd=common.REPO)
    except subprocess.TimeoutExpired as err:
        out = err.stdout.decode() if isinstance(err.stdout, bytes) else (err.stdout or "")
        recs = [_normalise(r, label) for r in common.parse_json_lines(out)]
        return recs + [common.record(f"{label}/timeout", None, None, status="timeout", timeout_s=timeout,
                                     note="no answer within the timeout (hung or too slow); killed")]
    recs = [_normalise(r, label) for r in common.parse_json_lines(proc.stdout)]
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        recs.append(common.record(f"{label}/error", None, None, status=f"exit {proc.returncode}",
                                  wall_s=time.perf_counter() - t0, error=" | ".join(tail)[-400:]))
    return recs


HANG_RETRIES = 1  # extra attempt of a worker that timed out (a hang, e.g. an XLA thread-pool deadlock)


def _run_worker(suite: str, mode: str, timeout: float, extra: list[str] | None = None,
                env: dict | None = None, retries: int = HANG_RETRIES) -> list[dict]:
    """Run one suite/worker in a fresh subprocess; a timed-out (hung) attempt is retried.

    Every record of the kept attempt carries ``attempts`` (1 = no hang), so hangs stay visible.
    """
    cmd = [sys.executable, str(RUN_PY), "--worker", suite, "--mode", mode, *(extra or [])]
    for attempt in range(1, retries + 2):
        recs = _subprocess_records(suite, cmd, timeout, env or {})
        hung = any(r.get("status") == "timeout" for r in recs)
        if not hung or attempt == retries + 1:
            return [{**r, "attempts": attempt} for r in recs]
    return recs


# ---------------------------------------------------------------------------------------------
# Entry points


def run_suite_inprocess(name: str, ctx: Ctx, **kwargs) -> list[dict]:
    """Run one suite (or worker) in this process, emitting its records; errors become a record."""
    workers = {"rss_point": worker_rss_point, "shard_point": worker_shard_point,
               "jax_point": worker_jax_point}
    fn = SUITES.get(name) or workers[name]
    out = []
    try:
        for rec in fn(ctx, **kwargs):
            out.append(common.emit(rec, ctx.sink))
    except Exception as err:  # noqa: BLE001  (one failing suite must not lose the others' figures)
        out.append(common.emit(common.record(f"{name}/error", None, None, status="error",
                                             error=f"{type(err).__name__}: {err}"[:500]), ctx.sink))
    return out


def _read_notes(arg: str) -> str:
    """``--notes`` text, or the contents of the file after '@'."""
    return Path(arg[1:]).read_text() if arg.startswith("@") else arg


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, <= ~2 minutes")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (the test suite)")
    parser.add_argument("--only", default="", help="comma-separated suites (see --list)")
    parser.add_argument("--skip", default="", help="comma-separated suites to leave out")
    parser.add_argument("--list", action="store_true")
    parser.add_argument("--record", action="store_true",
                        help="append the records (with the machine description) to RESULTS.md")
    parser.add_argument("--no-write", action="store_true", help="(default) do not append to RESULTS.md")
    parser.add_argument("--results", default=str(common.RESULTS_MD))
    parser.add_argument("--notes", default="", help="text (or @file) added to the RESULTS.md section")
    parser.add_argument("--from-jsonl", default="",
                        help="comma-separated saved JSON-line files: write them to RESULTS.md, run nothing")
    parser.add_argument("--inprocess", action="store_true", help="run suites in this process (no timeouts)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--mode", help=argparse.SUPPRESS)
    parser.add_argument("--S", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--N", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--label", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    mode = args.mode or ("smoke" if args.smoke else "quick" if args.quick else "full")
    ctx = Ctx(mode, MODES[mode], [])

    if args.list:
        for name, fn in SUITES.items():
            print(f"{name:12s} {fn.__doc__.splitlines()[0]}")
        return []
    if args.worker:
        kwargs = {}
        if args.worker == "rss_point":
            kwargs = {"s_n": args.S, "n": args.N}
        elif args.worker == "shard_point":
            kwargs = {"s_n": args.S}
        elif args.worker == "jax_point":
            kwargs = {"s_n": args.S, "n": args.N, "label": args.label}
        return run_suite_inprocess(args.worker, ctx, **kwargs)

    if args.from_jsonl:
        for path in args.from_jsonl.split(","):
            for rec in common.parse_json_lines(Path(path).read_text()):
                common.emit(rec, ctx.sink)
        if args.record and not args.no_write:
            notes = f"Records collected from saved runs ({args.from_jsonl}), mode `{mode}`."
            if args.notes:
                notes += "\n\n" + _read_notes(args.notes)
            common.append_results(ctx.sink, common.machine_description(), f"run.py {mode} (collected)",
                                  Path(args.results), notes)
        return ctx.sink
    default = QUICK_SUITES if mode in ("quick", "smoke") else tuple(SUITES)
    names = [n for n in (args.only.split(",") if args.only else default) if n]
    names = [n for n in names if n not in set(args.skip.split(","))]
    unknown = [n for n in names if n not in SUITES]
    if unknown:
        parser.error(f"unknown suite(s) {unknown}; choose from {list(SUITES)}")
    t0 = time.perf_counter()
    for name in names:
        if args.inprocess or name in ORCHESTRATING:
            run_suite_inprocess(name, ctx)
            continue
        for rec in _run_worker(name, mode, SUITE_TIMEOUT_S[mode], env=SUITE_ENV.get(name)):
            common.emit(rec, ctx.sink)
    wall = time.perf_counter() - t0
    if args.record and not args.no_write:
        machine = common.machine_description()
        notes = (f"Mode `{mode}`, suites {', '.join(names)}; wall {wall:.0f} s. Command: "
                 f"`OPENBLAS_NUM_THREADS=1 JAX_PLATFORMS=cpu .venv/bin/python benchmarks/run.py"
                 f"{' --' + mode if mode != 'full' else ''}`. frames/s = real scene-frames per steady second "
                 "(median of repeats, compile excluded).")
        if args.notes:
            notes += "\n\n" + _read_notes(args.notes)
        common.append_results(ctx.sink, machine, f"run.py {mode}", Path(args.results), notes)
    return ctx.sink


if __name__ == "__main__":
    main()
