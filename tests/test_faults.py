"""Faults: interrupted training resumes exactly, damaged checkpoints fail clearly, writes are atomic, and
every entry point answers bad input with one clean message, a non-zero exit and nothing lost.

The bad-input matrix runs all command lines in ONE helper process (the imports of jax/flax cost ~8 CPU
seconds per process on the 2-core CI machine): each script runs as ``__main__`` with its own
``sys.argv``, exactly as ``python script args...``. A sample of the cases is re-run as genuine separate
processes to confirm the helper reports what a real command line does.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from mmot_jax import io as mio
from mmot_jax.errors import InputError
from mmot_jax.nn import checkpoint, train
from mmot_jax.nn import learned_tracker as lt
from tests.test_determinism import TCFG, TINY, assert_trees_equal, tiny_training_data

REPO = Path(__file__).resolve().parents[1]
EXP = REPO / "experiments"
SENTINEL = '{"sentinel": "an earlier run\'s result"}'
OUTPUT_NAMES = ("summary.json", "metrics.json", "results.json", "train_metrics.json", "make_world.json",
                "tables.json", "stats.json", "sweep.json")


def env() -> dict:
    e = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return {**e, "JAX_PLATFORMS": "cpu", "OPENBLAS_NUM_THREADS": "1"}


# ---------------------------------------------------------------------------------------------
# Training interrupted mid-epoch


@pytest.fixture(autouse=True)
def shared_optimizer(monkeypatch):
    """One optax object for every run of this module: ``train_step`` takes the optimizer as a static
    argument, so a fresh ``optax.adam`` per ``train()`` call would recompile each run (same maths)."""
    monkeypatch.setattr(train, "make_optimizer", _cached_optimizer)


@functools.cache
def _cached_optimizer(train_cfg):
    return REAL_MAKE_OPTIMIZER(train_cfg)


REAL_MAKE_OPTIMIZER = train.make_optimizer


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """An uninterrupted training run with checkpoints (the reference of every resume test)."""
    d = tmp_path_factory.mktemp("trained") / "checkpoints"
    ds, latents = tiny_training_data()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "make_optimizer", _cached_optimizer)
        res = train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d)
    return res, d


def test_exception_mid_epoch_resumes_to_the_same_weights(full_run, tmp_path, monkeypatch):
    full = full_run[0]
    ds, latents = tiny_training_data()
    steps_per_epoch = math.ceil(len(ds) / TCFG.batch_size)
    real_step, calls = train.train_step, []

    def dying_step(*args, **kwargs):
        calls.append(1)
        if len(calls) == steps_per_epoch + 2:  # second step of epoch 2: after epoch 1's checkpoint
            raise KeyboardInterrupt("simulated kill")
        return real_step(*args, **kwargs)

    d = tmp_path / "ck"
    monkeypatch.setattr(train, "train_step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d)
    monkeypatch.setattr(train, "train_step", real_step)
    assert checkpoint.latest_step(d) == 1
    resumed = train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d)
    assert_trees_equal(full.params, resumed.params)
    assert [h["loss"] for h in resumed.history] == [h["loss"] for h in full.history]


CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from mmot_jax.nn import train
    from tests.test_determinism import TCFG, TINY, tiny_training_data
    ck, marker, kill_at = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    real, calls = train.train_step, []
    def step(*a, **k):
        calls.append(1)
        if len(calls) == kill_at:
            marker.write_text("in epoch 2")
            time.sleep(600)  # the parent SIGKILLs us here, mid-epoch
        return real(*a, **k)
    train.train_step = step
    ds, latents = tiny_training_data()
    train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=ck)
    """
)


@pytest.mark.slow
def test_sigkill_mid_epoch_resumes_to_the_same_weights(full_run, tmp_path):
    full = full_run[0]
    ds, latents = tiny_training_data()
    kill_at = math.ceil(len(ds) / TCFG.batch_size) + 2
    d, marker = tmp_path / "ck", tmp_path / "marker"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(d), str(marker), str(kill_at)], cwd=REPO,
                            env=env(), stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 600
        while not marker.exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "child never reached epoch 2"
            time.sleep(0.2)
        proc.send_signal(signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    assert checkpoint.latest_step(d) == 1
    resumed = train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d)
    assert_trees_equal(full.params, resumed.params)


def test_leftover_partial_step_is_ignored_and_resume_completes(full_run, tmp_path):
    """A save killed half-way leaves an orbax temporary folder: never taken for a checkpoint."""
    full = full_run[0]
    ds, latents = tiny_training_data()
    d = tmp_path / "ck"
    train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d, stop_after=1)
    tmp = d / "2.orbax-checkpoint-tmp-1234567890"
    shutil.copytree(d / "1", tmp)
    for f in tmp.rglob("*"):
        if f.is_file():
            f.write_bytes(b"\0half-written")
    assert checkpoint.latest_step(d) == 1
    resumed = train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d)
    assert_trees_equal(full.params, resumed.params)


# ---------------------------------------------------------------------------------------------
# Damaged checkpoints: one InputError naming the folder (training resume and tracking load)


@pytest.fixture(scope="module")
def trained_dir(full_run) -> Path:
    return full_run[1]


def data_files(checkpoint_dir: Path) -> list[Path]:
    """The OCDBT data files of the latest step's ``state`` (relative to ``checkpoint_dir``), largest first.

    OCDBT keeps a per-process B-tree beside the merged root one; a restore reads the root's nodes and the
    data, never the per-process nodes, so not every file here is read (which one is largest varies
    between runs: the CI failure of stop 20)."""
    state = checkpoint_dir / str(checkpoint.latest_step(checkpoint_dir)) / "state"
    files = [f for f in state.rglob("*") if f.is_file() and f.parent.name == "d"]
    return [f.relative_to(checkpoint_dir) for f in sorted(files, key=lambda f: -f.stat().st_size)]


def cut_in_half(f: Path) -> None:
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])


def restore_with_one_file_cut(src: Path, dst: Path, rel: Path):
    """Copy ``src``, cut ``rel`` in half, load for tracking: the model, or the InputError raised."""
    shutil.copytree(src, dst)
    cut_in_half(dst / rel)
    try:
        return lt.load_for_tracking(dst)
    except InputError as err:
        return err


@functools.cache
def _needed_data_file(src: str) -> Path:
    for i, rel in enumerate(data_files(Path(src))):
        out = restore_with_one_file_cut(Path(src), Path(src).parent / f"probe_{i}", rel)
        if isinstance(out, InputError):
            return rel
    raise AssertionError(f"{src}: no data file whose truncation fails the restore")


def needed_data_file(src: Path) -> Path:
    """The largest data file that the restore reads (its truncation is detected)."""
    return _needed_data_file(str(src))


def damage(src: Path, dst: Path, how: str) -> Path:
    shutil.copytree(src, dst)
    step = dst / str(checkpoint.latest_step(src))
    if how == "corrupt":
        for f in (step / "state").rglob("*"):
            if f.is_file() and f.stat().st_size > 0 and f.suffix != ".json" and "metadata" not in f.name:
                f.write_bytes(b"\0garbage")
    elif how == "truncated":
        for f in (step / "state").rglob("*"):
            if f.is_file() and f.stat().st_size > 8 and f.suffix != ".json" and "metadata" not in f.name:
                f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    elif how == "truncated_array":  # one array's data file cut in half, every metadata file intact
        cut_in_half(dst / needed_data_file(src))
    elif how == "partial":
        shutil.rmtree(step / "state")
    elif how == "meta_garbage":
        for f in (step / "meta").rglob("*"):
            if f.is_file():
                f.write_text("{not json")
    elif how == "shape_mismatch":  # the meta claims another size than the stored arrays
        f = step / "meta" / "metadata"  # orbax JsonSave's file (beside commit_success.txt)
        meta = json.loads(f.read_text())
        meta["model"]["conv_channels"] += 3
        f.write_text(json.dumps(meta))
    elif how == "empty":
        shutil.rmtree(dst)
        dst.mkdir()
    return dst


DAMAGE = ["corrupt", "truncated", "truncated_array", "partial", "meta_garbage", "shape_mismatch", "empty"]


@pytest.mark.parametrize("how", DAMAGE)
def test_damaged_checkpoint_clear_error_on_tracking_load(trained_dir, tmp_path, how):
    bad = damage(trained_dir, tmp_path / f"bad_{how}", how)
    with pytest.raises(InputError, match=str(bad)):
        lt.load_for_tracking(bad)


def test_a_cut_data_file_fails_the_restore_or_was_never_read(trained_dir, tmp_path):
    """Each data file cut in half, one at a time: the restore names the folder, or returns arrays
    bit-identical to the undamaged checkpoint's (the file is a per-process B-tree node it does not read).
    Never different weights without an error; and the array data itself is always checked."""
    ref = lt.load_for_tracking(trained_dir)
    errors = 0
    for i, rel in enumerate(data_files(trained_dir)):
        out = restore_with_one_file_cut(trained_dir, tmp_path / f"cut_{i}", rel)
        if isinstance(out, InputError):
            assert str(tmp_path / f"cut_{i}") in str(out)
            errors += 1
        else:
            assert_trees_equal(out.params, ref.params)
    assert errors >= 1


@pytest.mark.parametrize("how", ["corrupt", "truncated_array", "partial", "meta_garbage", "shape_mismatch"])
def test_damaged_checkpoint_clear_error_on_training_resume(trained_dir, tmp_path, how):
    bad = damage(trained_dir, tmp_path / f"bad_{how}", how)
    ds, latents = tiny_training_data()
    with pytest.raises(InputError, match=str(bad)):
        train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=bad)


@pytest.mark.parametrize("how", ["truncated_array", "truncated"])
def test_damaged_checkpoint_is_one_console_line(trained_dir, tmp_path, how):
    """The command line: one line naming the folder, none of orbax's or TensorStore's own output."""
    bad = damage(trained_dir, tmp_path / f"bad_{how}", how)
    run_dir = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(EXP / "track.py"), "data=tiny", f"model.checkpoint={bad}",
                           f"hydra.run.dir={run_dir}"], cwd=REPO, env=env(), capture_output=True, text=True,
                          timeout=600)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert len(lines) == 1 and str(bad) in lines[0] and len(lines[0]) < 600, lines[:5]
    assert "Event loop" not in proc.stdout + proc.stderr and "Traceback" not in proc.stdout + proc.stderr
    assert "[absl]" not in proc.stdout, proc.stdout  # nor orbax's log lines


def test_resume_is_said_and_recorded(full_run, tmp_path, caplog):
    ds, latents = tiny_training_data()
    d = tmp_path / "ck"
    first = train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d, stop_after=1)
    assert first.resumed_from is None
    with caplog.at_level("INFO", logger="mmot_jax.nn.train"):
        resumed = train.train(ds, latents, train.RawFeatures(), TINY, TCFG, checkpoint_dir=d)
    assert resumed.resumed_from == 1
    said = [r.getMessage() for r in caplog.records if r.name == "mmot_jax.nn.train"]
    assert any(f"resumed from {d} at step 1 of {len(full_run[0].history)}" in m for m in said), said
    assert_trees_equal(full_run[0].params, resumed.params)


# ---------------------------------------------------------------------------------------------
# Atomic result writing


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != "out.json")


@pytest.mark.parametrize("where", ["replace", "fsync", "write"])
def test_atomic_write_interrupted_keeps_old_file(tmp_path, monkeypatch, where):
    target = tmp_path / "out.json"
    target.write_text(SENTINEL)

    def boom(*args, **kwargs):
        raise KeyboardInterrupt(f"killed during {where}")

    if where == "replace":
        monkeypatch.setattr(os, "replace", boom)
    elif where == "fsync":
        monkeypatch.setattr(os, "fsync", boom)
    else:  # the JSON text itself fails half-way through serialisation
        monkeypatch.setattr(mio.json, "dumps", boom)
    with pytest.raises(KeyboardInterrupt):
        mio.atomic_write_json(target, {"new": list(range(1000))})
    assert target.read_text() == SENTINEL
    assert leftovers(tmp_path) == []


def test_atomic_write_unserialisable_keeps_old_file(tmp_path):
    target = tmp_path / "out.json"
    target.write_text(SENTINEL)
    with pytest.raises(TypeError):
        mio.atomic_write_json(target, {"bad": object()})
    assert target.read_text() == SENTINEL and leftovers(tmp_path) == []
    mio.atomic_write_json(target, {"nan": float("nan"), "inf": np.float32("inf"), "arr": np.arange(2)})
    assert json.loads(target.read_text()) == {"nan": None, "inf": None, "arr": [0, 1]}


SIGKILL_WRITER = textwrap.dedent(
    """
    import os, sys, time
    from mmot_jax import io
    def stuck(*a, **k):
        open(sys.argv[2], "w").write("written, not yet replaced")
        time.sleep(600)
    os.replace = stuck
    io.atomic_write_json(sys.argv[1], {"new": list(range(100000))})
    """
)


def test_atomic_write_sigkill_between_write_and_rename(tmp_path):
    target, marker = tmp_path / "out.json", tmp_path / "marker"
    target.write_text(SENTINEL)
    proc = subprocess.Popen([sys.executable, "-c", SIGKILL_WRITER, str(target), str(marker)], cwd=REPO,
                            env=env())
    try:
        deadline = time.monotonic() + 120
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert target.read_text() == SENTINEL
    # SIGKILL cannot run cleanup: the full temporary file stays, hidden (dot-prefixed, .tmp), never the
    # target name (docs/RELIABILITY.md).
    rest = [n for n in leftovers(tmp_path) if n != "marker"]
    assert all(n.startswith(".out.json.") and n.endswith(".tmp") for n in rest), rest


# ---------------------------------------------------------------------------------------------
# Bad inputs through every entry point

DRIVER = textwrap.dedent(
    """
    import contextlib, io, json, os, runpy, sys, traceback
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from hydra.core.global_hydra import GlobalHydra

    def run_case(script, argv):
        GlobalHydra.instance().clear()
        out, err, code, old = io.StringIO(), io.StringIO(), 0, sys.argv
        sys.argv = [script, *argv]
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    runpy.run_path(script, run_name="__main__")
                except SystemExit as exc:
                    code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
                except BaseException:  # what the interpreter prints before exiting 1
                    traceback.print_exc()
                    code = 1
        finally:
            sys.argv = old
            GlobalHydra.instance().clear()
        return {"rc": code, "stdout": out.getvalue(), "stderr": err.getvalue()}

    cases = json.load(open(sys.argv[1]))
    json.dump({c["id"]: run_case(c["script"], c["argv"]) for c in cases}, open(sys.argv[2], "w"))
    """
)

ENTRY_POINTS = ("track", "evaluate", "train", "make_world", "ablation", "sweep", "estimate_covariance",
                "world_stats")
HYDRA_EXIT = 2  # a config error (unknown key): Hydra's message, exit 2 like an InputError (errors.run)


def quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def write_inputs(root: Path) -> dict[str, Path]:
    """Tiny valid nuScenes-format files (1 scene x 3 frames, one car) and bad variants."""
    frames, gt_boxes, ego, results = [], [], {}, {}
    for t in range(3):
        tok = f"s0-{t}"
        frames.append({"sample_token": tok, "timestamp": 1_000_000 + 500_000 * t, "frame_index": t})
        ego[tok] = [0.0, 0.0, 0.0]
        box = {"translation": [5.0 + t, 2.0, 1.0], "size": [1.9, 4.5, 1.6], "rotation": quat(0.0),
               "velocity": [2.0, 0.0]}
        stamp = frames[-1]["timestamp"]
        gt_boxes.append({"sample_token": tok, "timestamp": stamp, "frame_index": t, **box,
                         "tracking_id": "car0", "tracking_name": "car", "num_pts": 10})
        results[tok] = [{"sample_token": tok, **box, "detection_name": "car", "detection_score": 0.9,
                         "attribute_name": ""}]
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}
    paths = {k: root / f"{k}.json" for k in ("det", "gt", "det_nan", "det_class", "pred_unknown_token")}
    paths["det"].write_text(json.dumps({"meta": meta, "results": results}))
    gt = {"scenes": {"s0": gt_boxes}, "frames": {"s0": frames}, "ego_poses": ego}
    paths["gt"].write_text(json.dumps(gt))
    nan = json.loads(paths["det"].read_text())
    nan["results"]["s0-1"][0]["translation"][0] = float("nan")
    paths["det_nan"].write_text(json.dumps(nan))
    cls = json.loads(paths["det"].read_text())
    cls["results"]["s0-2"][0]["detection_name"] = "spaceship"
    paths["det_class"].write_text(json.dumps(cls))
    keep = ("sample_token", "translation", "size", "rotation", "velocity")
    pred = {tok: [{**{k: r[0][k] for k in keep}, "tracking_id": "1", "tracking_name": "car",
                   "tracking_score": 0.9}] for tok, r in results.items()}
    pred["no-such-sample"] = [{**pred["s0-0"][0], "sample_token": "no-such-sample"}]
    paths["pred_unknown_token"].write_text(json.dumps({"meta": meta, "results": pred}))
    paths["garbage"] = root / "garbage.json"
    paths["garbage"].write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe garbage")
    # a real-feature file of the wrong shape: f3d is [D, 5] instead of [D, C, K, K]
    paths["bad_npz"] = root / "features_bad.npz"
    np.savez(paths["bad_npz"], sample_tokens=np.array(list(results)),
             sample_index=np.arange(3, dtype=np.int32), box_index=np.zeros(3, np.int32),
             f3d=np.zeros((3, 5), np.float32), f2d=np.zeros((3, 7), np.float32))
    return paths


def cases(p: dict[str, Path]) -> list[dict]:
    """(entry, case, argv, needle, rc): rc 2 = InputError via clean_exit, HYDRA_EXIT = Hydra config error."""
    nx = "/nonexistent/input.json"
    nus = ["data=nuscenes_json"]
    out = [
        ("track", "missing_data", [*nus, f"data.detections={nx}", f"data.gt={nx}"], nx, 2),
        ("track", "unreadable_data", [*nus, f"data.detections={p['garbage']}", f"data.gt={p['gt']}"],
         str(p["garbage"]), 2),
        ("track", "nan_detection", [*nus, f"data.detections={p['det_nan']}", f"data.gt={p['gt']}"],
         str(p["det_nan"]), 2),
        ("track", "unknown_class", [*nus, f"data.detections={p['det_class']}", f"data.gt={p['gt']}"],
         "spaceship", 2),
        ("track", "missing_checkpoint", [*nus, f"data.detections={p['det']}", f"data.gt={p['gt']}",
                                         "model.checkpoint=/nonexistent/ckpt"], "/nonexistent/ckpt", 2),
        ("evaluate", "missing_data", [*nus, f"data.gt={nx}", f"results={nx}"], nx, 2),
        ("evaluate", "unreadable_data", [*nus, f"data.gt={p['gt']}", f"results={p['garbage']}"],
         str(p["garbage"]), 2),
        ("evaluate", "unknown_sample_token",
         [*nus, f"data.gt={p['gt']}", f"results={p['pred_unknown_token']}"], "no-such-sample", 2),
        ("train", "missing_data", [*nus, f"data.train_detections={nx}", f"data.train_gt={nx}"], nx, 2),
        ("train", "features_wrong_shape", [*nus, f"data.detections={p['det']}", f"data.gt={p['gt']}",
                                           f"data.train_detections={p['det']}", f"data.train_gt={p['gt']}",
                                           f"+data.train_features={p['bad_npz']}"], str(p["bad_npz"]), 2),
        ("make_world", "unknown_preset", ["preset=nope"], "nope", 2),
        ("ablation", "missing_data", [*nus, f"data.detections={nx}", f"data.gt={nx}"], nx, 2),
        ("estimate_covariance", "missing_data", [*nus, f"data.train_detections={nx}", f"data.train_gt={nx}"],
         nx, 2),
        ("world_stats", "not_a_world", [*nus], "world", 2),
        ("sweep", "missing_data", [*nus, f"data.detections={nx}", f"data.gt={nx}"], nx, 2),
        ("sweep", "missing_multirun_dir", ["sweep=summarize", "sweep.dir=/nonexistent/multirun"],
         "/nonexistent/multirun", 2),
    ]
    out += [(e, "unknown_hydra_key", ["nonexistent_key=1"], "nonexistent_key", HYDRA_EXIT)
            for e in ENTRY_POINTS]
    # Hydra's config-error message keeps its own several lines; every InputError is one line
    return [dict(entry=e, case=c, argv=a, needle=n, rc=rc, one_line=c != "unknown_hydra_key")
            for e, c, a, n, rc in out]


CASE_IDS = [f"{c['entry']}-{c['case']}" for c in cases({k: Path(k) for k in (
    "det", "gt", "det_nan", "det_class", "pred_unknown_token", "garbage", "bad_npz")})]
KNOWN_BUGS: dict[str, str] = {}  # entry-point cases pinned as strict xfail while a bug is open
CASE_PARAMS = [pytest.param(cid, marks=pytest.mark.xfail(strict=True, reason=KNOWN_BUGS[cid]))
               if cid in KNOWN_BUGS else cid for cid in CASE_IDS]
TQDM_LINE = re.compile(r"\d+%\|")  # a progress bar (tqdm writes to stderr): not an error message


def argv_for(case: dict, run_dir: Path) -> list[str]:
    return [*case["argv"], f"hydra.run.dir={run_dir}"]


@pytest.fixture(scope="module")
def bad_input_runs(tmp_path_factory):
    """Run every existing entry point x case in one helper process; returns (cases, results, run dirs)."""
    root = tmp_path_factory.mktemp("bad_inputs")
    all_cases = cases(write_inputs(root))
    todo, dirs = [], {}
    for case in all_cases:
        cid = f"{case['entry']}-{case['case']}"
        script = EXP / f"{case['entry']}.py"
        if not script.exists():
            continue
        run_dir = root / "runs" / cid
        run_dir.mkdir(parents=True)
        for name in OUTPUT_NAMES:  # "nothing lost": an earlier run's results in the same run dir
            (run_dir / name).write_text(SENTINEL)
        dirs[cid] = run_dir
        todo.append({"id": cid, "script": str(script), "argv": argv_for(case, run_dir)})
    (root / "cases.json").write_text(json.dumps(todo))
    (root / "driver.py").write_text(DRIVER)
    env_ = {**env(), "MMOT_CACHE": str(root / "cache")}
    proc = subprocess.run([sys.executable, str(root / "driver.py"), str(root / "cases.json"),
                           str(root / "results.json")], cwd=REPO, env=env_, capture_output=True, text=True,
                          timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((root / "results.json").read_text())
    return {f"{c['entry']}-{c['case']}": c for c in all_cases}, results, dirs


def check_clean_failure(case: dict, res: dict, run_dir: Path) -> None:
    err = res["stderr"]
    assert res["rc"] == case["rc"], f"exit {res['rc']} (expected {case['rc']}); stderr:\n{err[-3000:]}"
    assert "Traceback" not in err, err[-3000:]
    assert case["needle"] in err, err[-3000:]
    if case["rc"] == 2 and case.get("one_line", True):  # clean_exit: one message line (progress bars aside)
        lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip() and not TQDM_LINE.search(ln)]
        assert len(lines) == 1, lines
    for name in OUTPUT_NAMES:
        assert (run_dir / name).read_text() == SENTINEL, f"{name} overwritten by a failed run"
    assert not list(run_dir.rglob("*.tmp")), "temporary files left behind"


@pytest.mark.parametrize("cid", CASE_PARAMS)
def test_entry_point_bad_input(bad_input_runs, cid):
    all_cases, results, dirs = bad_input_runs
    case = all_cases[cid]
    if cid not in results:
        pytest.skip(f"experiments/{case['entry']}.py does not exist (not testable yet)")
    check_clean_failure(case, results[cid], dirs[cid])


@pytest.mark.parametrize("cid", ["evaluate-missing_data"])
def test_helper_matches_a_real_command_line(bad_input_runs, cid, tmp_path):
    """The in-process helper reports what a genuine separate process does (exit code, stderr)."""
    all_cases, results, _ = bad_input_runs
    case = all_cases[cid]
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    for name in OUTPUT_NAMES:
        (run_dir / name).write_text(SENTINEL)
    proc = subprocess.run([sys.executable, str(EXP / f"{case['entry']}.py"), *argv_for(case, run_dir)],
                          cwd=REPO, env=env(), capture_output=True, text=True, timeout=600)
    real = {"rc": proc.returncode, "stderr": proc.stderr}
    check_clean_failure(case, real, run_dir)
    assert real["rc"] == results[cid]["rc"]
    assert real["stderr"] == results[cid]["stderr"]


def test_optimizer_is_a_stable_static_argument():
    assert hash(REAL_MAKE_OPTIMIZER(TCFG)) == hash(REAL_MAKE_OPTIMIZER(TCFG))


def test_nuscenes_json_config_declares_the_feature_keys():
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(REPO / "conf"), version_base="1.3"):
        cfg = compose("train", overrides=["data=nuscenes_json"])
    assert "features" in cfg.data and "train_features" in cfg.data
