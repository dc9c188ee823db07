"""Soak run of the learned tracking path (outside CI): one very long scene and a large scene batch.

    python benchmarks/soak.py                      # 10,000-frame scene + 700-scene batch, small sizes
    python benchmarks/soak.py --paper              # paper feature / module sizes (slower)
    python benchmarks/soak.py --quick              # seconds: the smoke used by tests/test_determinism.py
    python benchmarks/soak.py --json OUT.json      # also write the figures

Both runs go through the learned hooks (G1 fusion, G2+G3 distance combination, G4 birth gate) inside
``mmot_jax.tracker.step``, exactly as :func:`mmot_jax.nn.learned_tracker.track_scene` builds them, with
randomly initialised modules (reliability, not accuracy, is soaked here). The harness scans the same
step but also emits per-frame health figures of the carried track table — the minimum eigenvalue of
every live covariance, the largest asymmetry and whether every state / output entry is finite — which
``TrackOutputs`` does not carry. The long scene is scanned in chunks (the state is carried between
compiled calls), so the host sees the health figures and the RSS after every chunk; the batch is also
tracked by the public :func:`mmot_jax.nn.learned_tracker.track_batch` and its outputs compared with
the harness's (same path, same numbers). ``--quick`` skips the batch harness (one compile less).

Detections: constant-velocity objects with noise, misses, heading flips by pi, headings at +-pi,
clutter, empty frames, objects entering and leaving, at ranges up to the 50 m class-range edge.

Memory: VmRSS / VmHWM from /proc/self/status (psutil's RSS where installed) after the imports, after
the first chunk (compiled) and at the end. Flat memory = no growth of RSS after the first chunk.

Prints one JSON object; ``digest`` (sha256 of every output array) is what the determinism test compares
across two processes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import resource
import sys
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mmot_jax import lifecycle, tracker  # noqa: E402
from mmot_jax.data.features import SyntheticFeatureSource  # noqa: E402
from mmot_jax.nn import learned_tracker as lt  # noqa: E402
from mmot_jax.nn import modules as mod  # noqa: E402
from mmot_jax.nn import train as train_lib  # noqa: E402
from mmot_jax.types import Detections, TrackerConfig, TrackerParams  # noqa: E402

C = 3  # classes
LATENT = (8, 8)  # latent3d, latent2d sizes expanded by the SyntheticFeatureSource
SMALL = dict(f3d_channels=16, f3d_size=3, f2d_dim=32 + 6, g1_hidden=64, conv_channels=32, mlp_hidden=16)
PAPER = dict(f3d_channels=512, f3d_size=3, f2d_dim=1024 + 6, g1_hidden=1536, conv_channels=256,
             mlp_hidden=128)
RANGE_M = 50.0


def memory() -> dict:
    """Current and peak resident set size in MiB (VmRSS / VmHWM; ru_maxrss as a cross-check)."""
    out = {"ru_maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM"):
                    out[key] = int(value.split()[0]) / 1024
    except OSError:
        pass
    try:
        import psutil

        out["psutil_rss_mib"] = psutil.Process().memory_info().rss / 2**20
    except ImportError:
        pass
    return out


def tracker_params(masked: bool = False) -> TrackerParams:
    rng = np.random.default_rng(0)

    def spd(diag):
        a = rng.normal(size=(C, len(diag), len(diag))) * 0.02
        return np.diag(diag)[None] + a @ np.swapaxes(a, -1, -2)

    mask = np.ones(9, np.float32)
    if masked:
        mask[7:] = 0
    f = lambda a: jnp.asarray(a, jnp.float32)
    return TrackerParams(
        P0=f(spd(np.r_[np.full(7, 0.5), np.full(4, 10.0)])),
        Q=f(spd(np.r_[np.full(7, 0.05), np.full(4, 0.05)])),
        R=f(spd(np.full(9, 0.2))),
        obs_mask=f(mask),
        threshold=f(11.0),
        centre_gate=f(np.full(C, 2.0)),
        max_age=jnp.int32(2),
        min_hits=jnp.int32(3),
        min_score=f(0.1),
    )


def synthetic_stream(rng: np.random.Generator, frames: int, n: int, objects: int) -> tuple[dict, dict]:
    """One scene: dict of [T, N, ...] detection arrays and of [T, N, ...] feature latents (NumPy)."""
    box = np.zeros((frames, n, 7), np.float32)
    vel = np.zeros((frames, n, 2), np.float32)
    score = np.zeros((frames, n), np.float32)
    label = np.zeros((frames, n), np.int32)
    valid = np.zeros((frames, n), bool)
    lat3 = np.zeros((frames, n, LATENT[0]), np.float16)
    lat2 = np.zeros((frames, n, LATENT[1]), np.float16)
    cam = np.full((frames, n), -1, np.int8)
    # objects live for a random span and are replaced: a long scene keeps a steady population
    pos = rng.uniform(-RANGE_M, RANGE_M, (objects, 2))
    v = rng.normal(0, 0.5, (objects, 2))
    yaw = np.where(rng.random(objects) < 0.3, np.pi, rng.uniform(-np.pi, np.pi, objects))
    size = rng.uniform([0.5, 0.5, 1.0], [12.0, 3.0, 4.0], (objects, 3))
    lab = rng.integers(0, C, objects)
    ident3 = rng.normal(0, 0.3, (objects, LATENT[0]))
    ident2 = rng.normal(0, 0.3, (objects, LATENT[1]))
    for t in range(frames):
        pos += v
        gone = (np.abs(pos) > RANGE_M).any(-1) | (rng.random(objects) < 0.01)
        k = int(gone.sum())
        if k:
            pos[gone] = rng.uniform(-RANGE_M, RANGE_M, (k, 2))
            v[gone] = rng.normal(0, 0.5, (k, 2))
            yaw[gone] = rng.uniform(-np.pi, np.pi, k)
            ident3[gone] = rng.normal(0, 0.3, (k, LATENT[0]))
            ident2[gone] = rng.normal(0, 0.3, (k, LATENT[1]))
        if rng.random() < 0.02:
            continue  # an empty frame
        seen = np.flatnonzero(rng.random(objects) < 0.85)
        clutter = int(rng.integers(0, 4))
        rows = len(seen) + clutter
        m = min(rows, n)
        b = np.zeros((rows, 7))
        b[: len(seen), :2] = pos[seen] + rng.normal(0, 0.15, (len(seen), 2))
        b[: len(seen), 3] = yaw[seen] + np.where(rng.random(len(seen)) < 0.05, np.pi, 0.0)
        b[: len(seen), 4:] = size[seen]
        b[len(seen) :, :2] = rng.uniform(-RANGE_M, RANGE_M, (clutter, 2))
        b[len(seen) :, 3] = rng.uniform(-np.pi, np.pi, clutter)
        b[len(seen) :, 4:] = rng.uniform(0.3, 5.0, (clutter, 3))
        b[:, 3] = (b[:, 3] + np.pi) % (2 * np.pi) - np.pi
        vv = np.r_[v[seen] + rng.normal(0, 0.1, (len(seen), 2)), rng.normal(0, 1, (clutter, 2))]
        sc = np.r_[rng.uniform(0.3, 1.0, len(seen)), rng.uniform(0.0, 0.5, clutter)]
        la = np.r_[lab[seen], rng.integers(0, C, clutter)]
        z3 = np.r_[ident3[seen], np.zeros((clutter, LATENT[0]))] + rng.normal(0, 0.1, (rows, LATENT[0]))
        z2 = np.r_[ident2[seen], np.zeros((clutter, LATENT[1]))] + rng.normal(0, 0.1, (rows, LATENT[1]))
        box[t, :m], vel[t, :m], score[t, :m], label[t, :m] = b[:m], vv[:m], sc[:m], la[:m]
        valid[t, :m] = True
        lat3[t, :m], lat2[t, :m] = z3[:m], z2[:m]
        cam[t, :m] = rng.integers(-1, 6, m)
    dets = dict(box=box, vel=vel, score=score, label=label, valid=valid, frame_valid=np.ones(frames, bool))
    return dets, {"latent3d": lat3, "latent2d": lat2, "camera": cam}


def stack(items: list[dict]) -> dict:
    return {k: np.stack([it[k] for it in items]) for k in items[0]}


def health(state, out) -> dict:
    """Per-frame health of the track table: min eigenvalue, max asymmetry, all finite, overflow."""
    live = state.valid
    # the table stores slots last, [11, 11, M] (or the axis-block entries [15, M]) -> [M, 11, 11]
    cov = jnp.moveaxis(lifecycle.full_cov(state), -1, 0)
    eig = jnp.linalg.eigvalsh(jnp.where(live[:, None, None], cov, jnp.eye(cov.shape[-1], dtype=cov.dtype)))
    asym = jnp.abs(cov - jnp.swapaxes(cov, -1, -2)).max(axis=(-1, -2))
    finite = jnp.all(jnp.isfinite(state.mean)) & jnp.all(jnp.isfinite(cov))
    for leaf in (out.box, out.vel, out.score):
        finite &= jnp.all(jnp.isfinite(leaf))
    return {
        "min_eig": jnp.where(live.any(), eig.min(), jnp.inf),
        "max_asym": jnp.where(live, asym, 0.0).max(),
        "finite": finite,
        "live": live.sum(),
        "overflow": out.overflow,
    }


def make_scan(config: TrackerConfig, cfg: mod.ModelConfig, feature_fn):
    """jit(scan of tracker.step with the learned hooks), carrying the state in and out (one scene)."""
    hooks = lt.make_hooks(cfg)

    def run(params, state, dets, latents, model_params, fparams):
        def body(state, xs):
            frame, lat = xs
            f3d, f2d = feature_fn(fparams, lat)
            enc = mod.encode_detections(model_params, cfg, f3d, f2d, frame.score)
            state, out = tracker.step(params, state, frame, config, hooks, enc, model_params)
            return state, (out, health(state, out))

        return jax.lax.scan(body, state, (dets, latents))

    return run


def summarise(h: dict) -> dict:
    h = jax.device_get(h)
    return {
        "min_eig": float(np.min(h["min_eig"])),
        "max_asym": float(np.max(h["max_asym"])),
        "all_finite": bool(np.all(h["finite"])),
        "mean_live": float(np.mean(h["live"])),
        "overflow": int(np.sum(h["overflow"])),
    }


def digest(tree) -> str:
    sha = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(tree)):
        a = np.ascontiguousarray(leaf)
        sha.update(str((a.dtype, a.shape)).encode())
        sha.update(a.tobytes())
    return sha.hexdigest()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="seconds-long smoke (CI)")
    ap.add_argument("--paper", action="store_true", help="paper module / feature sizes")
    ap.add_argument("--frames", type=int, default=10_000, help="frames of the long scene")
    ap.add_argument("--chunk", type=int, default=1_000, help="frames per compiled call of the long scene")
    ap.add_argument("--scenes", type=int, default=700, help="scenes of the batch")
    ap.add_argument("--scene-frames", type=int, default=40, help="frames per batch scene")
    ap.add_argument("--detections", type=int, default=32, help="N: detection slots per frame")
    ap.add_argument("--capacity", type=int, default=64, help="M: track capacity")
    ap.add_argument("--repeats", type=int, default=2, help="batch runs (memory must stay flat)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    if args.quick:
        args.frames, args.chunk, args.scenes, args.scene_frames = 120, 60, 6, 12
        args.detections, args.capacity, args.repeats = 8, 12, 2
    sizes = PAPER if args.paper else SMALL
    cfg = mod.ModelConfig(mode="2d3d", use_dc=True, use_ti=True, **sizes)
    source = SyntheticFeatureSource.create(
        args.seed, LATENT[0], LATENT[1], cfg.f3d_channels, cfg.f3d_size, cfg.f2d_dim - 6, cameras=6
    )
    feature_fn = train_lib.SourceFeatures()
    model_params = mod.init_params(jax.random.key(args.seed), cfg)
    config = TrackerConfig(capacity=args.capacity, num_classes=C)
    params = tracker_params()
    report: dict = {
        "device": f"{jax.devices()[0].platform} x{jax.device_count()}",
        "model": dataclasses.asdict(cfg),
        "N": args.detections,
        "M": args.capacity,
        "memory": {"start": memory()},
    }
    rng = np.random.default_rng(args.seed)

    # ---- one long scene, scanned in chunks with the state carried between compiled calls
    dets, lat = synthetic_stream(rng, args.frames, args.detections, objects=args.detections // 2)
    run = jax.jit(make_scan(config, cfg, feature_fn))
    state = tracker.init_state(params, config, lt._encoding_template(cfg, args.detections),
                               lt.make_hooks(cfg))
    healths, rss, outs = [], [], []
    t0 = time.perf_counter()
    for lo in range(0, args.frames, args.chunk):
        sl = slice(lo, lo + args.chunk)
        chunk = Detections(**{k: jnp.asarray(v[sl]) for k, v in dets.items()})
        latc = {k: jnp.asarray(v[sl]) for k, v in lat.items()}
        state, (out, h) = run(params, state, chunk, latc, model_params, source)
        jax.block_until_ready(state)
        healths.append(summarise(h))
        outs.append(digest(out))
        rss.append(memory()["VmRSS"] if "VmRSS" in memory() else memory()["ru_maxrss_mib"])
        if lo == 0:
            report["memory"]["long_after_first_chunk"] = memory()
            t_first = time.perf_counter() - t0
    wall = time.perf_counter() - t0
    ids = int(jax.device_get(state.next_id))
    report["long_scene"] = {
        "frames": args.frames,
        "chunk": args.chunk,
        "first_chunk_s_incl_compile": t_first,
        "wall_s": wall,
        "frames_per_s_after_compile": (args.frames - args.chunk) / max(wall - t_first, 1e-9),
        "min_eig": min(h["min_eig"] for h in healths),
        "max_asym": max(h["max_asym"] for h in healths),
        "all_finite": all(h["all_finite"] for h in healths),
        "mean_live": float(np.mean([h["mean_live"] for h in healths])),
        "overflow": sum(h["overflow"] for h in healths),
        "track_ids_issued": ids,
        "rss_mib_per_chunk": [round(r, 1) for r in rss],
    }
    report["memory"]["after_long_scene"] = memory()

    # ---- a large batch: harness (vmap of the scan) and the public learned track_batch
    scenes = [synthetic_stream(rng, args.scene_frames, args.detections, objects=args.detections // 2)
              for _ in range(args.scenes)]
    bd = Detections(**{k: jnp.asarray(v) for k, v in stack([s[0] for s in scenes]).items()})
    bl = {k: jnp.asarray(v) for k, v in stack([s[1] for s in scenes]).items()}
    del scenes
    state0 = tracker.init_state(params, config, lt._encoding_template(cfg, args.detections),
                               lt.make_hooks(cfg))
    batch_run = jax.jit(jax.vmap(make_scan(config, cfg, feature_fn), in_axes=(None, None, 0, 0, None, None)))
    model = lt.LearnedModel(params=model_params, cfg=cfg, meta={})
    batch = {"scenes": args.scenes, "frames_per_scene": args.scene_frames, "runs": []}
    for _ in range(args.repeats):
        entry = {}
        t0 = time.perf_counter()
        out_api = lt.track_batch(params, bd, config, model, bl, feature_fn, source)
        jax.block_until_ready(out_api)
        entry["track_batch_s"] = time.perf_counter() - t0
        api = jax.device_get(out_api)
        entry["all_finite"] = all(bool(np.isfinite(getattr(api, k)).all()) for k in ("box", "vel", "score"))
        entry["overflow"] = int(np.sum(api.overflow))
        if not args.quick:  # the health harness is one more compile: skipped in the CI smoke
            t0 = time.perf_counter()
            _, (out_h, h) = batch_run(params, state0, bd, bl, model_params, source)
            jax.block_until_ready(out_h)
            entry["harness_s"] = time.perf_counter() - t0
            entry["api_equals_harness"] = all(
                np.array_equal(a, b, equal_nan=True)
                for a, b in zip(jax.tree.leaves(jax.device_get(out_h)), jax.tree.leaves(api), strict=True)
            )
            entry.update(summarise(h))
        entry["rss"] = memory()
        batch["runs"].append(entry)
        batch["digest"] = digest(api)
    report["batch"] = batch
    report["memory"]["end"] = memory()
    report["digest"] = hashlib.sha256(("".join(outs) + batch["digest"]).encode()).hexdigest()
    long_ok = report["long_scene"]
    report["ok"] = bool(
        long_ok["all_finite"] and long_ok["min_eig"] > 0
        and all(b["all_finite"] and b.get("min_eig", 1.0) > 0 and b.get("api_equals_harness", True)
                for b in batch["runs"])
    )
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        from mmot_jax.io import atomic_write_text

        atomic_write_text(args.json, text)
    return report


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)
