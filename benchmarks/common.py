"""Shared benchmark helpers: environment, machine description, timing, JSON records, RESULTS.md.

Import this module before jax in every benchmark script: it pins ``OPENBLAS_NUM_THREADS=1`` (OpenBLAS
threads fighting XLA's pool stall calls for seconds, FACTS.md) and ``JAX_PLATFORMS=cpu``.

Timing rules (STYLE.md, issue 7): compile time is measured apart from steady state (``lower().compile()``
for jitted functions), every timed call ends in ``block_until_ready``, and steady state is the median of
repeats. A record is one JSON object per line with at least ``name``, a rate (``frames_per_s`` or the
relevant ``*_per_s``), ``compile_s``, ``reference`` and ``ratio`` (None where no side-by-side was made).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

# ``MMOT_BENCH_EIGEN_THREADS=0`` switches XLA CPU's multi-threaded Eigen pool off (a reported cure for
# hangs of vmapped graphs, PyAutoLabs/PyAutoFit#1528). The hang seen here was jaxlib 0.10.2's LAPACK
# kernels deadlocking XLA's 2-thread pool (gdb: lapack_strsm_ffi -> ParallelBatchMap ->
# BlockingCounter::Wait); the flag did not cure it, the unrolled Cholesky in mmot_jax.kalman did. So
# XLA's default is kept; the "xla_flags" suite times both settings.
EIGEN_OFF_FLAG = "--xla_cpu_multi_thread_eigen=false"
if os.environ.get("MMOT_BENCH_EIGEN_THREADS") == "0" and "multi_thread_eigen" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + EIGEN_OFF_FLAG).strip()

# Every benchmark process compiles through JAX's persistent cache (MMOT_JAX_CACHE=off: always cold).
from mmot_jax import compile_cache  # noqa: E402  (after the environment above is set)

compile_cache.enable()

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
RESULTS_MD = BENCH_DIR / "RESULTS.md"

# Keys every record carries, in this order, first in the JSON line and in the tables.
REQUIRED_KEYS = ("name", "frames_per_s", "compile_s", "reference", "ratio")


# ---------------------------------------------------------------------------------------------
# Machine description


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_total_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return None


def _version(module: str) -> str | None:
    try:
        mod = __import__(module)
        return getattr(mod, "__version__", None)
    except ImportError:
        return None


def machine_description() -> dict[str, Any]:
    """What the figures were measured on: CPU, cores, RAM, library versions, XLA flags, load.

    The 1-minute load average is recorded because the development machine is shared: a load above
    the core count means the figures are contended.
    """
    import jax

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    try:
        load1 = round(os.getloadavg()[0], 2)
    except OSError:
        load1 = None
    return {
        "date_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": _cpu_model(),
        "cores_logical": os.cpu_count(),
        "cores_usable": usable,
        "ram_gib": _mem_total_gib(),
        "load_avg_1min": load1,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": _version("jaxlib"),
        "numpy": _version("numpy"),
        "scipy": _version("scipy"),
        "flax": _version("flax"),
        "devices": [str(d) for d in jax.devices()],
        "jax_enable_x64": bool(jax.config.jax_enable_x64),
        "XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
        "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", ""),
        "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", ""),
        "jax_compilation_cache": str(compile_cache.cache_dir()),
    }


def device_name() -> str:
    """Short description of the default JAX device, e.g. ``cpu:2 cores``."""
    import jax

    dev = jax.devices()[0]
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    return f"{dev.platform}:{len(jax.devices())}dev:{cores}cores"


# ---------------------------------------------------------------------------------------------
# Timing


def block(tree: Any) -> Any:
    """``block_until_ready`` on every array leaf of a pytree (NumPy leaves pass through)."""
    import jax

    return jax.block_until_ready(tree)


def time_jitted(fn: Callable, args: tuple, repeats: int = 5, kwargs: dict | None = None,
                warmup: bool = True) -> dict[str, Any]:
    """Compile ``fn`` (a ``jax.jit`` object) for ``args`` and time the compiled executable.

    Compile time is ``lower(...).compile()`` alone; the first execution of the compiled function is a
    warm-up and not counted; steady state is the median of ``repeats`` further calls.

    Args:
      fn: a jitted function (has ``.lower``).
      args: positional arguments (static ones already bound, e.g. with functools.partial).
      repeats: timed calls after the warm-up.
      kwargs: keyword arguments passed to ``lower`` and the call.
      warmup: run one untimed call first (off for minutes-long calls where it would double the run).
    Returns:
      dict(compile_s, steady_s (median), min_s, times_s, out (last output), compiled (the executable:
      ``memory_analysis()`` / ``cost_analysis()`` without compiling again)).
    """
    kwargs = kwargs or {}
    t0 = time.perf_counter()
    compiled = fn.lower(*args, **kwargs).compile()
    compile_s = time.perf_counter() - t0
    out = block(compiled(*args, **kwargs)) if warmup else None
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = block(compiled(*args, **kwargs))
        times.append(time.perf_counter() - t0)
    return {
        "compile_s": compile_s,
        "steady_s": statistics.median(times),
        "min_s": min(times),
        "times_s": times,
        "out": out,
        "compiled": compiled,
    }


def time_host(fn: Callable[[], Any], repeats: int = 3, warmup: int = 0) -> dict[str, Any]:
    """Median wall time of a host (NumPy / Python) callable; no compile step.

    Returns:
      dict(compile_s=0.0, steady_s, min_s, times_s, out).
    """
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return {"compile_s": 0.0, "steady_s": statistics.median(times), "min_s": min(times), "times_s": times,
            "out": out}


def peak_rss_mib() -> float:
    """Peak resident set size of this process so far, MiB (Linux ru_maxrss is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mib() -> float | None:
    """Current resident set size, MiB, from /proc/self/statm (None off Linux)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def tree_nbytes(tree: Any) -> int:
    """Total bytes of the array leaves of a pytree (device buffers or NumPy arrays)."""
    import jax

    return int(sum(getattr(leaf, "nbytes", 0) for leaf in jax.tree_util.tree_leaves(tree)))


# ---------------------------------------------------------------------------------------------
# Records


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float):
        if value != value or value in (float("inf"), float("-inf")):
            return None
        return float(f"{value:.6g}")
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    return str(value)


def record(name: str, rate: float | None, compile_s: float | None, reference: str | None = None,
           ratio: float | None = None, rate_key: str = "frames_per_s", **extra: Any) -> dict[str, Any]:
    """Build one benchmark record with the required keys first.

    Args:
      name: benchmark name, ``group/variant`` (the group names the RESULTS.md table).
      rate: the headline rate (frames/s unless ``rate_key`` says otherwise).
      compile_s: compile time in seconds (0.0 for host code, None if not applicable).
      reference: what the figure was compared with (None when nothing was).
      ratio: rate / reference rate, measured in the same run.
      rate_key: the rate's key; ``frames_per_s`` is always present (None if the rate is another unit).
      **extra: sizes (S, T, N, M), steady_s, device, dtype, notes, ...
    Returns:
      dict ready for :func:`emit`.
    """
    rec: dict[str, Any] = {"name": name, "frames_per_s": rate if rate_key == "frames_per_s" else None,
                           "compile_s": compile_s, "reference": reference, "ratio": ratio}
    if rate_key != "frames_per_s":
        rec[rate_key] = rate
    rec.update(extra)
    return _jsonable(rec)


def emit(rec: dict[str, Any], sink: list | None = None, stream=None) -> dict[str, Any]:
    """Print one record as a JSON line (flushed, so a parent process sees it at once); keep it in ``sink``."""
    stream = stream or sys.stdout
    print(json.dumps(rec), file=stream, flush=True)
    if sink is not None:
        sink.append(rec)
    return rec


def parse_json_lines(text: str) -> list[dict[str, Any]]:
    """The JSON-object lines of a benchmark's stdout (other lines are ignored)."""
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{") and line.endswith("}"):
            try:
                obj = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(obj, dict) and "name" in obj:
                out.append(obj)
    return out


# ---------------------------------------------------------------------------------------------
# RESULTS.md


def _fmt(value: Any) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        if abs(value) >= 1000:
            return f"{value:,.0f}"
        if abs(value) >= 10:
            return f"{value:.1f}"
        return f"{value:.3g}"
    if isinstance(value, (list, dict)):
        return json.dumps(value)[:60]
    return str(value).replace("|", "/")


def markdown_tables(records: Iterable[dict[str, Any]]) -> str:
    """One Markdown table per record group (the part of ``name`` before the first '/')."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for rec in records:
        groups.setdefault(str(rec["name"]).split("/", 1)[0], []).append(rec)
    parts = []
    skip = {"times_s"}
    for group, recs in groups.items():
        keys: list[str] = list(REQUIRED_KEYS)
        for rec in recs:
            for k in rec:
                if k not in keys and k not in skip:
                    keys.append(k)
        # Drop columns that are empty in the whole group (e.g. frames_per_s for a metrics rate).
        keys = [k for k in keys if k == "name" or any(rec.get(k) is not None for rec in recs)]
        lines = [f"### {group}", "", "| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
        for rec in recs:
            lines.append("| " + " | ".join(_fmt(rec.get(k)) for k in keys) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


def append_results(records: list[dict[str, Any]], machine: dict[str, Any], title: str,
                   path: Path = RESULTS_MD, notes: str = "") -> Path:
    """Append a dated section (machine description, notes, one table per group) to RESULTS.md.

    Appending keeps the history of runs (a noisy shared machine vs a quiet one) side by side.
    """
    header = "# Benchmark results\n\nGenerated by `benchmarks/run.py`; each run appends a section.\n"
    text = path.read_text() if path.exists() else header
    mach = "\n".join(f"- {k}: {_fmt(v) if not isinstance(v, list) else ', '.join(map(str, v))}"
                     for k, v in machine.items())
    section = [f"\n## {machine.get('date_utc', '')} — {title}\n", "Machine:\n", mach, ""]
    if notes:
        section += [notes.strip(), ""]
    section += [markdown_tables(records), ""]
    from mmot_jax.io import atomic_write_text

    atomic_write_text(path, text.rstrip("\n") + "\n" + "\n".join(section))
    return path

