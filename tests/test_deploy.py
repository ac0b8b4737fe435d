"""The deploy path: the digital twin end to end through a separate `sensor serve --source twin`,
the stop path (sensor server killed mid-cut, exceptions in the policy, a move given up on), a
killed deploy resumed, the twin on a loaded machine, the dry run and contradictory options."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ninja_cli.evaluation.closed_loop import LoopConfig
from ninja_cli.hardware.calibration import load_config
from ninja_cli.hardware.protocol import write_key
from ninja_cli.store import Store
from stages import deploy
from tests.replay_buffer_rules import check_episode_dataset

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
def twin(tmp_path: Path, request):
    """A `sensor serve --source twin` process on loopback, and a fast twin config pointing at it
    (at 400 Hz, or the rate an indirect parametrization gives)."""
    port, force_port = _free_port(), _free_port()
    key = tmp_path / "sensor.key"
    write_key(key)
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
            str(getattr(request, "param", 400)),
            "--key-file",
            str(key),
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    config = tmp_path / "twin.toml"
    config.write_text(
        "[robot]\nstep_duration = 0.03\nreset_duration = 0.1\n"
        f'[sensor]\nhost = "127.0.0.1"\nport = {port}\nkey_file = "{key}"\n'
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


def _deploy_core_0(store: Store, config_path: Path, max_moves: int, on_move=None):
    """`deploy.run` in this process on the twin, core 0 of cores@latest."""
    from ninja_cli.datasets.coreset import CoreSet

    config = load_config(config_path)
    scene = CoreSet(store.open("cores@latest")).scene
    return deploy.run(
        store,
        "sim",
        config,
        controller_factory=_controller_factory(config, scene),
        cores_ref="cores@latest",
        indices=[0],
        loop=LoopConfig(max_moves=max_moves),
        on_move=on_move,
    )


def test_twin_deploy_through_a_separate_sensor_server(store: Store, twin, cli, tmp_path: Path) -> None:
    _, config_path = twin
    result = subprocess.run(
        _deploy_command(store, config_path, "--index", "0", "--max-moves", "120", "--json"),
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


def test_the_runs_read_as_a_diffusion_policy_replay_buffer(store: Store, twin) -> None:
    """Issue #19 §8: a deploy's rows carry data/action as evaluate's do (one episode writer), read
    by the rules of diffusion_policy's ReplayBuffer and SequenceSampler."""
    _, config_path = twin
    summary = _deploy_core_0(store, config_path, 40)
    ds = store.open(summary.ref, expect_kind="runs")
    assert ds.attrs["schema"] == {"name": "roboninja.runs", "version": 2}
    assert check_episode_dataset(ds.path, ds.attrs["scene"]) == ds.group["data/pose"].shape[0]


def test_sensor_server_killed_mid_cut_stops_within_300_ms(store: Store, twin) -> None:
    server, config_path = twin
    killed: list[float] = []

    def on_move(_label: str, moves: int) -> None:
        if moves == 5 and not killed:
            server.kill()
            killed.append(time.time())

    with pytest.raises(deploy.DeployStopped) as stopped:
        _deploy_core_0(store, config_path, 400, on_move)
    summary = stopped.value.summary
    assert "silent" in summary.stop_reason
    group = store.open(summary.ref, expect_kind="runs").group
    events = group.attrs["events"][0]
    stops = [t for t, kind, _ in events if kind in ("fault", "stop")]
    assert stops, events
    assert stops[0] - killed[0] <= 0.3
    assert group.attrs["stop_reasons"][0] == summary.stop_reason
    assert group["data/move"].shape[0] >= 5  # the moves before the kill are kept


def _deploy_command(store: Store, config_path: Path, *args: str) -> list[str]:
    return [
        ROBONINJA,
        "deploy",
        "--robot",
        "sim",
        "--config",
        str(config_path),
        "--data-dir",
        str(store.root),
        *args,
    ]


def _contact_free(config_path: Path) -> Path:
    """The twin's config with a core that gives way (a spring far below the threshold, and far from
    the ADC's limit): no collision, so the policy's cuts do not depend on when a sample lands, and
    two runs make the same cuts."""
    text = config_path.read_text()
    assert "[twin]\n" in text
    free = config_path.with_name("contact-free.toml")
    free.write_text(text.replace("[twin]\n", "[twin]\ncore_stiffness_n_per_mm = 0.001\n"))
    return free


def test_a_killed_deploy_keeps_its_finished_cuts_and_resumes(store: Store, twin) -> None:
    _, config_path = twin
    command = _deploy_command(
        store, _contact_free(config_path), "--index", "0,1", "--max-moves", "40", "--json"
    )
    killed = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    runs = store.root / ".runs"
    deadline = time.monotonic() + 120
    while (
        not list(runs.glob("deploy-*/cut0000.npz")) and killed.poll() is None and time.monotonic() < deadline
    ):
        time.sleep(0.02)
    killed.kill()
    _, stderr = killed.communicate(timeout=30)
    assert killed.returncode == -signal.SIGKILL, stderr[-3000:]
    (part,) = runs.glob("deploy-*/cut0000.npz")
    assert store.versions("runs") == [] and not list(runs.glob("deploy-*/cut0001.npz"))
    t_killed = time.time()

    resumed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert json.loads(resumed.stdout)["resumed"] == 1
    assert not part.parent.exists()  # committed in full: nothing left to resume
    fresh = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    assert json.loads(fresh.stdout)["resumed"] == 0
    (a, b) = (store.open(ref, expect_kind="runs").group for ref in ("runs@v1", "runs@v2"))
    ends = a["meta/tick_ends"][:]
    assert (a["tick/t"][: ends[0]] < t_killed).all() and (a["tick/t"][ends[0] :] > t_killed).all()
    timing = {"data/t_start", "data/t_end", "data/measured"}  # measured: the twin's lag runs on wall time
    streams = ("sensor/", "tick/", "meta/sensor_ends", "meta/tick_ends")
    for name in _arrays(a):
        if name in timing or name.startswith(streams):
            continue
        np.testing.assert_array_equal(a[name][:], b[name][:], err_msg=name)
    np.testing.assert_allclose(a["data/measured"][:], b["data/measured"][:], atol=0.01)
    assert a.attrs["summary"] == b.attrs["summary"]
    for key in ("stop_reasons", "metric_names", "config"):
        assert a.attrs[key] == b.attrs[key]


@pytest.mark.parametrize(
    "twin", [100], indirect=True
)  # 1.5 s of one held force: under 200 samples, not "stuck"
def test_the_twin_rides_out_a_loaded_machine(store: Store, twin) -> None:
    """Beside CPU burners, with its control process frozen for 1.5 s mid-cut (SIGSTOP: what a loaded
    machine did for 318 ms), the twin cuts on: its arm, world and deadlines stopped with it."""
    _, config_path = twin
    config = load_config(config_path)
    from ninja_cli.datasets.coreset import CoreSet

    scene = CoreSet(store.open("cores@latest")).scene
    real_factory = _controller_factory(config, scene)
    controllers = []

    def factory():
        controllers.append(real_factory())
        return controllers[-1]

    frozen: list[float] = []

    def on_move(_label: str, moves: int) -> None:
        if moves == 10 and not frozen:
            os.kill(controllers[0].pid, signal.SIGSTOP)
            threading.Timer(1.5, os.kill, args=(controllers[0].pid, signal.SIGCONT)).start()
            frozen.append(time.time())

    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(3)]
    try:
        summary = deploy.run(
            store,
            "sim",
            config,
            controller_factory=factory,
            cores_ref="cores@latest",
            indices=[0],
            loop=LoopConfig(max_moves=30),
            on_move=on_move,
        )
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
    assert frozen and summary.cuts[0]["outcome"] != "stopped", summary.stop_reason
    periods = store.open(summary.ref, expect_kind="runs").group["tick/period"][:]
    assert np.nanmax(periods) >= 1.4  # the loop really was frozen, and went on


def _arrays(group, prefix: str = ""):
    for name in group.array_keys():
        yield prefix + name
    for name in group.group_keys():
        yield from _arrays(group[name], f"{prefix}{name}/")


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
    write_key(tmp_path / "sensor.key")
    config.write_text(
        f"[robot]\nstep_duration = 0.03\n[sensor]\nport = {_free_port()}\nconnect_timeout_s = 0.5\n"
        'key_file = "sensor.key"\n'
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


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--robot", "sim", "--index", "0", "--split", "eval"), "--index and --split both choose the cores"),
        (("--robot", "ur5", "--dry-run", "--split", "eval"), "--index and --split choose cores of --cores"),
        (
            ("--robot", "ur5", "--dry-run", "--cores", "cores@v1", "--index", "0,1"),
            "--dry-run plans one core",
        ),
        (("--robot", "ur5", "--dry-run", "--world", "mpm"), "--world is the digital twin's"),
        (("--robot", "sim", "--robot-ip", "10.0.0.2"), "--robot-ip is the real arm's address"),
    ],
)
def test_contradictory_options_are_refused_up_front(cli, tmp_path: Path, args, message) -> None:
    """One line and exit 2 before anything is read: the data directory does not even exist."""
    result = cli("deploy", *args, "--data-dir", tmp_path / "nowhere")
    assert result.exit_code == 2
    assert result.stderr.startswith(f"error: {message}") and result.stderr.count("\n") == 1, result.stderr


class _GivingUp:
    """A controller whose third move times out, as the real one does when its loop falls behind."""

    def __init__(self) -> None:
        self.moves, self.stopped = 0, []

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def call(self, name, *args):
        return None

    def stop(self, reason: str) -> None:
        self.stopped.append(reason)

    def move(self, pose6, duration=None, detect=True):
        from ninja_cli.errors import NinjaError
        from ninja_cli.hardware.ur5 import MoveResult

        self.moves += 1
        if self.moves == 3:
            raise NinjaError("the robot did not finish a 6.55 s move in time; stopped it")
        pose = np.asarray(pose6, np.float64)
        return MoveResult("reached", pose, pose, time.time(), "")

    def log(self) -> dict:
        empty, poses = np.zeros(0), np.zeros((0, 6))
        return {
            "tick_t": empty,
            "tick_commanded": poses,
            "tick_measured": poses,
            "tick_period": empty,
            "events": [],
        }


def test_a_stop_is_one_line_with_one_error_prefix(store: Store, cli, monkeypatch) -> None:
    controller = _GivingUp()
    monkeypatch.setattr("ninja_cli.cli.deploy._controller_factory", lambda *_: lambda: controller)
    result = cli("deploy", "--robot", "sim", "--index", "0", "--data-dir", store.root)
    assert result.exit_code == 2
    line = "error: deploy stopped: the robot did not finish a 6.55 s move in time; stopped it; the run is saved as runs@v1"
    assert result.stderr.splitlines()[-1] == line
    assert controller.stopped == ["the robot did not finish a 6.55 s move in time; stopped it"]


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
