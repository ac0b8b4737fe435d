"""The quick estimator against session 12's, trained on the same cores in the same run.

    python benchmarks/estimator_width.py --data-dir data              # needs quick cores there
    python benchmarks/estimator_width.py --data-dir data --seeds 0,1,2

The reference is session 12's quick estimator: the original's widths (16 … at this depth),
Adam 1e-4, constant, 14 epochs. The preset is `presets.estimator(quick)` (half the widths, 3e-3
on a cosine, 20 epochs), once per seed. Everything else is the preset's (extra cores, broad
family, core weight, rolled-out contacts). Each trains through `stages.train_estimator` on one
torch thread into its own scratch store holding a copy of the cores. Prints each one's wall time,
IoU@5 in and out of distribution, the OOD front error, and the ratios preset / reference. The
targets: OOD IoU@5 ≥ 0.75 and front error ≤ 8 mm (#16), in distribution no worse.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

import torch

from ninja_cli import presets
from ninja_cli.config import Preset
from ninja_cli.learning.nets.precision import cpu_info
from ninja_cli.learning.settings import EstimatorSettings
from ninja_cli.store import Store
from stages import train_estimator


def reference(preset: EstimatorSettings) -> EstimatorSettings:
    """Session 12's quick estimator: the preset's data, the original's net and optimizer."""
    train = dataclasses.replace(preset.train, epochs=14, lr=1e-4, lr_schedule="constant")
    return dataclasses.replace(preset, train=train, base_width=16, max_width=256)


def trained(cores_dir: Path, settings: EstimatorSettings, scratch: Path) -> tuple[float, dict]:
    root = scratch / "data"
    shutil.copytree(cores_dir, root / "cores")
    t0 = time.perf_counter()
    summary = train_estimator.run(Store(root), "cores@latest", settings, device=torch.device("cpu"))
    return time.perf_counter() - t0, summary.metrics


def line(name: str, seconds: float, m: dict) -> str:
    return (
        f"{name}: {seconds:.0f} s, eval IoU@5 {m['eval']['iou']['5']:.3f}, OOD IoU@5 "
        f"{m['ood']['iou']['5']:.3f}, OOD front error {m['ood']['front_error_mm']['5']:.2f} mm"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data-dir", default="data", help="a store with quick cores (its newest version)")
    parser.add_argument("--seeds", default="0", help="comma list: the preset's training seeds")
    args = parser.parse_args()
    torch.set_num_threads(1)
    versions = Store(args.data_dir).versions("cores")
    if not versions:
        raise SystemExit(f"{args.data_dir} holds no cores; run `roboninja gen-cores --preset quick` first")
    cores_dir = Path(args.data_dir) / "cores"
    cpu = cpu_info()
    print(f"CPU: {cpu.model} ({cpu.capability}), one torch thread", flush=True)
    preset = presets.estimator(Preset.quick)
    with tempfile.TemporaryDirectory() as tmp:
        ref_s, ref = trained(cores_dir, reference(preset), Path(tmp) / "reference")
        print(line("reference (16 … widths, 1e-4, 14 epochs)", ref_s, ref), flush=True)
        for seed in (int(s) for s in args.seeds.split(",")):
            settings = dataclasses.replace(preset, train=dataclasses.replace(preset.train, seed=seed))
            s, m = trained(cores_dir, settings, Path(tmp) / f"preset-{seed}")
            print(
                f"{line(f'preset, seed {seed}', s, m)}; time ×{s / ref_s:.2f}, OOD IoU@5 "
                f"×{m['ood']['iou']['5'] / ref['ood']['iou']['5']:.2f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
