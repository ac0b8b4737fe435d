"""Closed-form loss terms against hand-computed values, and the cut metrics."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from ninja_cli import kinematics, objectives
from ninja_cli.config import CoresConfig, SceneConfig
from ninja_cli.geometry.generate import generate_core
from ninja_cli.sim import trajectories

SCENE = SceneConfig()
SQUARE = np.array([[0.46, 0.05], [0.54, 0.05], [0.54, 0.13], [0.46, 0.13]])


def notebook_trajectory() -> torch.Tensor:
    """The original notebook's initial path: x0 = 0.46, 24 steps at −0.471 rad, then down."""
    start, actions = trajectories.initial_design(SCENE)
    start[0] = 0.46
    return kinematics.poses_from_actions(torch.tensor(start), torch.tensor(actions))


def test_cut_loss_matches_the_originals_logged_value() -> None:
    """The original logged L_cut = 0.0154448 for this path; ours drops its 0.025·Δx floor term."""
    poses = notebook_trajectory()
    ours = float(objectives.cut_loss(poses, SCENE))
    floor_term = (0.5 - float(poses[-1, 0])) * SCENE.meat_lower[1]
    assert ours + floor_term == pytest.approx(0.0154448, abs=2e-7)


def test_move_regularizer_matches_the_originals_logged_value() -> None:
    start, actions = trajectories.initial_design(SCENE)
    start[0] = 0.46
    a = torch.tensor(actions)
    poses = kinematics.poses_from_actions(torch.tensor(start), a)
    rotation, move = objectives.pre_contact_losses(poses, a, SCENE)
    assert float(move) == pytest.approx(0.0145470, abs=1e-7)
    assert float(rotation) == 0.0


def test_cut_loss_of_a_straight_cut_is_the_rectangle_it_leaves() -> None:
    """A vertical cut at x = 0.45 leaves 0.05 × 0.175 between it and x = 0.5, wherever it stops."""
    for n in (20, 48, 60):
        poses = kinematics.poses_from_actions(torch.tensor([0.45, 0.215, 0.0]), torch.zeros(n, 2))
        assert float(objectives.cut_loss(poses, SCENE)) == pytest.approx(0.05 * 0.175)


def test_collision_loss_for_a_blade_parallel_to_a_face() -> None:
    """Blade vertical at distance d left of the square's face: every point is d away."""
    d = 0.002
    poses = torch.tensor(
        [[0.46 - d, 0.2, 0.0], [0.46 - d, 0.06, 0.0], [0.46 - d, 0.07, 0.0]], dtype=torch.float64
    )
    loss = objectives.collision_loss(poses, SQUARE, SCENE)
    expected = 2 * 5 * ((SCENE.collision_margin - d) / objectives.ORIGINAL_SDF_UNIT) ** 4 / 2
    assert float(loss) == pytest.approx(expected, rel=1e-9)


def test_collision_loss_gradient_is_exact() -> None:
    poses = torch.tensor(
        [[0.455, 0.2, 0.0], [0.457, 0.08, 0.3], [0.458, 0.09, -0.2]], dtype=torch.float64, requires_grad=True
    )
    assert torch.autograd.gradcheck(lambda p: objectives.collision_loss(p, SQUARE, SCENE), (poses,))


def test_polygon_distance_matches_shapely() -> None:
    rng = np.random.default_rng(1)
    pts = rng.uniform([0.4, 0.0], [0.6, 0.2], (200, 2))
    ours = objectives.polygon_distance(torch.tensor(pts), SQUARE).numpy()
    ring = shapely.LinearRing(SQUARE)
    ref = shapely.distance(shapely.points(pts), ring)
    inside = shapely.contains_xy(shapely.Polygon(SQUARE), pts[:, 0], pts[:, 1])
    assert np.allclose(ours, np.where(inside, -ref, ref), atol=1e-12)


def test_polygon_distance_differentiates_as_the_minimum_over_every_segment() -> None:
    """Only the nearest segment is differentiated: the values and gradients of the brute-force
    minimum over all M × S point-segment distances, on a 500-point core."""
    contour = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour
    rng = np.random.default_rng(2)
    pts = torch.tensor(rng.uniform([0.4, 0.0], [0.6, 0.2], (300, 2)), requires_grad=True)
    a = torch.tensor(contour)
    ab = torch.roll(a, -1, 0) - a
    ap = pts[:, None, :] - a[None]
    t = torch.clamp((ap * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    brute = torch.sqrt(((ap - t[..., None] * ab) ** 2).sum(-1).min(dim=1).values + 1e-30)
    (g_brute,) = torch.autograd.grad((brute**3).sum(), pts)
    ours = objectives.polygon_distance(pts, contour)
    (g_ours,) = torch.autograd.grad((ours.abs() ** 3).sum(), pts)
    torch.testing.assert_close(ours.abs(), brute, rtol=0, atol=1e-15)
    torch.testing.assert_close(g_ours, g_brute, rtol=1e-12, atol=1e-15)


def test_cut_ratios_without_a_core() -> None:
    """No core: the cuttable region is the block left of the knife start; a cut halfway is 0.5."""
    region = objectives.cuttable_region(None, SCENE)
    assert region.area == pytest.approx(0.085 * 0.175)
    x_half = 0.4 + 0.085 / 2
    poses = kinematics.poses_from_actions(np.array([x_half, 0.215, 0.0]), np.zeros((48, 2)))
    assert objectives.geometric_cut_ratio(poses, None, SCENE) == pytest.approx(0.5)
    at_start = kinematics.poses_from_actions(np.array([0.485, 0.215, 0.0]), np.zeros((48, 2)))
    assert objectives.geometric_cut_ratio(at_start, None, SCENE) == pytest.approx(1.0)


def test_pockets_behind_the_start_line_count_as_cuttable() -> None:
    """A C-shaped core opening left encloses flesh right of x_ref that only a cut can free."""
    c_shape = np.array(
        [
            [0.47, 0.05],
            [0.56, 0.05],
            [0.56, 0.15],
            [0.47, 0.15],
            [0.47, 0.13],
            [0.54, 0.13],
            [0.54, 0.07],
            [0.47, 0.07],
        ]
    )
    region = objectives.cuttable_region(c_shape, SCENE)
    front = shapely.box(0.4, 0.025, 0.485, 0.2).difference(shapely.Polygon(c_shape)).area
    pocket = (0.54 - 0.485) * (0.13 - 0.07)
    assert region.area == pytest.approx(front + pocket)
