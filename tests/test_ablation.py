"""The ablation job end to end on the tiny world (small modules, few epochs), as the command runs it.

Independent checks: a baseline row equals running experiments/track.py + experiments/evaluate.py for
that row's groups separately; a rerun with the same cache trains nothing and reproduces the tables.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mmot_jax import datasets
from mmot_jax.classes import NUSCENES_CLASSES
from mmot_jax.config import to_settings
from mmot_jax.experiments_lib import ablation, ablation_cache, ablation_tables
from mmot_jax.settings import AblationJob, AblationOutput

REPO = Path(__file__).resolve().parents[1]
CONF = str(REPO / "conf")
# The tiny world and JAX's compiled programs are shared with other test runs (repo .cache/, ignored
# by git): neither decides what these tests check. The checkpoint cache is fresh per test session.
SHARED_CACHE = REPO / ".cache"
DATA = ["data=tiny", f"data.cache_dir={SHARED_CACHE / 'worlds'}"]
# modules small enough to train in seconds, 2 + 2 epochs
SMALL = ["train.stage1_epochs=2", "train.stage2_epochs=2", "model.g1_hidden=32", "model.conv_channels=16",
         "model.mlp_hidden=16"]
# a cut-down layout: two baselines, one learned mode with two switch settings (one training)
ROWS = ["tables.table1=[pt_baseline,centerpoint,ours_3d]", "tables.table4=[pt_baseline,ours_3d_dc,ours_3d]"]
# the rows with their configs' fixed knobs: what a separate track.py run uses (held-out tuning of the
# knobs, ablation.tune=true, is checked by tests/test_ablation_tune.py)
FIXED = ["ablation.tune=false"]
TABLE1_ROWS = ["ab3dmot", "pt_baseline", "centerpoint", "ours_3d", "ours_2d3d"]
TABLE4_ROWS = [
    "pt_baseline", "ours_3d_dc", "ours_3d_ti", "ours_3d", "ours_2d3d_dc", "ours_2d3d_ti", "ours_2d3d"
]


def _env(cache: Path) -> dict:
    env = dict(os.environ, MMOT_CACHE=str(cache), JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1")
    # the separate track.py run below reuses the ablation's compiled trackers (same HLO, same code)
    env["JAX_COMPILATION_CACHE_DIR"] = str(SHARED_CACHE / "jax")
    return env


def _run(script: str, args: list[str], env: dict) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(REPO / "experiments" / script), *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    root = tmp_path_factory.mktemp("ablation")
    cache = root / "cache"
    env = _env(cache)
    args = [*DATA, *SMALL, *ROWS, *FIXED, "progress=false", f"jax_cache={SHARED_CACHE / 'jax'}"]
    first = _run("ablation.py", [*args, f"hydra.run.dir={root / 'run1'}"], env)
    second = _run("ablation.py", [*args, f"hydra.run.dir={root / 'run2'}"], env)
    return {"root": root, "cache": cache, "env": env, "stdout": first.stdout, "rerun_stdout": second.stdout}


def _tables(run_dir: Path) -> dict:
    return json.loads((run_dir / "tables.json").read_text())


def test_tables_json_schema_and_files(job):
    run = job["root"] / "run1"
    tables = _tables(run)
    assert list(tables) == ["table1", "table4"]
    assert list(tables["table1"]) == ["pt_baseline", "centerpoint", "ours_3d"]
    assert list(tables["table4"]) == ["pt_baseline", "ours_3d_dc", "ours_3d"]
    for table in tables.values():
        for entry in table.values():
            assert list(entry) == ["overall", *NUSCENES_CLASSES]
            for value in entry.values():
                assert value is None or 0.0 <= value <= 1.0
            assert entry["overall"] is not None
    # a row shared by both tables ran once: same numbers in both
    assert tables["table1"]["ours_3d"] == tables["table4"]["ours_3d"]
    for name in ("table1.md", "table4.md", "table1.csv", "table4.csv", "config.yaml", "ablation_summary.json",
                 "tables.json"):
        assert (run / name).stat().st_size > 0
    md = (run / "table1.md").read_text()
    assert "| Method | overall | bicycle" in md and "CenterPoint-style" in md and "Ours 3D (DC+TI)" in md
    assert md in job["stdout"]  # the tables are printed at the end
    csv_lines = (run / "table4.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 3 and csv_lines[0].startswith("row,method,overall,bicycle")
    summary = json.loads((run / "ablation_summary.json").read_text())
    figs = [Path(p).name for p in summary["figures"]]
    assert {"bars_table1.png", "bars_table4.png", "train_loss.png"} <= set(figs)
    for p in summary["figures"]:
        assert Path(p).stat().st_size > 0
    # the learned rows' switches reached the tracker
    assert summary["rows"]["ours_3d_dc"]["use_ti"] is False and summary["rows"]["ours_3d"]["use_ti"] is True


def test_row_equals_separate_track_and_evaluate(job, tmp_path):
    """centerpoint row == experiments/track.py tracker=centerpoint + experiments/evaluate.py."""
    env = job["env"]
    track_dir = tmp_path / "track"
    _run("track.py", [*DATA, "tracker=centerpoint", f"hydra.run.dir={track_dir}"], env)
    gt = datasets.gt_path(_settings(DATA).data)
    eval_dir = tmp_path / "eval"
    _run("evaluate.py", ["data=nuscenes_json", f"data.gt={gt}", f"results={track_dir / 'results.json'}",
                         f"hydra.run.dir={eval_dir}"], env)
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    row = _tables(job["root"] / "run1")["table1"]["centerpoint"]
    assert row["overall"] == pytest.approx(metrics["overall"]["amota"], abs=1e-9)
    for c in NUSCENES_CLASSES:
        want = metrics["per_class"][c]["amota"]
        got = row[c]
        assert (got is None and (want is None or math.isnan(want))) or got == pytest.approx(want, abs=1e-9)


def test_rerun_uses_the_cached_checkpoint(job):
    first = json.loads((job["root"] / "run1" / "ablation_summary.json").read_text())
    second = json.loads((job["root"] / "run2" / "ablation_summary.json").read_text())
    assert first["rows"]["ours_3d"]["checkpoint_cached"] is False
    assert first["rows"]["ours_3d_dc"]["checkpoint_cached"] is True  # same mode, trained once
    assert second["rows"]["ours_3d"]["checkpoint_cached"] is True
    assert second["rows"]["ours_3d"]["checkpoint"] == first["rows"]["ours_3d"]["checkpoint"]
    entries = [p for p in (job["cache"] / "checkpoints").iterdir() if not p.name.startswith(".")]
    assert len(entries) == 1 and not entries[0].name.endswith(ablation_cache.PARTIAL_SUFFIX)
    assert _tables(job["root"] / "run2") == _tables(job["root"] / "run1")


def _compose(overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose(config_name="ablation", overrides=overrides)


def _settings(overrides):
    """The composed ablation config as the job's typed settings (what experiments/ablation.py passes)."""
    return to_settings(_compose(overrides), output=AblationOutput, job=AblationJob)


def test_default_layouts_and_every_row_composes():
    cfg = _settings([])
    assert cfg.data.name == "world" and (REPO / "conf" / "data" / f"{cfg.data.preset}.yaml").is_file()
    assert ablation.table_layout(cfg) == {"table1": TABLE1_ROWS, "table4": TABLE4_ROWS}
    kitti = _settings(["data=kitti"])
    assert list(ablation.table_layout(kitti)) == ["table3"]
    rows = {p.stem for p in (REPO / "conf" / "experiment").glob("*.yaml")}
    assert set(TABLE1_ROWS + TABLE4_ROWS) <= rows
    for row in sorted(rows):
        for base in ([], ["data=kitti", "data.category=Cyclist"]):
            c = _settings([*base, f"+experiment={row}"])
            spec = ablation.row_spec(row, c)
            assert spec.label and spec.label != row
            if spec.learned:
                assert c.tracker.distance == "mahalanobis" and c.model.mode in ("3d", "2d3d")
    assert _compose(["+experiment=ab3dmot"]).tracker.distance == "iou"
    ti = ablation.row_spec("ours_2d3d_ti", _settings(["+experiment=ours_2d3d_ti"]))
    assert (ti.learned, ti.use_dc, ti.use_ti) == (True, False, True)


def test_kitti_ab3dmot_cells_take_its_codes_association_per_category():
    # AB3DMOT_libs/model.py get_param (PointRCNN): Car giou_3d -0.2 hungar 3/2; Pedestrian giou_3d -0.4
    # greedy 1/4; Cyclist dist_3d 6 hungar 3/4 (min_hits / max_age). Our GIoU threshold is on -GIoU.
    job = _settings(["data=kitti"])
    expected = {"Car": ("giou", "hungarian", 0.2, 3, 2), "Pedestrian": ("giou", "greedy", 0.4, 1, 4),
                "Cyclist": ("dist3d", "hungarian", 6.0, 3, 4)}
    for category, want in expected.items():
        extra = ablation.category_overrides(job.job, "ab3dmot", category)
        c = _settings(["data=kitti", "+experiment=ab3dmot", f"data.category={category}", *extra])
        t = c.tracker
        assert (t.distance, t.matcher, t.threshold, t.min_hits, t.max_age) == want, category
        assert c.data.category == category and "per-category" in ablation.row_spec("ab3dmot", c).label
    assert ablation.category_overrides(job.job, "pt_baseline", "Cyclist") == []


def test_model_and_train_groups_chosen_on_the_command_line_apply():
    # ablation.yaml picks its groups in the defaults list (model=learned_small, train=paper) and sets
    # none of their keys in its body, so a group chosen on the command line replaces them — in the
    # job's config and in every row composed on top of it.
    paper_model = OmegaConf.load(REPO / "conf" / "model" / "learned.yaml")
    small_model = OmegaConf.load(REPO / "conf" / "model" / "learned_small.yaml")
    quick = OmegaConf.load(REPO / "conf" / "train" / "quick.yaml")
    paper = OmegaConf.load(REPO / "conf" / "train" / "paper.yaml")
    for row in ([], ["+experiment=ours_3d"]):
        default = _compose(row)
        assert (default.train.stage1_epochs, default.train.stage2_epochs) == (
            paper.stage1_epochs, paper.stage2_epochs)
        assert default.model.conv_channels == small_model.conv_channels
        chosen = _compose([*row, "train=quick", "model=learned"])
        assert (chosen.train.stage1_epochs, chosen.train.stage2_epochs) == (
            quick.stage1_epochs, quick.stage2_epochs)
        assert (chosen.model.g1_hidden, chosen.model.conv_channels, chosen.model.mlp_hidden) == (
            paper_model.g1_hidden, paper_model.conv_channels, paper_model.mlp_hidden)


def test_checkpoint_key_covers_what_determines_the_weights():
    base = _settings(["+experiment=ours_3d"])
    key = ablation_cache.checkpoint_key(ablation_cache.training_settings(base, progress=False))

    def key_of(overrides, progress=False, row="ours_3d"):
        cfg = _settings([f"+experiment={row}", *overrides])
        return ablation_cache.checkpoint_key(ablation_cache.training_settings(cfg, progress))

    # tracking-only settings leave the key alone
    assert key_of([], progress=True) == key
    assert key_of(["data.split=test"]) == key
    assert key_of([], row="ours_3d_dc") == key_of([], row="ours_3d_ti") == key  # switches act when tracking
    # the data, seed, model and training settings change it
    for change in (["data=tiny"], ["data.seed=1"], ["train.seed=3"], ["train.c_contr=4.0"],
                   ["model.mode=2d3d"], ["model.conv_channels=8"], ["covariance=pt2020"]):
        assert key_of(change) != key, change


def test_markdown_and_kitti_rows_by_hand():
    table = {"a": {"overall": 0.5, "car": 0.25, "bus": None}, "b": {"overall": 0.125, "car": float("nan")}}
    md = ablation_tables.to_markdown(table, {"a": "Method A"}, "T", 3)
    assert md.splitlines()[2] == "| Method | overall | car | bus |"
    assert "| Method A | 0.500 | 0.250 | – |" in md and "| b | 0.125 | – | – |" in md
    per_category = {"Car": {"sAMOTA": 90.0, "MOTA": 80.0}, "Cyclist": {"sAMOTA": 70.0, "MOTA": None}}
    row = ablation_tables.kitti_row(per_category)
    assert row == {"sAMOTA": 80.0, "MOTA": 80.0, "Car": {"sAMOTA": 90.0, "MOTA": 80.0},
                   "Cyclist": {"sAMOTA": 70.0, "MOTA": None}}
    md3 = ablation_tables.to_markdown({"x": row}, {}, "III", 2, kitti=True)
    assert "| x | 90.00 | 80.00 | 70.00 | – | 80.00 | 80.00 |" in md3
    assert ablation.distinct_rows({"t1": ["a", "b"], "t4": ["b", "c", "a"]}) == ["a", "b", "c"]
    assert OmegaConf.is_config(_compose([]).figures)


def test_guarded_cells_are_noted_in_the_markdown():
    # A KITTI row whose Cyclist model had too few positives (the counts of KITTI train) and a Car cell
    # that was not guarded: the note names the counts and what tracked; the cells carry its number.
    from mmot_jax.nn import train as train_lib

    spec = ablation.RowSpec("ours", "Ours", learned=True, use_dc=True, use_ti=True)
    guard = train_lib.data_guard({"pairs_pos": 364, "init_pos": 17}, train_lib.TrainConfig())
    cut = {**guard, "requested": {"use_dc": True, "use_ti": True}, "used": {"use_dc": False, "use_ti": False},
           "warning": "data guard (...)"}
    kept = {**guard, "use_dc": True, "use_ti": True, "requested": {"use_dc": True, "use_ti": True},
            "used": {"use_dc": True, "use_ti": True}, "warning": None}
    results = {("ours", c): ablation.RowResult(spec, c, {}, {"data_guard": g}, None, None)
               for c, g in (("Car", kept), ("Cyclist", cut))}
    results[("base", "Car")] = ablation.RowResult(ablation.RowSpec("base", "Base", False, True, True), "Car",
                                                  {}, {}, None, None)
    notes = ablation.guard_notes(results)
    text = ("Ours, Cyclist: distance combination (G2+G3) off: 364 positive pairs "
            "< train.min_positive_pairs=600; "
            "track initialisation (G4) off: 17 positive births < train.min_positive_births=30; "
            "tracked with the baseline tracker's rules.")
    assert notes == {"ours": {"Cyclist": text}}
    row = ablation_tables.kitti_row({"Car": {"sAMOTA": 90.0, "MOTA": 80.0},
                                     "Cyclist": {"sAMOTA": 70.0, "MOTA": 60.0}})
    md = ablation_tables.to_markdown({"base": row, "ours": row}, {"ours": "Ours"}, "III", 1, kitti=True,
                                     notes=notes)
    lines = md.splitlines()
    assert "| base | 90.0 | 80.0 | 70.0 | 60.0 | 80.0 | 70.0 |" in lines
    assert "| Ours | 90.0 | 80.0 | 70.0 [1] | 60.0 [1] | 80.0 [1] | 70.0 [1] |" in lines
    assert lines[-1] == f"[1] {text}"
    # a whole-row note (nuScenes layout) marks the method name
    md1 = ablation_tables.to_markdown({"a": {"overall": 0.5}}, {}, "I", 3, notes={"a": {None: "why"}})
    assert "| a [1] | 0.500 |" in md1 and md1.splitlines()[-1] == "[1] why"


def test_guarded_row_tracks_with_the_baseline(tmp_path):
    # A births threshold above any count: the TI-only row has no learned switch left, so it must equal
    # the PT-style baseline row (same covariances, tracker and evaluation), and its note says so.
    base = [*DATA, *SMALL, *FIXED, "train.min_positive_births=1000000000",
            "tables.table4=[pt_baseline,ours_3d_ti]", "progress=false", "figures.enabled=false",
            f"cache_dir={tmp_path / 'cache'}", f"jax_cache={SHARED_CACHE / 'jax'}"]
    cfg = _settings(base)
    result = ablation.run_ablation(cfg, lambda row, extra: _settings([*base, f"+experiment={row}", *extra]),
                                   tmp_path / "run")
    table = result["tables"]["table4"]
    assert table["ours_3d_ti"] == table["pt_baseline"]
    row = result["summary"]["rows"]["ours_3d_ti"]
    assert (row["use_dc"], row["use_ti"]) == (False, False)
    guard = row["data_guard"]
    assert guard["requested"] == {"use_dc": False, "use_ti": True} and guard["use_ti"] is False
    md = (tmp_path / "run" / "table4.md").read_text()
    assert "| Ours 3D (TI only) [1] |" in md
    assert "positive births < train.min_positive_births=1000000000" in md
    assert "tracked with the baseline tracker's rules." in md


def test_a_row_that_overflows_is_tracked_again_at_twice_the_capacity(monkeypatch):
    # Every row starts at 256 slots (ablation.yaml) whatever its tracker group says; a fake tracking
    # in which n new tracks need n slots shows the growth: 256 -> 512 -> 1024 for 700 tracks, the
    # tuning's overflow counting too, and the outgrown capacities are reported.
    s = _settings(["+experiment=ab3dmot"])
    assert s.tracker.capacity == 256
    seen = []

    def fake_track_row(s, spec, session, progress, row_dir):
        seen.append(s.tracker.capacity)
        cap = s.tracker.capacity
        info = {"overflow": max(0, 600 - cap), "tuned": {"overflow": max(0, 700 - cap)},
                "tracker_capacity": cap}  # what track_row reports: the size it tracked with
        return None, None, info

    monkeypatch.setattr(ablation, "track_row", fake_track_row)
    spec = ablation.row_spec("ab3dmot", s)
    _, _, info = ablation.track_row_without_overflow(s, spec, None, False, Path("unused"))
    assert seen == [256, 512, 1024]
    assert info["capacity"] == {"used": 1024, "outgrown": [256, 512]}
    assert info["overflow"] == 0


def test_background_training_trains_each_model_once_off_the_main_thread(monkeypatch, tmp_path):
    # Two rows of one mode share a model; a second mode's training fails: the rows get the first
    # model (trained for the first that asks, cached for the next), the failure is raised in the row
    # that waits for it, and every training ran on the background thread.
    import threading

    rows = [_settings(["+experiment=ours_3d"]), _settings(["+experiment=ours_3d_dc"]),
            _settings(["+experiment=ours_2d3d"])]
    calls = []

    def fake_ensure_trained(row, cache_dir, progress):
        calls.append((row.model.mode, threading.current_thread().name))
        if row.model.mode == "2d3d":
            raise RuntimeError("training failed")
        return tmp_path / row.model.mode, False

    monkeypatch.setattr(ablation_cache, "ensure_trained", fake_ensure_trained)
    bg = ablation_cache.BackgroundTraining(tmp_path / "cache", rows)
    assert bg.result(rows[0], False) == (tmp_path / "3d", False)
    assert bg.result(rows[1], False) == (tmp_path / "3d", True)
    with pytest.raises(RuntimeError, match="training failed"):
        bg.result(rows[2], False)
    assert calls == [("3d", "ablation-training"), ("2d3d", "ablation-training")]
