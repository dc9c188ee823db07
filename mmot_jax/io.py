"""Atomic result writing: a killed run never leaves a half-written file."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

# Files completed by this process, in order (the Ctrl-C message names the last one): every writer of
# results appends here once its file is complete, ``atomic_write_text`` and the checkpoint saver.
_WRITTEN: list[Path] = []


_critical_depth = 0  # > 0 while a write and its record must not be split by Ctrl-C


@contextlib.contextmanager
def uninterruptible() -> Iterator[None]:
    """A section Ctrl-C waits for (``mmot_jax.errors`` defers SIGINT while one is open): a file and its
    entry in the written list are done together, so the interrupt line names every complete file."""
    global _critical_depth
    _critical_depth += 1
    try:
        yield
    finally:
        _critical_depth -= 1


def in_uninterruptible() -> bool:
    return _critical_depth > 0


def record_written(path: str | os.PathLike) -> None:
    """Note that ``path`` (a file or a checkpoint folder) is now complete."""
    _WRITTEN.append(Path(path).absolute())


def written_count() -> int:
    """How many completed files were recorded so far (a mark for :func:`written_since`)."""
    return len(_WRITTEN)


def written_since(mark: int) -> list[Path]:
    """The files completed since ``mark`` (from :func:`written_count`), in order."""
    return list(_WRITTEN[mark:])


def _json_safe(obj: Any) -> Any:
    """NaN/inf -> None (JSON null); NumPy scalars/arrays -> Python."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _json_safe(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    with uninterruptible():
        _atomic_write(Path(path), text)
    record_written(Path(path))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """``atomic_write_text`` for bytes; not recorded as a command's output (caches use it)."""
    with uninterruptible():
        _atomic_write(Path(path), data)


def _atomic_write(path: Path, content: str | bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    # mkstemp creates 0600 files; results are meant to be shared like any file the user writes.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        with os.fdopen(fd, "wb" if isinstance(content, bytes) else "w") as f:
            f.write(content)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 1) -> None:
    """Atomically write ``obj`` as JSON (NaN/inf as null)."""
    atomic_write_text(path, json.dumps(_json_safe(obj), indent=indent, allow_nan=False))
