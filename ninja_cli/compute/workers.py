"""Worker processes that die with the stage that started them.

A stage killed with SIGKILL runs no cleanup, so its workers would be reparented to init and
keep computing, or wait for work forever. Every process a stage starts for a pool therefore
runs `die_with_parent` first: on Linux the kernel sends it SIGKILL when its parent dies
(prctl PR_SET_PDEATHSIG); elsewhere, or where prctl is refused, a thread polls the parent
pid once a second. Once the workers are gone, multiprocessing's resource tracker sees its
pipe close and exits too.

New stages get this by building their pools here: `spawn_pool` (multiprocessing.Pool),
`spawn_process_pool` (concurrent.futures) and `spawn_manager` (a Manager's server process).
All use the spawn start method, so no Taichi runtime is inherited and each worker's parent
is the stage itself. The kernel signals a worker when the *thread* that started it ends, so
start a pool from a thread that outlives it (the main thread, as every stage does).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from multiprocessing.managers import SyncManager
from multiprocessing.pool import Pool

_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>
_POLL_S = 1.0


def die_with_parent(parent_pid: int) -> None:
    """Pool initializer: end this process as soon as `parent_pid`, its parent, is gone.

    The parent may already have died while this process was starting; the kernel would then
    never signal it, so the parent pid is compared once the signal is armed."""
    if not _kill_me_with_parent():
        threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    if os.getppid() != parent_pid:
        os._exit(1)


def _kill_me_with_parent() -> bool:
    """Ask Linux for SIGKILL when the parent dies; False where that is not available."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return False
    return libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0


def _watch_parent(parent_pid: int) -> None:
    """A reparented process gets a new parent pid, so a changed one means the parent died."""
    while os.getppid() == parent_pid:
        time.sleep(_POLL_S)
    os._exit(1)


def spawn_pool(processes: int) -> Pool:
    """A spawn `multiprocessing.Pool` whose workers die with this process."""
    return get_context("spawn").Pool(processes, initializer=die_with_parent, initargs=(os.getpid(),))


def spawn_process_pool(max_workers: int) -> ProcessPoolExecutor:
    """A spawn `ProcessPoolExecutor` whose workers die with this process."""
    return ProcessPoolExecutor(
        max_workers,
        mp_context=get_context("spawn"),
        initializer=die_with_parent,
        initargs=(os.getpid(),),
    )


def spawn_manager() -> SyncManager:
    """A started `SyncManager` (for queues workers can be handed) whose server dies with us."""
    manager = SyncManager(ctx=get_context("spawn"))
    manager.start(die_with_parent, (os.getpid(),))
    return manager
