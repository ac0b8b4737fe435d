"""Convergence of the simulator presets: per-step energy and cut mass against finer settings.

Two cuts in one batch: a straight cut through a core-free block (to the board) and the
paper's initial path past train core 0 of the default cores. Each setting (dx, stiffness
scale s) runs both; the reference, measured in the same run, is the finest unscaled one. The
simulator issue's check is each preset against the next finer grid at the same s.

    python benchmarks/convergence.py            # the whole table (~5 minutes on 2 cores)
    python benchmarks/convergence.py --only quick,finer
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from ninja_cli import kinematics, objectives
from ninja_cli.config import CoresConfig, SceneConfig
from ninja_cli.geometry.generate import generate_core
from ninja_cli.geometry.shapes import IN_DISTRIBUTION
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.simulator import ENERGY_UNIT, CuttingSim
from ninja_cli.sim.trajectories import initial_design, straight

# name → (dx, stiffness scale); "quick", "tiny" and "paper" are the presets' settings
SETTINGS = {
    "tiny": (0.01, 1 / 16),
    "tiny_s8": (0.01, 1 / 8),
    "dx150": (1 / 150, 1 / 8),
    "quick_s16": (0.005, 1 / 16),
    "quick": (0.005, 1 / 8),
    "quick_s4": (0.005, 1 / 4),
    "quick_s1": (0.005, 1.0),
    "finer": (0.0025, 1 / 8),
    "paper": (0.0025, 1 / 4),
    "reference": (0.0025, 1.0),
}
# the check the issue asks for: a preset against the next finer grid at the same s (paper,
# already on the finest grid here, against the unscaled reference)
PAIRS = {"tiny": "quick_s16", "quick": "finer", "paper": "reference"}


def run_setting(dx: float, s: float, scene: SceneConfig, contour: np.ndarray) -> dict:
    _, straight_actions = straight(scene)
    start, init_actions = initial_design(scene)
    n = len(init_actions)
    straight_start = kinematics.start_pose(scene)
    straight_poses = np.asarray(kinematics.poses_from_actions(straight_start, straight_actions))
    init_poses = np.asarray(kinematics.poses_from_actions(start, init_actions))
    # both paths padded to the same horizon: the straight one rests on the board
    padded = np.concatenate([straight_poses, np.repeat(straight_poses[-1:], n + 1 - len(straight_poses), 0)])
    cfg = SimConfig(dx=dx, stiffness_scale=s, batch=2, max_actions=n)
    sim = CuttingSim(cfg)
    sim.load([None, contour])
    t0 = time.perf_counter()
    out = sim.rollout(np.stack([padded, init_poses]))
    seconds = time.perf_counter() - t0
    raw = out.energy / ENERGY_UNIT  # work / stiffness scale, before the unit
    return {
        "dx": dx,
        "stiffness_scale": s,
        "substeps_per_action": cfg.substeps_per_action,
        "particles": sim.n,
        "straight_mean_raw": float(raw[0, : len(straight_actions)].mean()),
        "init_mean_raw": float(raw[1].mean()),
        "physical_cut": objectives.physical_cut_ratio(
            out.initial_positions[1], out.positions[1], init_poses, contour, scene
        ),
        "seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--only", help="comma-separated setting names (default: all)")
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    args = parser.parse_args()
    names = args.only.split(",") if args.only else list(SETTINGS)
    unknown = sorted(set(names) - set(SETTINGS))
    if unknown:
        parser.error(f"unknown settings {unknown}; choose from {sorted(SETTINGS)}")
    scene = SceneConfig()
    contour = generate_core(CoresConfig(), scene, "train", IN_DISTRIBUTION, 0).contour
    results = {}
    for name in names:
        results[name] = run_setting(*SETTINGS[name], scene, contour)
        r = results[name]
        print(
            f"{name:>10}  dx {r['dx']:.4f}  s {r['stiffness_scale']:.4g}  substeps {r['substeps_per_action']:3d}  "
            f"particles {r['particles']:6d}  straight {r['straight_mean_raw']:.4f}  init {r['init_mean_raw']:.4f}  "
            f"cut {r['physical_cut']:.3f}  ({r['seconds']:.1f} s)",
            flush=True,
        )
    keys = ("straight_mean_raw", "init_mean_raw", "physical_cut")
    ref = results.get("reference")
    if ref:
        print("\nrelative to the reference (dx 0.0025, s = 1):")
        for name, r in results.items():
            print(f"{name:>10}  " + "  ".join(f"{k} {r[k] / ref[k] - 1:+.1%}" for k in keys))
    print("\neach preset against the next finer grid at its s (paper: vs s = 1), target |change| < 10%:")
    for coarse, fine in PAIRS.items():
        if coarse in results and fine in results:
            a, b = results[coarse], results[fine]
            print(f"{coarse:>10} vs {fine:<9} " + "  ".join(f"{k} {a[k] / b[k] - 1:+.1%}" for k in keys))
    if args.json:
        print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
