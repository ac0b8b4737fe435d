"""Estimators measured on both kinds of collision points: touchable contour points and the
contacts of rolled-out cuts (where the closed loop's knives meet the cores).

    python benchmarks/estimator_contacts.py --data-dir data estimator@v1 estimator@v2

IoU@k and front error / under-cover at k = 5 on the eval and OOD cores of each estimator's own
cores version; the first estimator is the reference the others are compared with.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from ninja_cli.datasets.coreset import CoreSet
from ninja_cli.datasets.models import image_of, load_network
from ninja_cli.learning.estimation import Estimator
from ninja_cli.learning.nets.precision import cpu_info
from ninja_cli.store import Store
from stages.train_estimator import measure


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("estimators", nargs="+")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    store = Store(args.data_dir)
    results = {}
    for ref in args.estimators:
        t0 = time.perf_counter()
        ds = store.open(ref, expect_kind="estimator")
        cores_parent = next(p for p in ds.attrs["parents"] if p["kind"] == "cores")
        cores = CoreSet(store.open(f"cores@v{cores_parent['version']}"))
        prior = torch.as_tensor(ds.group["prior/p_core"][...])
        metrics = measure(Estimator(load_network(ds), image_of(ds.attrs), precision="fp32"), cores, prior)
        results[ref] = {"metrics": metrics, "seconds": time.perf_counter() - t0}
    if args.json:
        print(json.dumps(results, indent=1))
        return
    print(f"CPU: {cpu_info().describe()}")
    first = next(iter(results.values()))["metrics"]
    for ref, result in results.items():
        for source, m in (("contour", result["metrics"]), ("rollout", result["metrics"]["rollout"])):
            for split in ("eval", "ood"):
                row = m[split]
                ref_row = (first if source == "contour" else first["rollout"])[split]
                print(
                    f"{ref} {source:7s} {split:4s} IoU@0/3/5/9 "
                    + " / ".join(f"{row['iou'][k]:.3f}" for k in ("0", "3", "5", "9"))
                    + f"  front@5 {row['front_error_mm']['5']:.2f} mm, under-cover@5"
                    f" {row['under_cover_mm']['5']:.2f} mm  (IoU@5 − first's:"
                    f" {row['iou']['5'] - ref_row['iou']['5']:+.3f})"
                )


if __name__ == "__main__":
    main()
