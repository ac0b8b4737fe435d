"""Rolled-out contacts: where knives meet cores, as the estimator's training points."""

from __future__ import annotations

import numpy as np
import shapely
import torch

from ninja_cli import images, presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.geometry.generate import generate_core
from ninja_cli.geometry.shapes import IN_DISTRIBUTION
from ninja_cli.learning import estimation
from ninja_cli.learning.contact_rollouts import MAX_CONTACTS, PATHS_PER_CORE, rollout_contacts

SCENE = SceneConfig()


def spline_cores(n: int) -> list[np.ndarray]:
    config = presets.cores(Preset.quick)
    return [generate_core(config, SCENE, "train", IN_DISTRIBUTION, i).contour for i in range(n)]


def test_contacts_are_tips_in_or_just_inside_their_core_and_repeat_for_a_seed() -> None:
    contours = spline_cores(12)
    found = rollout_contacts(contours, SCENE, np.random.default_rng(3))
    again = rollout_contacts(contours, SCENE, np.random.default_rng(3))
    assert all(np.array_equal(a, b) for a, b in zip(found, again, strict=True))
    assert sum(len(f) for f in found) >= 3 * len(contours)
    for contour, contacts in zip(contours, found, strict=True):
        assert len(contacts) <= PATHS_PER_CORE * MAX_CONTACTS
        polygon = shapely.Polygon(contour)
        assert shapely.intersects(shapely.points(contacts), polygon).all()
        depth = shapely.distance(shapely.points(contacts), polygon.exterior)
        assert depth.max() <= SCENE.step_length + 1e-9, "a tip stops within one move of the contour"


def test_rolled_out_contacts_avoid_the_foot_that_contour_points_crowd() -> None:
    """In closed loop 1-8% of contacts lie in the lowest fifth of a core's height, against 32% of
    the touchable contour points (docs/benchmarks.md, session 9)."""
    contours = spline_cores(24)
    found = rollout_contacts(contours, SCENE, np.random.default_rng(0))

    def low_share(points: list[np.ndarray]) -> float:
        low = [
            (p[:, 1] - c[:, 1].min()) / np.ptp(c[:, 1]) < 0.2 for c, p in zip(contours, points, strict=True)
        ]
        return float(np.concatenate(low).mean())

    touchable = [images.touchable_points(c, SCENE, 256) for c in contours]
    assert low_share(found) < 0.5 * low_share(touchable)


def test_rollout_samples_draw_only_the_cores_own_contacts() -> None:
    contours = spline_cores(6)
    pool = estimation.build_pool(contours, presets.cores(Preset.quick).image, SCENE, rollout_seed=1)
    assert pool.rollout is not None and pool.rollout_count is not None
    core = torch.arange(6).repeat(20)
    k = torch.full((len(core),), estimation.MAX_POINTS)
    rollout = torch.arange(len(core)) % 2 == 0
    points, valid = estimation.sample_points(pool, core, k, torch.Generator().manual_seed(0), rollout)
    for b in range(len(core)):
        i = int(core[b])
        own = pool.rollout[i, : pool.rollout_count[i]] if rollout[b] else pool.points[i]
        chosen = points[b, valid[b]]
        assert len(chosen) == min(estimation.MAX_POINTS, len(own))
        assert ((chosen[:, None] - own[None]).abs().sum(-1).min(1).values == 0).all()
