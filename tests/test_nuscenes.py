"""nuScenes loader: counts and map alignment on the real val split, and every bad input's error."""

from pathlib import Path

import numpy as np
import pytest
import torch

from data.nuscenes import NuScenesSource
from data.tables import DataError

ROW = "{frame} {track} Car -1 -1 -1 -1 -1 -1 -1 1.9 1.5 4.5 {x} 0.6 {y} 0.1 {flag}"


@pytest.fixture(scope="module")
def val_split(nuscenes_val):
    return nuscenes_val


@pytest.mark.real_data
def test_val_scored_agents_equal_flagged_rows(val_split, data_root):
    files = sorted((data_root / "nuscenes_pred" / "label" / "val").glob("*.txt"))
    flagged = sum(int(float(line.split()[17]) == 1.0) for f in files for line in f.read_text().splitlines())
    assert flagged == 8560
    assert val_split.num_scored_agents == flagged
    a = val_split.arrays
    # every included agent has >= 2 observed history frames, the current one among them, and a full future
    real = a.agent_mask
    assert (a.hist_mask.sum(-1)[real] >= 2).all()
    assert a.hist_mask[..., -1][real].all()
    assert a.fut_mask[real].all()


@pytest.mark.real_data
def test_ground_truth_lies_on_drivable_area(val_split):
    total = drivable = 0
    for start in range(0, len(val_split), 256):
        batch = val_split.collate(list(range(start, min(start + 256, len(val_split)))))
        points = torch.cat([batch.hist, batch.fut], dim=2)
        real = torch.cat([batch.hist_mask, batch.fut_mask], dim=2) & batch.agent_mask[..., None]
        on_road = batch.maps.is_drivable(points)
        total += int(real.sum())
        drivable += int((on_road & real).sum())
    assert drivable / total >= 0.99


@pytest.mark.real_data
def test_batches_are_padded_consistently(val_split):
    batch = val_split.collate([0, 1, 2, 3])
    batch.validate()
    counts = torch.from_numpy(val_split.arrays.num_agents[:4])
    assert batch.num_agents == int(counts.max())
    assert torch.equal(batch.agent_mask.sum(1), counts)
    assert batch.maps is not None and batch.maps.image.dtype == torch.uint8
    # scene frame: origin is the mean current position of the record's agents
    current = batch.hist[:, :, -1]
    mean = (current * batch.agent_mask[..., None]).sum(1) / counts[:, None]
    assert mean.abs().max() < 1e-3


# ---- bad input: a tiny fake dataset written by the test -------------------------------------------------


def _write_scene(root: Path, rows: list[str], scene: str = "scene-0001", split: str = "val", with_map=True):
    label = root / "nuscenes_pred" / "label" / split
    label.mkdir(parents=True, exist_ok=True)
    (label / f"{scene}.txt").write_text("\n".join(rows) + "\n")
    if with_map:
        from PIL import Image

        maps = root / "nuscenes_pred" / "map_0.1"
        maps.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.full((60, 60, 3), 255, np.uint8)).save(maps / f"{scene}.png")
        (maps / f"meta_{scene}.txt").write_text("0.00\n0.00\n3.00\n")
    return root


def _good_rows(num_frames: int = 16) -> list[str]:
    return [ROW.format(frame=f, track=1, x=1.0 + f, y=2.0, flag=int(f == 3)) for f in range(num_frames)]


def test_fake_scene_loads(tmp_path):
    root = _write_scene(tmp_path, _good_rows())
    records, maps = NuScenesSource(root).load("val")
    assert len(records) == 1 and records[0].frame == 3 and records[0].pred_mask.tolist() == [True]
    assert maps.images[0].shape == (3, 60, 60)


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (
            lambda rows: rows[:2] + [rows[2] + " 7"] + rows[3:],
            r"scene-0001.txt:3: expected 18 columns, found 19",
        ),
        (
            lambda rows: rows[:4] + [rows[4].replace(" 0.6 ", " abc ")] + rows[5:],
            r"scene-0001.txt:5: column 14 is not a number",
        ),
        (
            lambda rows: [rows[0].replace(" 0.6 ", " nan ")] + rows[1:],
            r"scene-0001.txt:1: column 14 is 'nan'",
        ),
        (
            lambda rows: rows + [rows[5]],
            r"scene-0001.txt:17: duplicated \(frame, id\) = \(5, 1\), first seen on line 6",
        ),
        (
            lambda rows: [rows[0].replace(" Car ", " Tram ")] + rows[1:],
            r"scene-0001.txt:1: unknown agent class 'Tram'",
        ),
    ],
    ids=["column-count", "non-numeric", "nan", "duplicate", "class"],
)
def test_bad_label_rows_name_file_and_line(tmp_path, mutate, pattern):
    root = _write_scene(tmp_path, mutate(_good_rows()))
    with pytest.raises(DataError, match=pattern):
        NuScenesSource(root).load("val")


def test_missing_map_or_meta(tmp_path):
    root = _write_scene(tmp_path, _good_rows())
    (root / "nuscenes_pred" / "map_0.1" / "meta_scene-0001.txt").unlink()
    with pytest.raises(DataError, match=r"missing map file .*meta_scene-0001.txt.*data.use_maps=false"):
        NuScenesSource(root).load("val")
    (root / "nuscenes_pred" / "map_0.1" / "scene-0001.png").unlink()
    with pytest.raises(DataError, match=r"missing map file .*scene-0001.png"):
        NuScenesSource(root).files("val")
    assert len(NuScenesSource(root, use_maps=False).load("val")[0]) == 1


def test_empty_split_and_split_without_records(tmp_path):
    root = _write_scene(tmp_path, _good_rows())
    (root / "nuscenes_pred" / "label" / "train").mkdir()
    with pytest.raises(DataError, match=r"data.train_split\) holds no scene-\*.txt"):
        NuScenesSource(root).load("train")
    short = _write_scene(tmp_path / "short", _good_rows(num_frames=8))
    with pytest.raises(DataError, match=r"data.val_split\) yields no records"):
        NuScenesSource(short).load("val")
    empty = _write_scene(tmp_path / "empty", ["", "  "])
    with pytest.raises(DataError, match="holds no rows"):
        NuScenesSource(empty).load("val")


def test_wrong_root_and_missing_split_folder_name_the_key(tmp_path):
    with pytest.raises(DataError, match=r"data.root=.*nowhere has no nuscenes_pred/"):
        NuScenesSource(tmp_path / "nowhere").files("val")
    root = _write_scene(tmp_path, _good_rows())
    with pytest.raises(DataError, match=r"data.test_split='test'.*use data.test_split=val"):
        NuScenesSource(root).files("test")


def test_tune_and_fit_parts_split_a_folder_by_scene(tmp_path):
    """`<folder>:tune` (every 10th scene in name order) and `<folder>:fit` (the rest) partition a folder,
    so hyperparameters can be chosen on part of train and reported on val."""
    for i in range(25):
        _write_scene(tmp_path, _good_rows(), scene=f"scene-{i:04d}", split="train")
    parts = {"train": "train:fit", "val": "train:tune", "test": "train"}
    source = NuScenesSource(tmp_path, splits=parts, use_maps=False)
    fit, tune, whole = (source.label_files(s) for s in ("train", "val", "test"))
    assert [p.stem for p in tune] == ["scene-0009", "scene-0019"]
    assert len(fit) == 23 and set(fit) | set(tune) == set(whole) and not set(fit) & set(tune)
    records, _ = source.load("val")
    assert {r.scene_name for r in records} == {"scene-0009", "scene-0019"}
    with pytest.raises(DataError, match=r"data.val_split='train:holdout'.*'fit' or 'tune'"):
        NuScenesSource(tmp_path, splits={**parts, "val": "train:holdout"}).label_files("val")
