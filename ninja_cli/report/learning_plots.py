"""Pictures of trained models: what the estimator sees from k contacts, how the policy cuts.

- estimator: for eval and OOD cores, the estimated core (P(core) shaded, the S_thr mask
  outlined) from 0, 3, 5 and 9 contact points over the true contour, and IoU against k.
- policy: kinematic rollouts at each validation tolerance over eval cores (the original's
  validation figure), and the training and validation loss curves.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.colors import ListedColormap
from matplotlib.patches import Polygon, Rectangle

from ninja_cli import images
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import image_of, load_network
from ninja_cli.evaluation import kinematic
from ninja_cli.learning import estimation, policy_learning
from ninja_cli.store.store import Dataset

MEAT, CORE_EDGE, EST, TRUE_CORE = "#f2c7a5", "#333333", "#8b4513", "#9a9a9a"
PLOT_KS = (0, 3, 5, 9)


def _block(ax, cores: CoreSet) -> None:
    (x0, y0), (x1, y1) = cores.scene.meat_lower, cores.scene.meat_upper
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, color=MEAT, lw=0, zorder=0))
    ax.set_xlim(x0 - 0.01, x1 + 0.01)
    ax.set_ylim(0.0, cores.scene.knife_start[1] + 0.05)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_estimator(ds: Dataset, cores: CoreSet, path: Path, *, per_split: int = 2) -> Path:
    """Estimates from k ∈ {0, 3, 5, 9} contacts for eval cores and OOD categories, IoU against k."""
    image = image_of(ds.attrs)
    estimator = estimation.Estimator(load_network(ds), image)
    ood = [
        cores.indices("ood", c)[:1] for c in dict.fromkeys(cores.category(i) for i in cores.indices("ood"))
    ]
    picks = [("eval", i) for i in cores.indices("eval")[:per_split]]
    picks += [("ood", i[0]) for i in ood if i][: per_split + 1]
    if not picks:
        picks = [("train", i) for i in cores.indices("train")[:per_split]]
    fig, axes = plt.subplots(
        len(picks) + 1, len(PLOT_KS), figsize=(3.0 * len(PLOT_KS), 3.0 * (len(picks) + 1))
    )
    extent = (*image.x_range, *image.y_range)
    generator = torch.Generator().manual_seed(0)
    for row, (split, index) in enumerate(picks):
        contour = cores.contour(index)
        pool = estimation.build_pool([contour], image, cores.scene)
        for col, k in enumerate(PLOT_KS):
            ax = axes[row, col]
            points, valid = estimation.sample_points(pool, torch.tensor([0]), torch.tensor([k]), generator)
            p = estimator.probability(images.collision_maps(points, valid, image))[0].numpy()
            _block(ax, cores)
            ax.add_patch(Polygon(contour, closed=True, color=TRUE_CORE, lw=0, zorder=1))
            estimate = np.ma.masked_where(~images.core_from_probability(p), np.ones_like(p))
            ax.imshow(estimate, extent=extent, cmap=ListedColormap([EST]), alpha=0.55, zorder=2)
            ax.add_patch(Polygon(contour, closed=True, fill=False, ec=CORE_EDGE, lw=1.0, ls="--", zorder=3))
            pts = points[0, :k].numpy()
            ax.plot(pts[:, 0], pts[:, 1], "o", color="red", ms=4, zorder=4)
            ax.set_title(f"{split} {cores.category(index)} core {index}, k = {k}", fontsize=9)
    ks = tuple(range(estimation.MAX_POINTS + 1))
    prior = torch.as_tensor(ds.group["prior/p_core"][...])
    curve = fig.add_subplot(len(picks) + 1, 1, len(picks) + 1)
    for ax in axes[-1]:
        ax.remove()
    for split, style in (("eval", "-o"), ("ood", "-s")):
        idx = cores.indices(split)
        if not idx:
            continue
        pool = estimation.build_pool([cores.contour(i) for i in idx], image, cores.scene)
        ious = estimation.evaluate(estimator, pool, cores.scene, ks=ks, draws=4)["iou"]
        line = curve.plot(ks, [ious[str(k)] for k in ks], style, label=f"{split} ({len(idx)} cores)")[0]
        if prior.numel():  # an imported model has no prior
            base = estimation.evaluate(estimator, pool, cores.scene, ks=(0,), draws=1, prior=prior)["iou"][
                "0"
            ]
            curve.axhline(
                base, color=line.get_color(), ls=":", lw=1, label=f"{split}: mean train mask (no contact)"
            )
    curve.set_xlabel("collision points k")
    curve.set_ylabel(f"core IoU at S_thr = {images.CORE_THRESHOLD}")
    curve.set_ylim(0, 1)
    curve.grid(alpha=0.3)
    curve.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{ds.ref}: estimated core (brown) over the true core (grey) from k contacts (red)")
    fig.tight_layout(rect=(0, 0, 1, 0.98))
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_policy(ds: Dataset, cores: CoreSet, path: Path, *, n_cores: int = 4) -> Path:
    image = image_of(ds.attrs)
    policy = policy_learning.CuttingPolicy(load_network(ds), image, cores.scene)
    idx = (cores.indices("eval") or cores.indices("train"))[:n_cores]
    taus = policy_learning.VALIDATION_TOLERANCES
    dist = policy_learning.distance_images(cores, idx)
    poses, steps = kinematic.rollout(
        policy.act,
        dist.repeat(len(taus), 1, 1),
        torch.tensor(taus, dtype=torch.float32).repeat_interleave(len(idx)),
        cores.scene,
    )
    fig, axes = plt.subplots(1, len(idx) + 1, figsize=(3.2 * (len(idx) + 1), 3.6), squeeze=False)
    colours = plt.cm.viridis(np.linspace(0, 0.9, len(taus)))
    for col, core in enumerate(idx):
        ax = axes[0, col]
        _block(ax, cores)
        ax.add_patch(Polygon(cores.contour(core), closed=True, color="#6b5a4e", lw=0, zorder=1))
        for j, tau in enumerate(taus):
            row = j * len(idx) + col
            p = poses[row, : steps[row] + 1]
            ax.plot(p[:, 0], p[:, 1], color=colours[j], lw=1.2, label=f"τ = {tau:g}", zorder=2)
        ax.set_title(f"core {core} ({cores.split(core)})", fontsize=9)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    ax = axes[0, -1]
    train = ds.group["history/train_loss"][...]
    val = ds.group["history/val_loss"][...]
    epochs = np.arange(1, len(train) + 1)
    ax.plot(epochs, train, "-o", ms=3, label="train")
    if len(val):
        ax.plot(epochs, val, "-s", ms=3, label="validation (held-out demos)")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE (rad²)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle(f"{ds.ref} ({ds.attrs['kind']}): kinematic rollouts over eval cores at each tolerance")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
