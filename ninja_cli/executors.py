"""Fan-out of independent jobs: in this process, in spawned worker processes, or on Ray.

Workers only compute and return results; the driver persists each finished job at once, so
there is one writer whatever runs the jobs, and a Ray cluster needs no shared filesystem.
Taichi is initialised inside each worker (spawned, never forked, so no runtime is inherited).
"""

from __future__ import annotations

import multiprocessing as mp
import os
from collections.abc import Callable, Iterator
from enum import Enum
from typing import Any

from ninja_cli.errors import NinjaError


class Executor(str, Enum):
    local = "local"
    ray = "ray"


def _threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def run_jobs(
    fn: Callable[..., Any],
    jobs: list[dict[str, Any]],
    *,
    executor: Executor = Executor.local,
    workers: int = 1,
    ray_address: str | None = None,
) -> Iterator[tuple[dict[str, Any], Any]]:
    """Yield (job, fn(**job, threads=…)) as jobs finish, in completion order."""
    if not jobs:
        return
    if executor is Executor.ray:
        yield from _run_ray(fn, jobs, workers, ray_address)
        return
    threads = _threads_per_worker(workers)
    if workers <= 1 or len(jobs) == 1:
        for job in jobs:
            yield job, fn(**job, threads=threads)
        return
    ctx = mp.get_context("spawn")
    with ctx.Pool(processes=min(workers, len(jobs))) as pool:
        pending = [(job, pool.apply_async(fn, kwds={**job, "threads": threads})) for job in jobs]
        while pending:
            for item in list(pending):
                job, handle = item
                if handle.ready():
                    pending.remove(item)
                    yield job, handle.get()
            if pending:
                pending[0][1].wait(0.2)


def _run_ray(
    fn: Callable[..., Any], jobs: list[dict[str, Any]], workers: int, address: str | None
) -> Iterator:
    try:
        import ray
    except ImportError as e:
        raise NinjaError("--executor ray needs Ray: pip install 'roboninja[ray]'") from e
    started_here = not ray.is_initialized()
    if started_here:
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise NinjaError(
                f"cannot reach a Ray cluster at {address or 'a new local instance'}: {e}"
            ) from None
    try:
        remote = ray.remote(num_cpus=1)(fn)
        threads = 1 if address else _threads_per_worker(workers)
        refs = {remote.remote(**job, threads=threads): job for job in jobs}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                job = refs.pop(ref)
                yield job, ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()
