"""Training examples for G2-G4 (paper §III-D): run the baseline tracker on the train split and record,
at every frame, the predicted tracks and the detections of that frame.

Per frame (scene s, frame t) one padded example holds:
- every track-detection pair of the frame (same class, active detection, live track; optionally only
  those with a Mahalanobis distance below ``PairConfig.record_gate``) with its label: positive iff the
  track's closest same-class GT box
  in the previous frame (its posterior at t-1) and the detection's closest same-class GT box at t have
  the same identity and both centre distances are < ``match_radius``;
- the Mahalanobis distance D_mah of each pair (the prediction of the baseline tracker at t);
- where each track's stored feature comes from: (frame, detection index) of its last matched detection
  (the tracker's feature hook records it, so this is exactly what the learned tracker stores);
- for G4: the active detections the baseline left unmatched, with the target of the decision G4 makes
  (``PairConfig.init_target``, :func:`free_gt_target`). "free_gt" (default): 1 iff the detection lies
  within ``match_radius`` of a same-class GT object that no live track holds, and is the closest such
  unmatched detection to it (one birth per free object: a second detection of the same untracked
  object in the frame is a duplicate too); else 0, so a duplicate of a tracked object is 0. "near_gt":
  1 iff a same-class GT box lies within ``match_radius`` (the target before it was the decision; it
  labels most near-duplicates real).

  A live track *holds* GT object g at frame t iff the detection it was last matched to (or born from)
  was associated to g: g is that detection's closest same-class GT box in its frame, within
  ``match_radius``. The live tracks are those of the table before frame t that survive the frame's
  deletion (after matching and update at t; a track matched at t holds the object of its detection at
  t); the frame's own births do not count, as G4 decides each detection on its own.

By default every same-class pair is recorded, as the paper records "track-detection pairs at every
frame". A record gate (e.g. 2 T) drops far pairs that the gated matching never considers, but it is not
a free speed-up: the far negatives are zero-loss terms of L_neg's and BCE's means, so dropping them
re-weights stage 2 towards the hard negatives. Measured on small/val (3D, DC only): gate 22 made G3 shift
every pedestrian distance up by ~4.5 (14 % of true pairs pushed over T) and scored 0.661 AMOTA; all
pairs 0.686 (baseline 0.688). The arrays are NumPy on the host; :func:`take` forms device batches.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mmot_jax import distances, lifecycle, tracker
from mmot_jax.settings import PairConfig
from mmot_jax.types import Detections, SceneGT, TrackerConfig, TrackerParams

NO_GT = -1  # identity of "no GT box of the class in this frame"
INIT_TARGETS = ("free_gt", "near_gt")  # PairConfig.init_target (see the module docstring)


@dataclasses.dataclass
class PairDataset:
    """Padded per-frame training examples (NumPy). E examples, N detections, M track slots."""

    scene: np.ndarray  # [E] int32 scene index into the latents
    frame: np.ndarray  # [E] int32 frame index
    trk_frame: np.ndarray  # [E, M] int32 frame of each track's last matched detection
    trk_det: np.ndarray  # [E, M] int32 its detection index
    positive: np.ndarray  # [E, N, M] bool
    pair_mask: np.ndarray  # [E, N, M] bool recorded pairs
    d_mah: np.ndarray  # [E, N, M] float32
    init_target: np.ndarray  # [E, N] float32 G4 target
    init_mask: np.ndarray  # [E, N] bool unmatched active detections
    det_score: np.ndarray  # [E, N] float32 detection scores (G4's score input)

    def __len__(self) -> int:
        return int(self.scene.shape[0])

    def stats(self) -> dict:
        """Counts and ratios of the classes (for class balancing and the report)."""
        pos = int(np.sum(self.positive & self.pair_mask))
        neg = int(np.sum(~self.positive & self.pair_mask))
        i_pos = int(np.sum((self.init_target > 0.5) & self.init_mask))
        i_neg = int(np.sum((self.init_target <= 0.5) & self.init_mask))
        return {
            "examples": len(self),
            "pairs_pos": pos,
            "pairs_neg": neg,
            "pairs_pos_fraction": pos / max(pos + neg, 1),
            "init_pos": i_pos,
            "init_neg": i_neg,
            "init_pos_fraction": i_pos / max(i_pos + i_neg, 1),
        }

    def subset(self, index: np.ndarray) -> PairDataset:
        return PairDataset(**{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)})

    def pairs_per_example(self) -> np.ndarray:
        """[E] number of recorded pairs of each example."""
        return self.pair_mask.reshape(len(self), -1).sum(axis=1)

    def max_pairs_per_example(self) -> int:
        """The largest number of recorded pairs of one example (sizes the static pair lists)."""
        return int(self.pairs_per_example().max(initial=0))


PAIR_LIST_MULTIPLE = 64  # pair-list lengths are rounded up to this (fewer distinct compiled shapes)


def pair_list_size(ds: PairDataset, batch_size: int, batches: Sequence[np.ndarray] | None = None) -> int:
    """Static pair-list length P for batches of ``batch_size`` examples of ``ds``.

    With ``batches`` (every index batch the caller will form), P is the largest pair count of any of
    them: exact, and far below the worst case ``batch_size x`` the largest example when every
    same-class pair is recorded (examples differ a lot in size). Without, that worst case.
    """
    if batches is None:
        need = ds.max_pairs_per_example() * batch_size
    else:
        per_example = ds.pairs_per_example()
        need = max((int(per_example[np.asarray(b)].sum()) for b in batches), default=0)
    need = max(1, need)
    return -(-need // PAIR_LIST_MULTIPLE) * PAIR_LIST_MULTIPLE


def take(ds: PairDataset, index: np.ndarray, num_pairs: int, num_real: int | None = None) -> dict:
    """Device batch (dict of jnp arrays, leading B) of the examples ``index``, with its pair list.

    Args:
      ds: the examples.
      index: [B] example indices.
      num_pairs: static length P of the pair list (:func:`pair_list_size`).
      num_real: only the first ``num_real`` rows are real (the rest pad a short last batch and get
        all-False masks); default all.
    Returns:
      dict of the PairDataset fields [B, ...] plus the pair list of the recorded pairs:
      pair_b, pair_n, pair_m [P] int32 and pair_valid [P] bool (padding entries point at (0, 0, 0)).
    """
    batch = {f.name: getattr(ds, f.name)[index] for f in dataclasses.fields(ds)}
    if num_real is not None and num_real < len(index):
        real = np.arange(len(index)) < num_real
        for k in ("pair_mask", "positive"):
            batch[k] = batch[k] & real[:, None, None]
        batch["init_mask"] = batch["init_mask"] & real[:, None]
    b, n, m = np.nonzero(batch["pair_mask"])
    if b.size > num_pairs:
        raise ValueError(f"pair list of {b.size} pairs exceeds its static size {num_pairs}")
    pad = num_pairs - b.size
    batch["pair_valid"] = np.arange(num_pairs) < b.size
    for k, v in (("pair_b", b), ("pair_n", n), ("pair_m", m)):
        batch[k] = np.concatenate([v, np.zeros(pad, v.dtype)]).astype(np.int32)
    return {k: jnp.asarray(v) for k, v in batch.items()}


def pad_gt(gts: Sequence[SceneGT], num_frames: int) -> dict:
    """Stack per-scene GT into [S, T, G] arrays (G = the largest per-frame GT count, at least 1)."""
    g = max([1] + [gt.box.shape[1] for gt in gts])
    s = len(gts)
    out = {
        "xy": np.zeros((s, num_frames, g, 2), np.float32),
        "track_id": np.full((s, num_frames, g), NO_GT, np.int64),
        "label": np.zeros((s, num_frames, g), np.int32),
        "valid": np.zeros((s, num_frames, g), bool),
    }
    for i, gt in enumerate(gts):
        t, gi = gt.box.shape[:2]
        t = min(t, num_frames)
        out["xy"][i, :t, :gi] = gt.box[:t, :, :2]
        out["track_id"][i, :t, :gi] = gt.track_id[:t]
        out["label"][i, :t, :gi] = gt.label[:t]
        out["valid"][i, :t, :gi] = gt.valid[:t]
    # Identities as dense int32 per scene (JAX default ints), NO_GT for padding.
    ids = out["track_id"]
    dense = np.full(ids.shape, NO_GT, np.int32)
    for i in range(s):
        real = out["valid"][i]
        _, inv = np.unique(ids[i][real], return_inverse=True)
        dense[i][real] = inv.astype(np.int32)
    out["track_id"] = dense
    return out


def closest_gt(xy: jax.Array, label: jax.Array, gt: dict) -> tuple[jax.Array, jax.Array]:
    """Closest same-class GT box of each query in BEV.

    Args:
      xy: [Q, 2] query centres; label: [Q] int classes.
      gt: one frame's GT: xy [G, 2], track_id [G], label [G], valid [G].
    Returns:
      (identity [Q] int32, NO_GT if none; distance [Q], inf if none).
    """
    diff = xy[:, None, :] - gt["xy"][None, :, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))
    ok = gt["valid"][None, :] & (gt["label"][None, :] == label[:, None])
    dist = jnp.where(ok, dist, jnp.inf)
    best = jnp.argmin(dist, axis=-1) if dist.shape[-1] else jnp.zeros(xy.shape[:1], jnp.int32)
    best_d = jnp.take_along_axis(dist, best[:, None], axis=-1)[:, 0]
    ident = jnp.where(jnp.isfinite(best_d), gt["track_id"][best], NO_GT)
    return ident, best_d


def free_gt_target(
    det_xy: jax.Array,
    det_label: jax.Array,
    candidate: jax.Array,
    gt: dict,
    held: jax.Array,
    match_radius: float,
) -> jax.Array:
    """G4's target "free_gt" of one frame: the unmatched detections that should start a track.

    A GT object is free iff no live track holds it (``held``). Each free GT object justifies one birth:
    the candidate of its class closest to it within ``match_radius`` (ties: the lowest index).

    Args:
      det_xy: [N, 2] detection centres; det_label: [N] int classes.
      candidate: [N] bool the unmatched active detections (the ones G4 decides).
      gt: one frame's GT: xy [G, 2], track_id [G], label [G], valid [G].
      held: [M] int32 the GT identity each live track holds (NO_GT: none, or not a live track).
      match_radius: metres.
    Returns:
      [N] float32 target, 1 for the births that start a free object's track, else 0.
    """
    n, g = det_xy.shape[0], gt["xy"].shape[0]
    if n == 0 or g == 0:
        return jnp.zeros((n,), jnp.float32)
    diff = det_xy[:, None, :] - gt["xy"][None, :, :]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))  # [N, G]
    is_held = jnp.any((gt["track_id"][None, :] == held[:, None]) & (held != NO_GT)[:, None], axis=0)  # [G]
    ok = (
        candidate[:, None]
        & (gt["valid"] & ~is_held)[None, :]
        & (gt["label"][None, :] == det_label[:, None])
        & (dist < match_radius)
    )
    dist = jnp.where(ok, dist, jnp.inf)
    winner = jnp.argmin(dist, axis=0)  # [G] closest candidate of each GT object
    claimed = jnp.any(ok, axis=0)  # [G] some candidate is within the radius
    hit = (winner[None, :] == jnp.arange(n)[:, None]) & claimed[None, :]  # [N, G]
    return jnp.any(hit, axis=1).astype(jnp.float32)


def _record_scene(params: TrackerParams, dets: Detections, gt: dict, config: TrackerConfig, pcfg: PairConfig):
    """Records of one scene: a dict of [T, ...] arrays (see :class:`PairDataset`)."""
    num_t, n = dets.valid.shape
    dtype = params.P0.dtype
    obs_mask = params.obs_mask.astype(dtype)
    # Per-track features written by the tracker's feature hook: the (frame, index) of the last matched
    # detection, and "g", the GT identity that detection was associated to (what the track holds).
    src = {
        "t": jnp.broadcast_to(jnp.arange(num_t, dtype=jnp.int32)[:, None], (num_t, n)),
        "n": jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None, :], (num_t, n)),
        "g": jnp.full((num_t, n), NO_GT, jnp.int32),
    }
    gt_prev = jax.tree.map(lambda x: jnp.concatenate([x[:1], x[:-1]], axis=0), gt)
    state = tracker.init_state(params, config, jax.tree.map(lambda x: x[0], src))

    def body(state, xs):
        frame, feat, gt_t, gt_p = xs
        det_obs = jnp.concatenate([frame.box, frame.vel], axis=-1).astype(dtype)
        pred = lifecycle.predict_tracks(state, params.Q)
        o_hat, _, linv = lifecycle.innovation_factors(pred, params.R, obs_mask)
        d_mah = distances.mahalanobis_matrix_table(det_obs, o_hat, linv, obs_mask)
        trk_id, trk_d = closest_gt(state.mean[:2].T, state.label, gt_p)
        det_id, det_d = closest_gt(frame.box[:, :2], frame.label, gt_t)
        det_active = frame.valid & (frame.score >= params.min_score) & frame.frame_valid
        same = frame.label[:, None] == state.label[None, :]
        pair_mask = det_active[:, None] & state.valid[None, :] & same
        if pcfg.record_gate is not None:
            pair_mask = pair_mask & (d_mah < pcfg.record_gate)
        near_det = det_d < pcfg.match_radius
        near_trk = trk_d < pcfg.match_radius
        feat = {**feat, "g": jnp.where(near_det, det_id, NO_GT).astype(jnp.int32)}
        positive = (
            (det_id[:, None] == trk_id[None, :])
            & (det_id != NO_GT)[:, None]
            & near_det[:, None]
            & near_trk[None, :]
        )
        new_state, out = tracker.step(params, state, frame, config, tracker.NO_HOOKS, feat)
        # A detection is "matched" iff an already-live track (same id after the step) took it.
        kept = state.valid & (out.track_id == state.track_id)
        took = (out.det_index[None, :] == jnp.arange(n)[:, None]) & kept[None, :]
        init_mask = det_active & ~jnp.any(took, axis=-1)
        if pcfg.init_target == "near_gt":
            init_target = near_det.astype(jnp.float32)
        else:
            held = jnp.where(kept, new_state.feature["g"], NO_GT)
            init_target = free_gt_target(
                frame.box[:, :2], frame.label, init_mask, gt_t, held, pcfg.match_radius
            )
        rec = {
            "trk_frame": state.feature["t"],
            "trk_det": state.feature["n"],
            "positive": positive & pair_mask,
            "pair_mask": pair_mask,
            "d_mah": jnp.where(pair_mask, d_mah, 0.0).astype(jnp.float32),
            "init_target": init_target,
            "init_mask": init_mask,
            "det_score": frame.score.astype(jnp.float32),
        }
        return new_state, rec

    _, recs = jax.lax.scan(body, state, (dets, src, gt, gt_prev))
    return recs


@functools.partial(jax.jit, static_argnames=("config", "pcfg"))
def _record_batch(params, dets, gt, config, pcfg):
    # lax.map, not vmap: scenes are independent sequential scans and batching them gains nothing on
    # CPU (docs/DESIGN.md, runtime constraints); a vmapped chunk of 4 long KITTI scenes (T = 837) also
    # stalled XLA:CPU here.
    return jax.lax.map(lambda xs: _record_scene(params, xs[0], xs[1], config, pcfg), (dets, gt))


def record_pairs(
    params: TrackerParams,
    dets: Detections,
    gts: Sequence[SceneGT],
    config: TrackerConfig,
    pcfg: PairConfig = PairConfig(),
    scene_chunk: int = 4,
) -> PairDataset:
    """Run the baseline tracker over a padded batch of scenes and record the training examples.

    Args:
      params: baseline tracker parameters (Mahalanobis distance expected: D_mah is what G3 combines).
      dets: Detections [S, T, N, ...] (NumPy or jnp).
      gts: S SceneGT records in the same tracking frame.
      config: static tracker config.
      pcfg: recording settings.
      scene_chunk: scenes per compiled call (bounds memory; the last chunk is padded by wrapping).
    Returns:
      PairDataset of the frames that hold at least one recorded pair or G4 target.
    """
    num_s, num_t = np.asarray(dets.frame_valid).shape
    gt = pad_gt(gts, num_t)
    scene_chunk = max(1, min(scene_chunk, num_s))
    chunks = []
    for lo in range(0, num_s, scene_chunk):
        idx = np.arange(lo, lo + scene_chunk) % num_s  # pad the last chunk by wrapping: one compile
        sub = jax.tree.map(lambda x, idx=idx: jnp.asarray(np.asarray(x)[idx]), dets)
        gsub = {k: jnp.asarray(v[idx]) for k, v in gt.items()}
        rec = jax.device_get(_record_batch(params, sub, gsub, config, pcfg))
        keep = min(scene_chunk, num_s - lo)
        chunks.append({k: v[:keep] for k, v in rec.items()})
    rec = {k: np.concatenate([c[k] for c in chunks], axis=0) for k in chunks[0]}
    scene, frame = np.meshgrid(
        np.arange(num_s, dtype=np.int32), np.arange(num_t, dtype=np.int32), indexing="ij"
    )
    flat = {k: v.reshape(num_s * num_t, *v.shape[2:]) for k, v in rec.items()}
    useful = flat["pair_mask"].any(axis=(1, 2)) | flat["init_mask"].any(axis=1)
    return compact_tracks(PairDataset(
        scene=scene.reshape(-1)[useful],
        frame=frame.reshape(-1)[useful],
        trk_frame=np.maximum(flat["trk_frame"][useful], 0).astype(np.int32),
        trk_det=np.maximum(flat["trk_det"][useful], 0).astype(np.int32),
        positive=flat["positive"][useful],
        pair_mask=flat["pair_mask"][useful],
        d_mah=flat["d_mah"][useful],
        init_target=flat["init_target"][useful],
        init_mask=flat["init_mask"][useful],
        det_score=flat["det_score"][useful],
    ))


TRACK_SLOT_MULTIPLE = 8  # the compacted track axis is rounded up to this


def compact_tracks(ds: PairDataset) -> PairDataset:
    """The same examples with the track axis cut to the slots that hold a recorded pair.

    The recording tracker has ``capacity`` slots, but a frame's pairs use only its live same-class
    tracks; training computes every slot's fused feature, so the unused ones are pure cost. Each
    example's used slots move to the front (stable order) and the axis is cut to the largest count
    of any example, rounded up to :data:`TRACK_SLOT_MULTIPLE`. The losses sum over the recorded
    pairs only, so they are unchanged (up to float summation order).

    Args:
      ds: examples with M track slots.
    Returns:
      examples with M' <= M track slots.
    """
    used = ds.pair_mask.any(axis=1)  # [E, M]
    count = int(used.sum(axis=1).max(initial=0))
    rounded = max(TRACK_SLOT_MULTIPLE, -(-count // TRACK_SLOT_MULTIPLE) * TRACK_SLOT_MULTIPLE)
    keep = min(ds.trk_det.shape[1], rounded)
    order = np.argsort(~used, axis=1, kind="stable")[:, :keep]  # [E, M'] used slots first
    rows = np.arange(len(ds))[:, None]
    return dataclasses.replace(
        ds,
        trk_frame=ds.trk_frame[rows, order],
        trk_det=ds.trk_det[rows, order],
        positive=np.take_along_axis(ds.positive, order[:, None, :], axis=2),
        pair_mask=np.take_along_axis(ds.pair_mask, order[:, None, :], axis=2),
        d_mah=np.take_along_axis(ds.d_mah, order[:, None, :], axis=2),
    )
