"""Traced programs kept on disk, so that a warm command skips tracing and lowering.

JAX's persistent compilation cache (:mod:`mmot_jax.compile_cache`) saves XLA's compile, but each
process still traces the Python tracker into a jaxpr and lowers it to StableHLO before it can look the
executable up: on a KITTI Car val ``track.py`` run that is 1.8 s of tracing and 0.5 s of lowering
against 0.5 s of loading the executable (2026-12-22, quiet 2-core machine). Here the traced program
is exported (:mod:`jax.export`: StableHLO with its calling convention) to
``$MMOT_CACHE/programs/<key>.jaxexport``; a later process with the same key deserializes it and
compiles ``exported.call``, whose executable the compilation cache then holds.

The key covers everything the traced program depends on: the caller's description of the static
function (``key``: e.g. the tracker config and the scene layout), the arguments' tree structure, shapes
and dtypes, the jax / jaxlib versions, the backend, ``jax_enable_x64``, ``XLA_FLAGS`` and the contents
of every source file of the ``mmot_jax`` package. A function that cannot be exported (a host callback:
the scipy Hungarian solver on CPU) is compiled directly, as without this cache. It is on exactly when
the compilation cache is on (the same off switches, ``MMOT_JAX_CACHE=off`` or ``jax_cache=null``).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from mmot_jax import compile_cache
from mmot_jax.io import atomic_write_bytes

SUFFIX = ".jaxexport"
PACKAGE = Path(__file__).resolve().parent


@functools.lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """sha256 of every ``.py`` file of the mmot_jax package (paths and contents)."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(PACKAGE)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def program_dir() -> Path | None:
    """``<compilation cache>/../programs``, or None when the compilation cache is off."""
    return compile_cache.sibling_dir("programs")


def program_key(key: str, args: tuple) -> str:
    """The file name stem of a program: sha256 of ``key``, the arguments' structure and avals, the
    versions, backend and flags, and :func:`source_fingerprint`."""
    leaves, treedef = jax.tree.flatten(args)
    parts = {
        "key": key,
        "tree": str(treedef),
        "avals": [f"{jax.numpy.shape(x)}:{jax.numpy.result_type(x)}" for x in leaves],
        "jax": jax.__version__,
        "jaxlib": jax.lib.__version__,
        "backend": jax.default_backend(),
        "x64": bool(jax.config.jax_enable_x64),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "source": source_fingerprint(),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]


def compile_program(fn: Callable, key: str | None, *args: Any,
                    compiler_options: dict | None = None) -> tuple[Any, dict]:
    """``jax.jit(fn)`` compiled for ``args``, through the program cache when ``key`` is given.

    ``compiler_options``: XLA options of this one compile (e.g.
    :data:`mmot_jax.runner.LANE_COMPILER_OPTIONS`); the compilation cache keys on them, the traced
    program does not depend on them.

    Returns:
      (compiled callable, {"compile_s": seconds to trace / load, lower and compile,
      "program_cache": "hit" | "miss" | "off" | "unsupported"}).
    """
    t0 = time.perf_counter()
    folder = program_dir()
    if key is None or folder is None:
        compiled = jax.jit(fn).lower(*args).compile(compiler_options)
        return compiled, {"compile_s": time.perf_counter() - t0, "program_cache": "off"}
    path = folder / f"{program_key(key, args)}{SUFFIX}"
    status = "miss"
    exported = None
    if path.is_file():
        try:
            exported = jax.export.deserialize(bytearray(path.read_bytes()))
            status = "hit"
        except Exception:  # noqa: BLE001 - a damaged or foreign file is a miss, rewritten below
            exported = None
    if exported is None:
        try:
            exported = jax.export.export(jax.jit(fn))(*args)
        except Exception:  # noqa: BLE001 - e.g. a host callback: not exportable, compiled directly
            compiled = jax.jit(fn).lower(*args).compile(compiler_options)
            return compiled, {"compile_s": time.perf_counter() - t0, "program_cache": "unsupported"}
        try:
            atomic_write_bytes(path, bytes(exported.serialize()))
        except OSError as err:  # a read-only or full cache folder: this run is not kept, and says so
            warnings.warn(f"program cache: could not write {path} ({err}); the next run traces again",
                          stacklevel=2)
    compiled = jax.jit(exported.call).lower(*args).compile(compiler_options)
    return compiled, {"compile_s": time.perf_counter() - t0, "program_cache": status}
