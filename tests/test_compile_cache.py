"""mmot_jax.compile_cache: the persistent compilation cache hits across processes, and its switches."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

PROGRAM = """
import json, sys
import jax, jax.numpy as jnp
from mmot_jax import compile_cache
folder = compile_cache.enable(sys.argv[1])
since = compile_cache.window()
f = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * 3.0) @ x)
y = float(f(jnp.arange(64.0)))
print(json.dumps({"folder": None if folder is None else str(folder), "y": y, **compile_cache.report(since)}))
"""


def _run(arg: str, **env: str) -> dict:
    base = {k: v for k, v in os.environ.items() if k != "MMOT_JAX_CACHE"}
    proc = subprocess.run([sys.executable, "-c", PROGRAM, arg], capture_output=True, text=True, cwd=REPO,
                          env={**base, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO), **env}, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_second_process_loads_from_the_cache(tmp_path):
    cold = _run(str(tmp_path / "jax"))
    warm = _run(str(tmp_path / "jax"))
    assert cold["folder"] == str((tmp_path / "jax").resolve())
    assert cold["jax_cache"]["misses"] >= 1 and cold["jax_cache"]["hits"] == 0 and not cold["cache_hit"]
    assert warm["jax_cache"]["hits"] >= 1 and warm["jax_cache"]["misses"] == 0 and warm["cache_hit"]
    assert warm["y"] == cold["y"]
    assert any((tmp_path / "jax").iterdir())
    assert warm["startup_s"] > 0


def test_off_switches(tmp_path):
    off = _run(str(tmp_path / "jax"), MMOT_JAX_CACHE="off")
    assert off["folder"] is None and not off["cache_hit"] and off["jax_cache"]["dir"] is None
    assert not (tmp_path / "jax").exists()
    assert _run("null")["folder"] is None  # a conf's ``jax_cache: null`` arrives as None / "null"
    moved = _run(str(tmp_path / "a"), MMOT_JAX_CACHE=str(tmp_path / "b"))
    assert moved["folder"] == str((tmp_path / "b").resolve())


def test_an_unusable_cache_folder_is_one_line_exit_2(tmp_path):
    """MMOT_CACHE naming a file: the command says so in one line (no traceback) and exits 2."""
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    base = {k: v for k, v in os.environ.items() if k != "MMOT_JAX_CACHE"}
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / "track.py"), "data=tiny",
                           f"hydra.run.dir={tmp_path / 'run'}"], capture_output=True, text=True, cwd=REPO,
                          env={**base, "JAX_PLATFORMS": "cpu", "MMOT_CACHE": str(not_a_folder)}, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "compilation cache: cannot use" in lines[0] and str(not_a_folder) in lines[0]
