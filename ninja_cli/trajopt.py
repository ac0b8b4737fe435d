"""Multi-objective trajectory optimization on the differentiable simulator (paper §III-A).

    L = L_m + η_col·L_col + η_e·L_e + 0.3·L_rot + 0.01·L_move

with the paper's weights (η_col = 2e4, η_e = 0.15; the original's config divided by its cut
weight 10). Parameters are the original's normalized ones, u ∈ [−1, 1]: angles are 1.57·u, so
Adam's learning rate of 1e-2 means what it meant there; the start x is optimized too (the
original never did), u_x ∈ [−1, 1] mapping onto `start_x_bounds`. The step length is fixed by
construction (`kinematics.poses_from_actions`).

L_e follows the original's definition, the mean knife work per substep of its 30-substep
actions: Σ_t E_t / (30·T) with E_t our per-step energy (calibrated to the original's scale).

A batch of demos is optimized together in one batched simulator; the demos do not interact,
so each demo's result is the same whatever batch it ran in (bit for bit on a CPU).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
import torch

from ninja_cli import kinematics, objectives
from ninja_cli.config import SceneConfig
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.simulator import CuttingSim
from ninja_cli.sim.trajectories import initial_design

ANGLE_SCALE = 1.57  # the original's action range: |θ| ≤ 1.57 rad
ORIGINAL_SUBSTEPS = 30  # substeps per action in the original, which L_e is normalized by
TERMS = ("total", "cut", "collision", "energy", "rotation", "move")


@dataclass(frozen=True)
class TrajOptConfig:
    iters: int = 300
    lr: float = 1e-2
    collision_weight: float = 2e4
    energy_weight: float = 0.15
    rotation_weight: float = 0.3
    move_weight: float = 0.01
    n_actions: int = 60
    start_x_bounds: tuple[float, float] = (0.45, 0.55)
    betas: tuple[float, float] = (0.9, 0.99)  # the original's Adam
    history_tail: int = 50  # last iterations whose actions are kept (policy augmentation)
    divergence_factor: float = 1e3  # a loss this many times the initial one has diverged
    warm_iters: int = 0  # iterations of the kinematic terms alone (no simulator) before `iters`
    blade_points: int = 5  # blade samples of L_col, tip to spine (the original's 5)

    def __post_init__(self) -> None:
        if self.iters < 1 or self.n_actions < 1 or self.warm_iters < 0:
            raise ValueError("iters and n_actions must be at least 1, warm_iters at least 0")
        if self.blade_points < 2:
            raise ValueError(
                f"the collision loss needs ≥ 2 blade points (tip and spine), got {self.blade_points}"
            )
        if not 0 < self.lr <= 1:
            raise ValueError(f"lr must be in (0, 1], got {self.lr!r}")
        if self.energy_weight < 0 or self.collision_weight < 0:
            raise ValueError("loss weights must be non-negative")


@dataclass
class DemoResult:
    """One optimized demonstration."""

    core_index: int
    start: np.ndarray  # (3,) start pose
    actions: np.ndarray  # (T, 2) radians
    poses: np.ndarray  # (T + 1, 3)
    energy: np.ndarray  # (T,) per-step energy of the final path
    history: np.ndarray  # (iters, len(TERMS)) loss terms per iteration
    tail_actions: np.ndarray  # (history_tail, T, 2) actions of the last iterations
    tail_starts: np.ndarray  # (history_tail, 3)
    geometric_cut: float
    physical_cut: float
    collisions: int
    lr: float
    failed: str = ""  # why the optimization failed, empty if it did not
    initial_geometric_cut: float = 0.0


def initial_parameters(cfg: TrajOptConfig, scene: SceneConfig) -> tuple[np.ndarray, float]:
    """u for the paper's pre-designed collision-free path, and u_x for the knife start."""
    start, actions = initial_design(scene, n_actions=cfg.n_actions)
    lo, hi = cfg.start_x_bounds
    return actions / ANGLE_SCALE, 2.0 * (start[0] - lo) / (hi - lo) - 1.0


def decode(
    u: torch.Tensor, ux: torch.Tensor, cfg: TrajOptConfig, scene: SceneConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """(start (3,), actions (T, 2)) from normalized parameters."""
    lo, hi = cfg.start_x_bounds
    x0 = lo + (ux + 1.0) * 0.5 * (hi - lo)
    start = torch.stack([x0, x0.new_tensor(scene.knife_start[1]), x0.new_tensor(0.0)])
    return start, u * ANGLE_SCALE


def count_collisions(poses: np.ndarray, contour: np.ndarray, scene: SceneConfig, n_points: int = 11) -> int:
    """Steps at which any point of the whole blade (tip to spine) is inside the core."""
    points = np.asarray(kinematics.blade_points(poses[1:], n_points, scene.blade_height))
    inside = shapely.contains_xy(shapely.Polygon(contour), points[..., 0], points[..., 1])
    return int(np.count_nonzero(inside.any(axis=1)))


class _Adam:
    """Plain Adam with bias correction (the original's hand-written one), per parameter array."""

    def __init__(self, lr: float, betas: tuple[float, float], eps: float = 1e-8) -> None:
        self.lr, (self.b1, self.b2), self.eps, self.t = lr, betas, eps, 0
        self.m: list[np.ndarray] = []
        self.v: list[np.ndarray] = []

    def step(self, params: list[np.ndarray], grads: list[np.ndarray], lr: np.ndarray) -> None:
        if not self.m:
            self.m = [np.zeros_like(p) for p in params]
            self.v = [np.zeros_like(p) for p in params]
        self.t += 1
        for p, g, m, v in zip(params, grads, self.m, self.v, strict=True):
            m *= self.b1
            m += (1 - self.b1) * g
            v *= self.b2
            v += (1 - self.b2) * g * g
            m_hat = m / (1 - self.b1**self.t)
            v_hat = v / (1 - self.b2**self.t)
            p -= lr.reshape((-1,) + (1,) * (p.ndim - 1)) * m_hat / (np.sqrt(v_hat) + self.eps)
            np.clip(p, -1.0, 1.0, out=p)


def optimize_batch(
    sim: CuttingSim,
    contours: list[np.ndarray],
    core_indices: list[int],
    cfg: TrajOptConfig,
    scene: SceneConfig,
    lrs: list[float] | None = None,
    on_iter: Callable[[int, np.ndarray], None] | None = None,
    evaluator: CuttingSim | None = None,
) -> list[DemoResult]:
    """Optimize one demo per contour, all in one batched simulator; returns them in order.

    The final paths are rolled out on `evaluator` (default: `sim`) for their energy and
    physical cut."""
    n, T = len(contours), cfg.n_actions
    lrs = lrs or [cfg.lr] * n
    sim.load(contours)
    u0, ux0 = initial_parameters(cfg, scene)
    u = np.repeat(u0[None], n, axis=0)
    ux = np.full(n, ux0)
    lr = np.array(lrs)
    warm_start(u, ux, contours, cfg, scene, lr)
    adam = _Adam(0.0, cfg.betas)
    history = np.zeros((n, cfg.iters, len(TERMS)))
    tail = min(cfg.history_tail, cfg.iters)
    tail_actions = np.zeros((n, tail, T, 2))
    tail_starts = np.zeros((n, tail, 3))
    failed = [""] * n
    first_total = np.full(n, np.nan)
    energy_weights = np.full((n, T), cfg.energy_weight / (ORIGINAL_SUBSTEPS * T))
    for it in range(cfg.iters):
        ut = torch.tensor(u, dtype=torch.float64, requires_grad=True)
        uxt = torch.tensor(ux, dtype=torch.float64, requires_grad=True)
        decoded = [decode(ut[b], uxt[b], cfg, scene) for b in range(n)]
        poses = torch.stack([kinematics.poses_from_actions(s, a) for s, a in decoded])
        sub = torch.stack([kinematics.substep_poses(p, sim.config.substeps_per_action) for p in poses])
        energy, sub_grad = sim.energy_and_grad(poses.detach().numpy(), energy_weights)
        totals = []
        for b in range(n):
            total, cut, col, rot, move = kinematic_loss(poses[b], decoded[b][1], contours[b], cfg, scene)
            e_term = float(energy[b].sum()) / (ORIGINAL_SUBSTEPS * T)
            totals.append(total)
            history[b, it] = [
                float(total.detach()) + cfg.energy_weight * e_term,
                float(cut.detach()),
                float(col.detach()),
                e_term,
                float(rot.detach()),
                float(move.detach()),
            ]
        kinematic = torch.stack(totals).sum()
        # the energy term's gradient comes from the simulator, through the substep poses
        (kinematic + (sub * torch.as_tensor(sub_grad)).sum()).backward()
        if it >= cfg.iters - tail:
            k = it - (cfg.iters - tail)
            for b in range(n):
                tail_starts[b, k] = decoded[b][0].detach().numpy()
                tail_actions[b, k] = decoded[b][1].detach().numpy()
        g_u, g_x = ut.grad.numpy().copy(), uxt.grad.numpy().copy()
        for b in range(n):
            value = history[b, it, 0]
            if it == 0:
                first_total[b] = value
            bad = not np.isfinite(value) or not np.all(np.isfinite(g_u[b])) or not np.isfinite(g_x[b])
            exploded = np.isfinite(value) and value > cfg.divergence_factor * max(first_total[b], 1e-6)
            if not failed[b] and (bad or exploded):
                failed[b] = f"{'non-finite loss or gradient' if bad else 'loss exploded'} at iteration {it}"
            if failed[b]:
                g_u[b], g_x[b] = 0.0, 0.0
        adam.step([u, ux], [g_u, g_x], lr)
        if on_iter:
            on_iter(it, history[:, it, 0])
    # final evaluation of the last evaluated iterate (its losses are the last history row)
    results = []
    final_starts = tail_starts[:, -1]
    final_actions = tail_actions[:, -1]
    final_poses = np.stack(
        [
            np.asarray(kinematics.poses_from_actions(s, a))
            for s, a in zip(final_starts, final_actions, strict=True)
        ]
    )
    if evaluator is not None:
        evaluator.load(contours)
    rollout = (evaluator or sim).rollout(final_poses)
    init_start, init_actions = initial_design(scene, n_actions=T)
    init_poses = np.asarray(kinematics.poses_from_actions(init_start, init_actions))
    for b in range(n):
        results.append(
            DemoResult(
                core_index=core_indices[b],
                start=final_starts[b],
                actions=final_actions[b],
                poses=final_poses[b],
                energy=rollout.energy[b].astype(np.float64),
                history=history[b],
                tail_actions=tail_actions[b],
                tail_starts=tail_starts[b],
                geometric_cut=objectives.geometric_cut_ratio(final_poses[b], contours[b], scene),
                physical_cut=objectives.physical_cut_ratio(
                    rollout.initial_positions[b], rollout.positions[b], final_poses[b], contours[b], scene
                ),
                collisions=count_collisions(final_poses[b], contours[b], scene),
                lr=float(lr[b]),
                failed=failed[b],
                initial_geometric_cut=objectives.geometric_cut_ratio(init_poses, contours[b], scene),
            )
        )
    return results


def kinematic_loss(
    poses: torch.Tensor, actions: torch.Tensor, contour: np.ndarray, cfg: TrajOptConfig, scene: SceneConfig
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, L_m, L_col, L_rot, L_move): every term but the simulator's energy."""
    cut = objectives.cut_loss(poses, scene)
    col = objectives.collision_loss(poses, contour, scene, n_points=cfg.blade_points)
    rot, move = objectives.pre_contact_losses(poses, actions, scene)
    total = cut + cfg.collision_weight * col + cfg.rotation_weight * rot + cfg.move_weight * move
    return total, cut, col, rot, move


def energy_proxy(poses: torch.Tensor, actions: torch.Tensor, scene: SceneConfig) -> torch.Tensor:
    """L_e's geometric stand-in for the warm start: the RL env's closed-form move energy
    (`rl.energy.EnergyModel`, fitted to the demos' MPM energies: submerged blade, misaligned
    with its travel, rotating), normalized as L_e is. Without it the warm start's path zigzags
    (the kinematic terms do not see the blade inside the block), and 60 simulated iterations
    did not undo it: 48% more energy at the same cut (docs/benchmarks.md)."""
    from ninja_cli.learning.rl.energy import EnergyModel, submerged

    model = EnergyModel()
    inside = torch.as_tensor(submerged(poses[1:].detach().numpy(), scene), dtype=poses.dtype)
    misalignment = torch.remainder(actions[:, 0] - actions[:, 1] + math.pi / 2, math.pi) - math.pi / 2
    rotation = poses[1:, 2] - poses[:-1, 2]
    energy = inside * (model.c0 + model.c1 * misalignment**2 + model.c2 * rotation**2)
    return energy.sum() / (ORIGINAL_SUBSTEPS * len(actions))


def warm_start(
    u: np.ndarray,
    ux: np.ndarray,
    contours: list[np.ndarray],
    cfg: TrajOptConfig,
    scene: SceneConfig,
    lr: np.ndarray,
) -> None:
    """`cfg.warm_iters` Adam iterations without the simulator, in place on (u, ux): the kinematic
    terms and `energy_proxy` in place of L_e.

    They cost milliseconds where a simulated iteration costs ~0.5 s, and they do what most
    simulated iterations spend their time on: moving the path from the paper's initial design
    towards the core while keeping clear of it. The simulated iterations then trade cut for
    the real energy from there, with a fresh Adam."""
    adam = _Adam(0.0, cfg.betas)
    for _ in range(cfg.warm_iters):
        ut = torch.tensor(u, dtype=torch.float64, requires_grad=True)
        uxt = torch.tensor(ux, dtype=torch.float64, requires_grad=True)
        total = ut.new_zeros(())
        for b, contour in enumerate(contours):
            start, actions = decode(ut[b], uxt[b], cfg, scene)
            poses = kinematics.poses_from_actions(start, actions)
            kinematic = kinematic_loss(poses, actions, contour, cfg, scene)[0]
            total = total + kinematic + cfg.energy_weight * energy_proxy(poses, actions, scene)
        total.backward()
        g_u, g_x = ut.grad.numpy().copy(), uxt.grad.numpy().copy()
        finite = np.isfinite(g_u).all(axis=(1, 2)) & np.isfinite(g_x)
        g_u[~finite], g_x[~finite] = 0.0, 0.0
        adam.step([u, ux], [g_u, g_x], lr)


def is_finite_result(result: DemoResult) -> bool:
    return (
        not result.failed
        and bool(np.all(np.isfinite(result.actions)))
        and math.isfinite(result.geometric_cut)
    )


_SIMS: dict[tuple[SimConfig, bool], CuttingSim] = {}


def _cached_sim(config: SimConfig, requires_grad: bool) -> CuttingSim:
    key = (config, requires_grad)
    if key not in _SIMS or not _SIMS[key].alive:
        _SIMS[key] = CuttingSim(config, requires_grad=requires_grad)
    return _SIMS[key]


def run_job(
    core_indices: list[int],
    contours: list[np.ndarray],
    sim_config: SimConfig,
    cfg: TrajOptConfig,
    scene: SceneConfig,
    eval_config: SimConfig | None = None,
    max_retries: int = 2,
    progress: Any = None,
) -> list[DemoResult]:
    """A worker's unit: optimize a batch of demos; demos that diverge are retried alone with
    half the learning rate, up to `max_retries` times, and returned with `failed` set if they
    never converge. Simulators are built once per process and reused for later jobs.
    `eval_config`: where the final paths are measured (default: the optimization's grid).
    `progress.put` (if given) receives (core indices, iteration, iterations, mean loss)."""
    sim = _cached_sim(sim_config, requires_grad=True)
    evaluator = _cached_sim(eval_config, requires_grad=False) if eval_config is not None else None

    def on_iter(it: int, totals: np.ndarray) -> None:
        if progress is not None:  # (core indices, iterations done, of, mean total loss)
            progress.put((tuple(core_indices), it + 1, cfg.iters, float(np.nanmean(totals))))

    results = optimize_batch(sim, contours, core_indices, cfg, scene, on_iter=on_iter, evaluator=evaluator)
    for attempt in range(1, max_retries + 1):
        redo = [i for i, r in enumerate(results) if not is_finite_result(r)]
        if not redo:
            break
        retried = optimize_batch(
            sim,
            [contours[i] for i in redo],
            [core_indices[i] for i in redo],
            cfg,
            scene,
            lrs=[cfg.lr * 0.5**attempt] * len(redo),
            evaluator=evaluator,
        )
        for i, r in zip(redo, retried, strict=True):
            if not is_finite_result(r):
                r.failed = f"{results[i].failed}; retry at lr {cfg.lr * 0.5**attempt:g}: {r.failed or 'non-finite result'}"
            results[i] = r
    return results
