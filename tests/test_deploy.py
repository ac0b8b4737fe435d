"""The deploy path: the digital twin end to end through a separate `sensor serve --source twin`,
the stop path (sensor server killed mid-cut, exceptions in the policy), the dry run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ninja_cli.evaluation.closed_loop import LoopConfig
from ninja_cli.hardware.calibration import load_config
from ninja_cli.store import Store
from stages import deploy

ROBONINJA = str(Path(sys.executable).with_name("roboninja"))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def store(trained, tmp_path: Path) -> Store:
    """A writable copy of the tiny trained store."""
    source, _ = trained
    shutil.copytree(source.root, tmp_path / "data")
    return Store(tmp_path / "data")


@pytest.fixture()
def twin(tmp_path: Path):
    """A `sensor serve --source twin` process on loopback, and a fast twin config pointing at it."""
    port, force_port = _free_port(), _free_port()
    server = subprocess.Popen(
        [
            ROBONINJA,
            "sensor",
            "serve",
            "--source",
            "twin",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--twin-port",
            str(force_port),
            "--rate",
            "400",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    config = tmp_path / "twin.toml"
    config.write_text(
        "[robot]\nstep_duration = 0.03\nreset_duration = 0.1\n"
        f'[sensor]\nhost = "127.0.0.1"\nport = {port}\n'
        f"[twin]\nforce_port = {force_port}\n"
    )
    try:
        yield server, config
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=5)
        except subprocess.TimeoutExpired:
            server.kill()


def _controller_factory(config, scene):
    from ninja_cli.cli.deploy import _controller_factory as factory

    return factory("sim", config, scene)


def test_twin_deploy_through_a_separate_sensor_server(store: Store, twin, cli, tmp_path: Path) -> None:
    _, config_path = twin
    result = subprocess.run(
        [
            ROBONINJA,
            "deploy",
            "--robot",
            "sim",
            "--config",
            str(config_path),
            "--data-dir",
            str(store.root),
            "--index",
            "0",
            "--max-moves",
            "120",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads(result.stdout)
    for key in ("ref", "completion", "cut_mass", "collisions", "stop_reason"):
        assert key in summary
    assert summary["ref"].startswith("runs@v")
    group = store.open(summary["ref"], expect_kind="runs").group
    n = int(group["meta/episode_ends"][-1])
    assert n == summary["cuts"][0]["moves"] or summary["cuts"][0]["outcome"] != "complete"
    assert group["data/commanded"].shape == (n, 6) and group["data/measured"].shape == (n, 6)
    assert group["sensor/seq"].shape[0] > 50  # samples came back through UDP
    assert group["tick/t"].shape[0] > n  # several control ticks per move
    assert group["estimate/mask"].shape[0] >= 1
    assert np.isfinite(group["data/tolerance"][:][group["data/move"][:] == 0]).all()
    collisions = group["data/collision"][:]
    # a collision flagged by the executor is exactly a move the sensor stopped
    assert (collisions == (group["data/status"][:] == 1)).all()
    picture = tmp_path / "run.png"
    shown = cli("data", "show", summary["ref"], "--plot", picture, "--data-dir", store.root)
    assert shown.exit_code == 0, shown.output
    assert picture.stat().st_size > 10_000


def test_sensor_server_killed_mid_cut_stops_within_300_ms(store: Store, twin) -> None:
    server, config_path = twin
    config = load_config(config_path)
    from ninja_cli.datasets.coreset import CoreSet

    scene = CoreSet(store.open("cores@latest")).scene
    killed: list[float] = []

    def on_move(_label: str, moves: int) -> None:
        if moves == 5 and not killed:
            server.kill()
            killed.append(time.time())

    with pytest.raises(deploy.DeployStopped) as stopped:
        deploy.run(
            store,
            "sim",
            config,
            controller_factory=_controller_factory(config, scene),
            cores_ref="cores@latest",
            indices=[0],
            loop=LoopConfig(max_moves=400),
            on_move=on_move,
        )
    summary = stopped.value.summary
    assert "silent" in summary.stop_reason
    group = store.open(summary.ref, expect_kind="runs").group
    events = group.attrs["events"][0]
    stops = [t for t, kind, _ in events if kind in ("fault", "stop")]
    assert stops, events
    assert stops[0] - killed[0] <= 0.3
    assert group.attrs["stop_reasons"][0] == summary.stop_reason
    assert group["data/move"].shape[0] >= 5  # the moves before the kill are kept


class _Exploding:
    """A method that fails after a few moves, as a policy bug would."""

    adaptive = True

    def __init__(self, inner, after: int) -> None:
        self.inner, self.after, self.calls = inner, after, 0

    def reset(self, n: int) -> None:
        self.inner.reset(n)

    def act(self, obs):
        self.calls += 1
        if self.calls > self.after:
            raise RuntimeError("policy exploded")
        return self.inner.act(obs)


def test_an_exception_in_the_policy_stops_the_robot_before_anything_else(
    store: Store, twin, monkeypatch
) -> None:
    _, config_path = twin
    config = load_config(config_path)
    from ninja_cli.datasets.coreset import CoreSet

    scene = CoreSet(store.open("cores@latest")).scene
    order: list[str] = []
    real_load = deploy.load_policy
    real_factory = _controller_factory(config, scene)

    def load_policy(*args, **kwargs):
        models, image, method, estimate = real_load(*args, **kwargs)
        return models, image, _Exploding(method, 4), estimate

    def factory():
        controller = real_factory()
        stop = controller.stop

        def recorded_stop(reason: str) -> None:
            order.append("stop")
            stop(reason)

        controller.stop = recorded_stop
        return controller

    real_commit = deploy._commit

    def commit(*args, **kwargs):
        order.append("commit")
        return real_commit(*args, **kwargs)

    monkeypatch.setattr(deploy, "load_policy", load_policy)
    monkeypatch.setattr(deploy, "_commit", commit)
    with pytest.raises(deploy.DeployStopped, match="policy exploded"):
        deploy.run(store, "sim", config, controller_factory=factory, cores_ref="cores@latest", indices=[0])
    assert order == ["stop", "commit"]


def test_dry_run_prints_safe_poses_and_connects_to_nothing(store: Store, cli) -> None:
    out = cli.json(
        "deploy",
        "--robot",
        "ur5",
        "--dry-run",
        "--cores",
        "cores@latest",
        "--angles",
        "-45,0,45",
        "--data-dir",
        store.root,
    )
    assert out["safe"] is True
    assert [p["angle"] for p in out["plans"]] == [-45.0, 0.0, 45.0]
    lo, hi = np.array(out["workspace"]["min"]), np.array(out["workspace"]["max"])
    for p in out["plans"]:
        xyz = np.array(p["poses"])[:, :3]
        assert ((xyz >= lo) & (xyz <= hi)).all()
    assert store.versions("runs") == []


def test_dry_run_refuses_a_plan_outside_the_workspace(store: Store, cli, tmp_path: Path) -> None:
    config = tmp_path / "small.toml"
    config.write_text("[workspace]\nmin = [0.34, -0.3, 0.1]\nmax = [0.36, -0.2, 0.2]\n")
    result = cli("deploy", "--robot", "ur5", "--dry-run", "--config", config, "--data-dir", store.root)
    assert result.exit_code == 2
    assert "leave the workspace box" in result.stderr
    assert "Traceback" not in result.output


def test_the_real_robot_needs_explicit_confirmation(store: Store, cli) -> None:
    result = cli("deploy", "--robot", "ur5", "--data-dir", store.root)
    assert result.exit_code == 2
    assert "--yes-move-the-robot" in result.stderr


def test_no_sensor_server_is_a_clear_error(store: Store, tmp_path: Path) -> None:
    config = tmp_path / "nosensor.toml"
    config.write_text(
        f"[robot]\nstep_duration = 0.03\n[sensor]\nport = {_free_port()}\nconnect_timeout_s = 0.5\n"
    )
    env = os.environ | {"ROBONINJA_DATA": str(store.root)}
    result = subprocess.run(
        [ROBONINJA, "deploy", "--robot", "sim", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert result.returncode == 2
    assert "sensor serve" in result.stderr and "Traceback" not in result.stderr
    assert store.versions("runs") == []


def test_dry_run_checks_the_slicing_strokes_too(store: Store, cli, tmp_path: Path) -> None:
    """A box 1 cm wide along the blade holds the plain path (x = 0.35), not 1.5 cm strokes."""
    box = "[workspace]\nmin = [0.345, -0.54, 0.0125]\nmax = [0.355, -0.055, 0.2]\n"
    plain, sawing = tmp_path / "plain.toml", tmp_path / "sawing.toml"
    plain.write_text(box)
    sawing.write_text(box + "[slicing]\namplitude = 0.015\nstrokes_per_step = 1\n")
    args = ("deploy", "--robot", "ur5", "--dry-run", "--data-dir", store.root, "--config")
    assert cli(*args, plain).exit_code == 0
    result = cli(*args, sawing)
    assert result.exit_code == 2
    assert "leave the workspace box" in result.stderr


def test_policy_is_refused_for_the_non_adaptive_method(store: Store, cli) -> None:
    result = cli(
        "deploy",
        "--robot",
        "ur5",
        "--dry-run",
        "--method",
        "non_adaptive",
        "--policy",
        "policy@v1",
        "--data-dir",
        store.root,
    )
    assert result.exit_code == 2
    assert "--policy picks RoboNinja's adaptive policy" in result.stderr
