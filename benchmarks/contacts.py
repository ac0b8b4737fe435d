"""Does the closed loop listen? Per method and split of an evaluation: how many contacts are core
in the estimate made right after them (`episode_metrics.contact_registration`).

    python benchmarks/contacts.py --data-dir data                  # evaluation@latest
    python benchmarks/contacts.py --data-dir data --ref evaluation@v3

The reference in the same run is the estimate made *before* each contact: how often the contact's
pixel was core already (a contact the estimate expected adds nothing).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ninja_cli.evaluation.episode_metrics import contact_registration
from ninja_cli.report.episode_plots import Evaluation
from ninja_cli.store import Store


def expected_before(episode, image) -> tuple[int, int]:
    """(core already, contacts) with the estimate in force when each contact happened."""
    from ninja_cli.geometry.raster import world_to_pixel

    hits = np.flatnonzero(episode.collision)
    if not len(hits) or not len(episode.masks):
        return 0, 0
    before = np.searchsorted(episode.mask_moves, hits, side="left") - 1  # last estimate made earlier
    rows, cols = world_to_pixel(episode.contact[hits], image).T
    r = image.resolution
    ok = (rows >= 0) & (rows < r) & (cols >= 0) & (cols < r) & (before >= 0)
    core = episode.masks[before.clip(0), rows.clip(0, r - 1), cols.clip(0, r - 1)]
    return int((ok & core).sum()), int(ok.sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--ref", default="evaluation@latest")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    ev = Evaluation(Store(args.data_dir).open(args.ref, expect_kind="evaluation"))
    rows: dict[str, dict[str, list[int]]] = {}
    for e in range(len(ev)):
        episode = ev.episode(e)
        cell = rows.setdefault(episode.method, {}).setdefault(episode.split, [0, 0, 0, 0])
        after, before = contact_registration(episode, ev.image), expected_before(episode, ev.image)
        cell[0] += after[0]
        cell[1] += after[1]
        cell[2] += before[0]
        cell[3] += before[1]
    print(f"{ev.dataset.ref} ({ev.env} env): contacts core in the next estimate (and in the one before)")
    for method, by_split in rows.items():
        for split, (reg, n, core_before, m) in by_split.items():
            share = f"{reg / n:.2f}" if n else "—"
            prior = f"{core_before / m:.2f}" if m else "—"
            print(f"  {method:13s} {split:5s} {reg:4d} of {n:4d} = {share} (before the contact: {prior})")
    if args.json:
        print(json.dumps({"ref": ev.dataset.ref, "rows": rows}))


if __name__ == "__main__":
    main()
