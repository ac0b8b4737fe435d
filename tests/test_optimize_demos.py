"""optimize-demos: the optimizer, executors, kill-and-resume, divergence, bad inputs."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from ninja_cli import kinematics, objectives, presets, trajopt
from ninja_cli.compute.executors import Executor
from ninja_cli.compute.ray_loopback import loopback_cluster
from ninja_cli.config import CoresConfig, Preset, SceneConfig
from ninja_cli.datasets.demos import DemoSet
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.generate import generate_core
from ninja_cli.sim.simulator import CuttingSim
from ninja_cli.store import Store
from ninja_cli.store.runs import RUNS_DIR
from stages import gen_cores, optimize_demos
from tests.test_cli import one_line_error

SCENE = SceneConfig()
TRAJ, SIM = presets.optimize(Preset.tiny).traj, presets.optimize(Preset.tiny).sim


@pytest.fixture()
def two_core_store(tmp_path: Path) -> Store:
    store = Store(tmp_path / "data")
    gen_cores.run(store, dataclasses.replace(presets.cores(Preset.tiny), n_train=2, n_eval=0, n_ood=0), SCENE)
    return store


def test_optimizer_lowers_the_loss_and_beats_the_initial_path() -> None:
    contour = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour
    sim = CuttingSim(dataclasses.replace(SIM, batch=1), requires_grad=True)
    cfg = dataclasses.replace(TRAJ, iters=6)
    [result] = trajopt.optimize_batch(sim, [contour], [0], cfg, SCENE)
    total = result.history[:, 0]
    assert total[-1] < 0.9 * total[0]
    assert result.geometric_cut > result.initial_geometric_cut + 0.05
    assert result.collisions == 0 and not result.failed
    assert np.allclose(np.linalg.norm(np.diff(result.poses[:, :2], axis=0), axis=1), SCENE.step_length)
    assert cfg.start_x_bounds[0] <= result.start[0] <= cfg.start_x_bounds[1]


def test_the_warm_start_moves_the_path_to_the_core_without_the_simulator() -> None:
    """The quick preset's warm start: kinematic terms and the energy proxy only, clear of the
    core (whole blade, 11 points), most of the cut gained before the first simulated iteration."""
    contour = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour
    cfg = dataclasses.replace(presets.optimize(Preset.quick).traj, warm_iters=120)
    u0, ux0 = trajopt.initial_parameters(cfg, SCENE)
    u, ux = u0[None].copy(), np.array([ux0])
    trajopt.warm_start(u, ux, [contour], cfg, SCENE, np.array([cfg.lr]))

    def poses(u: np.ndarray, ux: np.ndarray) -> np.ndarray:
        start, actions = trajopt.decode(torch.tensor(u[0]), torch.tensor(ux[0]), cfg, SCENE)
        return kinematics.poses_from_actions(start, actions).numpy()

    before, after = poses(u0[None], np.array([ux0])), poses(u, ux)
    cut_before = objectives.geometric_cut_ratio(before, contour, SCENE)
    cut_after = objectives.geometric_cut_ratio(after, contour, SCENE)
    assert cut_after > cut_before + 0.2
    assert trajopt.count_collisions(after, contour, SCENE) == 0
    misaligned = np.abs(np.diff(u[0, :, 1])).sum()  # the travel's turning, radians / 1.57
    assert misaligned < 3.0


def test_a_demo_does_not_depend_on_its_batch() -> None:
    contours = [generate_core(CoresConfig(), SCENE, "train", "spline3", i).contour for i in range(2)]
    cfg = dataclasses.replace(TRAJ, iters=2)
    sim = CuttingSim(dataclasses.replace(SIM, batch=2), requires_grad=True)
    together = trajopt.optimize_batch(sim, contours, [0, 1], cfg, SCENE)
    alone = trajopt.optimize_batch(sim, contours[1:], [1], cfg, SCENE)
    assert np.array_equal(together[1].actions, alone[0].actions)
    assert np.array_equal(together[1].history, alone[0].history)


def test_final_paths_are_measured_on_the_evaluation_grid() -> None:
    """quick optimizes on the tiny grid but reports energy and physical cut from a finer one."""
    contour = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour
    fine = dataclasses.replace(SIM, dx=0.008, batch=1)
    cfg = dataclasses.replace(TRAJ, iters=1)
    [result] = trajopt.run_job([0], [contour], SIM, cfg, SCENE, eval_config=fine)
    check = CuttingSim(fine)
    check.load([contour])
    assert np.array_equal(result.energy, check.rollout(result.poses[None]).energy[0].astype(np.float64))
    [coarse] = trajopt.run_job([0], [contour], SIM, cfg, SCENE)
    assert np.array_equal(coarse.poses, result.poses) and not np.array_equal(coarse.energy, result.energy)


def test_divergence_is_retried_at_half_the_learning_rate(monkeypatch: pytest.MonkeyPatch) -> None:
    """A loss that is NaN once is retried and converges; one that stays NaN is reported."""
    contours = [generate_core(CoresConfig(), SCENE, "train", "spline3", i).contour for i in range(2)]
    real = trajopt.objectives.cut_loss
    calls = {"n": 0}

    def flaky(poses: torch.Tensor, scene: SceneConfig) -> torch.Tensor:
        calls["n"] += 1
        value = real(poses, scene)
        return value * float("nan") if calls["n"] == 1 else value  # only the very first evaluation

    monkeypatch.setattr(trajopt.objectives, "cut_loss", flaky)
    cfg = dataclasses.replace(TRAJ, iters=2, warm_iters=0)  # the warm start skips non-finite steps
    [result] = trajopt.run_job([0], contours[:1], SIM, cfg, SCENE)
    assert not result.failed and result.lr == pytest.approx(cfg.lr / 2)

    monkeypatch.setattr(
        trajopt.objectives, "cut_loss", lambda poses, scene: real(poses, scene) * float("nan")
    )
    [result] = trajopt.run_job([0], contours[:1], SIM, cfg, SCENE, max_retries=1)
    assert "non-finite" in result.failed and "retry at lr" in result.failed


def test_failed_demos_block_the_commit_unless_allowed(
    two_core_store: Store, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = trajopt.optimize_batch

    def one_fails(*args, **kwargs):
        results = real(*args, **kwargs)
        for r in results:
            if r.core_index == 1:
                r.failed = "loss exploded at iteration 0"
        return results

    monkeypatch.setattr(trajopt, "optimize_batch", one_fails)
    traj = dataclasses.replace(TRAJ, iters=1)
    settings = optimize_demos.RunSettings(batch=2)
    with pytest.raises(NinjaError, match=r"1 demo\(s\) failed .*core 1.*--max-failures 1"):
        optimize_demos.run(two_core_store, "cores@latest", traj, SIM, settings, [])
    assert two_core_store.versions("demos") == []
    [summary] = optimize_demos.run(
        two_core_store, "cores@latest", traj, SIM, dataclasses.replace(settings, max_failures=1), []
    )
    assert summary.demos == 1 and summary.failures[0]["core_index"] == 1
    assert summary.resumed == 2  # both demos were already done by the first call
    demos = DemoSet(two_core_store.open(summary.ref))
    assert demos.dataset.attrs["failures"][0]["reason"].startswith("loss exploded")


def _demos_arrays(store: Store, ref: str) -> dict[str, np.ndarray]:
    g = store.open(ref).group
    return {k: g[k][...] for k in ("data/action", "data/pose", "meta/cut_geometric", "history/loss")}


@pytest.fixture()
def ray_cluster(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    """A real Ray head node on loopback, as `ray start` makes one, stopped afterwards; this
    process's client reads the cluster's own token (`ray_loopback`), whatever ~/.ray holds."""
    with loopback_cluster(workers=0, cpus=2) as cluster:
        for name, value in cluster.env.items():
            monkeypatch.setenv(name, value)
        monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)  # it would win over the file
        yield cluster.address


def test_executors_agree(two_core_store: Store, ray_cluster: str) -> None:
    """In-process, two spawned workers, a Ray instance started for the run and a running Ray
    cluster reached by address give the same demos, bit for bit: on a CPU every kernel loop
    is serial, so sums never change order."""
    traj = dataclasses.replace(TRAJ, iters=2)
    refs = {}
    for name, settings in {
        "inline": optimize_demos.RunSettings(batch=1, workers=1),
        "spawn": optimize_demos.RunSettings(batch=1, workers=2),
        "ray": optimize_demos.RunSettings(executor=Executor.ray, batch=1, workers=2),
        "ray-cluster": optimize_demos.RunSettings(executor=Executor.ray, batch=1, ray_address=ray_cluster),
    }.items():
        [summary] = optimize_demos.run(two_core_store, "cores@latest", traj, SIM, settings, [])
        refs[name] = summary.ref
    base = _demos_arrays(two_core_store, refs["inline"])
    for name in ("spawn", "ray", "ray-cluster"):
        other = _demos_arrays(two_core_store, refs[name])
        for key in base:
            assert np.array_equal(base[key], other[key]), (name, key, np.abs(base[key] - other[key]).max())
    runs = [DemoSet(two_core_store.open(refs[name])).dataset.attrs for name in ("ray-cluster", "inline")]
    assert runs[0]["params"]["run"]["ray_address"] == ray_cluster


def _cli(data: Path, *extra: str) -> list[str]:
    exe = Path(sys.executable).with_name("roboninja")
    return [
        str(exe),
        "optimize-demos",
        "--preset",
        "tiny",
        "--iters",
        "2",
        "--batch",
        "1",
        "--data-dir",
        str(data),
        "--json",
        *extra,
    ]


def test_kill_and_resume_matches_an_uninterrupted_run(tmp_path: Path) -> None:
    """SIGKILL after the first demo is saved; the rerun finishes the rest and the committed
    dataset equals an uninterrupted run's."""
    stores = {}
    for name in ("killed", "clean"):
        stores[name] = Store(tmp_path / name)
        gen_cores.run(
            stores[name], dataclasses.replace(presets.cores(Preset.tiny), n_train=3, n_eval=0, n_ood=0), SCENE
        )
    proc = subprocess.Popen(_cli(stores["killed"].root), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    runs = stores["killed"].root / RUNS_DIR
    deadline = time.time() + 300
    while time.time() < deadline and not list(runs.glob("*/demo_*.npz")):
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    assert stores["killed"].versions("demos") == []
    saved = len(list(runs.glob("*/demo_*.npz")))
    assert 1 <= saved < 3
    resumed = subprocess.run(_cli(stores["killed"].root), capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads(resumed.stdout)
    assert summary["resumed"] == saved and summary["demos"] == 3
    clean = subprocess.run(_cli(stores["clean"].root), capture_output=True, text=True, timeout=600)
    assert clean.returncode == 0, clean.stderr[-2000:]
    a = _demos_arrays(stores["killed"], "demos@v1")
    b = _demos_arrays(stores["clean"], "demos@v1")
    for key in a:
        assert np.array_equal(a[key], b[key]), key  # serial loops: bit for bit
    assert not list(runs.glob("*"))  # the run area is gone once committed


def test_bad_inputs(cli, tmp_path: Path) -> None:
    data = tmp_path / "d"
    core = tmp_path / "c.csv"
    core.write_text("0.46,0.05\n0.54,0.05\n0.54,0.13\n0.46,0.13\n")
    assert cli("import-cores", core, "--data-dir", data, "--resolution", "16").exit_code == 0
    one_line_error(cli("optimize-demos", "--preset", "tiny", "--data-dir", data), "no train split")
    one_line_error(cli("optimize-demos", "--cores", "cores@v5", "--data-dir", data), "no such version")
    one_line_error(cli("optimize-demos", "--workers", "0", "--data-dir", data), "--workers")
    one_line_error(cli("optimize-demos", "--lr", "-1", "--data-dir", data), "lr")
    one_line_error(cli("optimize-demos", "--warm-iters", "-1", "--data-dir", data), "warm_iters")
    one_line_error(cli("optimize-demos", "--blade-points", "1", "--data-dir", data), "blade points")


def test_unreachable_ray_cluster_fails_fast(cli, two_core_store: Store) -> None:
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        closed = f"127.0.0.1:{sock.getsockname()[1]}"
    base = ("optimize-demos", "--preset", "tiny", "--executor", "ray", "--data-dir", two_core_store.root)
    t0 = time.monotonic()
    one_line_error(cli(*base, "--ray-address", closed), "cannot reach a Ray cluster", closed)
    one_line_error(cli(*base, "--ray-address", "nowhere"), "--ray-address must be")
    assert time.monotonic() - t0 < 60


def test_energy_weight_ablation_writes_one_version_per_weight(two_core_store: Store) -> None:
    """Two weights in one call: two demos versions, each recording its weight."""
    traj = dataclasses.replace(TRAJ, iters=1)
    summaries = optimize_demos.run(
        two_core_store, "cores@latest", traj, SIM, optimize_demos.RunSettings(batch=2), [0.0, 0.6]
    )
    assert [s.ref for s in summaries] == ["demos@v1", "demos@v2"]
    assert [s.energy_weight for s in summaries] == [0.0, 0.6]
    for s in summaries:
        ds = two_core_store.open(s.ref)
        assert ds.attrs["params"]["traj"]["energy_weight"] == s.energy_weight
        assert ds.attrs["parents"][0]["kind"] == "cores"
