"""The UR5 controller against fake ur_rtde modules (tests/fake_rtde.py): no robot, no RTDE server.

Each Controller spawns a real control process; the fakes record every call to a file, read
once the processes are gone.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ninja_cli.errors import NinjaError
from ninja_cli.hardware import ur5
from ninja_cli.hardware.calibration import DeployConfig, Transform, WorkspaceError
from ninja_cli.hardware.ur5 import Controller, Interpolator, RTDEBackend, RTDEFactory
from tests.fake_rtde import FAKE_IP, START_POSE, FakeFactory, FakeSensorFactory, fake_modules, read_calls

CONFIG = DeployConfig()
DT = 1.0 / CONFIG.robot.rate_hz
V_MAX, W_MAX = CONFIG.robot.max_linear_speed, CONFIG.robot.max_angular_speed
SHUTDOWN = ["servoStop", "stopScript", "disconnect"]
ROOT = Path(__file__).resolve().parents[1]


def scene(x: float, y: float, theta: float = 0.0) -> np.ndarray:
    return Transform().scene_to_robot(np.array([x, y, theta]))[0]


def make(tmp_path: Path, sensor: FakeSensorFactory | None = None, **fake) -> tuple[Controller, Path]:
    log = tmp_path / "calls.jsonl"
    return Controller(CONFIG, FakeFactory(str(log), **fake), sensor), log


def servo_targets(calls: list[dict]) -> list[tuple[float, np.ndarray]]:
    return [(c["t"], np.array(c["args"][0])) for c in calls if c["call"] == "servoL"]


def assert_shut_down(calls: list[dict]) -> None:
    """After the last servoL: exactly servoStop → stopScript → disconnect, then the sensor closes."""
    robot = [c["call"] for c in calls if c["call"] in ("servoL", *SHUTDOWN)]
    last = max((i for i, name in enumerate(robot) if name == "servoL"), default=-1)
    assert robot[last + 1 :] == SHUTDOWN, robot[last + 1 :]
    names = [c["call"] for c in calls]
    if "sensor.close" in names:
        assert names.index("sensor.close") > names.index("disconnect")


def wait_for_call(log: Path, name: str, timeout: float = 10.0) -> list[dict]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        calls = read_calls(log)
        if any(c["call"] == name for c in calls):
            return calls
        time.sleep(0.05)
    raise AssertionError(f"no {name} in {[c['call'] for c in read_calls(log)][-10:]}")


def assert_within_caps(poses: np.ndarray, dt: np.ndarray | float) -> None:
    """Each consecutive pair of poses (N, 6), `dt` s apart, within the speed caps."""
    poses = np.asarray(poses)
    step = np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)
    rotations = Rotation.from_rotvec(poses[:, 3:])
    turn = (rotations[:-1].inv() * rotations[1:]).magnitude()
    assert np.all(step <= V_MAX * dt * (1 + 1e-9) + 1e-12)
    assert np.all(turn <= W_MAX * dt * (1 + 1e-9) + 1e-9)


poses6 = st.tuples(*(st.floats(-0.5, 0.5) for _ in range(3)), *(st.floats(-3.0, 3.0) for _ in range(3))).map(
    np.array
)


@settings(deadline=None, max_examples=100)
@given(start=poses6, target=poses6, duration=st.floats(0.01, 2.0), dt=st.sampled_from([1 / 125, 1 / 500]))
def test_interpolation_keeps_the_caps_and_exact_endpoints(
    start: np.ndarray, target: np.ndarray, duration: float, dt: float
) -> None:
    path = Interpolator(start, target, duration, V_MAX, W_MAX)
    assert path.duration >= duration
    assert path.duration * V_MAX >= path.distance * (1 - 1e-12)
    assert path.duration * W_MAX >= path.angle * (1 - 1e-12)
    assert np.array_equal(path.pose_at(0.0), start) and np.array_equal(path.pose_at(path.duration), target)
    ticks = path.ticks(dt)
    assert np.array_equal(ticks[-1], target) and len(ticks) >= duration / dt - 1e-6
    assert_within_caps(np.vstack([start, ticks]), dt)
    times = np.sort(np.random.default_rng(0).uniform(-0.1, path.duration + 0.1, 50))
    assert_within_caps(path.pose_at(times), np.diff(times))


def test_moves_stream_servoL_in_bounds_after_setup(tmp_path: Path) -> None:
    sensor = FakeSensorFactory(str(tmp_path / "calls.jsonl"))
    controller, log = make(tmp_path, sensor)
    with controller:
        first = controller.move(scene(0.5, 0.15, 0.05))
        second = controller.move(scene(0.45, 0.12, -0.05), 0.3, detect=False)
        assert np.allclose(controller.call("getActualTCPPose"), second.commanded)
        with pytest.raises(NinjaError, match="no callable 'nope'"):
            controller.call("nope")
        with pytest.raises(NinjaError, match="loop owns it"):
            controller.call("servoL", list(START_POSE), 0.5, 0.5, DT, 0.1, 300)
        data = controller.log()
    for result, target in ((first, scene(0.5, 0.15, 0.05)), (second, scene(0.45, 0.12, -0.05))):
        assert result.status == "reached" and result.reason == ""
        assert np.array_equal(result.commanded, target) and np.allclose(result.pose, target)
    calls = read_calls(log)
    names = [c["call"] for c in calls]
    first_servo = names.index("servoL")
    assert names.index("setTcp") < first_servo and names.index("setPayload") < first_servo
    assert calls[names.index("setTcp")]["args"] == [list(CONFIG.robot.tcp)]
    assert calls[names.index("setPayload")]["args"] == [1.0, [0.0, -0.05, 0.05]]
    assert names.index("sensor.start") < first_servo
    for c in calls:
        if c["call"] == "servoL":
            _, speed, acceleration, t, lookahead, gain = c["args"]
            assert t == pytest.approx(DT) and 0.03 <= lookahead <= 0.2 and 100 <= gain <= 2000
            assert (speed, acceleration) == (0.5, 0.5)
    targets = [p for _, p in servo_targets(calls)]
    assert_within_caps(np.vstack([START_POSE, *targets]), DT)
    assert len(targets) >= 0.5 / DT + 0.3 / DT
    armed = [c["args"][0] for c in calls if c["call"] == "sensor.armed"]
    assert armed == [True, False]  # detect, then a move that does not
    assert_shut_down(calls)
    n = len(data["tick_t"])
    assert n >= 0.8 / DT and data["tick_commanded"].shape == (n, 6) and data["tick_measured"].shape == (n, 6)
    assert np.isfinite(data["tick_period"][1:]).all()  # the loop's very first tick has no period (NaN)
    assert np.nanmedian(data["tick_period"]) == pytest.approx(DT, rel=0.2)
    assert np.all(np.diff(data["tick_t"]) > 0)
    assert len(data["sensor_t_recv"]) > 0 and data["events"] == []


def test_targets_outside_the_box_are_refused_before_anything_is_sent(tmp_path: Path) -> None:
    high = START_POSE.copy()
    high[2] = 0.35  # above the box
    controller, log = make(tmp_path, initial_pose=tuple(high))
    with controller:
        with pytest.raises(WorkspaceError, match=r"target at \(0\.3500, -0\.2950, 0\.3500\) m is outside"):
            controller.move(high)
        with pytest.raises(
            WorkspaceError, match=r"the path from the current pose \(0\.3500, -0\.2950, 0\.3500\) m leaves"
        ):
            controller.move(START_POSE)  # inside, but the way there starts above the box
        assert controller.fault is None
    calls = read_calls(log)
    assert "servoL" not in [c["call"] for c in calls]
    assert_shut_down(calls)


def test_a_collision_stops_the_arm_within_two_ticks(tmp_path: Path) -> None:
    log = tmp_path / "calls.jsonl"
    controller, _ = make(tmp_path, FakeSensorFactory(str(log), collide_after_s=0.3))
    with controller:
        hit = controller.move(scene(0.5, 0.05), 2.0)
        after = controller.move(scene(0.5, 0.15), 0.3)
        events = controller.log()["events"]
    assert hit.status == "collision" and after.status == "reached"
    calls = read_calls(log)
    collision = next(c["t"] for c in calls if c["call"] == "sensor.collision")
    stop = next(c["t"] for c in calls if c["call"] == "servoStop")
    assert 0 <= stop - collision <= 2 * DT
    assert sum(1 for t, _ in servo_targets(calls) if collision < t < stop) <= 1
    names = [c["call"] for c in calls]
    assert names.count("sensor.rearm") == 2 and names.index("sensor.rearm", names.index("servoStop")) > 0
    resumed = next(p for t, p in servo_targets(calls) if t > stop)
    assert np.linalg.norm(resumed[:3] - hit.pose[:3]) <= V_MAX * DT + 1e-9  # from where it stopped
    assert [e[1] for e in events] == ["collision"] and events[0][0] == pytest.approx(collision, abs=1e-3)
    assert_shut_down(calls)


def test_a_silent_sensor_stops_the_arm_for_good(tmp_path: Path) -> None:
    log = tmp_path / "calls.jsonl"
    controller, _ = make(tmp_path, FakeSensorFactory(str(log), fault_after_s=0.4))
    with controller:
        result = controller.move(scene(0.5, 0.05), 2.0)
        assert result.status == "stopped" and result.reason == "sensor silent for 250 ms"
        for _ in range(2):
            with pytest.raises(NinjaError, match="sensor silent for 250 ms"):
                controller.move(scene(0.5, 0.15))
        events = controller.log()["events"]
        assert controller.fault == "sensor silent for 250 ms"
    assert ("fault", "sensor silent for 250 ms") in [(e[1], e[2]) for e in events]
    calls = read_calls(log)
    fault = next(c["t"] for c in calls if c["call"] == "sensor.fault")
    assert next(c["t"] for c in calls if c["call"] == "servoStop") - fault <= 2 * DT
    assert_shut_down(calls)


def test_stop_from_the_main_process(tmp_path: Path) -> None:
    controller, log = make(tmp_path)
    with controller:
        timer = threading.Timer(0.3, controller.stop, args=("operator stop",))
        timer.start()
        result = controller.move(scene(0.5, 0.05), 2.0)
        assert result.status == "stopped" and result.reason == "operator stop"
        with pytest.raises(NinjaError, match="operator stop"):
            controller.move(scene(0.5, 0.15))
        calls = wait_for_call(log, "disconnect")  # the shutdown runs at once, not at close()
        data = controller.log()  # after a stop, as the deploy stage logs the cut it ends
    assert [(e[1], e[2]) for e in data["events"]] == [("stop", "operator stop")]
    assert len(data["tick_t"]) >= 0.25 / DT
    assert_shut_down(calls)


def test_an_error_in_the_control_process_shuts_down(tmp_path: Path) -> None:
    controller, log = make(tmp_path, servo_error_after=5)
    with controller:
        with pytest.raises(NinjaError, match="RuntimeError: fake: servoL lost the connection"):
            controller.move(scene(0.5, 0.1))
        with pytest.raises(NinjaError, match="servoL lost the connection"):
            controller.move(scene(0.5, 0.15))
        events = controller.log()["events"]
    assert [e[1] for e in events] == ["error"] and "servoL lost the connection" in events[0][2]
    calls = read_calls(log)
    assert [c["call"] for c in calls].count("servoL") == 5
    assert_shut_down(calls)


def test_a_hung_control_process_is_terminated_into_the_shutdown(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(ur5.controller, "CLOSE_GRACE_S", 0.5)
    controller, log = make(tmp_path, hang_servo_after=5)
    with controller, pytest.raises(NinjaError, match="did not finish"):
        controller.move(scene(0.5, 0.18), 0.2)
    assert controller._proc.exitcode is not None
    assert_shut_down(read_calls(log))


def test_the_real_arm_stops_when_its_control_process_freezes(tmp_path: Path) -> None:
    """The freeze the twin rides out (tests/test_deploy.py) stops the real arm: its deadlines are
    wall time, so a move 1.2 s late is a loop out of control."""
    controller, log = make(tmp_path)
    with controller:
        assert not controller.simulated
        os.kill(controller.pid, signal.SIGSTOP)
        try:
            t0 = time.monotonic()
            with pytest.raises(NinjaError, match=r"did not finish a 0\.20 s move in time"):
                controller.move(scene(0.5, 0.18), 0.2)
            assert time.monotonic() - t0 < 2.0
        finally:
            os.kill(controller.pid, signal.SIGCONT)
        assert controller.fault == "the control loop did not finish a move in time"
    assert_shut_down(read_calls(log))


def test_sigint_in_the_control_process_stops_the_move(tmp_path: Path) -> None:
    controller, log = make(tmp_path)
    with controller:
        threading.Timer(0.3, os.kill, args=(controller.pid, signal.SIGINT)).start()
        result = controller.move(scene(0.5, 0.05), 2.0)
        assert result.status == "stopped" and "SIGINT" in result.reason
    assert_shut_down(read_calls(log))


def test_a_model_that_does_not_match_the_robots_rate_is_a_fault(tmp_path: Path) -> None:
    controller, _ = make(tmp_path, rate_hz=500.0)  # an e-Series pace under [robot] model = cb3
    with controller:
        time.sleep(0.3)
        with pytest.raises(NinjaError, match="faster than the 125 Hz of \\[robot\\] model = cb3"):
            controller.move(scene(0.5, 0.15))


def _helper(log: Path) -> tuple[subprocess.Popen, int]:
    """A small main process (tests/fake_rtde.py) with a Controller in a long move; → (it, control pid)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.fake_rtde", str(log)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert line.startswith("ready "), line
    wait_for_call(log, "servoL")
    return proc, int(line.split()[1])


def _gone(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in status  # a zombie waiting for init to reap it is gone too


def test_the_control_process_shuts_down_when_the_main_process_dies(tmp_path: Path) -> None:
    log = tmp_path / "calls.jsonl"
    parent, child = _helper(log)
    parent.kill()
    parent.wait(5)
    calls = wait_for_call(log, "disconnect", 5.0)
    assert_shut_down(calls)
    deadline = time.monotonic() + 5
    while not _gone(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(child)


def test_ctrl_c_in_the_main_process_shuts_down(tmp_path: Path) -> None:
    log = tmp_path / "calls.jsonl"
    parent, _ = _helper(log)
    parent.send_signal(signal.SIGINT)  # KeyboardInterrupt in move() → Controller.__exit__
    assert parent.wait(60) != 0
    assert_shut_down(read_calls(log))


def test_connection_errors_are_clear(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # `import rtde_control` → ImportError
    with pytest.raises(NinjaError, match=r"^ur_rtde is not installed: pip install ur_rtde$"):
        RTDEBackend(FAKE_IP, 1.0)
    for behaviour, match in (
        (FakeFactory(fail_connect=True), "fake: connection refused"),
        (FakeFactory(hang_connect=True), "no answer within 0.2 s"),
    ):
        control, receive = fake_modules(behaviour)
        monkeypatch.setitem(sys.modules, "rtde_control", control)
        monkeypatch.setitem(sys.modules, "rtde_receive", receive)
        with pytest.raises(NinjaError, match=f"cannot connect to the UR robot at {FAKE_IP}: {match}"):
            RTDEBackend(FAKE_IP, 0.2)


def test_a_failed_start_comes_back_as_the_control_process_reason(tmp_path: Path) -> None:
    controller, _ = make(tmp_path, fail_connect=True)
    with pytest.raises(NinjaError, match=f"cannot connect to the UR robot at {FAKE_IP}"):
        controller.start()
    with pytest.raises(NinjaError, match="closed"):
        controller.move(START_POSE)
    if importlib.util.find_spec("rtde_control") is None:
        with pytest.raises(NinjaError, match=r"^ur_rtde is not installed: pip install ur_rtde$"):
            Controller(CONFIG, RTDEFactory(FAKE_IP, 1.0)).start()
