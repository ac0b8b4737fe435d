"""Why the simulator serializes its loops on a CPU: Taichi's parallel CPU loops vs serial ones.

An MPM-like scatter (each particle adds to its 3×3 grid nodes with `+=`) and gather (each
particle reads them) over 1 151 (a tiny scene), 5 000 (quick) and 40 000 particles, each
kernel launched 1 000 times. In a parallel loop `+=` compiles to compare-and-swap atomics and
every launch pays the thread pool's dispatch; `ti.loop_config(serialize=True)` gives plain
adds. Prints microseconds per launch and serial/parallel ratios.

    python benchmarks/taichi_cpu_loops.py
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ninja_cli.sim.runtime import import_taichi


def measure(ti: Any, n: int) -> dict[str, float]:
    side = 27 if n < 3000 else 60
    x = ti.Vector.field(2, ti.f32, n)
    v = ti.Vector.field(2, ti.f32, n)
    grid_m = ti.field(ti.f32, (side, side))
    grid_mv = ti.Vector.field(2, ti.f32, (side, side))
    x.from_numpy((np.random.default_rng(0).random((n, 2)) * (side - 7) + 2).astype(np.float32))

    @ti.func
    def weights(p):
        base = ti.cast(x[p] - 0.5, ti.i32)
        fx = x[p] - base
        return base, fx, [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]

    @ti.func
    def scatter(p):
        base, fx, w = weights(p)
        for i, j in ti.static(ti.ndrange(3, 3)):
            wt = w[i][0] * w[j][1]
            grid_mv[base + ti.Vector([i, j])] += wt * fx
            grid_m[base + ti.Vector([i, j])] += wt

    @ti.func
    def gather(p):
        base, _, w = weights(p)
        acc = ti.Vector([0.0, 0.0])
        for i, j in ti.static(ti.ndrange(3, 3)):
            acc += w[i][0] * w[j][1] * grid_mv[base + ti.Vector([i, j])]
        v[p] = acc

    def launcher(body: Any, serial: bool) -> Any:
        @ti.kernel
        def run():
            ti.loop_config(serialize=serial)
            for p in range(n):
                body(p)

        return run

    kernels = {
        f"{name}_{mode}": launcher(body, mode == "serial")
        for name, body in (("scatter", scatter), ("gather", gather))
        for mode in ("parallel", "serial")
    }
    times = {}
    for name, kernel in kernels.items():
        kernel()
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(1000):
            kernel()
        ti.sync()
        times[name] = (time.perf_counter() - t0) * 1e3  # µs per launch
    return times


def main() -> None:
    ti = import_taichi()
    ti.init(arch=ti.cpu, offline_cache=False, log_level=ti.WARN)
    print(
        f"{'particles':>9}  {'scatter par':>11}  {'serial':>7}  {'ratio':>6}  {'gather par':>10}  {'serial':>7}  {'ratio':>6}"
    )
    for n in (1151, 5000, 40000):
        t = measure(ti, n)
        print(
            f"{n:>9}  {t['scatter_parallel']:>9.0f}µs  {t['scatter_serial']:>5.0f}µs  "
            f"{t['scatter_serial'] / t['scatter_parallel']:>6.2f}  {t['gather_parallel']:>8.0f}µs  "
            f"{t['gather_serial']:>5.0f}µs  {t['gather_serial'] / t['gather_parallel']:>6.2f}"
        )


if __name__ == "__main__":
    main()
