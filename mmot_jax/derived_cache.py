"""Results of deterministic computations on input files, kept on disk across commands.

The PT-2020 covariance estimate of a KITTI run reads the 10 train sequences and associates every
frame (1.2 s of a 7 s warm ``track.py`` run, scipy's import included); its result depends only on the
settings, the input files and the code. :func:`load` / :func:`save` keep such a result under
``$MMOT_CACHE/derived/<kind>/<key>.pkl``, keyed by :func:`key`: the caller's settings, the path, size
and modification time of every input file, and the contents of every ``mmot_jax`` source file (a
code change never reuses a stale result). It is on exactly when the compilation cache is on (the same
off switches: ``MMOT_JAX_CACHE=off``, ``jax_cache=null``).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from mmot_jax import compile_cache, program_cache
from mmot_jax.io import atomic_write_bytes


def folder(kind: str) -> Path | None:
    """``<compilation cache>/../derived/<kind>``, or None when the caches are off."""
    base = compile_cache.sibling_dir("derived")
    return None if base is None else base / kind


def file_identities(paths: Iterable[str | os.PathLike]) -> list[list]:
    """[path, size, mtime_ns] of each file (folders: of every file below them), sorted."""
    found: list[list] = []
    for p in paths:
        p = Path(p).resolve()
        if not p.exists():
            found.append([str(p), -1, -1])
            continue
        files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
        for f in files:
            st = f.stat()
            found.append([str(f), st.st_size, st.st_mtime_ns])
    return sorted(found)


def key(settings: Any, inputs: Iterable[str | os.PathLike]) -> str:
    """sha256 of ``repr(settings)``, :func:`file_identities` of ``inputs`` and the source fingerprint."""
    parts = [repr(settings), file_identities(inputs), program_cache.source_fingerprint()]
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:32]


def load(kind: str, name: str) -> Any | None:
    """The saved result, or None (caches off, never saved, or unreadable: recomputed then)."""
    where = folder(kind)
    path = None if where is None else where / f"{name}.pkl"
    if path is None or not path.is_file():
        return None
    try:
        return pickle.loads(path.read_bytes())
    except Exception:  # noqa: BLE001 - a damaged entry is a miss; save() rewrites it
        return None


def save(kind: str, name: str, value: Any) -> None:
    """Keep ``value`` (picklable) for :func:`load`; nothing when the caches are off."""
    where = folder(kind)
    if where is None:
        return
    try:
        atomic_write_bytes(where / f"{name}.pkl", pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
    except OSError as err:  # a read-only or full cache folder: the result is only not kept
        warnings.warn(f"derived cache: could not write {where / name}.pkl ({err}); computed again next time",
                      stacklevel=2)
