"""Collision points where a rolled-out cutting path meets a core: the state estimator's inputs as
the closed loop makes them.

Points spread over the touchable contour (`images.touchable_points`) are not where knives touch:
in the closed loop's contacts (geometric env, 50 + 50 cores, every method) 1–8% lie in the
lowest fifth of the core's height against 32% of the touchable points, and 30–70% in the top
fifth. A knife follows an estimate of the core at some tolerance and meets the true core where
the estimate under-covers it, so the paths here do the same: each follows the front of another
core of the pool (a stand-in for a wrong estimate) at a random tolerance plus a smooth random
offset, clear of what that front holds in the next 1 cm below the knife, from the knife's start
pose down to the board with the real kinematics (one `step_length` per move, travel angle
limited). A move whose end pose puts the tip in or on the core is a contact, the paper's rule.
Then, with the closed loop's defaults (`LoopConfig`): the knife retracts R_dis moves along its
path, the path's clearance rises by the loop's tolerance raise from there, its estimate learns
the contact (its front near that height moves to it), and the cut ends at the collision that
would end an episode.
"""

from __future__ import annotations

import collections

import numpy as np
import shapely

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.evaluation.closed_loop import LoopConfig, tolerance_raise

LOOP = LoopConfig()  # the retraction, tolerance raise and collision limit the cuts follow
PATHS_PER_CORE = 16
LOOK_AHEAD = 10  # rows (half steps, 1 cm): a path keeps clear of the estimate this far below it
LEARN_ROWS = 3  # rows (half steps) either side of a contact the next estimate moves its front to it
MAX_CONTACTS = LOOP.max_collisions + 1  # an episode ends at the collision after its limit
MAX_TRAVEL = 1.0  # rad: the steepest sideways travel a path takes
WOBBLE = 0.01  # scene units: amplitude bound of a path's smooth offset


def fronts(contours: list[np.ndarray], rows: np.ndarray, scene: SceneConfig) -> np.ndarray:
    """(n, len(rows)) the leftmost x of each core at heights `rows`, the block's back face where
    a row has no core (a path planned on that estimate cuts through there)."""
    x0, x1 = scene.meat_lower[0] - 0.05, scene.meat_upper[0] + 0.05
    lines = shapely.linestrings(
        np.stack(
            [np.stack([np.full_like(rows, x0), rows], 1), np.stack([np.full_like(rows, x1), rows], 1)], 1
        )
    )
    out = np.full((len(contours), len(rows)), scene.meat_upper[0])
    for i, contour in enumerate(contours):
        cut = shapely.intersection(lines, shapely.Polygon(contour))
        hit = ~shapely.is_empty(cut)
        out[i, hit] = shapely.bounds(cut[hit])[:, 0]
    return out


def rollout_contacts(
    contours: list[np.ndarray], scene: SceneConfig, rng: np.random.Generator, paths: int = PATHS_PER_CORE
) -> list[np.ndarray]:
    """Per core, the (m, 2) contacts of `paths` rolled-out cuts (m may be 0)."""
    n = len(contours)
    step = scene.step_length
    top, board = scene.knife_start[1], scene.meat_lower[1]
    rows = np.arange(top, board - step, -step / 2)
    b = n * paths
    owner = np.repeat(np.arange(n), paths)
    guide = (owner + rng.integers(1, max(n, 2), b)) % max(n, 1)
    estimate = fronts(contours, rows, scene)[guide]  # (b, rows): the front each path plans on
    clearance = np.zeros_like(estimate)
    tolerance = LOOP.max_tolerance * rng.uniform(0.0, 1.0, b) ** 2  # mostly small, as a loop starts at 0
    amp = rng.uniform(0.0, WOBBLE / 2, (b, 2))
    freq = rng.uniform(0.0, 2 * np.pi / (top - board), (b, 2))
    phase = rng.uniform(0.0, 2 * np.pi, (b, 2))
    profile = np.repeat(tolerance_raise(LOOP), 2)  # per row: rows are half a step apart
    cores = np.array([shapely.Polygon(c) for c in contours], dtype=object)[owner]
    shapely.prepare(cores)

    def row(y: np.ndarray) -> np.ndarray:
        return np.clip(np.round((top - y) / (step / 2)).astype(int), 0, len(rows) - 1)

    pose = np.tile(kinematics.start_pose(scene), (b, 1))  # the blade stays vertical
    history = collections.deque([pose.copy()], maxlen=LOOP.retract_steps + 1)
    contacts = np.zeros(b, int)
    done = np.zeros(b, bool)
    hits_xy: list[np.ndarray] = []  # per move, the contacts in lane order, and their cores
    hits_core: list[np.ndarray] = []
    lane = np.arange(b)
    learn = np.arange(-LEARN_ROWS, LEARN_ROWS + 1)
    for _ in range(8 * len(rows)):
        if done.all():
            break
        y = pose[:, 1] - step
        j = row(y)
        wobble = (amp * np.sin(freq * y[:, None] + phase)).sum(1)
        keep = np.minimum(tolerance + clearance[lane, j], LOOP.max_tolerance)
        ahead = np.minimum(j[:, None] + np.arange(LOOK_AHEAD), len(rows) - 1)
        dx = estimate[lane[:, None], ahead].min(1) - keep - wobble - pose[:, 0]
        travel = np.arcsin(np.clip(dx / step, -np.sin(MAX_TRAVEL), np.sin(MAX_TRAVEL)))
        moved = kinematics.step(pose, np.stack([np.zeros(b), travel], 1), step)
        pose = np.where(done[:, None], pose, moved)
        history.append(pose.copy())
        hit = np.zeros(b, bool)  # the tip in or on the core: `intersects` of its point, unbuilt
        live = np.nonzero(~done)[0]
        hit[live] = shapely.intersects_xy(cores[live], pose[live, 0], pose[live, 1])
        k = np.nonzero(hit)[0]  # every lane on its own: each step below is one lane's, vectorized
        if len(k):
            hits_xy.append(pose[k, :2].copy())
            hits_core.append(owner[k])
            # the estimate learns the contact: its front within LEARN_ROWS rows moves to it
            near = j[k, None] + learn
            ok = (near >= 0) & (near < len(rows))
            at = np.broadcast_to(k[:, None], near.shape)[ok], near[ok]
            estimate[at] = np.minimum(estimate[at], np.broadcast_to(pose[k, :1], near.shape)[ok])
            # retract R_dis moves, and raise the clearance from there by the loop's profile
            pose[k] = history[0][k]
            span = row(pose[k, 1])[:, None] + np.arange(len(profile))
            ok = span < len(rows)
            clearance[np.broadcast_to(k[:, None], span.shape)[ok], span[ok]] += np.broadcast_to(
                profile, span.shape
            )[ok]
        contacts += hit
        done |= (pose[:, 1] <= board) | (contacts >= MAX_CONTACTS)
    xy = np.concatenate(hits_xy) if hits_xy else np.zeros((0, 2))
    core = np.concatenate(hits_core) if hits_core else np.zeros(0, int)
    order = np.argsort(core, kind="stable")  # per core, in the order the contacts happened
    return np.split(xy[order], np.searchsorted(core[order], np.arange(1, n))) if n else []
