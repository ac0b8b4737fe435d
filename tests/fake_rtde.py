"""Fake `rtde_control` / `rtde_receive` modules and a fake load cell, for the controller's tests.

The control loop runs in a spawned process, so the fakes are built there: `FakeFactory` (a
picklable backend factory) installs the fake modules into that process's `sys.modules` and
returns the real `RTDEBackend` over them. Every call is appended, with its time, to a JSON-lines
file, which the test reads after the processes are gone. The measured TCP follows the last
servo target at once.

Run as `python -m tests.fake_rtde LOG` it is a small main process for the
parent-death and Ctrl-C tests: it starts a Controller, prints `ready <control pid>`, and makes a
long move.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ninja_cli.hardware.calibration import DeployConfig, Transform
from ninja_cli.hardware.ur5 import RTDEBackend

START_SCENE = np.array([0.5, 0.2, 0.0])  # the original's start pose, inside the default box
START_POSE = Transform().scene_to_robot(START_SCENE)[0]
FAKE_IP = "10.11.12.13"


class Recorder:
    """Appends one JSON line per call; line-buffered, so a killed process loses nothing written."""

    def __init__(self, path: str | None) -> None:
        self.file = open(path, "a", buffering=1) if path else None  # noqa: SIM115 (lives with the process)

    def __call__(self, name: str, *args: Any) -> None:
        if self.file is not None:
            row = {"t": time.time(), "call": name, "args": [_plain(a) for a in args]}
            self.file.write(json.dumps(row) + "\n")


def _plain(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def read_calls(path: Path) -> list[dict[str, Any]]:
    """The recorded calls, in order."""
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@dataclass(frozen=True)
class FakeFactory:
    """A backend factory for `Controller`: the real `RTDEBackend` over fake ur_rtde modules."""

    log: str | None = None
    rate_hz: float = 125.0
    initial_pose: tuple[float, ...] = tuple(START_POSE)
    fail_connect: bool = False
    hang_connect: bool = False
    servo_error_after: int | None = None  # servoL raises on this call (1-based)
    hang_servo_after: int | None = None  # servoL blocks on this call
    connect_timeout_s: float = 2.0

    def __call__(self) -> RTDEBackend:
        control, receive = fake_modules(self)
        sys.modules["rtde_control"], sys.modules["rtde_receive"] = control, receive
        return RTDEBackend(FAKE_IP, self.connect_timeout_s, self.rate_hz)


def fake_modules(behaviour: FakeFactory) -> tuple[types.ModuleType, types.ModuleType]:
    """A pair of modules standing in for ur_rtde's, sharing one simulated arm."""
    record = Recorder(behaviour.log)
    arm = {"pose": list(behaviour.initial_pose), "servo_calls": 0}
    lock = threading.Lock()

    class RTDEControlInterface:
        def __init__(self, ip: str, frequency: float = -1.0) -> None:
            record("connect", ip, frequency)
            if behaviour.hang_connect:
                time.sleep(60.0)
            if behaviour.fail_connect:
                raise RuntimeError("fake: connection refused")
            self.period = 1.0 / (125.0 if frequency <= 0 else frequency)

        def servoL(self, pose, speed, acceleration, t, lookahead_time, gain) -> bool:
            with lock:
                arm["servo_calls"] += 1
                n = arm["servo_calls"]
            record("servoL", list(pose), speed, acceleration, t, lookahead_time, gain)
            if n == behaviour.servo_error_after:
                raise RuntimeError("fake: servoL lost the connection")
            if n == behaviour.hang_servo_after:
                time.sleep(3600.0)
            with lock:
                arm["pose"] = list(pose)
            return True

        def servoStop(self, a: float = 10.0) -> bool:
            record("servoStop", a)
            return True

        def stopScript(self) -> None:
            record("stopScript")

        def disconnect(self) -> None:
            record("disconnect")

        def setTcp(self, pose) -> bool:
            record("setTcp", list(pose))
            return True

        def setPayload(self, mass, cog) -> bool:
            record("setPayload", mass, list(cog))
            return True

        def initPeriod(self) -> float:
            return time.perf_counter()

        def waitPeriod(self, t_start: float) -> None:
            time.sleep(max(0.0, t_start + self.period - time.perf_counter()))

    class RTDEReceiveInterface:
        def __init__(self, ip: str, frequency: float = -1.0) -> None:
            pass

        def getActualTCPPose(self) -> list[float]:
            with lock:
                return list(arm["pose"])

        def disconnect(self) -> None:
            record("receive.disconnect")

    control = types.ModuleType("rtde_control")
    control.RTDEControlInterface = RTDEControlInterface  # type: ignore[attr-defined]
    receive = types.ModuleType("rtde_receive")
    receive.RTDEReceiveInterface = RTDEReceiveInterface  # type: ignore[attr-defined]
    return control, receive


class FakeSensor:
    """The `SensorLike` calls, with a collision `collide_after_s` after it is next armed (once) and
    a watchdog fault `fault_after_s` after start."""

    def __init__(self, log: str | None, collide_after_s: float | None, fault_after_s: float | None) -> None:
        self.record = Recorder(log)
        self.collide_after_s, self.fault_after_s = collide_after_s, fault_after_s
        self.collision, self.fault = threading.Event(), threading.Event()
        self.collision_time: float | None = None
        self.fault_reason: str | None = None
        self._armed = False
        self._armed_at = 0.0
        self._fired = False
        self._stop = threading.Event()
        self._samples: list[tuple[float, bool]] = []

    @property
    def armed(self) -> bool:
        return self._armed

    @armed.setter
    def armed(self, value: bool) -> None:
        self.record("sensor.armed", value)
        if value and not self._armed:
            self._armed_at = time.time()
        self._armed = value

    def start(self) -> None:
        self.record("sensor.start")
        self._t0 = time.time()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            now = time.time()
            self._samples.append((now, self._armed))
            due = self.collide_after_s is not None and now - self._armed_at >= self.collide_after_s
            if self._armed and due and not self._fired:
                self._fired = True
                self.collision_time = now
                self.collision.set()
                self.record("sensor.collision")
            if (
                self.fault_after_s is not None
                and now - self._t0 >= self.fault_after_s
                and not self.fault.is_set()
            ):
                self.fault_reason = "sensor silent for 250 ms"
                self.fault.set()
                self.record("sensor.fault")

    def rearm(self) -> None:
        self.record("sensor.rearm")
        self.collision.clear()
        self.collision_time = None

    def drain(self) -> dict[str, np.ndarray]:
        rows, self._samples = self._samples, []
        return {"t_recv": np.array([r[0] for r in rows]), "armed": np.array([r[1] for r in rows], bool)}

    def close(self) -> None:
        self.record("sensor.close")
        self._stop.set()


@dataclass(frozen=True)
class FakeSensorFactory:
    log: str | None = None
    collide_after_s: float | None = None
    fault_after_s: float | None = None

    def __call__(self) -> FakeSensor:
        return FakeSensor(self.log, self.collide_after_s, self.fault_after_s)


def _main(log: str) -> None:
    from ninja_cli.hardware.ur5 import Controller

    # Ctrl-C as in a terminal: a process inherits an ignored SIGINT from its parent, and a test
    # that ran the control loop inside the pytest worker leaves SIGINT ignored there
    signal.signal(signal.SIGINT, signal.default_int_handler)

    target = Transform().scene_to_robot(np.array([0.5, 0.1, 0.0]))[0]
    with Controller(DeployConfig(), FakeFactory(log)) as controller:
        print(f"ready {controller.pid}", flush=True)
        controller.move(target, duration=30.0, detect=False)


if __name__ == "__main__":
    _main(sys.argv[1])
