"""The grid of cores by split and category, like the paper's figure of generated cores."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Polygon, Rectangle

from ninja_cli.datasets.coreset import CoreSet

MEAT_COLOUR = "#f2c7a5"
CORE_COLOUR = "#6b5a4e"
KNIFE_COLOUR = "#4a7fb5"


def plot_cores(cores: CoreSet, path: Path, *, per_row: int = 8) -> Path:
    """One row per (split, category) group, up to `per_row` cores each, drawn in the scene frame."""
    groups = []
    for split in ("train", "eval", "ood", "custom"):
        seen: list[str] = []
        for i in cores.indices(split):
            if cores.category(i) not in seen:
                seen.append(cores.category(i))
        groups += [(split, c, cores.indices(split, c)) for c in seen]
    if not groups:
        raise ValueError("the dataset holds no cores")
    scene = cores.scene
    (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
    fig, axes = plt.subplots(len(groups), per_row, figsize=(1.4 * per_row, 1.45 * len(groups)), squeeze=False)
    for row, (split, category, indices) in enumerate(groups):
        for col in range(per_row):
            ax = axes[row][col]
            ax.set_axis_off()
            if col >= len(indices):
                continue
            i = indices[col]
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=MEAT_COLOUR, lw=0))
            ax.add_patch(Polygon(cores.contour(i), closed=True, color=CORE_COLOUR, lw=0))
            kx, ky = scene.knife_start
            ax.plot([kx, kx], [ky, ky + scene.blade_height], color=KNIFE_COLOUR, lw=1.5)
            ax.set_xlim(x0 - 0.01, x1 + 0.01)
            ax.set_ylim(y0 - 0.01, ky + scene.blade_height + 0.005)
            ax.set_aspect("equal")
            ax.set_title(f"#{i}", fontsize=7, pad=1)
        axes[row][0].text(
            -0.08,
            0.5,
            f"{split}\n{category}\n({len(indices)})",
            transform=axes[row][0].transAxes,
            ha="right",
            va="center",
            fontsize=8,
        )
    fig.suptitle(f"{cores.dataset.ref}: {len(cores)} cores (knife start in blue)", fontsize=10)
    fig.tight_layout(rect=(0.06, 0, 1, 0.97))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
