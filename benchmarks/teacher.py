"""The quick teacher against session 11's, on the same cores in the same run (issue #15's "the teacher").

    python benchmarks/teacher.py                     # the 24 quick train cores, 2 workers
    python benchmarks/teacher.py --n-train 6 --workers 1

Both run `roboninja optimize-demos --preset quick` as a user would, each in a fresh data folder
holding the same `gen-cores --preset quick` cores: the reference with `--warm-iters 0
--blade-points 5` (the quick teacher until 2026-12-18: 60 simulated iterations from the paper's
initial path, the original's 5 blade samples), then the preset's own. Prints each one's wall time,
mean geometric cut, collisions and energy, and the ratios new / reference; the issue's bar is a
mean cut ≥ 0.92 with no collisions, within the time the reference takes.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ninja_cli.learning.nets.precision import cpu_info

EXE = str(Path(sys.executable).with_name("roboninja"))
REFERENCE = ["--warm-iters", "0", "--blade-points", "5"]


def demos(data: Path, n_train: int | None, workers: int, extra: list[str]) -> tuple[float, dict]:
    gen = [EXE, "gen-cores", "--preset", "quick", "--data-dir", str(data), "--json"]
    if n_train is not None:
        gen += ["--n-train", str(n_train)]
    subprocess.run(gen, check=True, capture_output=True)
    cmd = [EXE, "optimize-demos", "--preset", "quick", "--workers", str(workers), "--data-dir", str(data)]
    t0 = time.perf_counter()
    out = subprocess.run([*cmd, *extra, "--json"], check=True, capture_output=True, text=True)
    return time.perf_counter() - t0, json.loads(out.stdout)


def line(name: str, seconds: float, s: dict) -> str:
    return (
        f"{name}: {s['demos']} demos in {seconds:.0f} s, mean cut {s['mean_cut_geometric']:.3f} "
        f"(physical {s['mean_cut_physical']:.3f}), collisions {s['total_collisions']}, "
        f"energy {s['mean_energy_total']:.1f} total / {s['mean_energy_max']:.2f} max per step"
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--n-train", type=int, default=None, help="train cores (default: the preset's 24)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    cpu = cpu_info()
    print(f"CPU: {cpu.model} ({cpu.capability}), {args.workers} worker(s)", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        ref_s, ref = demos(Path(tmp) / "reference", args.n_train, args.workers, REFERENCE)
        print(line("reference (warm 0, 5 blade points)", ref_s, ref), flush=True)
        new_s, new = demos(Path(tmp) / "preset", args.n_train, args.workers, [])
        print(line("quick preset", new_s, new), flush=True)
    cut, collisions = new["mean_cut_geometric"], new["total_collisions"]
    print(
        f"time ×{new_s / ref_s:.2f} the reference's; cut {cut:.3f} against {ref['mean_cut_geometric']:.3f} "
        f"(bar ≥ 0.92 with no collisions: {'met' if cut >= 0.92 and collisions == 0 else 'NOT met'}); "
        f"energy ×{new['mean_energy_total'] / ref['mean_energy_total']:.2f}"
    )


if __name__ == "__main__":
    main()
