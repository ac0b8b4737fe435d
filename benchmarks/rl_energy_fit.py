"""Refit the RL baseline's energy stand-in (`ninja_cli.learning.rl.energy`) to a demos version's MPM energies.

    python benchmarks/rl_energy_fit.py [--data-dir D] [--demos demos@latest]

Prints the least-squares coefficients of e = s·(c0 + c1·m² + c2·Δθ_k²) and, for comparison,
of the form without the submerged fraction s, each with its R², over every demo move that
starts above the board (the moves an RL episode executes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.learning.rl.energy import EnergyModel, features, move_terms
from ninja_cli.store import Store
from ninja_cli.store.refs import Ref


def moves(demos: DemoSet, board: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start poses, end poses, energies) of every demo move starting above the board."""
    starts, ends, energy = [], [], []
    for i in range(len(demos)):
        poses = demos.poses(i)
        keep = poses[:-1, 1] > board
        starts.append(poses[:-1][keep])
        ends.append(poses[1:][keep])
        energy.append(demos.energy(i)[keep])
    return np.concatenate(starts), np.concatenate(ends), np.concatenate(energy)


def fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
    c, *_ = np.linalg.lstsq(x, y, rcond=None)
    r2 = 1.0 - float(((y - x @ c) ** 2).sum() / ((y - y.mean()) ** 2).sum())
    return c, r2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, default=Path("data"))
    parser.add_argument("--demos", default="demos@latest")
    args = parser.parse_args()
    store = Store(args.data_dir)
    demos_ds = store.open(args.demos, expect_kind="demos")
    cores_parent = next(p for p in demos_ds.attrs["parents"] if p["kind"] == "cores")
    scene = CoreSet(store.open(Ref("cores", version=cores_parent["version"]))).scene
    start, end, energy = moves(DemoSet(demos_ds), scene.meat_lower[1])
    x = features(start, end, scene)
    c, r2 = fit(x, energy)
    print(f"{demos_ds.ref}: {len(energy)} moves from {len(DemoSet(demos_ds))} demos")
    print(f"per-move energy mean {energy.mean():.3f}, max {energy.max():.3f}")
    print(f"e = s·(c0 + c1·m² + c2·Δθ²): c = {np.round(c, 3).tolist()}, R² = {r2:.3f}")
    _, m, rotation = move_terms(start, end, scene)
    c_bare, r2_bare = fit(np.stack([np.ones_like(m), m**2, rotation**2], 1), energy)
    print(f"e = c0 + c1·m² + c2·Δθ² (no s): c = {np.round(c_bare, 3).tolist()}, R² = {r2_bare:.3f}")
    shipped = x @ np.array([EnergyModel().c0, EnergyModel().c1, EnergyModel().c2])
    r2_shipped = 1.0 - float(((energy - shipped) ** 2).sum() / ((energy - energy.mean()) ** 2).sum())
    print(f"shipped EnergyModel(): R² = {r2_shipped:.3f}")


if __name__ == "__main__":
    main()
