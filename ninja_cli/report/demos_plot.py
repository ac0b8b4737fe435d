"""Per demo: initial vs optimized path over the core (paper Fig. 4), loss terms per iteration,
and energy per step (paper Fig. 2)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon, Rectangle

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.sim.trajectories import initial_design

MEAT, CORE, INIT, OPT = "#f2c7a5", "#6b5a4e", "0.5", "#2b6cb0"


def plot_demos(demos: DemoSet, cores: CoreSet | None, path: Path, *, max_demos: int = 6) -> Path:
    n = min(len(demos), max_demos)
    scene = SceneConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in demos.dataset.attrs["scene"].items()}
    )
    fig, axes = plt.subplots(n, 3, figsize=(11, 3.0 * n), squeeze=False)
    init_start, init_actions = initial_design(scene, n_actions=len(demos.actions(0)))
    init = np.asarray(kinematics.poses_from_actions(init_start, init_actions))
    (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
    for row in range(n):
        ax_path, ax_loss, ax_energy = axes[row]
        core_index = int(demos.core_index[row])
        poses = demos.poses(row)
        ax_path.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=MEAT, lw=0))
        if cores is not None:
            ax_path.add_patch(Polygon(cores.contour(core_index), closed=True, color=CORE, lw=0))
        ax_path.plot(init[:, 0], init[:, 1], "--", color=INIT, lw=1.2, label="initial")
        ax_path.plot(poses[:, 0], poses[:, 1], color=OPT, lw=1.6, label="optimized")
        for p in poses[::6]:
            tip, spine = p[:2], np.asarray(kinematics.blade_points(p[None], 2, scene.blade_height))[0, -1]
            ax_path.plot([tip[0], spine[0]], [tip[1], spine[1]], color=OPT, lw=0.6, alpha=0.6)
        ax_path.set_xlim(x0 - 0.02, x1 + 0.01)
        ax_path.set_ylim(0.0, scene.knife_start[1] + scene.blade_height)
        ax_path.set_aspect("equal")
        ax_path.set_title(f"core {core_index}", fontsize=9)
        if row == 0:
            ax_path.legend(fontsize=7, loc="lower left")
        history = demos.history(row)
        for k, term in enumerate(demos.terms):
            values = history[:, k]
            if np.any(values > 0):
                ax_loss.semilogy(
                    np.arange(len(values)), np.maximum(values, 1e-12), label=term, lw=1, color=f"C{k}"
                )
        ax_loss.set_xlabel("iteration", fontsize=8)
        ax_loss.set_title("loss terms", fontsize=9)
        ax_loss.legend(fontsize=6, ncol=2)
        energy = demos.energy(row)
        ax_energy.bar(np.arange(1, len(energy) + 1), energy, color=OPT)
        ax_energy.set_xlabel("action step", fontsize=8)
        ax_energy.set_title(f"energy per step (total {energy.sum():.1f})", fontsize=9)
        for ax in (ax_loss, ax_energy):
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{demos.dataset.ref}: {len(demos)} demos", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / (3.0 * n)))  # room for the title
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
