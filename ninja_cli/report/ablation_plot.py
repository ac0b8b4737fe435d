"""Fig. 10 (left): cut mass and collision ratio of RoboNinja against one loop parameter."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from ninja_cli.report.table import SPLIT_LABELS

AXIS_LABELS = {
    "threshold": "state estimation threshold $S_{thr}$",
    "tolerance-increment": r"tolerance increment $\tau^+$ (scene units)",
    "retract-steps": "retract distance $R_{dis}$ (steps)",
}


def ablation_figure(folder: Path, parameter: str, env: str) -> Path:
    """Where `evaluate --ablate` draws a sweep's figure (its data beside it, as .json), and where
    the report finds it."""
    return folder / f"ablation-{parameter}-{env}.png"


def plot_ablation(
    parameter: str,
    values: list[float],
    results: list[dict[str, dict[str, float]]],
    splits: list[str],
    path: Path,
    default: float | None = None,
) -> Path:
    """Two panels side by side, one line per split; the paper's value (`default`) marked."""
    fig, (ax_cut, ax_col) = plt.subplots(1, 2, figsize=(8.5, 3.2))
    for split in splits:
        name = SPLIT_LABELS.get(split, split)
        ax_cut.plot(values, [r[split]["cut_mass"] for r in results], "o-", label=name)
        ax_col.plot(values, [r[split]["collision_ratio"] for r in results], "o-", label=name)
    for ax, title in ((ax_cut, "cut mass ratio ↑"), (ax_col, "collision ratio ↓")):
        if default is not None:
            ax.axvline(default, color="0.6", ls=":", lw=1)
        ax.set_xlabel(AXIS_LABELS.get(parameter, parameter))
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    ax_cut.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
