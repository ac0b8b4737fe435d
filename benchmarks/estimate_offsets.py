"""Where the closed loop's estimates put the core's front: behind it (under-cover) or ahead.

    python benchmarks/estimate_offsets.py --data-dir data evaluation@v10 evaluation@v12
    python benchmarks/estimate_offsets.py --data-dir data evaluation@v12 --method greedy --json

Reads the estimates an evaluation stored (every estimate a method planned with) and compares
each with its core's true mask, row by row (`estimation.front_offsets`), grouped by how many
contacts the episode had made before it. Under-cover (the estimated front behind the true one)
is what makes a planner that follows the estimate collide; over-cover only costs yield. The
first evaluation is the reference: the others' under-cover is printed as a ratio to it.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ninja_cli.learning.estimation import front_offsets
from ninja_cli.report.episode_plots import Evaluation
from ninja_cli.report.plots import parent_cores
from ninja_cli.store import Store

MOST_CONTACTS = 3  # episodes' estimates after 3 or more contacts are pooled


def offsets(ev: Evaluation, cores, method: str, split: str) -> dict[int, np.ndarray]:
    """{contacts before the estimate: (n, 2) mean signed offset and mean under-cover, mm}."""
    mm = 1000.0 * ev.scene.meters_per_unit
    found: dict[int, list[tuple[float, float]]] = {}
    for e in range(len(ev)):
        if ev.method(e) != method or ev.split(e) != split:
            continue
        episode = ev.episode(e)
        true = cores.core_mask(episode.core_index)[None]
        for mask, move in zip(episode.masks, episode.mask_moves, strict=True):
            d = front_offsets(mask[None], true, ev.image, ev.scene)[0] * mm
            contacts = min(int(np.sum(episode.collision[:move])), MOST_CONTACTS)
            found.setdefault(contacts, []).append((float(d.mean()), float(np.clip(d, 0, None).mean())))
    return {k: np.asarray(v) for k, v in sorted(found.items())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("evaluations", nargs="+", help="evaluation refs; the first is the reference")
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--method", default="greedy")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    store = Store(args.data_dir)
    results: dict[str, dict] = {}
    for ref in args.evaluations:
        ds = store.open(ref, expect_kind="evaluation")
        ev, cores = Evaluation(ds), parent_cores(ds)
        estimator = next(p for p in ds.attrs["parents"] if p["kind"] == "estimator")
        results[ref] = {"estimator": f"estimator@v{estimator['version']}", "splits": {}}
        for split in ev.splits:
            outcomes = [
                ev.outcome(e) for e in range(len(ev)) if ev.method(e) == args.method and ev.split(e) == split
            ]
            if not outcomes:
                continue
            rows = {
                str(k): {
                    "estimates": len(a),
                    "signed_mm": float(a[:, 0].mean()),
                    "under_cover_mm": float(a[:, 1].mean()),
                }
                for k, a in offsets(ev, cores, args.method, split).items()
            }
            results[ref]["splits"][split] = {
                "completion": outcomes.count("complete") / len(outcomes),
                "by_contacts": rows,
            }
    reference = results[args.evaluations[0]]
    for ref, result in results.items():
        print(f"{ref} ({result['estimator']}), {args.method}:")
        for split, row in result["splits"].items():
            print(f"  {split}: completion {row['completion']:.2f}")
            for k, r in row["by_contacts"].items():
                base = reference["splits"].get(split, {}).get("by_contacts", {}).get(k)
                ratio = (
                    f", ×{r['under_cover_mm'] / base['under_cover_mm']:.2f} the reference's" if base else ""
                )
                label = f"{k}+" if int(k) == MOST_CONTACTS else k
                print(
                    f"    after {label} contacts: {r['estimates']:4d} estimates, front offset {r['signed_mm']:+.2f} mm,"
                    f" under-cover {r['under_cover_mm']:.2f} mm{ratio}"
                )
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
