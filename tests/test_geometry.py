"""Core generation, validation, rasters and meshes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from ninja_cli import presets
from ninja_cli.config import CoresConfig, ImageConfig, Preset, SceneConfig
from ninja_cli.errors import CoreGeometryError
from ninja_cli.geometry.generate import generate_core, generate_cores, ood_counts
from ninja_cli.geometry.mesh import extrude, section
from ninja_cli.geometry.polygon import knife_entry_path, validate_core
from ninja_cli.geometry.raster import pixel_centres, rasterize, world_to_pixel
from ninja_cli.geometry.shapes import OOD_CATEGORIES

SCENE = SceneConfig()
SPLIT_CATEGORIES = [("train", "spline3"), ("eval", "spline3")] + [("ood", c) for c in OOD_CATEGORIES]


@settings(deadline=None, max_examples=150)
@given(
    seed=st.integers(0, 2**32 - 1),
    index=st.integers(0, 10_000),
    split_category=st.sampled_from(SPLIT_CATEGORIES),
    samples=st.sampled_from([50, 200, 1000]),
)
def test_every_generated_core_is_a_valid_core(seed: int, index: int, split_category, samples: int) -> None:
    """Simple polygon, inside the meat block, clear of the knife's entry: for any seed and index."""
    split, category = split_category
    config = CoresConfig(seed=seed, contour_samples=samples)
    core = generate_core(config, SCENE, split, category, index)
    ring = shapely.LinearRing(core.contour)
    assert ring.is_simple
    polygon = shapely.Polygon(core.contour)
    assert polygon.is_valid and polygon.area > 1e-4
    (x0, y0), (x1, y1) = SCENE.meat_lower, SCENE.meat_upper
    minx, miny, maxx, maxy = polygon.bounds
    assert x0 <= minx and maxx <= x1 + 1e-12 and y0 - 1e-12 <= miny and maxy <= y1
    assert polygon.distance(knife_entry_path(SCENE)) >= SCENE.start_clearance
    assert core.category == category and core.split == split


def test_spline_cores_match_the_papers_placement() -> None:
    """Spline cores have the back wall at x = 0.5525 and span y ∈ [0.025, 0.175]."""
    for i in range(20):
        contour = generate_core(CoresConfig(), SCENE, "train", "spline3", i).contour
        assert contour[:, 0].max() == pytest.approx(0.5525)
        assert contour[:, 1].min() == pytest.approx(0.025)
        assert contour[:, 1].max() == pytest.approx(0.175)
        assert 0.44 < contour[:, 0].min() < 0.5


def test_ood_free_floating_shapes_do_not_touch_the_back_wall() -> None:
    for category in ("triangle", "rectangle", "ellipse"):
        for i in range(10):
            contour = generate_core(CoresConfig(), SCENE, "ood", category, i).contour
            assert contour[:, 0].max() < 0.55


def test_generation_is_deterministic_per_seed_and_stable_under_counts() -> None:
    """Same seed → same cores; asking for more train cores leaves the existing ones alone."""
    small = generate_cores(CoresConfig(n_train=3, n_eval=2, n_ood=5, seed=7), SCENE)
    again = generate_cores(CoresConfig(n_train=3, n_eval=2, n_ood=5, seed=7), SCENE)
    more = generate_cores(CoresConfig(n_train=6, n_eval=2, n_ood=5, seed=7), SCENE)
    other = generate_cores(CoresConfig(n_train=3, n_eval=2, n_ood=5, seed=8), SCENE)
    assert all(np.array_equal(a.contour, b.contour) for a, b in zip(small, again, strict=True))
    assert all(np.array_equal(a.contour, b.contour) for a, b in zip(small[:3], more[:3], strict=True))
    eval_small = [c for c in small if c.split == "eval"]
    eval_more = [c for c in more if c.split == "eval"]
    assert all(np.array_equal(a.contour, b.contour) for a, b in zip(eval_small, eval_more, strict=True))
    assert not np.array_equal(small[0].contour, other[0].contour)


def test_ood_counts_spread_over_categories() -> None:
    assert ood_counts(50) == dict.fromkeys(OOD_CATEGORIES, 10)
    assert list(ood_counts(7).values()) == [2, 2, 1, 1, 1]
    assert sum(ood_counts(0).values()) == 0


def test_presets_have_the_papers_counts() -> None:
    paper = presets.cores(Preset.paper)
    assert (paper.n_train, paper.n_eval, paper.n_ood, paper.image.resolution) == (300, 50, 50, 256)
    assert presets.cores(Preset.tiny).n_train < presets.cores(Preset.quick).n_train


def test_image_convention_row0_is_top_col0_is_left() -> None:
    """A core in the lower right of the window appears in the bottom-right of the image."""
    image = ImageConfig(resolution=40)
    square = np.array([[0.55, 0.03], [0.6, 0.03], [0.6, 0.08], [0.55, 0.08]])
    mask, _ = rasterize(square, image)
    rows, cols = np.nonzero(mask)
    assert rows.min() > 20 and cols.min() > 20
    x, y = pixel_centres(image)
    assert x[0, 0] < x[0, -1] and y[0, 0] > y[-1, 0]
    rc = world_to_pixel(np.array([[x[3, 7], y[3, 7]]]), image)
    assert rc.tolist() == [[3, 7]]


def test_sdf_is_exact_signed_distance() -> None:
    """SDF values match the analytic distance to a square, negative inside."""
    image = ImageConfig(resolution=48)
    square = np.array([[0.45, 0.05], [0.55, 0.05], [0.55, 0.15], [0.45, 0.15]])
    mask, sdf = rasterize(square, image)
    x, y = pixel_centres(image)
    dx = np.maximum(np.abs(x - 0.5) - 0.05, 0)
    dy = np.maximum(np.abs(y - 0.1) - 0.05, 0)
    outside = np.hypot(dx, dy)
    inside = -np.minimum(0.05 - np.abs(x - 0.5), 0.05 - np.abs(y - 0.1))
    expected = np.where(mask.astype(bool), inside, outside)
    assert np.abs(sdf - expected).max() < 1e-6
    assert ((sdf < 0) == mask.astype(bool)).all()


def test_extruded_mesh_is_watertight_with_exact_volume() -> None:
    core = generate_core(CoresConfig(contour_samples=200), SCENE, "train", "spline3", 0)
    mesh = extrude(core.contour, SCENE.core_z)
    assert mesh.is_watertight
    thickness = SCENE.core_z[1] - SCENE.core_z[0]
    assert mesh.volume == pytest.approx(shapely.Polygon(core.contour).area * thickness, rel=1e-9)
    loop = section(mesh, 0.5, "test")
    assert shapely.Polygon(loop).symmetric_difference(shapely.Polygon(core.contour)).area < 1e-10


@pytest.mark.parametrize(
    ("points", "reason"),
    [
        ([[0.45, 0.05], [0.55, 0.15], [0.55, 0.05], [0.45, 0.15]], "crosses itself"),
        ([[0.45, 0.05], [0.5, 0.05]], "at least 3"),
        ([[0.45, 0.05], [0.5, 0.05], [0.55, 0.05]], "no area"),
        ([[0.35, 0.05], [0.5, 0.05], [0.5, 0.15]], "outside the meat block"),
        ([[0.47, 0.15], [0.5, 0.15], [0.5, 0.195], [0.47, 0.195]], "knife's entry"),
        ([[0.45, 0.05], [np.nan, 0.05], [0.5, 0.15]], "non-finite"),
    ],
)
def test_invalid_contours_are_refused_with_the_reason(points, reason: str) -> None:
    with pytest.raises(CoreGeometryError, match=reason):
        validate_core(np.array(points, dtype=float), SCENE)


def test_validate_orients_counter_clockwise_and_drops_the_closing_point() -> None:
    cw = np.array([[0.45, 0.05], [0.45, 0.15], [0.55, 0.15], [0.55, 0.05], [0.45, 0.05]])
    out = validate_core(cw, SCENE)
    assert len(out) == 4
    assert shapely.LinearRing(out).is_ccw


def test_config_checks_name_the_bad_value() -> None:
    with pytest.raises(ValueError, match="n_train"):
        dataclasses.replace(CoresConfig(), n_train=-1)
    with pytest.raises(ValueError, match="resolution"):
        ImageConfig(resolution=2)


def test_many_cores_rasterize_in_worker_processes_to_the_same_bits() -> None:
    from ninja_cli.datasets.coreset import _rasterize_all

    image = ImageConfig(resolution=128)
    cores = [
        generate_core(CoresConfig(contour_samples=200), SceneConfig(), "train", "spline3", i)
        for i in range(64)
    ]
    parallel = list(_rasterize_all(cores, image))  # 64 cores at 128²: the worker-process path
    for core, (mask, sdf) in zip(cores, parallel, strict=True):
        serial_mask, serial_sdf = rasterize(core.contour, image)
        assert np.array_equal(mask, serial_mask) and np.array_equal(sdf, serial_sdf)
