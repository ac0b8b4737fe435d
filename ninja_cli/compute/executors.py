"""Fan-out of independent jobs: in this process, in spawned worker processes, or on Ray.

Workers only compute and return results; the driver persists each finished job at once, so
there is one writer whatever runs the jobs, and a Ray cluster needs no shared filesystem.
Taichi is initialised inside each worker (spawned, never forked, so no runtime is inherited),
and local workers die with the driver (`ninja_cli.compute.workers`).
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
from collections.abc import Callable, Iterator
from enum import Enum
from pathlib import Path
from typing import Any

from ninja_cli.compute.workers import spawn_manager, spawn_pool
from ninja_cli.errors import NinjaError


class Executor(str, Enum):
    local = "local"
    ray = "ray"


class _Direct:
    """Stands in for a queue when the job runs in this process."""

    def __init__(self, on_progress: Callable[[Any], None]) -> None:
        self.put = on_progress


def run_jobs(
    fn: Callable[..., Any],
    jobs: list[dict[str, Any]],
    *,
    executor: Executor = Executor.local,
    workers: int = 1,
    ray_address: str | None = None,
    on_progress: Callable[[Any], None] | None = None,
) -> Iterator[tuple[dict[str, Any], Any]]:
    """Yield (job, fn(**job, progress=…)) as jobs finish, in completion order.

    `fn` may call `progress.put(message)`; messages reach `on_progress` while jobs run (local
    executors; Ray reports only finished jobs).
    """
    if not jobs:
        return
    if executor is Executor.ray:
        yield from _run_ray(fn, jobs, workers, ray_address)
        return
    report = on_progress or (lambda _message: None)
    if workers <= 1 or len(jobs) == 1:
        for job in jobs:
            yield job, fn(**job, progress=_Direct(report))
        return
    with spawn_manager() as manager, spawn_pool(min(workers, len(jobs))) as pool:
        queue = manager.Queue()
        pending = [(job, pool.apply_async(fn, kwds={**job, "progress": queue})) for job in jobs]
        while pending:
            while not queue.empty():
                report(queue.get())
            ready = [item for item in pending if item[1].ready()]
            # by identity: jobs compare as dicts of arrays, which have no truth value
            done = {id(item) for item in ready}
            pending = [item for item in pending if id(item) not in done]
            for job, handle in ready:
                yield job, handle.get()
            if pending:
                pending[0][1].wait(0.2)
        # let the workers exit on their own: a terminated worker that had imported numcodecs
        # (a job that commits to the store) leaves a semaphore the resource tracker warns of
        pool.close()
        pool.join()


def _use_token_auth_if_available() -> None:
    """Send the cluster's token when this machine has one (RAY_AUTH_TOKEN, the file
    RAY_AUTH_TOKEN_PATH names, or ~/.ray/auth_token). Ray 2.61 sends it by default; releases
    whose default mode is "disabled" only with RAY_AUTH_MODE=token, and otherwise fail with a
    bare "Failed to connect". A mode the user set is kept: a cluster started with
    RAY_AUTH_MODE=disabled rejects clients that send a token."""
    if "RAY_AUTH_MODE" in os.environ:
        return
    token_file = Path(os.environ.get("RAY_AUTH_TOKEN_PATH", Path.home() / ".ray" / "auth_token"))
    if "RAY_AUTH_TOKEN" in os.environ or token_file.is_file():
        os.environ["RAY_AUTH_MODE"] = "token"


def _reload_auth_token() -> None:
    """Ray 2.61 loads its auth token once a process and keeps it, so a process that already
    ran a Ray session (a local instance, another cluster) would send that session's token
    and be refused ("InvalidAuthToken"). Dropping the cache makes this session read the
    token the environment names now. Releases without the cache have nothing to drop."""
    try:
        from ray._raylet import AuthenticationTokenLoader
    except ImportError:
        return
    AuthenticationTokenLoader.instance().reset_cache()


def _check_reachable(address: str) -> None:
    """Fail in seconds, not after Ray's minutes of reconnecting, when nothing listens there."""
    if address == "auto":
        return  # Ray finds the local cluster from its own files, and says so quickly if none
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit():
        raise NinjaError(f"--ray-address must be 'auto' or host:port, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as e:
        raise NinjaError(f"cannot reach a Ray cluster at {address}: {e.strerror or e}") from None


# a job is a pure function of its inputs and only the driver persists results, so a job whose
# worker or node died is safe to run again, on whichever node is left
RAY_TASK_RETRIES = 3


def _get(ray: Any, ref: Any) -> Any:
    """A job's result. A job that raised raises the same (a NinjaError stays one line); one Ray
    lost, with its worker or node, more often than it retries, is one line saying a rerun
    resumes (both stages save each job as it finishes), not a page of Ray's traceback."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError:
        raise
    except ray.exceptions.RayError as e:
        cause = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise NinjaError(
            f"a Ray task was lost ({type(e).__name__}: {cause}) after up to {RAY_TASK_RETRIES} retries; "
            "the finished jobs are saved: rerun the same command to do the rest"
        ) from None


def _run_ray(
    fn: Callable[..., Any], jobs: list[dict[str, Any]], workers: int, address: str | None
) -> Iterator:
    """Ray's driver prints the cluster's error messages (a task retried after its node died)
    on stdout, whatever log_to_driver says, and stdout is where --json output goes: while
    Ray runs, stdout is stderr."""
    with contextlib.redirect_stdout(sys.stderr):
        yield from _ray_session(fn, jobs, workers, address)


def _ray_session(
    fn: Callable[..., Any], jobs: list[dict[str, Any]], workers: int, address: str | None
) -> Iterator:
    try:
        import ray
    except ImportError as e:
        raise NinjaError("--executor ray needs Ray: pip install 'roboninja[ray]'") from e
    started_here = not ray.is_initialized()
    if started_here:
        _reload_auth_token()
        try:
            if address:
                _check_reachable(address)
                _use_token_auth_if_available()
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise NinjaError(
                f"cannot reach a Ray cluster at {address or 'a new local instance'}: {e}"
            ) from None
    try:
        remote = ray.remote(num_cpus=1, max_retries=RAY_TASK_RETRIES)(fn)
        refs = {remote.remote(**job, progress=None): job for job in jobs}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                job = refs.pop(ref)
                yield job, _get(ray, ref)
    finally:
        if started_here:
            ray.shutdown()
