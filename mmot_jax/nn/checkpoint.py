"""Orbax checkpoints of the learned modules: params + optimizer state + config, resumable.

Layout (orbax ``CheckpointManager``): ``<dir>/<step>/state`` (StandardSave of
``{"params", "opt_state"}``) and ``<dir>/<step>/meta`` (JSON: format tag, model and training config,
stage, epochs done, metrics so far). ``step`` counts the training epochs done over both stages.

Restoring needs the exact target structure (without one, optax NamedTuples come back as lists), so
:func:`restore` first reads the JSON meta, lets the caller build the abstract state from it, then
restores into that target. Every failure (no checkpoint, a partial or corrupt folder, a
config or shape mismatch) surfaces as one :class:`mmot_jax.errors.InputError` naming the folder.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from mmot_jax import io as mio
from mmot_jax.errors import InputError

# orbax logs every save/finalize step at INFO through absl; Hydra's INFO root level would flood the
# run log and the terminal with them.
logging.getLogger("absl").setLevel(logging.WARNING)

FORMAT = "mmot_jax.nn.checkpoint/1"
# orbax's own text after a failed read (TensorStore specs, the tracebacks of cancelled sibling reads)
# is cut from the one-line message at these markers.
_DETAIL_MARKERS = ("See full TensorStore details", "\n")
MAX_REASON_CHARS = 300
_ARRAY_PATH = re.compile(r"'path': '([^'/]+)/'")
# Loggers whose records a failed restore silences: orbax (through absl) and asyncio, which reports the
# cancelled sibling reads ("Task exception was never retrieved", "Event loop is closed").
_NOISY_LOGGERS = ("absl", "asyncio", "orbax")


def manager(
    directory: str | Path, max_to_keep: int | None = None, read_only: bool = False
) -> ocp.CheckpointManager:
    """A CheckpointManager over ``directory`` (created unless read-only)."""
    directory = Path(directory).absolute()
    absl = logging.getLogger("absl")
    level = absl.level
    if read_only:  # orbax warns that a read-only manager does not save: what read-only means
        absl.setLevel(logging.ERROR)
    try:
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, create=not read_only, read_only=read_only
        )
        return ocp.CheckpointManager(directory, options=options)
    finally:
        absl.setLevel(level)


def save(mgr: ocp.CheckpointManager, step: int, state: Any, meta: dict) -> None:
    """Save ``state`` (a pytree) and ``meta`` (JSON-able) as ``step``; waits until written."""
    meta = {"format": FORMAT, **meta}
    with mio.uninterruptible():  # Ctrl-C waits for the step to be complete and recorded
        items = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))
        mgr.save(step, args=items)
        mgr.wait_until_finished()
        mio.record_written(Path(mgr.directory) / str(step))


def latest_step(directory: str | Path) -> int | None:
    """The newest complete step in ``directory``, None if there is none (or no folder)."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    mgr = manager(directory, read_only=True)
    try:
        return mgr.latest_step()
    finally:
        mgr.close()


def _reason(err: BaseException) -> str:
    """One short line for an orbax/TensorStore exception (its spec dumps and tracebacks cut off)."""
    full = str(err)
    text = full
    array = _ARRAY_PATH.findall(full)  # TensorStore's spec names the array as the kvstore path
    for marker in _DETAIL_MARKERS:
        text = text.split(marker, 1)[0]
    text = text.strip().rstrip(".")
    if len(text) > MAX_REASON_CHARS:
        text = text[:MAX_REASON_CHARS] + " ..."
    if array:
        text = f"array {array[-1]}: {text}"
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def _drop_unraisable(unraisable: Any) -> None:
    """After a failed restore, orbax's abandoned coroutines complain when collected: not for the user."""


def _silence_after_failure() -> None:
    """Keep orbax's late output (collected coroutines, a closed event loop) off the console for good."""
    for name in _NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    sys.unraisablehook = _drop_unraisable


@contextlib.contextmanager
def _quiet_orbax() -> Iterator[None]:
    """Run an orbax read with its console output captured; on failure, silence its aftermath too.

    The failure itself is raised as one InputError line by the caller.
    """
    levels = {name: logging.getLogger(name).level for name in _NOISY_LOGGERS}
    for name in _NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    except BaseException:
        _silence_after_failure()
        raise
    else:
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


def _check_tree(restored: Any, abstract: Any, where: str) -> None:
    flat_r, tree_r = jax.tree_util.tree_flatten(restored)
    flat_a, tree_a = jax.tree_util.tree_flatten(abstract)
    if tree_r != tree_a:
        raise InputError(f"{where}: checkpoint structure does not match the model config")
    for path_a, (r, a) in zip(
        jax.tree_util.tree_flatten_with_path(abstract)[0], zip(flat_r, flat_a, strict=True), strict=True
    ):
        if tuple(np.shape(r)) != tuple(a.shape):
            name = jax.tree_util.keystr(path_a[0])
            raise InputError(f"{where}: array {name} has shape {np.shape(r)}, the config expects {a.shape}")


@contextlib.contextmanager
def _no_compilation_cache():
    """JAX's persistent compilation cache switched off inside the block (restored afterwards)."""
    before = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        yield
    finally:
        jax.config.update("jax_enable_compilation_cache", before)


def restore(
    directory: str | Path, abstract_from_meta: Callable[[dict], Any], step: int | None = None
) -> tuple[Any, dict, int]:
    """Restore a checkpoint written by :func:`save`.

    Args:
      directory: the checkpoint folder (``OUT/checkpoints``).
      abstract_from_meta: builds the abstract target state (``jax.ShapeDtypeStruct`` leaves) from the
        checkpoint's meta dict; may raise InputError on an incompatible config.
      step: which step (default: the latest).
    Returns:
      (state, meta, step).
    Raises:
      InputError: no checkpoint, unreadable/partial/corrupt files, or a structure/shape mismatch.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"{directory}: no checkpoint folder")
    mgr = manager(directory, read_only=True)
    try:
        step = mgr.latest_step() if step is None else step
        if step is None:
            raise InputError(f"{directory}: no complete checkpoint step found")
        where = f"{directory}/{step}"
        try:
            with _quiet_orbax():
                meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except InputError:
            raise
        except Exception as err:  # orbax raises many types for a damaged folder: name the folder once
            raise InputError(f"{where}: cannot read checkpoint meta ({_reason(err)})") from None
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise InputError(
                f"{where}: not a mmot_jax learned-module checkpoint (format {FORMAT!r} expected)"
            )
        abstract = abstract_from_meta(meta)
        try:
            # With JAX's persistent compilation cache on, a truncated array file restored without an
            # error (measured: tests/test_faults.py truncated_array); the cache is off for the restore.
            with _quiet_orbax(), _no_compilation_cache():
                restored = mgr.restore(
                    step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
                )["state"]
        except Exception as err:
            raise InputError(
                f"{where}: cannot restore checkpoint arrays ({_reason(err)})"
            ) from None
        _check_tree(restored, abstract, where)
        return restored, meta, step
    finally:
        mgr.close()
