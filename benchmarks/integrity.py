"""What checking stored bytes against their committed hashes costs when a stage reads them.

    python benchmarks/integrity.py --data-dir data

Per model version: reading its weight arrays as before (the reference) against `read_weights`,
which hashes what it read. Per version of every kind: `Store.open(..., verify=True)` against a
plain open. Best of `--repeat` runs each, milliseconds; the ratio is checked / unchecked.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

from ninja_cli.datasets.models import MODEL_KINDS, read_weights
from ninja_cli.learning.nets.precision import cpu_info
from ninja_cli.store import Store
from ninja_cli.store.refs import Ref


def best_ms(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default="data")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    store = Store(args.data_dir)
    info = cpu_info()
    cpu = f"{info.model}, {info.capability}"
    rows = []
    for kind in store.kinds():
        for version in store.versions(kind):
            ref = Ref(kind, version=version)
            ds = store.open(ref)
            row = {
                "ref": ds.ref,
                "mb": round(sum(p.stat().st_size for p in ds.path.rglob("*") if p.is_file()) / 1e6, 2),
                "open_ms": best_ms(lambda ref=ref: store.open(ref), args.repeat),
                "open_verified_ms": best_ms(lambda ref=ref: store.open(ref, verify=True), args.repeat),
            }
            if kind in MODEL_KINDS:
                names = ds.attrs["tensors"]
                row["weights_ms"] = best_ms(
                    lambda ds=ds, names=names: [ds.group[f"weights/{n}"][...] for n in names], args.repeat
                )
                row["weights_checked_ms"] = best_ms(lambda ds=ds: read_weights(ds), args.repeat)
            rows.append(row)
    if args.json:
        print(json.dumps({"cpu": cpu, "rows": rows}, indent=2))
        return
    print(f"cpu: {cpu}")
    print(
        f"{'version':<18}{'MB':>7}{'open':>9}{'verified':>10}{'ratio':>7}{'weights':>9}{'checked':>9}{'ratio':>7}"
    )
    for r in rows:
        line = f"{r['ref']:<18}{r['mb']:>7.2f}{r['open_ms']:>9.1f}{r['open_verified_ms']:>10.1f}"
        line += f"{r['open_verified_ms'] / r['open_ms']:>7.1f}"
        if "weights_ms" in r:
            line += f"{r['weights_ms']:>9.1f}{r['weights_checked_ms']:>9.1f}"
            line += f"{r['weights_checked_ms'] / r['weights_ms']:>7.2f}"
        print(line)


if __name__ == "__main__":
    main()
