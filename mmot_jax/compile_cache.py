"""JAX's persistent compilation cache for every command, and how a run knows whether it hit.

Every entry point calls :func:`enable` before its first ``jit``: compiled XLA programs are written to
``$MMOT_CACHE/jax`` (default ``.cache/jax``) and a later process with the same program, shapes and
static config loads the executable instead of compiling it. On this CPU jaxlib that turns a KITTI
``track.py`` run's seconds of compilation into tens of milliseconds of loading.

Two thresholds must be lowered for the cache to be used on CPU: JAX skips programs that compiled in
under ``jax_persistent_cache_min_compile_time_secs`` (default 1 s, which leaves out most of ours) and
may apply a file-system minimum entry size. Both are set to "cache everything".

Off switches: ``MMOT_JAX_CACHE=off`` in the environment (wins over everything, for timing cold runs),
or ``jax_cache=null`` on a command line. ``MMOT_JAX_CACHE=<dir>`` moves the cache.

``MMOT_XLA_FAST_COMPILE=1`` also switches XLA CPU's new fusion emitters off
(``--xla_cpu_use_fusion_emitters=false``, set before the backend starts): on the 2-core machine the KITTI
Car val tracker then compiled 2.3-2.6x faster with bit-identical outputs, but the nuScenes-sized batch
(16 x 40, N = 128, M = 256) ran 3.4x slower in steady state, so it suits one-off small runs only.

Hits are counted through ``jax.monitoring`` events (``/jax/compilation_cache/cache_hits`` and
``cache_misses``); :func:`counts` and :func:`report` turn a window of them into summary fields.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import jax

from mmot_jax.errors import InputError

ENV_SWITCH = "MMOT_JAX_CACHE"
FAST_COMPILE_ENV = "MMOT_XLA_FAST_COMPILE"
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"
OFF_VALUES = ("off", "0", "false", "none", "null", "")
HIT_EVENT = "/jax/compilation_cache/cache_hits"
MISS_EVENT = "/jax/compilation_cache/cache_misses"
REQUEST_EVENT = "/jax/compilation_cache/compile_requests_use_cache"
SAVED_EVENT = "/jax/compilation_cache/compile_time_saved_sec"

_COUNTS = {HIT_EVENT: 0, MISS_EVENT: 0, REQUEST_EVENT: 0}
_SAVED_S = [0.0]
_STATE: dict = {"dir": None, "listening": False}


def default_dir() -> Path:
    """``$MMOT_CACHE/jax`` (``.cache/jax`` when MMOT_CACHE is unset)."""
    return Path(os.environ.get("MMOT_CACHE", ".cache")) / "jax"


def _on_event(event: str, **_: object) -> None:
    if event in _COUNTS:
        _COUNTS[event] += 1


def _on_duration(event: str, duration: float, **_: object) -> None:
    if event == SAVED_EVENT:
        _SAVED_S[0] += float(duration)


def _listen() -> None:
    if not _STATE["listening"]:
        jax.monitoring.register_event_listener(_on_event)
        jax.monitoring.register_event_duration_secs_listener(_on_duration)
        _STATE["listening"] = True


def enable(path: str | os.PathLike | None = "default") -> Path | None:
    """Turn on the persistent compilation cache (call before the first ``jit`` of the process).

    Args:
      path: cache folder; ``"default"``: :func:`default_dir`; None (a conf's ``jax_cache: null``): off.
        The environment variable ``MMOT_JAX_CACHE`` overrides it: ``off`` disables, a path moves it.
        ``MMOT_XLA_FAST_COMPILE=1`` adds the fast-compile XLA flag (module docstring).
    Returns:
      The cache folder in use, or None when the cache stays off.
    Raises:
      InputError: the folder cannot be created (e.g. MMOT_CACHE names a file).
    """
    if os.environ.get(FAST_COMPILE_ENV, "").strip().lower() in ("1", "true", "on"):
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_cpu_use_fusion_emitters" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()
    env = os.environ.get(ENV_SWITCH)
    if env is not None:
        path = None if env.strip().lower() in OFF_VALUES else env
    if path == "default":
        path = default_dir()
    _listen()
    if path is None or str(path).strip().lower() in OFF_VALUES:
        return None
    folder = Path(path).expanduser().resolve()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # a user's MMOT_CACHE / MMOT_JAX_CACHE / jax_cache: one line, not a traceback
        raise InputError(f"compilation cache: cannot use {folder} ({err.strerror}); point MMOT_CACHE or "
                         f"MMOT_JAX_CACHE at a writable folder, or set MMOT_JAX_CACHE=off") from None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # cache every program, however fast it compiled (the default skips those under 1 s)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    # -1: no minimum entry size and no file-system-specific override of it
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _STATE["dir"] = folder
    return folder


def cache_dir() -> Path | None:
    """The folder :func:`enable` set, or None when the cache is off."""
    return _STATE["dir"]


def sibling_dir(name: str) -> Path | None:
    """``<cache folder>/../<name>``: where the project's other caches live (traced programs, derived
    results), on and off with this one; None when it is off."""
    folder = cache_dir()
    return None if folder is None else folder.parent / name


def counts() -> dict[str, float]:
    """Cache events of this process so far: {"hits", "misses", "requests", "saved_s"}."""
    return {
        "hits": _COUNTS[HIT_EVENT],
        "misses": _COUNTS[MISS_EVENT],
        "requests": _COUNTS[REQUEST_EVENT],
        "saved_s": _SAVED_S[0],
    }


def window() -> dict[str, float]:
    """Snapshot at the start of a command's work: :func:`counts` plus ``startup_s`` (see :func:`report`)."""
    return {**counts(), "startup_s": startup_s()}


def report(since: dict[str, float]) -> dict:
    """Summary fields for the compilations since the snapshot ``since`` (a :func:`window` result).

    Returns:
      {"startup_s": process start to the snapshot (imports, Hydra), "cache_hit": every program
      compiled since came from the cache (False when the cache is off or nothing was compiled),
      "jax_cache": {"dir", "hits", "misses", "saved_s"}}.
    """
    now = counts()
    hits = now["hits"] - since["hits"]
    misses = now["misses"] - since["misses"]
    folder = cache_dir()
    return {
        "startup_s": since.get("startup_s"),
        "cache_hit": bool(folder is not None and hits > 0 and misses == 0),
        "jax_cache": {
            "dir": None if folder is None else str(folder),
            "hits": int(hits),
            "misses": int(misses),
            "saved_s": now["saved_s"] - since["saved_s"],
        },
    }


def process_start() -> float:
    """Wall-clock time (``time.time()``) at which this process started (Linux /proc; else import time)."""
    try:
        with open("/proc/self/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        ticks = int(fields[19])  # field 22 of stat(5): starttime, clock ticks after boot
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return time.time() - uptime + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return _IMPORTED_AT


def startup_s() -> float:
    """Seconds from the process start until now (interpreter, imports, Hydra composition)."""
    return time.time() - process_start()


_IMPORTED_AT = time.time()
