"""A stage killed with SIGKILL takes its worker processes with it (`ninja_cli.compute.workers`)."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest

from ninja_cli import presets
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.store import Store
from stages import gen_cores

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="walks /proc")

CLK_TCK = os.sysconf("SC_CLK_TCK")
BUSY_CPU_S = 2.0  # a worker with this much CPU time has started and is computing


class Proc(NamedTuple):
    pid: int
    ppid: int
    session: int
    zombie: bool
    cpu_s: float
    cmdline: str


def _processes() -> list[Proc]:
    procs = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:  # it ended while we looked
            continue
        fields = stat[stat.rindex(")") + 2 :].split()  # the name in parentheses may hold spaces
        cpu = (int(fields[11]) + int(fields[12])) / CLK_TCK
        procs.append(Proc(int(entry.name), int(fields[1]), int(fields[3]), fields[0] == "Z", cpu, cmdline))
    return procs


def _descendants(root: int, procs: list[Proc]) -> list[Proc]:
    found, frontier = [], {root}
    while frontier:
        children = [p for p in procs if p.ppid in frontier]
        found += children
        frontier = {p.pid for p in children}
    return found


def _living_in_session(session: int) -> list[Proc]:
    """Reparented workers keep the session, so this finds them after their parent is gone."""
    return [p for p in _processes() if p.session == session and not p.zombie]


def _kill_once_workers_compute(cmd: list[str], busy_workers: int, tmp_path: Path) -> None:
    """Start `cmd` in its own session, SIGKILL only its main process once `busy_workers`
    spawned workers compute, and require the whole session to be gone within seconds."""
    log = tmp_path / "stderr.txt"
    env = {**os.environ, "TMPDIR": str(tmp_path)}  # a killed stage leaves multiprocessing's pymp-* dir
    with log.open("wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env, start_new_session=True)
    try:
        deadline = time.monotonic() + 40
        while True:
            workers = [p for p in _descendants(proc.pid, _processes()) if "spawn_main" in p.cmdline]
            if sum(p.cpu_s >= BUSY_CPU_S for p in workers) >= busy_workers:
                break
            assert proc.poll() is None, f"it ended before its workers got busy: {log.read_text()[-2000:]}"
            assert time.monotonic() < deadline, f"no {busy_workers} busy workers: {workers}"
            time.sleep(0.2)
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 10
        while (left := _living_in_session(proc.pid)) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not left, f"outlived their parent: {left}"
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        for p in _living_in_session(proc.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
        proc.wait()


def _roboninja(*args: str) -> list[str]:
    return [str(Path(sys.executable).with_name("roboninja")), *args]


def test_optimize_demos_workers_die_with_it(tmp_path: Path) -> None:
    store = Store(tmp_path / "data")
    cores = dataclasses.replace(presets.cores(Preset.tiny), n_train=2, n_eval=0, n_ood=0)
    gen_cores.run(store, cores, SceneConfig())
    cmd = _roboninja("optimize-demos", "--preset", "tiny", "--workers", "2", "--batch", "1", "--iters", "50")
    _kill_once_workers_compute([*cmd, "--data-dir", str(store.root), "--json"], 2, tmp_path)


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="gen-cores rasterizes in this process on one CPU")
def test_gen_cores_workers_die_with_it(tmp_path: Path) -> None:
    """128 cores at 256² take `_rasterize_all`'s pool path, two chunks of 4 a worker on 16 CPUs."""
    cmd = _roboninja("gen-cores", "--preset", "quick", "--resolution", "256", "--n-train", "128")
    cmd += ["--n-eval", "0", "--n-ood", "0", "--data-dir", str(tmp_path / "data"), "--json"]
    _kill_once_workers_compute(cmd, 2, tmp_path)
