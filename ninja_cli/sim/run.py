"""One-scene conveniences over `CuttingSim`: a rollout summary, and the gradient check."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ninja_cli import kinematics, objectives
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.simulator import CuttingSim


@dataclass
class RolloutSummary:
    steps: int
    particles: int
    substeps_per_action: int
    energy: list[float]  # per action step, energy units
    total_energy: float
    mean_energy: float
    max_energy: float
    geometric_cut_ratio: float
    physical_cut_ratio: float
    seconds: float
    frames: list[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=list, repr=False)

    def public(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("frames")
        return d


def rollout(
    config: SimConfig,
    contour: np.ndarray | None,
    start: np.ndarray,
    actions: np.ndarray,
    n_frames: int = 5,
    on_step: Callable[[int, int], None] | None = None,
) -> RolloutSummary:
    """Simulate one cut and measure it; keeps `n_frames` evenly spaced snapshots for pictures."""
    config = dataclasses.replace(config, batch=1, max_actions=max(config.max_actions, len(actions)))
    sim = CuttingSim(config)
    sim.load([contour])
    poses = np.asarray(kinematics.poses_from_actions(start, actions))
    steps = tuple(sorted({round(float(s)) for s in np.linspace(0, len(actions), n_frames)}))
    t0 = time.perf_counter()
    result = sim.rollout(poses[None], snapshot_steps=steps, on_step=on_step)
    seconds = time.perf_counter() - t0
    energy = result.energy[0].astype(np.float64)
    scene = config.scene
    return RolloutSummary(
        steps=len(actions),
        particles=sim.n,
        substeps_per_action=config.substeps_per_action,
        energy=[round(float(e), 6) for e in energy],
        total_energy=float(energy.sum()),
        mean_energy=float(energy.mean()),
        max_energy=float(energy.max()),
        geometric_cut_ratio=objectives.geometric_cut_ratio(poses, contour, scene),
        physical_cut_ratio=objectives.physical_cut_ratio(
            result.initial_positions[0], result.positions[0], poses, contour, scene
        ),
        seconds=seconds,
        frames=[(s, result.snapshots[s][0], poses[s]) for s in steps],
    )


@dataclass
class GradCheck:
    dim: int
    precision: str
    max_rel_err: float
    components: list[dict]
    compile_and_run_seconds: float


def grad_check(
    config: SimConfig, contour: np.ndarray | None, n_actions: int = 10, seed: int = 0
) -> GradCheck:
    """Autodiff vs central finite differences of the total energy on a few action components.

    Runs in f64 (finite differences in f32 are noise). Grid contact switches on and off as
    nodes enter the blade, so the energy is smooth only piecewise; a tiny step (1e-7) makes
    crossing a switch unlikely, and a second, smaller step confirms each difference.
    """
    t0 = time.perf_counter()
    config = dataclasses.replace(config, precision="f64", batch=1, max_actions=n_actions)
    sim = CuttingSim(config, requires_grad=True)
    sim.load([contour])
    rng = np.random.default_rng(seed)
    scene = config.scene
    # start low so the blade is in the flesh for most of the horizon
    start = np.array([scene.knife_start[0] - 0.01, scene.meat_upper[1] + 0.002, 0.0])
    actions = np.stack([0.15 * rng.standard_normal(n_actions), 0.2 * rng.standard_normal(n_actions)], axis=1)
    weights = np.ones((1, n_actions))
    _, grad_actions, grad_start = sim.energy_and_action_grad(start[None], actions[None], weights)

    def total(a: np.ndarray, s: np.ndarray) -> float:
        poses = np.asarray(kinematics.poses_from_actions(s, a))
        return float(sim.rollout(poses[None]).energy.sum())

    picks = [("start_x", None, None)]
    picks += [(f"theta_v[{i}]", i, 1) for i in rng.choice(np.arange(2, n_actions), 3, replace=False)]
    picks += [(f"theta_k[{i}]", i, 0) for i in rng.choice(np.arange(2, n_actions), 2, replace=False)]
    components = []
    for name, i, j in picks:
        analytic = float(grad_start[0, 0]) if i is None else float(grad_actions[0, i, j])

        def fd(h: float, i: int | None = i, j: int | None = j) -> float:
            a_plus, a_minus, s_plus, s_minus = actions.copy(), actions.copy(), start.copy(), start.copy()
            if i is None:
                s_plus[0] += h
                s_minus[0] -= h
            else:
                a_plus[i, j] += h
                a_minus[i, j] -= h
            return (total(a_plus, s_plus) - total(a_minus, s_minus)) / (2 * h)

        estimates = [fd(1e-7), fd(3e-8)]
        if abs(estimates[0] - estimates[1]) > 1e-3 * max(abs(estimates[1]), 1e-9):
            estimates = [fd(4.3e-8), fd(1.7e-8)]  # a contact switch was crossed: step elsewhere
        numeric = estimates[-1]
        scale = max(abs(numeric), abs(analytic), 1e-9)
        components.append(
            {
                "component": name,
                "autodiff": analytic,
                "finite_difference": numeric,
                "rel_err": abs(analytic - numeric) / scale,
            }
        )
    return GradCheck(
        config.dim, "f64", max(c["rel_err"] for c in components), components, time.perf_counter() - t0
    )
