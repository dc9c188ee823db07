"""Trained-checkpoint cache of the ablation job, keyed by a hash of what determines the weights.

The learned modules of one ``model.mode`` are trained once (both switches on) through
:func:`mmot_jax.experiments_lib.learned.run_train` into ``<cache_dir>/<hash>.partial/`` and renamed to
``<cache_dir>/<hash>/`` when training finished (``train_metrics.json`` written last), so a killed run
never leaves a directory that looks complete; an interrupted one resumes from its partial checkpoints
(run_train resumes) the next time. ``<hash>/key.json`` holds the hashed config for people.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import os
import shutil
import threading
from collections.abc import Iterable
from pathlib import Path

from mmot_jax import settings as st
from mmot_jax.config import Settings, as_dict
from mmot_jax.experiments_lib import learned
from mmot_jax.io import atomic_write_json

# Bump when the meaning of a cached checkpoint changes without any config key changing.
# 2: G3 starts at alpha = beta = 0 (zero output layer); stage 2 with the exact fast L_contr.
# 3: KITTI pair labels / G4 targets from descriptors.training_gt (Car + Van); the data guard's meta.
# 4: G4 reads the detection score (model.g4_score, on by default); pair records hold det_score.
# 5: G4's target is its decision (pairs.init_target=free_gt: near a GT object no live track holds).
CACHE_VERSION = 5
PARTIAL_SUFFIX = ".partial"
KEY_FILE = "key.json"
METRICS_FILE = "train_metrics.json"
CHECKPOINTS = "checkpoints"
# Keys that do not change the trained weights: the tracked and tuning splits / sequences, where a world
# is cached, the checkpoint a run tracks with, how G4's decision is used when tracking (model.ti_mode),
# and whether bars are drawn. Everything else of the groups in
# HASHED_GROUPS is hashed (including the world's split sizes and overrides, KITTI's category and root).
IGNORED_KEYS = {
    "data": ("split", "tune_split", "sequences", "cache_dir"),
    "model": ("checkpoint", "ti_mode"),
    "train": ("progress",),
}
HASHED_GROUPS = ("data", "covariance", "tracker", "model", "train", "pairs")


def training_settings(row: Settings, progress: bool) -> Settings:
    """The ``train`` command's settings for the modules of a learned row (both switches on).

    Args:
      row: a learned row's settings (data, tracker, covariance, model, train, pairs).
      progress: show the training's tqdm bars.
    """
    model = st.LearnedModel(**{**as_dict(row.model), "use_dc": True, "use_ti": True, "checkpoint": None})
    train = st.TrainConfig(**{**as_dict(row.train), "progress": bool(progress)})
    return Settings(data=row.data, tracker=row.tracker, covariance=row.covariance, model=model, train=train,
                    pairs=row.pairs, output=st.TrainOutput(checkpoints=CHECKPOINTS, metrics=METRICS_FILE))


def hashed_content(train: Settings) -> dict:
    """The part of a training config that determines the weights (what :func:`checkpoint_key` hashes)."""
    content: dict = {"version": CACHE_VERSION}
    for group in HASHED_GROUPS:
        node = dict(as_dict(getattr(train, group)) or {})
        for key in IGNORED_KEYS.get(group, ()):
            node.pop(key, None)
        content[group] = node
    return content


def checkpoint_key(train: Settings) -> str:
    """Hex hash of :func:`hashed_content` (stable: sorted keys, plain JSON)."""
    blob = json.dumps(hashed_content(train), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cached_dir(cache_dir: str | os.PathLike, key: str) -> Path | None:
    """The finished cache entry of ``key``, or None."""
    final = Path(cache_dir) / key
    return final if (final / METRICS_FILE).is_file() and (final / CHECKPOINTS).is_dir() else None


def ensure_trained(row: Settings, cache_dir: str | os.PathLike, progress: bool) -> tuple[Path, bool]:
    """Train the modules of the row's ``model.mode`` unless the cache holds them.

    Args:
      row: a learned row's settings.
      cache_dir: the checkpoint cache root.
      progress: show the training's progress bars.
    Returns:
      (the entry's folder holding ``checkpoints/`` and ``train_metrics.json``, whether it was cached).
    """
    train = training_settings(row, progress)
    key = checkpoint_key(train)
    hit = cached_dir(cache_dir, key)
    if hit is not None:
        return hit, True
    final = Path(cache_dir) / key
    partial = Path(cache_dir) / f"{key}{PARTIAL_SUFFIX}"
    partial.mkdir(parents=True, exist_ok=True)
    atomic_write_json(partial / KEY_FILE, hashed_content(train))
    learned.run_train(train, partial)
    # run_train records where it wrote; after the rename that path is the final entry.
    metrics = json.loads((partial / METRICS_FILE).read_text())
    metrics["checkpoints"] = str(final / CHECKPOINTS)
    atomic_write_json(partial / METRICS_FILE, metrics)
    try:
        os.rename(partial, final)
    except OSError:  # another run finished the same key first: its weights are the same config's
        if cached_dir(cache_dir, key) is None:
            raise
        shutil.rmtree(partial, ignore_errors=True)
    return final, False


class BackgroundTraining:
    """The learned rows' trainings, run one after another on a background thread.

    The ablation starts every training its rows will need before tracking the first row, so the
    baseline rows (and their tuning) run while the modules train: JAX releases the GIL while it
    computes, and the two overlap on a multi-core CPU. A row that needs its modules waits for them
    (:meth:`result`); a training that is not prefetched (a KITTI fold's) runs in the caller.

    The thread is a daemon: a failed or interrupted run does not wait for a training to finish
    (a killed training leaves a ``.partial`` entry that the next run resumes).
    """

    def __init__(self, cache_dir: str | os.PathLike, rows: Iterable[Settings]) -> None:
        self.cache_dir = cache_dir
        self.pending: dict[str, tuple[Settings, concurrent.futures.Future]] = {}
        self.handed_out: set[str] = set()
        for row in rows:
            key = checkpoint_key(training_settings(row, False))
            if key not in self.pending and cached_dir(cache_dir, key) is None:
                self.pending[key] = (row, concurrent.futures.Future())
        self.thread = threading.Thread(target=self._work, name="ablation-training", daemon=True)
        if self.pending:
            self.thread.start()

    def _work(self) -> None:
        for row, future in self.pending.values():
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(ensure_trained(row, self.cache_dir, False))
            except BaseException as err:  # handed to the row that waits for it
                future.set_exception(err)

    def result(self, row: Settings, progress: bool) -> tuple[Path, bool]:
        """:func:`ensure_trained` of ``row``: the background training's result, or trained here."""
        key = checkpoint_key(training_settings(row, False))
        entry = self.pending.get(key)
        if entry is None:
            return ensure_trained(row, self.cache_dir, progress)
        folder, hit = entry[1].result()
        # as ensure_trained says it: trained for the first row that asks, cached for the others
        hit = hit or key in self.handed_out
        self.handed_out.add(key)
        return folder, hit
