"""Built-in scene generator: determinism, storage, physical consistency and realism checks."""

from __future__ import annotations

import math
import re
import time

import numpy as np
import pytest
import torch

from data.batch import VEHICLE
from data.datamodule import load_split
from data.scenes import SceneArrays, SceneDataset
from data.synthetic import (
    ACCEL_BOUNDS,
    CURVATURE_BOUND,
    LAYOUT_KINDS,
    MAP_MARGIN,
    SPEED_RANGE,
    Layout,
    SyntheticSource,
    dense_hist_steps,
    generate,
    layout_kind,
    rasterize,
)
from data.tables import DataError

NUM_SCENES = 400


@pytest.fixture(scope="module")
def generated():
    start = time.perf_counter()
    records, maps = generate(NUM_SCENES, seed=11)
    seconds = time.perf_counter() - start
    print(f"\ngenerate({NUM_SCENES} scenes): {seconds:.2f} s")
    return records, maps, seconds


@pytest.fixture(scope="module")
def batch(generated):
    records, maps, _ = generated
    arrays = SceneArrays.from_records(records, maps)
    dataset = SceneDataset(
        arrays, dt=0.5, maps=maps, dense_dt=0.1, dense_hist_steps=dense_hist_steps(4, 0.5, 0.1)
    )
    return dataset.collate(list(range(len(dataset))))


def _all_dense(records) -> np.ndarray:
    return np.concatenate([r.dense for r in records])  # [agents, J, 6]


def test_generation_is_fast(generated):
    """Well under 10 s for 500 scenes on one core; the bound here is loose so a busy machine passes."""
    assert generated[2] < 30.0 * NUM_SCENES / 500


def test_deterministic_by_seed():
    (a, maps_a), (b, maps_b) = generate(30, seed=5), generate(30, seed=5)
    c, maps_c = generate(30, seed=6)
    for ra, rb in zip(a, b, strict=True):
        assert ra.scene_name == rb.scene_name and ra.map_index == rb.map_index
        for name in ("hist", "fut", "heading", "pred_mask", "dense"):
            np.testing.assert_array_equal(getattr(ra, name), getattr(rb, name))
    for ia, ib in zip(maps_a.images, maps_b.images, strict=True):
        np.testing.assert_array_equal(ia, ib)
    np.testing.assert_array_equal(maps_a.corner, maps_b.corner)
    assert not np.array_equal(maps_a.corner, maps_c.corner)
    assert any(
        ra.hist.shape != rc.hist.shape or not np.allclose(ra.hist, rc.hist)
        for ra, rc in zip(a, c, strict=True)
    )


def test_record_layout(generated):
    records, maps, _ = generated
    for r in records:
        n = len(r.agent_id)
        assert 2 <= n <= 15
        assert r.hist.shape == (n, 4, 2) and r.fut.shape == (n, 12, 2) and r.heading.shape == (n, 4)
        assert r.hist_mask.all() and r.fut_mask.all()
        assert r.dense.shape == (n, (4 - 1 + 12) * 5 + 1, 6)
        assert r.pred_mask.any()
        np.testing.assert_array_equal(r.agent_id, np.arange(n))
        assert (r.agent_type == VEHICLE).all()
        assert r.frame == 3
        assert 0 <= r.map_index < len(maps.images)
        assert re.fullmatch(r"synth-(straight|curved|intersection)-\d{4}", r.scene_name)
        assert layout_kind(r.scene_name) == r.scene_name.split("-")[1]
    counts = np.array([len(r.agent_id) for r in records])
    assert counts.min() <= 4 and counts.max() >= 13  # the whole 2..15 range is used
    image = maps.images[0]
    assert image.dtype == np.uint8 and image.shape[0] == 3 and set(np.unique(image)) <= {0, 255}
    assert maps.scale == 3.0


def test_other_horizons_and_agent_counts():
    records, _ = generate(20, seed=2, hist_len=8, fut_len=6, dt=0.4, min_agents=5, max_agents=6)
    for r in records:
        assert 5 <= len(r.agent_id) <= 6
        assert r.hist.shape[1:] == (8, 2) and r.fut.shape[1:] == (6, 2)
        assert r.dense.shape[1] == (8 - 1 + 6) * 4 + 1
        np.testing.assert_allclose(r.hist[:, -1], r.dense[:, (8 - 1) * 4, :2])


def test_every_layout_kind_is_used(generated):
    records, _, _ = generated
    kinds = [layout_kind(r.scene_name) for r in records]
    for kind in LAYOUT_KINDS:
        assert kinds.count(kind) >= NUM_SCENES // 10, kind


def test_controls_and_speeds_within_bounds(generated):
    dense = _all_dense(generated[0])
    accel, kappa, speed = dense[..., 4], dense[..., 5], dense[..., 3]
    assert accel.min() >= ACCEL_BOUNDS[0] - 1e-12 and accel.max() <= ACCEL_BOUNDS[1] + 1e-12
    assert np.abs(kappa).max() <= CURVATURE_BOUND + 1e-12
    assert speed.min() >= 0.0 and speed.max() <= SPEED_RANGE[1] + 0.1
    moving = speed > 1.0
    assert np.percentile(speed[moving] ** 2 * np.abs(kappa[moving]), 99) < 3.5  # lateral acceleration
    assert (accel < -3.5).any(1).mean() < 0.02  # hard braking is rare


def test_dense_states_follow_the_bicycle_model(generated):
    """Rolling the model from the first dense state with the recorded controls gives every dense state."""
    dense = _all_dense(generated[0])
    dt = 0.1
    x, y, th, v = (dense[:, 0, i].copy() for i in range(4))
    for j in range(dense.shape[1] - 1):
        a, k = dense[:, j, 4], dense[:, j, 5]
        x, y, th, v = x + v * np.cos(th) * dt, y + v * np.sin(th) * dt, th + v * k * dt, v + a * dt
        np.testing.assert_allclose(np.stack([x, y, th, v], 1), dense[:, j + 1, :4], atol=1e-6)


def test_two_hz_samples_are_the_dense_states(generated):
    for r in generated[0]:
        frames = r.dense[:, ::5]
        np.testing.assert_array_equal(r.hist, frames[:, :4, :2])
        np.testing.assert_array_equal(r.fut, frames[:, 4:, :2])
        diff = np.angle(np.exp(1j * (r.heading - frames[:, :4, 2])))
        np.testing.assert_allclose(diff, 0.0, atol=1e-9)
        assert (np.abs(r.heading) <= math.pi).all()
        np.testing.assert_allclose(r.dense[:, 15, 2], r.heading[:, -1], atol=1e-9)


def test_positions_are_on_the_drivable_area(batch):
    points = torch.cat([batch.hist, batch.fut], dim=2)
    mask = torch.cat([batch.hist_mask, batch.fut_mask], dim=2)
    drivable = batch.maps.is_drivable(points)
    assert drivable[mask].float().mean().item() >= 0.99
    for kind in LAYOUT_KINDS:
        scenes = torch.tensor([layout_kind(n) == kind for n in batch.scene_name])
        assert drivable[scenes][mask[scenes]].float().mean().item() >= 0.99, kind
    # The dense 10 Hz states lie on it too (they are in the same scene frame).
    dense_xy = batch.dense.states[..., :2]
    on_road = batch.maps.is_drivable(dense_xy)
    assert on_road[batch.agent_mask].float().mean().item() >= 0.99


def test_heading_matches_the_direction_of_motion(generated):
    errors = []
    for r in generated[0]:
        points = np.concatenate([r.hist, r.fut], axis=1)
        heading = r.dense[:, ::5, 2]
        step = np.diff(points, axis=1)
        moving = np.linalg.norm(step, axis=-1) > 2.0
        direction = np.arctan2(step[..., 1], step[..., 0])
        mean = np.angle(np.exp(1j * heading[:, :-1]) + np.exp(1j * heading[:, 1:]))
        errors.append(np.abs(np.angle(np.exp(1j * (direction - mean))))[moving])
    errors = np.concatenate(errors)
    assert errors.size > 1000
    assert errors.max() < 0.1


def test_stopped_and_moving_cars(generated):
    dense = _all_dense(generated[0])
    standing = dense[..., 3].max(axis=1) < 0.1
    assert 0.03 < standing.mean() < 0.4
    speed = dense[:, 15, 3]
    assert np.median(speed) > 4.0 and speed.max() > 10.0
    # Speed targets vary: moving cars do not all drive at one speed.
    assert np.std(speed[speed > 1.0]) > 1.5


def test_turns_at_intersections(generated):
    records = [r for r in generated[0] if layout_kind(r.scene_name) == "intersection"]
    turn = np.concatenate([r.dense[:, -1, 2] - r.dense[:, 0, 2] for r in records])
    assert (turn > 1.0).sum() >= 5 and (turn < -1.0).sum() >= 5  # left and right turns
    straight_roads = [r for r in generated[0] if layout_kind(r.scene_name) == "straight"]
    assert max(np.abs(r.dense[:, -1, 2] - r.dense[:, 0, 2]).max() for r in straight_roads) < 0.3


def test_vehicles_keep_apart(batch):
    """No two vehicles closer than 2 m (centres) at any 2 Hz sample; tolerated in under 0.5 % of scenes."""
    points = torch.cat([batch.hist, batch.fut], dim=2).transpose(1, 2)  # [B, H + T, N, 2]
    dist = torch.cdist(points, points)
    pair = (
        batch.agent_mask[:, :, None] & batch.agent_mask[:, None, :] & ~torch.eye(batch.num_agents, dtype=bool)
    )
    close = ((dist < 2.0) & pair[:, None]).flatten(1).any(1)
    assert close.float().mean().item() < 0.005


def test_scored_agents_are_mostly_the_moving_ones(generated):
    moving, scored = [], []
    for r in generated[0]:
        moving.append(np.linalg.norm(r.fut[:, -1] - r.hist[:, 0], axis=-1) > 2.0)
        scored.append(r.pred_mask)
    moving, scored = np.concatenate(moving), np.concatenate(scored)
    assert 0.7 < scored[moving].mean() < 0.98
    assert scored[~moving].mean() < 0.4


def test_observation_noise_only_on_two_hz_positions():
    clean, _ = generate(30, seed=3)
    noisy, _ = generate(30, seed=3, obs_noise_std=0.3)
    residual = []
    for c, n in zip(clean, noisy, strict=True):
        np.testing.assert_array_equal(c.dense, n.dense)
        residual.append((np.concatenate([n.hist, n.fut], 1) - n.dense[:, ::5, :2]).ravel())
    assert 0.27 < np.std(np.concatenate(residual)) < 0.33


def test_raster_rows_run_along_x():
    """A 30 m x 2 m rectangle along x fills ~90 rows x 6 columns, at the nuScenes row/column convention."""
    rect = np.array([[100.0, 50.0], [130.0, 50.0], [130.0, 52.0], [100.0, 52.0]])
    line = np.array([[100.0, 51.0], [130.0, 51.0]])
    layout = Layout("straight", np.zeros(2), [], [], [], [], [], [], [rect], [], [line], [])
    image, corner = rasterize(layout)
    np.testing.assert_allclose(corner, rect.min(0) - MAP_MARGIN)
    rows, cols = np.nonzero(image[0])
    assert 88 <= rows.max() - rows.min() + 1 <= 92 and 5 <= cols.max() - cols.min() + 1 <= 8
    # World (x, y) -> pixel (round((x - cx) * 3), round((y - cy) * 3)).
    assert image[0, round((115.0 - corner[0]) * 3), round((51.0 - corner[1]) * 3)] == 255
    assert image[0, round((115.0 - corner[0]) * 3), round((54.0 - corner[1]) * 3)] == 0
    assert image[1, round((115.0 - corner[0]) * 3), round((51.0 - corner[1]) * 3)] == 255
    assert not image[2].any()


def test_bad_arguments_name_the_config_key():
    with pytest.raises(DataError, match="data.sim_dt"):
        generate(5, seed=0, dt=0.5, sim_dt=0.3)
    with pytest.raises(DataError, match="data.min_agents"):
        generate(5, seed=0, min_agents=6, max_agents=3)
    with pytest.raises(DataError, match="data.num_scenes"):
        generate(0, seed=0)
    with pytest.raises(DataError, match="num_scenes"):
        SyntheticSource(num_scenes={"train": 5})


def test_source_splits_feed_scene_datasets():
    source = SyntheticSource(num_scenes={"train": 12, "val": 6, "test": 6}, seed=1)
    assert source.files("val") == []
    val = load_split(source, "val", cache_dir=None)
    test = load_split(source, "test", cache_dir=None)
    assert len(val) == 6 and val.dense_hist_steps == 16 and val.dense_dt == 0.1
    batch = val.collate([0, 1, 2])
    batch.validate()
    assert batch.dense.states.shape[2] == 76 and batch.maps is not None
    torch.testing.assert_close(batch.dense.states[:, :, 15, :2], batch.hist[:, :, -1], atol=1e-3, rtol=0)
    assert not np.array_equal(val.arrays.origin, test.arrays.origin)
    no_maps = SyntheticSource(num_scenes={"train": 3, "val": 3, "test": 3}, use_maps=False)
    assert load_split(no_maps, "val", cache_dir=None).collate([0]).maps is None
