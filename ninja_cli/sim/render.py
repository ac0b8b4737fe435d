"""Pictures of a rollout: particles, core and knife, as a PNG strip or an animated GIF."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation
from matplotlib.patches import Polygon

from ninja_cli.sim.config import KnifeGeometry, SimConfig

MEAT = "#e39b73"
CORE = "#6b5a4e"
KNIFE = "#4a7fb5"


def knife_outline(pose: np.ndarray, knife: KnifeGeometry) -> np.ndarray:
    """The blade's cross-section polygon (5, 2) at pose (x, y, θ), scene units."""
    hw, h = knife.half_width, knife.height
    wedge_top = hw / np.tan(knife.wedge_half_angle)
    local = np.array([[0.0, 0.0], [hw, wedge_top], [hw, h], [-hw, h], [-hw, wedge_top]])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return local @ np.array([[c, s], [-s, c]]) + pose[:2]


def _draw(
    ax, config: SimConfig, particles: np.ndarray, contour: np.ndarray | None, pose: np.ndarray, title: str
) -> None:
    ax.clear()
    pts = particles if config.dim == 2 else particles[np.abs(particles[:, 2] - 0.5) < config.dx]
    ax.scatter(pts[:, 0], pts[:, 1], s=0.6, c=MEAT, linewidths=0)
    if contour is not None:
        ax.add_patch(Polygon(contour, closed=True, color=CORE, lw=0))
    ax.add_patch(Polygon(knife_outline(pose, config.knife), closed=True, color=KNIFE, alpha=0.85, lw=0))
    ax.axhline(config.scene.meat_lower[1], color="0.4", lw=0.8)
    lo, shape = config.grid_lower, config.grid_shape
    ax.set_xlim(lo[0], lo[0] + (shape[0] - 1) * config.dx)
    ax.set_ylim(lo[1], config.scene.knife_start[1] + config.knife.height)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def save_strip(
    path: Path,
    config: SimConfig,
    frames: list[tuple[int, np.ndarray, np.ndarray]],
    contour: np.ndarray | None,
    energy: np.ndarray,
) -> Path:
    """A row of panels (step, particles, knife pose) plus the per-step energy curve."""
    fig, axes = plt.subplots(1, len(frames) + 1, figsize=(2.3 * (len(frames) + 1), 2.6))
    for ax, (step, particles, pose) in zip(axes, frames, strict=False):
        _draw(ax, config, particles, contour, pose, f"step {step}")
    axes[-1].plot(np.arange(1, len(energy) + 1), energy, color=KNIFE)
    axes[-1].set_title("energy per step", fontsize=8)
    axes[-1].tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=140)
    plt.close(fig)
    return path


def save_gif(
    path: Path,
    config: SimConfig,
    frames: list[tuple[int, np.ndarray, np.ndarray]],
    contour: np.ndarray | None,
) -> Path:
    fig, ax = plt.subplots(figsize=(3.2, 3.2))

    def update(i: int) -> list:
        step, particles, pose = frames[i]
        _draw(ax, config, particles, contour, pose, f"step {step}")
        return []

    anim = animation.FuncAnimation(fig, update, frames=len(frames), blit=False)
    anim.save(path, writer=animation.PillowWriter(fps=8))
    plt.close(fig)
    return path
