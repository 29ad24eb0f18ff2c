"""ETH/UCY leave-one-out loader: fold files, counts, derived heading, bad input."""

import math

import numpy as np
import pytest

from data.eth_ucy import FOLDS, EthUcySource, motion_heading, sequence_records
from data.tables import DataError


@pytest.mark.real_data
@pytest.mark.parametrize("fold", list(FOLDS))
def test_fold_splits_hold_out_the_test_sequences(data_root, fold):
    source = EthUcySource(data_root, fold=fold)
    test_files = {p.stem for p in source.files("test")}
    train_files = {p.stem.removesuffix("_train") for p in source.files("train")}
    assert test_files == set(FOLDS[fold])
    assert not test_files & train_files
    assert {"uni_examples", "crowds_zara03"} <= train_files


@pytest.mark.real_data
def test_zara1_test_split_records(data_root):
    records, maps = EthUcySource(data_root, fold="zara1").load("test")
    assert maps is None and len(records) > 100
    for rec in records[:50]:
        assert rec.hist.shape[1:] == (8, 2) and rec.fut.shape[1:] == (12, 2)
        assert rec.hist_mask.all() and rec.pred_mask.all()
        # derived heading points along the last displacement of moving pedestrians
        step = rec.hist[:, -1] - rec.hist[:, -2]
        moving = np.linalg.norm(step, axis=-1) > 0.2 * 0.4
        angle = np.arctan2(step[moving, 1], step[moving, 0])
        assert np.allclose(np.cos(rec.heading[moving, -1] - angle), 1.0, atol=1e-6)


def test_heading_is_held_while_standing_and_zero_before_moving():
    # one pedestrian: still for 2 frames, moves +y, stands still, moves -x
    xs = [0, 0, 0, 0, 0, -1]
    ys = [0, 0, 1, 2, 2, 2]
    pos = np.array([[[x, y]] for x, y in zip(xs, ys, strict=True)], dtype=float)
    present = np.ones((6, 1), bool)
    heading = motion_heading(pos, present, dt=0.4, still_speed=0.2)[:, 0]
    assert heading.tolist() == pytest.approx([0, 0, math.pi / 2, math.pi / 2, math.pi / 2, math.pi])


def test_bad_rows_name_file_and_line(tmp_path):
    path = tmp_path / "seq.txt"
    path.write_text("0\t1\t1.0\t2.0\n10\t1\t1.5\n")
    with pytest.raises(DataError, match=r"seq.txt:2: expected 4 columns, found 3"):
        sequence_records(path, 8, 12, 8, 0.4, 10, 0.2)
    path.write_text("0\t1\t1.0\t2.0\n15\t1\t1.5\t2.0\n")
    with pytest.raises(
        DataError, match=r"seq.txt:2: frame index 15.0 is not a multiple of the frame step 10"
    ):
        sequence_records(path, 8, 12, 8, 0.4, 10, 0.2)


def test_unknown_fold_and_wrong_root(tmp_path):
    with pytest.raises(DataError, match="data.fold='mars'"):
        EthUcySource(tmp_path, fold="mars")
    with pytest.raises(DataError, match="has no eth_ucy/ folder"):
        EthUcySource(tmp_path / "x").files("test")
