"""The image module: pixel geometry, distance and knife images, collision maps, touchable points."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ninja_cli import images, kinematics
from ninja_cli.config import CoresConfig, ImageConfig, SceneConfig
from ninja_cli.geometry.generate import generate_core
from ninja_cli.geometry.raster import covering_mask, rasterize
from ninja_cli.images import pixel_size, touchable_points, world_to_pixel

SCENE = SceneConfig()
IMAGE = ImageConfig(resolution=64)


@settings(deadline=None, max_examples=200)
@given(x=st.floats(0.38, 0.62 - 1e-9), y=st.floats(1e-9, 0.24), resolution=st.sampled_from([16, 64, 256]))
def test_world_pixel_round_trip_is_within_half_a_pixel(x: float, y: float, resolution: int) -> None:
    image = ImageConfig(resolution=resolution)
    rc = images.world_to_pixel(np.array([[x, y]]), image)
    back = images.pixel_to_world(rc, image)[0]
    half = images.pixel_size(image) / 2
    assert abs(back[0] - x) <= half + 1e-12 and abs(back[1] - y) <= half + 1e-12


def test_distance_image_is_signed_and_zero_on_the_boundary() -> None:
    core = generate_core(CoresConfig(), SCENE, "train", "spline3", 0)
    mask, sdf = rasterize(core.contour, IMAGE)
    d = images.distance_image(mask)
    assert (d[mask == 1] < 0).all() and (d[mask == 0] > 0).all()
    # away from the clip, it agrees with the exact SDF to a pixel (image widths vs scene units)
    width = IMAGE.x_range[1] - IMAGE.x_range[0]
    inner = np.abs(sdf) < 0.3 * width
    assert np.abs(d[inner] - sdf[inner] / width).max() <= 1.0 / IMAGE.resolution
    assert (images.distance_image(np.zeros_like(mask)) == images.DISTANCE_CLIP).all()


@settings(deadline=None, max_examples=40)
@given(x=st.floats(0.42, 0.58), y=st.floats(0.05, 0.2), theta=st.floats(-1.2, 1.2))
def test_knife_image_draws_the_kinematic_blade(x: float, y: float, theta: float) -> None:
    """Lit pixels lie within 1.5 px of the blade segment, and every point of the blade is lit."""
    img = images.knife_images(torch.tensor([[x, y, theta]], dtype=torch.float64), IMAGE)[0].numpy()
    blade = kinematics.blade_points(np.array([x, y, theta]), 20)
    segment = shapely.LineString(blade)
    rows, cols = np.nonzero(img > 0)
    centres = images.pixel_to_world(np.stack([rows, cols], 1), IMAGE)
    h = images.pixel_size(IMAGE)
    assert shapely.distance(shapely.points(centres), segment).max() <= 1.5 * h + 1e-9
    rc = images.world_to_pixel(blade, IMAGE)
    inside = np.all((rc >= 0) & (rc < IMAGE.resolution), 1)
    assert (img[rc[inside, 0], rc[inside, 1]] > 0.25).all()  # ≥ (1.5 − √½)·½ at the spine
    tip, spine = images.world_to_pixel(blade[[0, -1]], IMAGE)
    if inside[0] and inside[-1] and not np.array_equal(tip, spine):
        assert img[tip[0], tip[1]] > img[spine[0], spine[1]]  # the tip is the bright end


def test_collision_maps_match_the_single_map() -> None:
    pts = np.array([[0.5013, 0.1007], [0.4511, 0.1502], [0.7, 0.1]])  # the last is outside the window
    single = images.collision_map(pts, IMAGE)
    batch = images.collision_maps(
        torch.tensor(pts[None], dtype=torch.float32), torch.tensor([[True, True, True]]), IMAGE
    )[0]
    assert single.sum() == 2 and np.array_equal(single, batch.numpy())
    none = images.collision_maps(torch.zeros(1, 3, 2), torch.zeros(1, 3, dtype=torch.bool), IMAGE)
    assert none.sum() == 0


@pytest.mark.parametrize(
    ("category", "index"), [("spline3", 0), ("spline3", 7), ("spline2", 1), ("spline4", 2), ("ellipse", 0)]
)
def test_touchable_points_skip_the_back_wall_and_the_board(category: str, index: int) -> None:
    core = generate_core(CoresConfig(), SCENE, "train" if category == "spline3" else "ood", category, index)
    pts = images.touchable_points(core.contour, SCENE, 256)
    polygon = shapely.Polygon(core.contour)
    assert shapely.distance(shapely.points(pts), polygon.exterior).max() < 1e-9  # on the contour
    assert (pts[:, 1] > SCENE.meat_lower[1] + 1e-6).all()  # never the board edge
    back_wall_x = core.contour[:, 0].max()
    on_wall = np.abs(pts[:, 0] - back_wall_x) < 1e-6
    assert (pts[on_wall, 1] >= core.contour[:, 1].max() - 1e-6).all()  # at most the top corner
    # every point is in front of the core: nothing of the core lies straight left of it or above it
    left = shapely.linestrings([[(x - 1e-6, y), (x - 1.0, y)] for x, y in pts])
    up = shapely.linestrings([[(x, y + 1e-6), (x, y + 1.0)] for x, y in pts])
    assert (~shapely.intersects(left, polygon) | ~shapely.intersects(up, polygon)).all()


def test_the_covering_mask_holds_the_raster_and_every_contour_pixel() -> None:
    core = generate_core(CoresConfig(), SCENE, "eval", "spline3", 3)
    covering = covering_mask(core.contour, IMAGE)
    centre = rasterize(core.contour, IMAGE)[0].astype(bool)
    assert (covering >= centre).all() and covering.sum() > centre.sum()
    on_contour = touchable_points(core.contour, SCENE, 500)
    rows, cols = world_to_pixel(on_contour, IMAGE).T
    assert covering[rows, cols].all()  # a contact's pixel is core; by pixel centres only some are
    assert not centre[rows, cols].all()
    extra = covering & ~centre  # what it adds lies within half a pixel diagonal of the contour
    _, sdf = rasterize(core.contour, IMAGE)
    assert (sdf[extra] <= pixel_size(IMAGE) / np.sqrt(2) + 1e-9).all()
