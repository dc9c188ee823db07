"""Held-out tuning of the ablation rows (mmot_jax.experiments_lib.ablation_tune) and the seed tables.

- the per-class choice picks each class's best grid point (hand case), ties to the first;
- classes never interact in the tracker: tracking class c alone equals class c of the full run
  (the property that makes per-class knobs = each class's tracks from its own grid point);
- composing per-class outputs keeps exactly class c's reported boxes of its point, ids unique;
- mean ± std over seeds and the ordering verdicts against NumPy / hand cases;
- the informativeness overrides scale the preset's latent terms as documented.
"""

from __future__ import annotations

import functools
import math

import jax
import numpy as np
import pytest

from mmot_jax import tracker
from mmot_jax.data.synthetic_config import LatentConfig
from mmot_jax.experiments_lib import ablation_tables as tables
from mmot_jax.experiments_lib import ablation_tune as tune
from mmot_jax.experiments_lib import sensitivity
from mmot_jax.types import TrackerConfig, TrackOutputs
from tests.test_tracker import make_params, make_scene, stack

CLASSES = ("car", "pedestrian", "bicycle")


def _record(overall: float, per_class: dict[str, float]) -> dict:
    return {"overall": {"amota": overall}, "per_class": {c: {"amota": v} for c, v in per_class.items()}}


def test_choose_per_class_and_overall():
    points = [{"threshold": t} for t in (8.0, 11.0, 14.0)]
    records = [
        _record(0.50, {"car": 0.9, "pedestrian": 0.3, "bicycle": 0.3}),
        _record(0.60, {"car": 0.8, "pedestrian": 0.7, "bicycle": 0.3}),
        _record(0.40, {"car": 0.1, "pedestrian": 0.7, "bicycle": 0.4}),
    ]
    distinct, class_point, score = tune.choose(points, records, CLASSES, per_class=True)
    picked = [distinct[i]["threshold"] for i in class_point]
    assert picked == [8.0, 11.0, 14.0]  # car: 0.9 at T=8; pedestrian: first of the 0.7 ties; bicycle: T=14
    assert score == pytest.approx((0.9 + 0.7 + 0.4) / 3)
    distinct, class_point, score = tune.choose(points, records, CLASSES, per_class=False)
    assert distinct == [points[1]] and class_point == [0, 0, 0] and score == pytest.approx(0.60)


def test_choose_class_without_gt_takes_the_overall_best():
    points = [{"threshold": 8.0}, {"threshold": 11.0}]
    records = [_record(0.5, {"car": 0.6, "pedestrian": math.nan}),
               _record(0.7, {"car": 0.5, "pedestrian": math.nan})]
    distinct, class_point, score = tune.choose(points, records, ("car", "pedestrian"), per_class=True)
    assert [distinct[i] for i in class_point] == [points[0], points[1]]
    assert score == pytest.approx(0.6)  # the mean over the classes with a finite AMOTA


def _reported_boxes(out, c: int) -> list[np.ndarray]:
    rep = np.asarray(out.reported) & (np.asarray(out.label) == c)
    box = np.asarray(out.box)
    return [np.sort(np.round(box[t][rep[t]], 6), axis=0) for t in range(rep.shape[0])]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_classes_never_interact(seed):
    rng = np.random.default_rng(seed)
    _, params = make_params(rng, masked=False, dtype=np.float32)
    scene = make_scene(rng)
    config = TrackerConfig(capacity=64, num_classes=3)  # room for every track: no overflow coupling
    one = lambda sc: jax.tree.map(lambda x: x[0], stack([sc], np.float32))  # noqa: E731
    track = jax.jit(functools.partial(tracker.track_scene, config=config))
    full = jax.device_get(track(params, one(scene)))
    assert int(np.asarray(full.overflow).sum()) == 0
    for c in range(3):
        alone = dict(scene, valid=scene["valid"] & (scene["label"] == c))
        only = jax.device_get(track(params, one(alone)))
        for got, want in zip(_reported_boxes(full, c), _reported_boxes(only, c), strict=True):
            np.testing.assert_allclose(got, want, atol=1e-5)


def _outputs(label: np.ndarray, reported: np.ndarray, ids: np.ndarray, offset: float) -> TrackOutputs:
    s, t, m = label.shape
    return TrackOutputs(
        box=np.full((s, t, m, 7), offset), vel=np.zeros((s, t, m, 2)), track_id=ids, score=np.ones((s, t, m)),
        label=label, reported=reported, det_index=np.full((s, t, m), -1), overflow=np.zeros((s, t), np.int32),
    )


def test_compose_by_class_keeps_each_class_of_its_point():
    label = np.array([[[0, 1, 2, 0]]])  # S=1, T=1, M=4
    ids = np.array([[[5, 6, 7, -1]]])
    rep = np.array([[[True, True, True, False]]])
    a, b = _outputs(label, rep, ids, 1.0), _outputs(label, rep, ids, 2.0)
    out = tune.compose_by_class([a, b], [1, 0, 1])  # car and bicycle from b, pedestrian from a
    assert np.asarray(out.reported).shape == (1, 1, 12)
    reported = np.asarray(out.reported)[0, 0]
    boxes = np.asarray(out.box)[0, 0, reported, 0]
    labels = np.asarray(out.label)[0, 0, reported]
    assert sorted(zip(labels.tolist(), boxes.tolist(), strict=True)) == [(0, 2.0), (1, 1.0), (2, 2.0)]
    kept = np.asarray(out.track_id)[0, 0, reported]
    assert len(set(kept.tolist())) == 3
    assert tune.compose_by_class([a], [0, 0, 0]) is a


def test_mean_std_matches_numpy_and_ordering_verdicts():
    entries = [{"overall": v, "car": v + 0.1} for v in (0.60, 0.64, 0.65)]
    got = tables.mean_std(entries)
    assert got["overall"] == pytest.approx(np.mean([0.60, 0.64, 0.65]))
    assert got["std"]["overall"] == pytest.approx(np.std([0.60, 0.64, 0.65], ddof=1))
    assert len(got["seeds"]) == 3
    close = tables.mean_std([{"overall": 0.54}, {"overall": 0.58}])
    table = {"base": {"overall": 0.55}, "ours": got, "close": close}
    lines = tables.ordering_notes(table, {}, "base", "overall", 3)
    assert any(line.startswith("ours:") and line.endswith("above it") for line in lines)
    assert any(line.startswith("close:") and "within the seed spread" in line for line in lines)


def test_informativeness_overrides_scale_the_latent_terms():
    latent = LatentConfig()
    over = dict(o.lstrip("+").split("=", 1) for o in sensitivity.informativeness_overrides(2.0, latent))
    assert float(over["data.world.latent.objectness_shift3d"]) == pytest.approx(2 * latent.objectness_shift3d)
    nuisance = [float(v) for v in over["data.world.latent.nuisance3d"].strip("[]").split(",")]
    np.testing.assert_allclose(nuisance, np.asarray(latent.nuisance3d) / 2.0, rtol=1e-5)


def test_cell_gap_picks_the_learned_row_by_tuning_score():
    table = {
        "pt_baseline": {"overall": 0.70, "tuned": {"score": 0.72}},
        "a": {"overall": 0.75, "std": {"overall": 0.01}, "tuned": {"score": 0.71}},
        "b": {"overall": 0.71, "std": {"overall": 0.02}, "tuned": {"score": 0.74}},
    }
    got = sensitivity.cell_gap(table, "pt_baseline", ["a", "b"])
    assert got["best_row"] == "b"  # chosen on the tuning split, not by the reported 0.75
    assert got["gap"] == pytest.approx(0.01) and got["spread"] == pytest.approx(0.02)


def test_sensitivity_study_goes_on_from_finished_cells(tmp_path):
    # A cell finished in its folder (tables.json + cell.json with the same overrides) is read back,
    # not run again; a cell whose overrides changed runs again. The gaps are the hand-computed ones.
    from mmot_jax.io import atomic_write_json
    from mmot_jax.settings import SensitivityJob, SensitivityOutput

    job = SensitivityJob(base=["data=tiny"], informativeness=[1.0, 2.0], covariances=["estimate"],
                         learned_rows=["a"], progress=False)
    ran = []

    def run_cell(overrides, folder):
        k = float(overrides[-1].split("=")[1]) / LatentConfig().objectness_shift2d  # the cell's k
        table = {"pt_baseline": {"overall": 0.70, "tuned": {"score": 0.7}},
                 "a": {"overall": 0.70 + 0.01 * round(k), "tuned": {"score": 0.8}}}
        ran.append(round(k))
        atomic_write_json(folder / "tables.json", {"table4": table})
        return {"tables": {"table4": table}}

    files = SensitivityOutput()
    first = sensitivity.run_sensitivity(job, run_cell, tmp_path, files)
    assert ran == [1, 2]
    np.testing.assert_allclose(first["gap"], [[0.01, 0.02]], atol=1e-12)
    again = sensitivity.run_sensitivity(job, run_cell, tmp_path, files)
    assert ran == [1, 2] and again["gap"] == first["gap"]
    changed = SensitivityJob(**{**job.__dict__, "base": ["data=tiny", "train=quick"]})
    sensitivity.run_sensitivity(changed, run_cell, tmp_path, files)
    assert ran == [1, 2, 1, 2]


def test_every_cell_of_the_default_sensitivity_study_composes():
    # The study's own config and each cell's ablation rows compose into typed settings, as
    # experiments/sensitivity.py builds them (base + covariance + informativeness + the row).
    import os

    from hydra import compose, initialize_config_dir

    from mmot_jax.config import to_settings
    from mmot_jax.settings import AblationJob, AblationOutput, SensitivityJob, SensitivityOutput

    conf = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        study = to_settings(compose(config_name="sensitivity", overrides=["covariances=[pt2020]"]),
                            output=SensitivityOutput, job=SensitivityJob).job
        assert study.covariances == ["pt2020"]
        study = to_settings(compose(config_name="sensitivity"), output=SensitivityOutput,
                            job=SensitivityJob).job
        for cov in study.covariances:
            for k in study.informativeness:
                cell = [*study.base, f"covariance={cov}", *sensitivity.informativeness_overrides(k)]
                s = to_settings(compose(config_name="ablation", overrides=cell), output=AblationOutput,
                                job=AblationJob)
                assert s.data.scenes and s.job.ablation.seeds >= 1
                for row in [study.baseline, *study.learned_rows]:
                    to_settings(compose(config_name="ablation", overrides=[*cell, f"+experiment={row}"]),
                                output=AblationOutput, job=AblationJob)


def test_tracklet_filter_drops_tracks_by_their_mean_reported_score():
    # Hand-made [S=2, T=3, M=2] outputs; the means are counted by hand over the reported frames only.
    import numpy as np

    from mmot_jax import tracklet_filter
    from mmot_jax.types import TrackOutputs

    track_id = np.array([[[1, 2], [1, 2], [3, 2]], [[7, -1], [7, -1], [7, -1]]], np.int32)
    score = np.array([[[1.0, 5.0], [3.0, 0.0], [9.0, 4.0]], [[0.5, 0.0], [0.5, 0.0], [2.5, 0.0]]])
    reported = np.array([[[True, True], [True, False], [True, True]],
                         [[True, False], [True, False], [True, False]]])
    out = TrackOutputs(box=np.zeros((2, 3, 2, 7)), vel=np.zeros((2, 3, 2, 2)), track_id=track_id, score=score,
                       label=np.zeros_like(track_id), reported=reported, det_index=np.zeros_like(track_id),
                       overflow=np.zeros((2, 3), np.int32))
    # means: scene 0: id 1 -> (1 + 3) / 2 = 2, id 2 -> (5 + 4) / 2 = 4.5 (frame 1 not reported), id 3 -> 9;
    # scene 1: id 7 -> (0.5 + 0.5 + 2.5) / 3 = 7/6
    assert tracklet_filter.tracklet_means(track_id[0], score[0], reported[0]) == {1: 2.0, 2: 4.5, 3: 9.0}
    kept, dropped = tracklet_filter.filter_tracklets(out, 2.5)
    assert dropped == 2  # id 1 (2.0) and id 7 (1.1667)
    want = reported.copy()
    want[0][track_id[0] == 1] = False
    want[1][track_id[1] == 7] = False
    np.testing.assert_array_equal(kept.reported, want)
    np.testing.assert_array_equal(out.reported, reported)  # the input is left as it was
    same, none = tracklet_filter.filter_tracklets(out, None)
    assert none == 0 and same is out
    single, n1 = tracklet_filter.filter_tracklets(jax_free_scene(out, 1), 1.0)
    assert n1 == 0 and single.reported.shape == (3, 2)


def jax_free_scene(out, s):
    import dataclasses

    fields = {f.name: getattr(out, f.name) for f in dataclasses.fields(out)}
    return dataclasses.replace(out, **{k: None if v is None else v[s] for k, v in fields.items()})
