"""Cost and quality of `roboninja optimize-demos --preset quick`, run as a user runs it.

Two runs in fresh data folders: one train core alone (the reference, and the issue's
"one quick demo ≤ 60 s"), then the whole quick training set with `--workers N` (≤ 10 min for
2 workers). Prints wall times, the set's time over the single demo's (ideal: demos/workers),
and the quality bar (mean cut-mass ratio ≥ 0.85, no collisions).

    python benchmarks/optimize_demos.py [--workers 2] [--skip-set]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXE = str(Path(sys.executable).with_name("roboninja"))


def timed_run(data: Path, n_train: int | None, workers: int) -> tuple[float, dict]:
    gen = [EXE, "gen-cores", "--preset", "quick", "--data-dir", str(data), "--json"]
    if n_train is not None:
        gen += ["--n-train", str(n_train), "--n-eval", "0", "--n-ood", "0"]
    subprocess.run(gen, check=True, capture_output=True)
    cmd = [EXE, "optimize-demos", "--preset", "quick", "--workers", str(workers), "--data-dir", str(data)]
    t0 = time.perf_counter()
    out = subprocess.run([*cmd, "--json"], check=True, capture_output=True, text=True)
    return time.perf_counter() - t0, json.loads(out.stdout)


def report(name: str, seconds: float, summary: dict, target_s: float) -> None:
    print(
        f"{name}: {summary['demos']} demos in {seconds:.1f} s (target ≤ {target_s:.0f} s: "
        f"{'met' if seconds <= target_s else 'NOT met'}); mean cut {summary['mean_cut_geometric']:.3f} "
        f"(initial {summary['mean_initial_cut_geometric']:.3f}, physical {summary['mean_cut_physical']:.3f}), "
        f"collisions {summary['total_collisions']}, energy {summary['mean_energy_total']:.1f} total / "
        f"{summary['mean_energy_max']:.2f} max per step",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip-set", action="store_true", help="only the single-demo run")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        one_s, one = timed_run(Path(tmp) / "one", 1, 1)
        report("one quick demo, 1 worker", one_s, one, 60)
        if args.skip_set:
            return
        set_s, full = timed_run(Path(tmp) / "set", None, args.workers)
        report(f"quick training set, {args.workers} workers", set_s, full, 600)
    ideal = full["demos"] / args.workers
    print(
        f"set time / one demo's: {set_s / one_s:.1f} ({ideal:.1f} for {full['demos']} demos on "
        f"{args.workers} workers without start-up costs); quality bar (mean cut ≥ 0.85, 0 collisions): "
        f"{'met' if full['mean_cut_geometric'] >= 0.85 and full['total_collisions'] == 0 else 'NOT met'}"
    )


if __name__ == "__main__":
    main()
