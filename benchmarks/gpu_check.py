"""The simulator's GPU checks in one short run, prepared for the device tool.

The simulator issue's CUDA path and its GPU numbers could not be measured on the 2-core CPU
machine. This script does both in one call (a few minutes on an H100):

1. CUDA agrees with the CPU: one quick-grid batch (a straight cut through a core-free block,
   the paper's initial path past a core), energies and final particle positions, and an
   energy gradient. f32 sums run in another order on a GPU, so agreement is to a tolerance.
2. The issue's numbers on CUDA (each task in its own process, as `roboninja sim bench`):
   throughput vs Taichi's mpm99 on the same device, backward/forward, batch of 8 vs 1.

The device machine has Python 3.12 with numpy, scipy, torch and rich but no Taichi, and
nothing can be downloaded there. Carry wheels (≈ 59 MB, under the 64 MiB limit; the
simulator does not import zarr, so its wheels can stay behind):

    echo /.whl/ >> .git/info/exclude
    python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 \\
        --implementation cp --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \\
        --platform manylinux_2_17_x86_64 -d .whl taichi==1.7.4 dill==0.4.1 shapely==2.2.0
    # device run, carry [".whl"]:
    python3 -m pip install -q --no-index --no-deps --target /tmp/site .whl/*.whl && \\
        PYTHONPATH=/tmp/site:. TI_SKIP_VERSION_CHECK=ON python3 benchmarks/gpu_check.py --out $OUT/gpu.json

`--arch cpu` runs the same script on a CPU (both sides then agree exactly), to check it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from ninja_cli import kinematics, presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.geometry.polygon import validate_core
from ninja_cli.geometry.shapes import make_shape
from ninja_cli.sim import bench
from ninja_cli.sim.simulator import CuttingSim
from ninja_cli.sim.trajectories import initial_design, straight

TOLERANCE = {"energy_total": 0.02, "positions_rms": 2e-3, "gradient": 0.05}  # relative; rms in scene units


def _poses(scene: SceneConfig, n_actions: int) -> np.ndarray:
    start, actions = straight(scene)
    down = np.asarray(kinematics.poses_from_actions(start, np.zeros((n_actions, 2))))
    start, actions = initial_design(scene, n_actions=n_actions)
    return np.stack([down, np.asarray(kinematics.poses_from_actions(start, actions))])


def _simulate(arch: str, contour: np.ndarray, scene: SceneConfig) -> dict[str, np.ndarray]:
    cfg = dataclasses.replace(presets.simulator(Preset.quick), arch=arch, batch=2, max_actions=40)
    sim = CuttingSim(cfg)
    sim.load([None, contour])
    out = sim.rollout(_poses(scene, 40))
    grad_sim = CuttingSim(cfg, requires_grad=True)
    grad_sim.load([None, contour])
    _, grad = grad_sim.energy_and_grad(_poses(scene, 6), np.ones((2, 6)))
    return {"energy": out.energy, "positions": np.concatenate(out.positions), "gradient": grad}


def agreement(arch: str) -> dict[str, float | bool]:
    scene = SceneConfig()
    contour = validate_core(make_shape("spline3", np.random.default_rng(0), 500).contour, scene)
    cpu = _simulate("cpu", contour, scene)
    other = _simulate(arch, contour, scene)
    energy = abs(other["energy"].sum() - cpu["energy"].sum()) / cpu["energy"].sum()
    rms = float(np.sqrt(np.mean((other["positions"] - cpu["positions"]) ** 2)))
    grad = float(np.linalg.norm(other["gradient"] - cpu["gradient"]) / np.linalg.norm(cpu["gradient"]))
    return {
        "energy_total_rel_diff": float(energy),
        "positions_rms_diff": rms,
        "gradient_rel_diff": grad,
        "agrees": energy < TOLERANCE["energy_total"]
        and rms < TOLERANCE["positions_rms"]
        and grad < TOLERANCE["gradient"],
    }


def numbers(arch: str) -> dict[str, float]:
    mpm99 = bench.run_task("mpm99", arch=arch)
    ours = bench.run_task("ours_forward", arch=arch, n_actions=8)
    grad10 = bench.run_task("gradient", arch=arch, preset="quick", n_actions=10)
    one = bench.run_task("ours_forward", arch=arch, preset="quick", n_actions=6, batch=1)
    eight = bench.run_task("ours_forward", arch=arch, preset="quick", n_actions=6, batch=8)
    g1 = bench.run_task("gradient", arch=arch, preset="quick", n_actions=6, batch=1)
    g8 = bench.run_task("gradient", arch=arch, preset="quick", n_actions=6, batch=8)
    return {
        "ratio_vs_mpm99": ours["particle_updates_per_s"] / mpm99["particle_updates_per_s"],
        "ours_particle_updates_per_s": ours["particle_updates_per_s"],
        "mpm99_particle_updates_per_s": mpm99["particle_updates_per_s"],
        "backward_over_forward": grad10["backward_over_forward"],
        "batch8_over_batch1_forward": eight["seconds_per_action"] / one["seconds_per_action"],
        "batch8_over_batch1_gradient": g8["gradient_step_s"] / g1["gradient_step_s"],
        "quick_forward_s_per_action": one["seconds_per_action"],
        "quick_gradient_s_per_action": g1["gradient_step_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--arch", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--out", type=Path, help="also write the results here as JSON")
    args = parser.parse_args()
    t0 = time.perf_counter()
    results: dict = {"arch": args.arch, "agreement": agreement(args.arch)}
    print(json.dumps(results["agreement"]), flush=True)
    results["numbers"] = numbers(args.arch)
    results["seconds"] = time.perf_counter() - t0
    print(json.dumps(results, indent=2))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    sys.exit(0 if results["agreement"]["agrees"] else 1)


if __name__ == "__main__":
    main()
