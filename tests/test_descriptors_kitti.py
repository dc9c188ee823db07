"""KITTI descriptor mode: the training GT of the pair / G4 labels (mmot_jax.nn.descriptors.training_gt).

References: the KITTI loader's own category GT (data/kitti.py) and a plain text parse of the label
files (type column, frame, track id, bottom-centre position), independent of both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mmot_jax import datasets
from mmot_jax.nn import descriptors
from mmot_jax.settings import KittiData

SEQS = ["0001", "0006"]  # two short val sequences with Cars and Vans


def _load(root: Path, category: str) -> datasets.Dataset:
    data = KittiData(root=str(root), split="val", category=category, sequences=SEQS)
    return datasets.load_data(data)


def _label_rows(root: Path, seq: str, types: tuple[str, ...]) -> dict[tuple[int, int], np.ndarray]:
    """{(frame, track id): camera-rect bottom centre [3]} of the label rows whose type is in ``types``."""
    rows = {}
    for line in (root / "labels" / f"{seq}.txt").read_text().splitlines():
        col = line.split()
        if col and col[2] in types:
            rows[(int(col[0]), int(col[1]))] = np.array([float(v) for v in col[13:16]])
    return rows


@pytest.mark.parametrize("category", ["Pedestrian", "Cyclist"])
def test_training_gt_without_neighbour_is_the_loader_gt(kitti_dir: Path, category: str) -> None:
    ds = _load(kitti_dir, category)
    for want, got in zip(ds.gts, descriptors.training_gt(ds), strict=True):
        for field in ("box", "track_id", "label", "valid"):
            a, b = np.asarray(getattr(want, field)), np.asarray(getattr(got, field))
            g = min(a.shape[1], b.shape[1])
            assert np.array_equal(a[:, :g], b[:, :g]), field
            assert not np.asarray(want.valid)[:, g:].any() and not np.asarray(got.valid)[:, g:].any()


def test_car_training_gt_adds_the_vans(kitti_dir: Path) -> None:
    ds = _load(kitti_dir, "Car")
    gts = descriptors.training_gt(ds)
    car_label = ds.classes.index("Car")
    total_vans = 0
    for meta, gt in zip(ds.metas, gts, strict=True):
        want = _label_rows(kitti_dir, meta.name, ("Car", "Van"))
        vans = _label_rows(kitti_dir, meta.name, ("Van",))
        total_vans += len(vans)
        valid = np.asarray(gt.valid)
        t, g = np.nonzero(valid)
        got = {(int(f), int(i)) for f, i in zip(t, np.asarray(gt.track_id)[t, g], strict=True)}
        assert got == set(want)
        assert (np.asarray(gt.label)[valid] == car_label).all()
        # tracking frame: x_t = x_cam, y_t = z_cam (DESIGN.md)
        for f, slot in zip(t, g, strict=True):
            x, _, z = want[(int(f), int(np.asarray(gt.track_id)[f, slot]))]
            assert np.allclose(np.asarray(gt.box)[f, slot, :2], [x, z], atol=1e-4)
    assert total_vans > 0  # the sequences hold Vans: the neighbour class is really added
