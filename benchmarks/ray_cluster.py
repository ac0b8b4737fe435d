"""The paper preset's cost per demo, measured on a two-node Ray cluster on this machine.

Starts a head and a worker node (`ninja_cli.compute.ray_loopback`, one CPU each), runs one
paper-preset demo with `--iters N` (default 2) on each node through `run_jobs(executor=ray)`,
and the same demo in this process with the local executor first, as the reference. Each job
times its own iterations: the last one is the clean per-iteration cost (the first compiles),
so a demo's 300 iterations cost setup + 300 × iteration + final rollout. Prints CPU seconds
(the job process's) and wall seconds per part, CPU-hours per demo, and Ray's over local's.

    python benchmarks/ray_cluster.py [--iters 2]

Both nodes share this machine's cores: the numbers show what a demo costs a core, not a
speed-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import time
from typing import Any

import ray

from ninja_cli import presets, trajopt
from ninja_cli.compute.executors import Executor, run_jobs
from ninja_cli.compute.ray_loopback import loopback_cluster
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.geometry.generate import generate_core

PAPER_ITERS = presets.optimize(Preset.paper).traj.iters


class _Marks:
    """Stands in for the progress queue: (wall, CPU) time at the end of each iteration."""

    def __init__(self) -> None:
        self.times: list[tuple[float, float]] = []

    def put(self, _message: Any) -> None:
        self.times.append((time.perf_counter(), time.process_time()))


def timed_job(progress: Any = None, **job: Any) -> dict[str, Any]:
    """trajopt.run_job, with where it ran and when each iteration ended."""
    marks = _Marks()
    start = (time.perf_counter(), time.process_time())
    [result] = trajopt.run_job(**job, progress=marks)
    end = (time.perf_counter(), time.process_time())
    node = ray.get_runtime_context().get_node_id()[:8] if ray.is_initialized() else "local"
    return {"node": node, "pid": os.getpid(), "start": start, "marks": marks.times, "end": end,
            "cut": result.geometric_cut}  # fmt: skip


def cost(timing: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per clock (wall, cpu): the last iteration, setup (to the first iteration's end, less one
    iteration), the final rollout, and a paper demo's hours."""
    parts = {}
    for k, clock in enumerate(("wall", "cpu")):
        marks = [m[k] for m in timing["marks"]]
        iteration = marks[-1] - marks[-2]
        setup = marks[0] - timing["start"][k] - iteration
        final = timing["end"][k] - marks[-1]
        hours = (setup + PAPER_ITERS * iteration + final) / 3600
        parts[clock] = {"iteration": iteration, "setup": setup, "final": final, "hours": hours}
    return parts


def show(name: str, timing: dict[str, Any]) -> dict[str, dict[str, float]]:
    c = cost(timing)
    print(
        f"{name:<24} node {timing['node']:<8} iteration {c['cpu']['iteration']:6.1f} s CPU "
        f"({c['wall']['iteration']:6.1f} s wall), setup {c['cpu']['setup']:5.1f} s, final rollout "
        f"{c['cpu']['final']:5.1f} s CPU → {c['cpu']['hours']:.2f} CPU-hours per {PAPER_ITERS}-iteration "
        f"demo ({c['wall']['hours']:.2f} h wall)",
        flush=True,
    )
    return c


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--iters", type=int, default=2, help="iterations per measured demo (≥ 2)")
    args = parser.parse_args()
    if args.iters < 2:
        parser.error("--iters must be at least 2: the first iteration compiles")
    scene, paper = SceneConfig(), presets.optimize(Preset.paper)
    sim = dataclasses.replace(
        paper.sim, batch=1, max_actions=max(paper.sim.max_actions, paper.traj.n_actions)
    )
    traj = dataclasses.replace(paper.traj, iters=args.iters)
    cores = presets.cores(Preset.paper)

    def job(i: int) -> dict[str, Any]:
        contour = generate_core(cores, scene, "train", "spline3", i).contour
        return {"core_indices": [i], "contours": [contour], "sim_config": sim, "cfg": traj, "scene": scene}

    cpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next(
        (line.split(":", 1)[1].strip() for line in cpu.splitlines() if line.startswith("Model name")), "?"
    )
    print(f"CPU: {model}, {os.cpu_count()} cores; paper preset, dx {sim.dx}, {args.iters} iterations a demo")
    t0 = time.perf_counter()
    [(_, local)] = run_jobs(timed_job, [job(0)])
    reference = show("local executor", local)
    with loopback_cluster(workers=1, cpus=1) as cluster:
        os.environ.update(cluster.env)
        os.environ.pop("RAY_AUTH_TOKEN", None)
        up = time.perf_counter()
        done = list(run_jobs(timed_job, [job(0), job(1)], executor=Executor.ray, ray_address=cluster.address))
        ray_s = time.perf_counter() - up
    timings = [t for _, t in done]
    same = next(t for j, t in done if j["core_indices"] == [0])["cut"] == local["cut"]
    nodes = {t["node"] for t in timings}
    print(f"two-node cluster: {len(timings)} demos on {len(nodes)} nodes in {ray_s:.0f} s wall")
    costs = [show(f"ray, train core {j['core_indices'][0]}", t) for j, t in done]
    mean = {clock: sum(c[clock]["iteration"] for c in costs) / len(costs) for clock in ("cpu", "wall")}
    hours = sum(c["cpu"]["hours"] for c in costs) / len(costs)
    print(
        f"ray / local, per iteration: {mean['cpu'] / reference['cpu']['iteration']:.2f} CPU, "
        f"{mean['wall'] / reference['wall']['iteration']:.2f} wall; paper demo: {hours:.2f} CPU-hours on "
        f"the cluster, {reference['cpu']['hours']:.2f} local; same demo, same result: "
        f"{same}; "
        f"total {time.perf_counter() - t0:.0f} s"
    )


if __name__ == "__main__":
    main()
