"""A picture of a `runs` version: per cut, where the knife went, what the load cell read, how
steady the control loop ticked — the three things to look at after a session on the robot."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon, Rectangle

from ninja_cli.config import ImageConfig, SceneConfig
from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.report.episode_plots import (
    CONTACT,
    ESTIMATE,
    FORWARD_PATH,
    MEAT,
    MEAT_EDGE,
    RETRACT_PATH,
    TRUE_CORE,
)
from ninja_cli.store.store import Dataset

MAX_CUTS = 8


def _bounds(ends: np.ndarray, k: int) -> slice:
    return slice(int(ends[k - 1]) if k else 0, int(ends[k]))


def plot_runs(ds: Dataset, cores: CoreSet | None, path: Path) -> Path:
    """One row per cut (the first MAX_CUTS): path and contacts on the scene, the tared sensor signal
    against the threshold, and the control loop's tick periods."""
    g = ds.group
    attrs = ds.attrs
    scene = SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in attrs["scene"].items()})
    image = ImageConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in attrs["image"].items()})
    sensor_cfg, robot_cfg = attrs["config"]["sensor"], attrs["config"]["robot"]
    rate = 125.0 if robot_cfg["model"] == "cb3" else 500.0
    ends = g["meta/episode_ends"][:]
    sensor_ends, tick_ends = g["meta/sensor_ends"][:], g["meta/tick_ends"][:]
    n = min(len(ends), MAX_CUTS)
    fig, axes = plt.subplots(
        n, 3, figsize=(13, 3.4 * n), squeeze=False, gridspec_kw={"width_ratios": [1, 1.6, 1]}
    )
    target, move, collision = g["data/pose"][:], g["data/move"][:], g["data/collision"][:]
    contact = g["data/contact"][:]
    est_episode, est_mask = g["estimate/episode"][:], g["estimate/mask"]
    outcomes, reasons = attrs["outcomes"], attrs["stop_reasons"]
    for k in range(n):
        ax_scene, ax_sensor, ax_tick = axes[k]
        rows = _bounds(ends, k)
        core_index, angle = int(g["meta/core_index"][k]), float(g["meta/angle"][k])
        (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
        ax_scene.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fc=MEAT, ec=MEAT_EDGE))
        if cores is not None and core_index >= 0:
            ax_scene.add_patch(Polygon(cores.contour(core_index), fc=TRUE_CORE, ec="none", alpha=0.9))
        masks = np.nonzero(est_episode == k)[0]
        if len(masks):
            (ix0, ix1), (iy0, iy1) = image.x_range, image.y_range
            centres = (np.arange(image.resolution) + 0.5) / image.resolution
            ax_scene.contour(
                ix0 + centres * (ix1 - ix0),
                iy1 - centres * (iy1 - iy0),
                est_mask[int(masks[-1])].astype(float),
                levels=[0.5],
                colors=ESTIMATE,
                linewidths=1.2,
            )
        pts = np.concatenate([[[*scene.knife_start]], target[rows][:, :2]])
        kinds = move[rows]
        for j in range(len(kinds)):
            ax_scene.plot(
                pts[j : j + 2, 0], pts[j : j + 2, 1], color=RETRACT_PATH if kinds[j] else FORWARD_PATH, lw=1.2
            )
        hits = contact[rows][collision[rows]]
        ax_scene.plot(hits[:, 0], hits[:, 1], "x", color=CONTACT, ms=6)
        ax_scene.set(xlim=(0.38, 0.62), ylim=(0.0, 0.24), aspect="equal", xticks=[], yticks=[])
        outcome = outcomes[int(g["meta/outcome"][k])]
        ax_scene.set_title(f"core {core_index} at {angle:+g}°: {outcome}", fontsize=9)
        s = _bounds(sensor_ends, k)
        t_recv, value = g["sensor/t_recv"][s], g["sensor/value"][s]
        if len(t_recv):
            t = t_recv - t_recv[0]
            armed = g["sensor/armed"][s]
            ax_sensor.fill_between(
                t, 0, 1, where=armed, color="#e8f0e8", transform=ax_sensor.get_xaxis_transform(), lw=0
            )
            ax_sensor.plot(t, value, lw=0.6, color="0.2")
            fired = g["sensor/collision"][s]
            ax_sensor.plot(t[fired], value[fired], "v", color=RETRACT_PATH, ms=6)
        ax_sensor.axhline(sensor_cfg["threshold"], color=RETRACT_PATH, ls="--", lw=0.8)
        ax_sensor.set_ylim(-0.5 * sensor_cfg["threshold"], 4 * sensor_cfg["threshold"])  # a hard core clips
        unit = "N" if sensor_cfg.get("counts_per_newton") else "counts"
        ax_sensor.set(xlabel="s", ylabel=f"tared signal ({unit})")
        ax_sensor.set_title(f"load cell (armed shaded), threshold dashed: {reasons[k]}", fontsize=9)
        period = g["tick/period"][_bounds(tick_ends, k)] * 1e3
        period = period[np.isfinite(period)]
        if len(period):
            ax_tick.hist(period, bins=40, color=FORWARD_PATH)
            p99 = np.percentile(period, 99)
            ax_tick.set_title(f"tick period: p99 {p99:.2f} ms, max {period.max():.1f}", fontsize=9)
        ax_tick.axvline(1e3 / rate, color="0.3", ls="--", lw=0.8)
        ax_tick.set(xlabel="ms", yscale="log")
    fig.suptitle(
        f"{ds.ref} ({attrs['robot']}): {len(ends)} cut(s)" + (f", first {n} shown" if n < len(ends) else "")
    )
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
