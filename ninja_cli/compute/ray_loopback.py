"""A real multi-node Ray cluster on this one machine, on loopback, for the tests and
`benchmarks/ray_cluster.py`: `--executor ray` across nodes, and a node's death, without a
second machine.

Each node is its own `ray start --block` process group (raylet, object store, agents). Worker
nodes join the head by address, as from another machine. No extra flags are needed on one
machine (Ray 2.61): a joining node takes random ports and puts its sockets, with distinct
names, in the head's session folder under the head's --temp-dir. The nodes register with this
machine's address, not 127.0.0.1 (Ray resolves a loopback --node-ip-address to it), and are
reached at 127.0.0.1:<port> all the same. Ray enables token
authentication by default and `ray start` refuses to run without a token, so the cluster has
its own, in its temp folder, and every node and client reads it from there (`env`): nothing
comes from ~/.ray.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

RAY = str(Path(sys.executable).with_name("ray"))
# An idle node leaves on SIGINT in ~0.4-1.4 s; one that a test's driver or crashed tasks kept
# busy did not leave in 30 s either (the suite's teardowns waited 30 s a node), so after this
# grace the node is killed, as it was after 30 s before.
STOP_GRACE_S = 10.0

_COUNT_NODES = """
import json, sys, time, ray
sys.stdout = sys.stderr  # where Ray's driver prints the cluster's errors (a node marked dead)
ray.init(address=sys.argv[1], log_to_driver=False)
deadline = time.monotonic() + float(sys.argv[3])
while True:
    nodes = [{"node_id": n["NodeID"], "alive": n["Alive"]} for n in ray.nodes()]
    if sum(n["alive"] for n in nodes) == int(sys.argv[2]) or time.monotonic() > deadline:
        break
    time.sleep(0.5)
print(json.dumps(nodes), file=sys.__stdout__)
"""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _signal_group(pgid: int, sig: signal.Signals) -> None:
    """Signal a process group that may already be gone."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pgid, sig)


def _processes() -> list[tuple[int, int, int, str]]:
    """(pid, parent pid, process group, title) of every process (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            title = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue  # it ended meanwhile
        fields = stat[stat.rindex(")") + 2 :].split()
        found.append((int(entry.name), int(fields[1]), int(fields[2]), title.strip()))
    return found


class LoopbackCluster:
    """A head node and any number of worker nodes, `cpus` CPUs each; `stop()` ends them all."""

    def __init__(self, cpus: int = 1) -> None:
        self.cpus = cpus
        self.temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # Ray's socket paths must stay short
        token = self.temp / "auth_token"
        token.write_text(secrets.token_hex(32))
        self.env = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token)}
        self.port = free_port()
        self.head: subprocess.Popen | None = None
        self.workers: list[subprocess.Popen] = []

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _start(self, name: str, *args: str) -> subprocess.Popen:
        # a RAY_AUTH_TOKEN of the caller's would win over the cluster's token file
        env = {k: v for k, v in os.environ.items() if k != "RAY_AUTH_TOKEN"} | self.env
        with (self.temp / f"{name}.log").open("wb") as out:
            return subprocess.Popen(
                [RAY, "start", "--block", f"--num-cpus={self.cpus}", "--disable-usage-stats", *args],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=env,
                start_new_session=True,
            )

    def log(self, proc: subprocess.Popen) -> str:
        name = "head" if proc is self.head else f"worker{self.workers.index(proc)}"
        return (self.temp / f"{name}.log").read_text(errors="replace")[-2000:]

    def start_head(self, timeout: float = 60) -> None:
        self.head = self._start(
            "head",
            "--head",
            f"--port={self.port}",
            "--include-dashboard=false",
            f"--temp-dir={self.temp}",
        )
        deadline = time.monotonic() + timeout
        while True:  # the head's GCS accepts connections once the cluster is up
            with socket.socket() as sock:
                if sock.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            if self.head.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the Ray head node did not start:\n{self.log(self.head)}")
            time.sleep(0.5)

    def add_worker(self) -> subprocess.Popen:
        """Start a worker node that joins the head (see `wait_for_nodes`)."""
        proc = self._start(f"worker{len(self.workers)}", f"--address={self.address}")
        self.workers.append(proc)
        return proc

    def nodes(self, alive: int = 0, timeout: float = 60) -> list[dict]:
        """Every node the head knows, {"node_id", "alive"}, once `alive` of them are alive (0:
        at once; else within `timeout`), asked by a separate client process so that this one
        stays clear of Ray. Ray marks a killed node dead when it misses its health checks,
        seconds after the kill."""
        out = subprocess.run(
            [sys.executable, "-c", _COUNT_NODES, self.address, str(alive), str(timeout if alive else 0)],
            env=os.environ | self.env,
            capture_output=True,
            text=True,
            timeout=timeout + 60,
            check=True,
        )
        return json.loads(out.stdout)

    def wait_for_nodes(self, alive: int, timeout: float = 60) -> list[dict]:
        """The nodes, once exactly `alive` are alive."""
        nodes = self.nodes(alive, timeout)
        if sum(n["alive"] for n in nodes) != alive:
            logs = "\n".join(self.log(p) for p in self.workers if p.poll() is not None)
            raise RuntimeError(f"not {alive} alive Ray nodes after {timeout:.0f} s: {nodes}\n{logs}")
        return nodes

    def task_processes(self, node: subprocess.Popen) -> list[tuple[int, str]]:
        """(pid, title) of the worker processes a node's raylet started. Ray puts each in a
        session of its own, outside the node's process group, and titles it `ray::<task>` while
        it runs one (`ray::IDLE` between tasks)."""
        procs = _processes()
        raylets = {pid for pid, _, pgid, title in procs if pgid == node.pid and "raylet/raylet" in title}
        return [
            (pid, title)
            for pid, ppid, pgid, title in procs
            if ppid in raylets and pgid != node.pid and title.startswith("ray::")
        ]

    def kill(self, node: subprocess.Popen) -> None:
        """SIGKILL a node as a crash would: its process group and its worker processes."""
        tasks = self.task_processes(node)
        _signal_group(node.pid, signal.SIGKILL)
        for pid, _ in tasks:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        node.wait()

    def stop(self) -> None:
        """Stop every node (worker nodes first) and remove the temp folder."""
        nodes = [*self.workers, *([self.head] if self.head else [])]
        tasks = [pid for node in nodes if node.poll() is None for pid, _ in self.task_processes(node)]
        for node in nodes:
            _signal_group(node.pid, signal.SIGINT)  # `ray start --block` stops its processes on SIGINT
            with contextlib.suppress(subprocess.TimeoutExpired):
                node.wait(STOP_GRACE_S)
            _signal_group(node.pid, signal.SIGKILL)  # whatever of the node outlived it
            node.wait()
        for pid, _, _, title in _processes():  # still there, still a Ray worker: not a reused pid
            if pid in tasks and title.startswith("ray::"):
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
        shutil.rmtree(self.temp, ignore_errors=True)


@contextlib.contextmanager
def loopback_cluster(workers: int = 1, cpus: int = 1) -> Iterator[LoopbackCluster]:
    """A head and `workers` worker nodes, all alive, stopped on exit."""
    cluster = LoopbackCluster(cpus)
    try:
        cluster.start_head()
        for _ in range(workers):
            cluster.add_worker()
        if workers:
            cluster.wait_for_nodes(1 + workers)
        yield cluster
    finally:
        cluster.stop()
