"""optimize-demos and evaluate on a real two-node Ray cluster on this machine (`ray_loopback`):
the jobs run on both nodes, the results equal the local executor's bit for bit, a worker node
SIGKILLed mid-run costs nothing, and a task lost more often than Ray retries it is one line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from ninja_cli import presets, trajopt
from ninja_cli.cli import app
from ninja_cli.compute.executors import Executor, run_jobs
from ninja_cli.compute.ray_loopback import LoopbackCluster, loopback_cluster
from ninja_cli.config import Preset, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.evaluation import jobs as evaluation_jobs
from ninja_cli.store import Store
from ninja_cli.store.runs import RUNS_DIR
from stages import evaluate, gen_cores, optimize_demos

pytest.importorskip("ray")

DEMOS = ("optimize-demos", "--preset", "tiny", "--iters", "2", "--batch", "1")  # 4 train cores: 4 jobs
EVALUATE = ("evaluate", "--env", "geometric", "--preset", "tiny", "--methods", "greedy", "--batch", "1")


@pytest.fixture(scope="module")
def cluster() -> Iterator[LoopbackCluster]:
    """A head and a worker node, one CPU each; this process and the CLIs it starts use the
    cluster's token."""
    with pytest.MonkeyPatch.context() as mp, loopback_cluster(workers=1, cpus=1) as c:
        for name, value in c.env.items():
            mp.setenv(name, value)
        mp.delenv("RAY_AUTH_TOKEN", raising=False)  # it would win over the file
        yield c


@pytest.fixture()
def two_nodes(cluster: LoopbackCluster) -> LoopbackCluster:
    """The cluster with two alive nodes: a worker node killed by an earlier test is replaced."""
    if all(worker.poll() is not None for worker in cluster.workers):
        cluster.add_worker()
    cluster.wait_for_nodes(2)
    return cluster


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Store:
    """Tiny cores (4 train, 2 eval, 5 OOD) and a one-epoch estimator; tests work on copies."""
    store = Store(tmp_path_factory.mktemp("ray_base") / "data")
    gen_cores.run(store, presets.cores(Preset.tiny), SceneConfig())
    _cli_json(
        "train-estimator", "--preset", "tiny", "--epochs", "1", "--extra-cores", "0",
        "--contacts", "contour", "--data-dir", store.root,
    )  # fmt: skip
    return store


@pytest.fixture(scope="module")
def local_demos(base: Store, tmp_path_factory: pytest.TempPathFactory) -> str:
    """The content hash of the local executor's demos."""
    store = _copy(base, tmp_path_factory.mktemp("ray_local"))
    return store.open(_cli_json(*DEMOS, "--data-dir", store.root)["ref"]).content_hash


def _cli_json(*args: Any) -> dict:
    result = CliRunner().invoke(app, [str(a) for a in (*args, "--json")])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def _copy(store: Store, where: Path) -> Store:
    shutil.copytree(store.root, where / "data", ignore=shutil.ignore_patterns(RUNS_DIR))
    return Store(where / "data")


def _on_node(fn: Callable[..., Any], log: Path) -> Callable[..., Any]:
    """`fn`, appending to `log` the id of the Ray node each call runs on. A closure, so Ray
    pickles it by value: the nodes need not import this test module. The results are fn's own."""

    def job(**kwargs: Any) -> Any:
        import ray

        with log.open("a") as f:
            f.write(ray.get_runtime_context().get_node_id() + "\n")
        return fn(**kwargs)

    return job


def _alive(cluster: LoopbackCluster) -> set[str]:
    return {n["node_id"] for n in cluster.nodes() if n["alive"]}


def _cache_a_stale_token(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Make Ray hold another cluster's token, as a process that met one first does (Ray 2.61
    loads the token once a process; another test file on this worker may have)."""
    from ray._raylet import AuthenticationTokenLoader

    stale = tmp_path / "stale_token"
    stale.write_text("0" * 64)
    with monkeypatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN_PATH", str(stale))
        AuthenticationTokenLoader.instance().reset_cache()
        assert AuthenticationTokenLoader.instance().get_raw_token() == "0" * 64


def test_optimize_demos_runs_on_both_nodes_bit_for_bit(
    two_nodes: LoopbackCluster, base: Store, local_demos: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Also when the process holds a stale token from an earlier Ray session."""
    _cache_a_stale_token(tmp_path, monkeypatch)
    store = _copy(base, tmp_path)
    log = tmp_path / "nodes.txt"
    monkeypatch.setattr(optimize_demos, "run_job", _on_node(trajopt.run_job, log))
    out = _cli_json(*DEMOS, "--executor", "ray", "--ray-address", two_nodes.address, "--data-dir", store.root)
    assert out["demos"] == 4 and out["resumed"] == 0
    assert store.open(out["ref"]).content_hash == local_demos
    ran_on = log.read_text().split()
    assert len(ran_on) == 4 and set(ran_on) == _alive(two_nodes)  # each job once, both nodes used


def test_a_worker_node_killed_mid_run_loses_nothing(
    two_nodes: LoopbackCluster, base: Store, local_demos: str, tmp_path: Path
) -> None:
    """SIGKILL the worker node (raylet, object store, its task's process) while it runs a job:
    Ray runs the lost job again on the head and the run commits the same demos, in one go."""
    store = _copy(base, tmp_path)
    worker = two_nodes.workers[-1]
    stderr = tmp_path / "stderr.txt"
    cmd = [str(Path(sys.executable).with_name("roboninja")), *DEMOS, "--executor", "ray"]
    cmd += ["--ray-address", two_nodes.address, "--data-dir", str(store.root), "--json"]
    with stderr.open("w") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, env=os.environ)
    deadline = time.monotonic() + 120
    while not any(title.startswith("ray::run_job") for _, title in two_nodes.task_processes(worker)):
        assert proc.poll() is None and time.monotonic() < deadline, stderr.read_text()[-2000:]
        time.sleep(0.1)
    two_nodes.kill(worker)
    out, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr.read_text()[-2000:]
    summary = json.loads(out)
    assert summary["demos"] == 4 and summary["resumed"] == 0  # finished without a rerun
    assert store.open(summary["ref"]).content_hash == local_demos
    assert not list((store.root / RUNS_DIR).glob("*"))
    nodes = two_nodes.nodes(alive=1)  # Ray, too, finds the worker node dead, within seconds
    assert [n["alive"] for n in nodes].count(False) == 1 and len(nodes) == 2


def test_evaluate_runs_on_both_nodes_with_the_local_table(
    two_nodes: LoopbackCluster, base: Store, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    local_store, ray_store = _copy(base, tmp_path / "local"), _copy(base, tmp_path / "ray")
    local = _cli_json(*EVALUATE, "--data-dir", local_store.root)
    log = tmp_path / "nodes.txt"
    monkeypatch.setattr(evaluate, "run_job", _on_node(evaluation_jobs.run_job, log))
    out = _cli_json(
        *EVALUATE, "--executor", "ray", "--ray-address", two_nodes.address, "--data-dir", ray_store.root
    )
    assert out["episodes"] == local["episodes"] == 7 and not out["reused"]
    assert out["table"] == local["table"]
    assert ray_store.open(out["ref"]).content_hash == local_store.open(local["ref"]).content_hash
    ran_on = log.read_text().split()
    assert len(ran_on) == 7 and set(ran_on) == _alive(two_nodes)


def test_a_task_lost_more_often_than_ray_retries_is_one_line(two_nodes: LoopbackCluster) -> None:
    """A job whose worker process dies every time: Ray retries it, then the driver says so in one
    NinjaError (the CLI's one-line error), not Ray's traceback."""

    def dies(progress: Any = None) -> None:
        os._exit(1)

    with pytest.raises(NinjaError, match=r"Ray task was lost \(WorkerCrashedError.*3 retries.*rerun") as e:
        list(run_jobs(dies, [{}], executor=Executor.ray, ray_address=two_nodes.address))
    assert "\n" not in str(e.value)
