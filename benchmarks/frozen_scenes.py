"""What a finished scene costs its batch in the MPM closed loop: `CuttingSim.step(poses, active)`.

    python benchmarks/frozen_scenes.py                 # the quick grid, a batch of 4
    python benchmarks/frozen_scenes.py --batch 2 --moves 20

A batch of `--batch` quick-grid scenes (eval cores) is stepped down into the block, every
scene moving, then with the first 1, 2, … of them frozen (a finished episode: its grid is
skipped and its particles copied). Prints ms per substep for each count, best of `--repeats`,
and each as a ratio to the all-moving batch of the same run; before frozen scenes a finished
one cost as much as a moving one (ratio 1 for every count).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from ninja_cli import kinematics, presets
from ninja_cli.config import CoresConfig, Preset, SceneConfig
from ninja_cli.geometry.generate import generate_core
from ninja_cli.geometry.shapes import IN_DISTRIBUTION
from ninja_cli.learning.nets.precision import cpu_info
from ninja_cli.sim.simulator import CuttingSim


def substep_ms(sim: CuttingSim, active: np.ndarray, moves: int, repeats: int) -> float:
    """Best ms per substep of `moves` moves down from the start pose."""
    n_sub = sim.config.substeps_per_action
    start = np.tile(kinematics.start_pose(sim.config.scene), (sim.n_scenes, 1))
    down = np.array([0.0, -0.5 * sim.config.scene.step_length, 0.0])
    best = float("inf")
    for _ in range(repeats):
        sim.reset_state(start)
        t0 = time.perf_counter()
        for k in range(moves):
            sim.step(start + (k + 1) * down, active)
        best = min(best, (time.perf_counter() - t0) / (moves * n_sub))
    return 1000 * best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4, help="scenes per job (the quick MPM eval's)")
    parser.add_argument("--moves", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    scene = SceneConfig()
    config = dataclasses.replace(presets.simulator(Preset.quick), batch=args.batch, scene=scene)
    contours = [
        generate_core(CoresConfig(), scene, "eval", IN_DISTRIBUTION, i).contour for i in range(args.batch)
    ]
    sim = CuttingSim(config)
    sim.load(contours)
    cpu = cpu_info()
    print(f"CPU: {cpu.model} ({cpu.capability})")
    print(
        f"quick grid, {sim.n} particles in {args.batch} scenes, {config.substeps_per_action} substeps a move"
    )
    substep_ms(sim, np.ones(args.batch, bool), 2, 1)  # compiles the kernels
    reference = None
    for frozen in range(args.batch):
        active = np.arange(args.batch) >= frozen
        ms = substep_ms(sim, active, args.moves, args.repeats)
        reference = reference or ms
        print(
            f"  {frozen} of {args.batch} frozen: {ms:6.3f} ms a substep (×{ms / reference:.2f} the all-moving batch's)"
        )


if __name__ == "__main__":
    main()
