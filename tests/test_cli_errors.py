"""No silent drops, no tracebacks: KITTI files, checkpoints, config errors and Ctrl-C at the command line.

Each case of the fault table is checked where its promise lives: the library raises an InputError naming
file, line and field, or counts the rows a protocol leaves out; the command line prints one line and
exits 2 (bad input, config error), 130 (Ctrl-C) or keeps a genuine bug's code. The command-line cases run
in ONE helper process (the ``DRIVER`` of tests/test_faults.py: each script as ``__main__``), the Ctrl-C
cases as real processes receiving a real SIGINT.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from mmot_jax.data import kitti as kitti_data
from mmot_jax.data import report
from mmot_jax.errors import InputError
from mmot_jax.metrics import kitti
from tests.conftest import kitti_root
from tests.test_faults import DRIVER, OUTPUT_NAMES, SENTINEL, TQDM_LINE, check_clean_failure, env

REPO = Path(__file__).resolve().parents[1]
EXP = REPO / "experiments"
REFERENCE = REPO.parent / "shared" / "reference" / "kitti_ab3dmot_results" / "Car_val"
SEQ = "0012"  # the shortest val sequence (78 frames)
EMPTY_SEQ = "0014"  # its detection file is emptied in the empty-file case


# ---------------------------------------------------------------------------------------------
# Helpers: a KITTI folder of symlinks with some files replaced, edited result lines


def kitti_copy(dst: Path, edits: dict[str, str] | None = None) -> Path:
    """A KITTI root at ``dst``: every file a symlink to the shared one, except ``edits`` {relpath: text}."""
    src = kitti_root()
    edits = edits or {}
    for f in src.rglob("*"):
        if f.is_file():
            rel = str(f.relative_to(src))
            out = dst / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            if rel in edits:
                out.write_text(edits[rel])
            else:
                out.symlink_to(f)
    return dst


def reference_lines() -> list[str]:
    if not REFERENCE.is_dir():
        pytest.skip(f"reference results not found at {REFERENCE}")
    return (REFERENCE / f"{SEQ}.txt").read_text().splitlines()


def edit_field(line: str, index: int, value: str) -> str:
    tok = line.split()
    tok[index] = value
    return " ".join(tok)


def results_dir(root: Path, lines: list[str]) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    (root / f"{SEQ}.txt").write_text("\n".join(lines) + "\n")
    return root


def evaluate_seq(res: Path, root: Path | None = None) -> dict:
    return kitti.evaluate(res, root=root or kitti_root(), seqs=[SEQ], category="Car", iou_thresholds=(0.25,))


# ---------------------------------------------------------------------------------------------
# Evaluator: rows of other types are counted drops; a bad row is an error naming file, line, field


def test_other_type_rows_are_counted_and_change_nothing(kitti_dir, tmp_path):
    lines = reference_lines()
    # the same boxes again as Truck / Pedestrian rows (new ids): the devkit's class filter skips them
    extra = [edit_field(edit_field(ln, 2, "Truck"), 1, str(100_000 + i)) for i, ln in enumerate(lines[:30])]
    extra += [
        edit_field(edit_field(ln, 2, "Pedestrian"), 1, str(200_000 + i)) for i, ln in enumerate(lines[:5])
    ]
    plain = evaluate_seq(results_dir(tmp_path / "plain", lines))["0.25"]
    mixed = evaluate_seq(results_dir(tmp_path / "mixed", lines + extra))["0.25"]
    for key in ("sAMOTA", "AMOTA", "MOTA", "FP", "FN", "IDS", "TP", "nGT"):
        assert mixed[key] == plain[key], key
    path = str(tmp_path / "mixed" / f"{SEQ}.txt")
    assert mixed["dropped"][path] == {"type Truck": 30, "type Pedestrian": 5}
    assert str(tmp_path / "plain" / f"{SEQ}.txt") not in plain["dropped"]
    message = kitti.drop_message(mixed["dropped"])
    assert "results: 35 rows (type Pedestrian 5, type Truck 30)" in message


@pytest.mark.parametrize(
    "case,edit,match",
    [
        (
            "unknown_type",
            lambda ln: edit_field(ln, 2, "Foo"),
            r"line 4, field type: unknown object type 'Foo'",
        ),
        (
            "frame_beyond",
            lambda ln: edit_field(ln, 0, str(int(ln.split()[0]) + 100)),
            r"line 4, field frame: frame \d+ is beyond the sequence \(frames 0\.\.77\)",
        ),
        (
            "negative_height",
            lambda ln: edit_field(ln, 10, "-1.5"),
            r"line 4, fields h w l: non-positive size",
        ),
        (
            "float32_overflow",
            lambda ln: edit_field(ln, 15, "1e39"),
            r"line 4, field z: value 1e\+39 overflows",
        ),
    ],
)
def test_bad_result_row_names_file_line_field(kitti_dir, tmp_path, case, edit, match):
    lines = reference_lines()
    lines[3] = edit(lines[3])
    with pytest.raises(InputError, match=rf"{SEQ}\.txt: {match}"):
        evaluate_seq(results_dir(tmp_path / case, lines))


def _misspelt_label_root(tmp_path: Path) -> tuple[Path, int]:
    text = (kitti_root() / "labels" / f"{SEQ}.txt").read_text().splitlines()
    number = next(i for i, ln in enumerate(text, start=1) if ln.split()[2] == "Car")
    text[number - 1] = edit_field(text[number - 1], 2, "Cra")
    return kitti_copy(tmp_path / "kitti", {f"labels/{SEQ}.txt": "\n".join(text) + "\n"}), number


def test_misspelt_label_type_is_an_error_for_evaluate_and_track(kitti_dir, tmp_path):
    root, number = _misspelt_label_root(tmp_path)
    match = rf"labels/{SEQ}\.txt: line {number}, field type: unknown object type 'Cra'"
    with pytest.raises(InputError, match=match):
        evaluate_seq(results_dir(tmp_path / "res", reference_lines()), root=root)
    with pytest.raises(InputError, match=match):
        kitti_data.load_sequences(root, [SEQ], "Car")


# ---------------------------------------------------------------------------------------------
# Readers: float32 overflow, per-scene counts against an independent count, empty detection files


def test_detection_value_beyond_float32_names_file_line_field(kitti_dir, tmp_path):
    rel = f"detections/pointrcnn/Car_val/{SEQ}.txt"
    lines = (kitti_root() / rel).read_text().splitlines()
    tok = lines[6].split(",")
    tok[12] = "1e39"  # z
    lines[6] = ",".join(tok)
    root = kitti_copy(tmp_path / "kitti", {rel: "\n".join(lines) + "\n"})
    with pytest.raises(
        InputError, match=rf"{SEQ}\.txt: line 7, column 13 \(z\): value 1e\+39 overflows float32"
    ):
        kitti_data.load_sequences(root, [SEQ], "Car")


def test_scene_counts_match_an_independent_count(kitti_dir, tmp_path):
    rel = f"detections/pointrcnn/Car_val/{EMPTY_SEQ}.txt"
    root = kitti_copy(tmp_path / "kitti", {rel: ""})  # a 0-byte detection file
    dets, metas, gts = kitti_data.load_sequences(root, [SEQ, EMPTY_SEQ], "Car")
    counts = report.scene_counts(dets, gts, metas)
    for seq in (SEQ, EMPTY_SEQ):
        det_file = kitti_root() / "detections/pointrcnn/Car_val" / f"{seq}.txt"
        n_det = 0 if seq == EMPTY_SEQ else len(det_file.read_text().splitlines())
        types = [ln.split()[2] for ln in (kitti_root() / "labels" / f"{seq}.txt").read_text().splitlines()]
        entry = counts["per_scene"][seq]
        assert entry["detections"] == n_det
        assert entry["gt"] == types.count("Car")
        label_drops = entry["dropped"][str(root / "labels" / f"{seq}.txt")]
        assert sum(label_drops.values()) == len(types) - types.count("Car")
        assert label_drops["DontCare"] == types.count("DontCare")
    assert counts["empty_files"] == [str(root / rel)]
    message = report.input_message(counts)
    assert f"1 empty input file(s), tracked as empty: {root / rel}" in message


# ---------------------------------------------------------------------------------------------
# The command lines: one helper process for every case (exit code, one stderr line, no traceback)

GENUINE_BUG = textwrap.dedent(
    """
    import hydra
    from mmot_jax.errors import clean_exit, run

    @hydra.main(version_base="1.3", config_path=None, config_name=None)
    @clean_exit
    def main(cfg):
        raise RuntimeError("a genuine bug")

    if __name__ == "__main__":
        run(main)
    """
)


def cli_cases(tmp_path: Path) -> list[dict]:
    """(script, case, argv, needle, rc); KITTI inputs are edited copies in ``tmp_path``."""
    lines = reference_lines()
    res = {}
    for case, index, value in (
        ("unknown_type", 2, "Foo"),
        ("negative_height", 10, "-1.5"),
        ("float32_overflow", 15, "1e39"),
    ):
        edited = list(lines)
        edited[3] = edit_field(edited[3], index, value)
        res[case] = results_dir(tmp_path / "res" / case, edited)
    res["frame_beyond"] = results_dir(
        tmp_path / "res" / "frame_beyond", [edit_field(ln, 0, str(int(ln.split()[0]) + 100)) for ln in lines]
    )
    res["other_types"] = results_dir(
        tmp_path / "res" / "other_types",
        lines
        + [edit_field(edit_field(ln, 2, "Truck"), 1, str(100_000 + i)) for i, ln in enumerate(lines[:7])],
    )
    label_root, number = _misspelt_label_root(tmp_path / "cra")
    bug = tmp_path / "genuine_bug.py"
    bug.write_text(GENUINE_BUG)
    kitti_args = ["data=kitti", f"data.sequences=[{SEQ}]"]
    seq_file = f"{SEQ}.txt"
    out = [
        (
            "evaluate",
            "unknown_type",
            [*kitti_args, f"results_dir={res['unknown_type']}"],
            f"{seq_file}: line 4, field type: unknown object type 'Foo'",
            2,
        ),
        (
            "evaluate",
            "frame_beyond",
            [*kitti_args, f"results_dir={res['frame_beyond']}"],
            f"{seq_file}: line 1, field frame: frame 100 is beyond the sequence",
            2,
        ),
        (
            "evaluate",
            "negative_height",
            [*kitti_args, f"results_dir={res['negative_height']}"],
            f"{seq_file}: line 4, fields h w l: non-positive size",
            2,
        ),
        (
            "evaluate",
            "float32_overflow",
            [*kitti_args, f"results_dir={res['float32_overflow']}"],
            f"{seq_file}: line 4, field z: value 1e+39 overflows float32",
            2,
        ),
        (
            "evaluate",
            "misspelt_label",
            [*kitti_args, f"data.root={label_root}", f"results_dir={res['other_types']}"],
            f"labels/{seq_file}: line {number}, field type: unknown object type 'Cra'",
            2,
        ),
        (
            "track",
            "misspelt_label",
            [*kitti_args, f"data.root={label_root}"],
            f"labels/{seq_file}: line {number}, field type: unknown object type 'Cra'",
            2,
        ),
        (
            "evaluate",
            "other_types",
            [*kitti_args, f"results_dir={res['other_types']}"],
            "rows left out by the protocol: results: 7 rows (type Truck 7)",
            0,
        ),
        ("track", "config_wrong_type", ["tracker.capacity=abc"], "tracker.capacity", 2),
        ("track", "config_unknown_option", ["tracker=nope"], "nope", 2),
        ("train", "config_unknown_option", ["model=nope"], "nope", 2),
        (str(bug), "genuine_bug", [], "a genuine bug", 1),
    ]
    # Hydra's config-error message keeps its own several lines; every InputError is one line
    return [
        dict(script=s, case=c, argv=a, needle=n, rc=rc, one_line=not c.startswith("config_"))
        for s, c, a, n, rc in out
    ]


@pytest.fixture(scope="module")
def cli_runs(tmp_path_factory):
    if not (kitti_root() / "labels").is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"KITTI data not found at {kitti_root()}")
        pytest.skip(f"KITTI data not found at {kitti_root()}")
    root = tmp_path_factory.mktemp("cli")
    all_cases, todo, dirs = cli_cases(root), [], {}
    for case in all_cases:
        cid = f"{Path(case['script']).stem}-{case['case']}"
        run_dir = root / "runs" / cid
        run_dir.mkdir(parents=True)
        if case["rc"] != 0:
            for name in OUTPUT_NAMES:  # a failed run leaves an earlier run's results alone
                (run_dir / name).write_text(SENTINEL)
        dirs[cid] = run_dir
        script = case["script"] if case["script"].endswith(".py") else str(EXP / f"{case['script']}.py")
        todo.append({"id": cid, "script": script, "argv": [*case["argv"], f"hydra.run.dir={run_dir}"]})
    (root / "cases.json").write_text(json.dumps(todo))
    (root / "driver.py").write_text(DRIVER)
    proc = subprocess.run(
        [sys.executable, str(root / "driver.py"), str(root / "cases.json"), str(root / "results.json")],
        cwd=REPO,
        env={**env(), "MMOT_CACHE": str(root / "cache")},
        capture_output=True,
        text=True,
        timeout=1200,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((root / "results.json").read_text())
    return {f"{Path(c['script']).stem}-{c['case']}": c for c in all_cases}, results, dirs


CLI_IDS = [
    "evaluate-unknown_type",
    "evaluate-frame_beyond",
    "evaluate-negative_height",
    "evaluate-float32_overflow",
    "evaluate-misspelt_label",
    "track-misspelt_label",
    "track-config_wrong_type",
    "track-config_unknown_option",
    "train-config_unknown_option",
]


@pytest.mark.parametrize("cid", CLI_IDS)
def test_command_line_bad_input_is_one_line_exit_2(cli_runs, cid):
    all_cases, results, dirs = cli_runs
    check_clean_failure(all_cases[cid], results[cid], dirs[cid])


def test_command_line_counted_drop(cli_runs):
    all_cases, results, dirs = cli_runs
    res = results["evaluate-other_types"]
    assert res["rc"] == 0, res["stderr"][-3000:]
    assert all_cases["evaluate-other_types"]["needle"] in res["stdout"]
    metrics = json.loads((dirs["evaluate-other_types"] / "metrics.json").read_text())
    files = [f for f in metrics["dropped"] if f.endswith(f"other_types/{SEQ}.txt")]
    assert len(files) == 1 and metrics["dropped"][files[0]] == {"type Truck": 7}


def test_genuine_bug_keeps_a_non_2_exit(cli_runs):
    _, results, _ = cli_runs
    res = results["genuine_bug-genuine_bug"]
    assert res["rc"] == 1 and "a genuine bug" in res["stderr"]


# ---------------------------------------------------------------------------------------------
# An empty detection file: tracked, said on the console, counted in summary.json (one real run)


@pytest.mark.slow
def test_track_empty_detection_file_is_reported(kitti_dir, tmp_path):
    rel = f"detections/pointrcnn/Car_val/{EMPTY_SEQ}.txt"
    root = kitti_copy(tmp_path / "kitti", {rel: ""})
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            str(EXP / "track.py"),
            "data=kitti",
            f"data.root={root}",
            f"data.sequences=[{SEQ},{EMPTY_SEQ}]",
            f"hydra.run.dir={out}",
        ],
        cwd=REPO,
        env=env(),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"1 empty input file(s), tracked as empty: {root / rel}" in proc.stdout + proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["inputs"]["empty_files"] == [str(root / rel)]
    assert summary["inputs"]["per_scene"][EMPTY_SEQ]["detections"] == 0
    assert (out / "results" / f"{EMPTY_SEQ}.txt").read_text() == ""


# ---------------------------------------------------------------------------------------------
# Ctrl-C

DEFER_CHILD = textwrap.dedent(
    """
    import faulthandler, os, signal, sys, threading, time, traceback
    # A stuck child prints every thread's stack and the interrupt machinery's state, and exits,
    # instead of running into the parent's timeout (seen in full local runs beside other work, never
    # alone: the interrupt was not raised after the compile; this shows what was left of it).
    def watchdog():
        handler_ = globals().get("handler")
        state = {"inherited SIGINT": inherited, "requested": getattr(handler_, "requested", None),
                 "itimer": signal.getitimer(signal.ITIMER_REAL), "pending": sorted(signal.sigpending()),
                 "blocked": sorted(signal.pthread_sigmask(signal.SIG_BLOCK, [])),
                 "SIGINT": signal.getsignal(signal.SIGINT), "SIGALRM": signal.getsignal(signal.SIGALRM)}
        print("stuck:", state, file=sys.stderr, flush=True)
        faulthandler.dump_traceback()
        os._exit(1)

    threading.Timer(150, watchdog).start()
    # A child started with Ctrl-C ignored keeps it ignored (errors._DeferredInterrupt.install: a
    # background job), and would never see the signal below: start from Python's default handler, as
    # a command started in a terminal does, whatever the test runner's workers inherited.
    inherited = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    import jax, jax.numpy as jnp
    from mmot_jax import errors

    handler = errors._DeferredInterrupt()
    handler.install()
    jax_dir = os.path.dirname(jax.__file__)

    def body(x):  # long to trace and compile: the signal lands inside JAX
        for i in range(400):
            x = jnp.sin(x * (i + 1.0)) + jnp.cos(x)
        return x

    compiled_at = []
    threading.Timer(0.3, lambda: os.kill(os.getpid(), signal.SIGINT)).start()
    try:
        jax.jit(body).lower(jnp.ones(8)).compile()
        compiled_at.append(time.monotonic())
        while True:
            time.sleep(0.01)
    except KeyboardInterrupt:
        handler.acknowledge()
        last = traceback.extract_tb(sys.exc_info()[2])[-2]  # the frame the handler interrupted
        print("compiled" if compiled_at else "not compiled", last.filename.startswith(jax_dir), flush=True)
        os._exit(0)  # the watchdog thread would keep the process alive
    """
)


def test_sigint_inside_jax_is_deferred_until_it_returns():
    proc = subprocess.run(
        [sys.executable, "-c", DEFER_CHILD], cwd=REPO, env=env(), capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["compiled", "False"], proc.stdout


def interrupt(
    argv: list[str], run_dir: Path, after_s: float, jax_cache: bool = True
) -> subprocess.CompletedProcess:
    """Start an entry point, send SIGINT ``after_s`` seconds after its task started (Hydra wrote its
    config), and collect the outcome (``jax_cache`` False: JAX's persistent compilation cache off)."""
    proc = subprocess.Popen(
        [sys.executable, *argv, f"hydra.run.dir={run_dir}"],
        cwd=REPO,
        env={**env(), **({} if jax_cache else {"MMOT_JAX_CACHE": "off"})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 300
        while not (run_dir / ".hydra" / "config.yaml").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the task never started"
            time.sleep(0.05)
        time.sleep(after_s)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def check_interrupted(proc: subprocess.CompletedProcess, run_dir: Path) -> str:
    lines = [
        ln for ln in proc.stderr.replace("\r", "\n").splitlines() if ln.strip() and not TQDM_LINE.search(ln)
    ]
    assert proc.returncode == 130, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("interrupted; "), lines
    assert not list(run_dir.rglob("*.tmp")), "temporary files left behind"
    return lines[0]


@pytest.mark.parametrize("after_s", [0.5, 3.0])
def test_sigint_during_track_is_one_line_exit_130(tmp_path, after_s):
    run_dir = tmp_path / "run"
    proc = interrupt([str(EXP / "track.py"), "data=tiny"], run_dir, after_s, jax_cache=False)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal")
    line = check_interrupted(proc, run_dir)
    if line == "interrupted; nothing written":
        assert not (run_dir / "summary.json").exists()


def test_sigint_during_track_with_the_compilation_cache(tmp_path):
    # with the caches warm (compiled and traced programs, the covariance estimate) the whole task takes
    # ~1-2 s: 0.5 s after it starts lands in the loading / program loading
    run_dir = tmp_path / "run"
    proc = interrupt([str(EXP / "track.py"), "data=tiny"], run_dir, 0.5)
    if proc.returncode == 0:
        pytest.skip("the run finished before the signal")
    line = check_interrupted(proc, run_dir)
    if line == "interrupted; nothing written":
        assert not (run_dir / "summary.json").exists()


@pytest.mark.slow
def test_sigint_during_ablation_is_one_line_exit_130(tmp_path):
    run_dir = tmp_path / "run"
    proc = interrupt([str(EXP / "ablation.py"), "data=tiny", "train=quick"], run_dir, 8.0)
    check_interrupted(proc, run_dir)


def test_interrupt_message_names_the_last_complete_file(tmp_path):
    from mmot_jax import io as mio
    from mmot_jax.errors import interrupt_message

    mark = mio.written_count()
    assert interrupt_message(mio.written_since(mark)) == "interrupted; nothing written"
    mio.atomic_write_text(tmp_path / "results" / "0001.txt", "")
    mio.atomic_write_text(tmp_path / "results" / "0006.txt", "")
    want = f"interrupted; partial results in {tmp_path / 'results'} are complete up to 0006.txt (2 written)"
    assert interrupt_message(mio.written_since(mark)) == want
    mio.atomic_write_json(tmp_path / "summary.json", {})
    want = f"interrupted; partial results in {tmp_path} are complete up to summary.json (3 written)"
    assert interrupt_message(mio.written_since(mark)) == want


SLOW_SHUTDOWN_CHILD = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from mmot_jax.errors import run

    class SlowTeardown:
        # a slow interpreter shutdown, late in finalisation (as XLA's teardown after a warm-cache run)
        def __del__(self, sleep=time.sleep):  # module globals may be gone by then
            sleep(3.0)

    def main():
        global keep
        keep = SlowTeardown()  # released when __main__'s globals are cleared, after the signal fini
        Path(sys.argv[1]).write_text("done")

    if __name__ == "__main__":
        run(main)
    """
)


def test_sigint_during_shutdown_keeps_the_commands_exit_code(tmp_path):
    # The command finished; a Ctrl-C during interpreter finalisation (which resets Python-level
    # SIGINT handlers to the default action) used to end the process by the signal: exit -2, no line.
    marker = tmp_path / "done"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_SHUTDOWN_CHILD, str(marker)], cwd=REPO, env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not marker.exists():
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)
    time.sleep(1.0)  # inside the slow teardown
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, (proc.returncode, err[-2000:])
    assert "Traceback" not in err, err[-2000:]
