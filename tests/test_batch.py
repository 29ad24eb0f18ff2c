import math

import pytest
import torch

from data.batch import RasterMap
from tests.factories import make_batch


def _stripe_map(batch_size: int = 1) -> RasterMap:
    """Drivable only for 0 <= y < 10 m (columns 0..29 at 3 px/m, corner at the origin), x in [0, 100) m."""
    image = torch.zeros(batch_size, 3, 300, 300, dtype=torch.uint8)
    image[:, 0, :, :30] = 255
    return RasterMap(
        image=image,
        corner=torch.zeros(batch_size, 2),
        size=torch.tensor([[300, 300]] * batch_size),
        scale=3.0,
    )


def test_validate_accepts_factory_batch_and_rejects_bad_shapes():
    batch = make_batch()
    batch.validate()
    with pytest.raises(ValueError, match="heading"):
        batch.replace(heading=batch.heading[:, :, :2]).validate()
    with pytest.raises(ValueError, match="pred_mask marks padding"):
        batch.replace(pred_mask=torch.ones_like(batch.pred_mask)).validate()


def test_replace_returns_new_batch_and_leaves_original():
    batch = make_batch()
    before = batch.hist.clone()
    new = batch.replace(hist=batch.hist + 1.0)
    assert torch.equal(batch.hist, before)
    assert torch.allclose(new.hist, before + 1.0)
    assert new.fut is batch.fut


def test_index_selects_scenes_consistently():
    batch = make_batch(batch_size=4)
    sub = batch.index([3, 1])
    assert sub.scene_name == ["toy-3", "toy-1"]
    assert torch.equal(sub.hist[0], batch.hist[3])
    assert torch.equal(sub.maps.image[1], batch.maps.image[1])
    masked = batch.index(torch.tensor([True, False, True, False]))
    assert masked.scene_name == ["toy-0", "toy-2"]


def test_is_drivable_uses_nearest_pixel_and_outside_is_off_road():
    maps = _stripe_map()
    points = torch.tensor([[[5.0, 5.0], [5.0, 9.8], [5.0, 10.2], [-1.0, 5.0], [99.0, 5.0], [120.0, 5.0]]])
    # y = 9.8 m -> column round(29.4) = 29 (drivable); y = 10.2 -> column 31 (not); x < 0 or >= 100 m outside
    assert maps.is_drivable(points).tolist() == [[True, True, False, False, True, False]]


def test_patches_are_rotated_to_heading_and_differentiable():
    maps = _stripe_map()
    center = torch.tensor([[[50.0, 5.0]]], requires_grad=True)
    # heading +y: forward runs across the stripe, which ends 5 m ahead
    heading = torch.tensor([[math.pi / 2]], requires_grad=True)
    patch = maps.patches(center, heading, size_px=100, resolution=3.0, behind_px=10)
    assert patch.shape == (1, 1, 3, 100, 100)
    drivable = patch[0, 0, 0]
    assert drivable[10 + 3 * 3, 50] > 0.99  # 3 m ahead: inside
    assert drivable[10 + 3 * 8, 50] < 0.01  # 8 m ahead: outside
    # heading +x: forward along the stripe, lateral +-16.7 m crosses its edges at +5 m / -5 m
    along = maps.patches(center, torch.zeros(1, 1), size_px=100)[0, 0, 0]
    assert along[60, 50 + 3 * 3] > 0.99 and along[60, 50 + 3 * 7] < 0.01 and along[60, 50 - 3 * 7] < 0.01
    patch[0, 0, 0].sum().backward()
    assert torch.isfinite(center.grad).all() and center.grad.abs().sum() > 0
    assert torch.isfinite(heading.grad).all() and heading.grad.abs().sum() > 0


def test_to_moves_every_tensor():
    batch = make_batch().to("cpu")
    assert batch.maps.image.device.type == "cpu"
    assert batch.hist.device.type == "cpu"


def test_select_patches_equal_the_full_crops_of_the_selected_agents():
    batch = make_batch(3, 4, with_maps=True, seed=1)
    heading = batch.heading[:, :, -1]
    select = torch.tensor(
        [[True, False, True, False], [False, False, False, False], [False, True, True, True]]
    )
    full = batch.maps.patches(batch.current, heading, size_px=20)
    picked = batch.maps.select_patches(batch.current, heading, select, size_px=20)
    assert torch.equal(picked, full[select])
    none = batch.maps.select_patches(batch.current, heading, torch.zeros_like(select), size_px=20)
    assert none.shape == (0, 3, 20, 20)


def test_float_image_is_converted_once_per_map_and_not_shared_by_copies():
    maps = make_batch(2, 3, with_maps=True).maps
    first = maps.float_image(torch.float32)
    assert first is maps.float_image(torch.float32)
    assert torch.equal(first, maps.image.float() / 255.0)
    assert maps.float_image(torch.float64).dtype == torch.float64
    assert torch.equal(maps.index([1]).float_image(torch.float32), first[1:])


def test_float_image_made_under_inference_mode_is_not_reused_for_autograd():
    batch = make_batch(1, 2, with_maps=True)
    with torch.inference_mode():
        batch.maps.patches(batch.current, batch.heading[:, :, -1], size_px=10)
    centers = batch.current.clone().requires_grad_(True)
    batch.maps.patches(centers, batch.heading[:, :, -1], size_px=10).sum().backward()
    assert centers.grad is not None


def test_rotated_batch_keeps_every_map_lookup_of_the_unrotated_scene():
    """A scene turned by `SceneBatch.rotated` is the same scene: heading-aligned patches, drivable checks
    and relative geometry equal those of the original (Trajectron++'s rotation augmentation), while
    positions and headings really turn."""
    batch = make_batch(batch_size=2, num_agents=3, seed=4)
    angle = torch.tensor([math.radians(90.0), math.radians(-135.0)])
    turned = batch.rotated(angle)
    cos, sin = math.cos(math.pi / 2), math.sin(math.pi / 2)
    x, y = batch.hist[0].unbind(-1)
    torch.testing.assert_close(turned.hist[0], torch.stack([cos * x - sin * y, sin * x + cos * y], -1))
    torch.testing.assert_close(turned.heading, batch.heading + angle[:, None, None])
    torch.testing.assert_close(turned.fut.norm(dim=-1), batch.fut.norm(dim=-1))
    assert not torch.allclose(turned.fut, batch.fut)
    centers, headings = batch.current, batch.heading[:, :, -1]
    torch.testing.assert_close(
        turned.maps.patches(turned.current, turned.heading[:, :, -1]),
        batch.maps.patches(centers, headings),
        atol=1e-4,
        rtol=0,
    )
    points = batch.fut
    assert torch.equal(turned.maps.is_drivable(turned.fut), batch.maps.is_drivable(points))
    # rotations compose, and survive index / to
    back = turned.rotated(-angle)
    torch.testing.assert_close(back.hist, batch.hist, atol=1e-5, rtol=0)
    torch.testing.assert_close(back.maps.rotation, torch.zeros(2))
    assert torch.equal(turned.index([1]).maps.rotation, angle[1:])
    assert torch.equal(turned.to("cpu").maps.rotation, angle)


def test_rotation_augment_turns_each_scene_by_a_seeded_multiple_of_the_step():
    from models.constant_velocity import ConstantVelocity
    from trainers.module import TrajectoryModule

    module = TrajectoryModule(ConstantVelocity(fut_len=12), num_samples=1, train_rotation_deg=15.0)
    batch = make_batch(batch_size=16, num_agents=2, seed=1)
    turned = module.rotation_augment(batch, (0, 3, 0))
    assert torch.equal(turned.hist, module.rotation_augment(batch, (0, 3, 0)).hist)
    assert not torch.equal(turned.hist, module.rotation_augment(batch, (1, 3, 0)).hist)
    degrees = torch.rad2deg(turned.maps.rotation)
    torch.testing.assert_close(degrees / 15, (degrees / 15).round(), atol=1e-4, rtol=0)
    assert len(set((degrees.round() % 360).tolist())) > 4  # several angles over 16 scenes
    torch.testing.assert_close(
        turned.heading - batch.heading, turned.maps.rotation[:, None, None].expand_as(batch.heading)
    )
    seen = []
    module.regime.losses = lambda predictor, b, key: (seen.append(b), ({"loss": torch.zeros(())}, {}))[1]
    with pytest.warns(UserWarning, match="self.log"):  # no Trainer attached: logging is skipped
        module.training_step(batch, 3)
    assert torch.equal(seen[0].hist, turned.hist)  # the training step trains on the turned scenes
    with pytest.raises(ValueError, match="data.train_rotation_deg"):
        TrajectoryModule(ConstantVelocity(fut_len=12), num_samples=1, train_rotation_deg=0.0)
