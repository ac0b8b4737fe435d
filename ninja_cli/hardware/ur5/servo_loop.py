"""The control process: a servo loop at the RTDE rate that checks every way to stop before each
tick, and the shutdown every way out of the process goes through (see the package docstring)."""

from __future__ import annotations

import contextlib
import math
import os
import signal
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ninja_cli.errors import NinjaError
from ninja_cli.hardware.calibration import DeployConfig, Workspace, WorkspaceError
from ninja_cli.hardware.ur5.backend import SERVO_STOP_DECELERATION, Backend, SensorLike
from ninja_cli.hardware.ur5.interpolator import Interpolator
from ninja_cli.hardware.ur5.messages import (
    CallCommand,
    CallFailed,
    Event,
    Failed,
    FlushCommand,
    Halted,
    MoveCommand,
    MoveResult,
    Ready,
    Refused,
    Reply,
    SensorLog,
    Status,
    Ticks,
    one_line,
)

SERVO_SPEED = 0.5  # m/s and m/s²: servoL ignores both; the values the original passed
SERVO_ACCELERATION = 0.5
LOG_BATCH_S = 1.0  # tick rows are sent to the main process at least this often
PACE_WINDOW = 25  # ticks over which the loop's rate is checked
PACE_TOO_FAST = 0.75  # a mean period below this fraction of 1/rate is a misconfigured rate
_LOOP_METHODS = frozenset(
    {"servoL", "servoStop", "stopScript", "disconnect", "setTcp", "setPayload", "initPeriod", "waitPeriod"}
)


class _Terminated(BaseException):
    """SIGTERM in the control process: unwinds even a blocked call into the shutdown."""


@dataclass
class _Move:
    seq: int
    targets: np.ndarray
    detect: bool
    i: int = 0


class _Loop:
    """The control process's state; `run` is its whole life.

    `simulated` (the digital twin): the loop also counts the sensor's silence in its own ticks,
    the twin's clock (see `controller`), and stops after `[sensor] watchdog_s` of it; the
    client's wall-clock watchdog is then only the backstop for a hung twin."""

    def __init__(self, config: DeployConfig, link: tuple, parent_pid: int, simulated: bool = False) -> None:
        self.config = config
        self.commands, self.up, self.stop_event, self.closing, self.reason, self.ticks = link
        self.parent = parent_pid
        self.simulated = simulated
        self.tick = 0
        self.heard = (-1, 0)  # (samples received, at which tick): when the sensor was last heard
        self.rate = config.robot.rate_hz
        self.dt = 1.0 / self.rate
        self.workspace = Workspace(config.workspace)
        self.backend: Backend | None = None
        self.sensor: SensorLike | None = None
        self.commanded = np.zeros(6)
        self.measured = np.zeros(6)
        self.servoing = False
        self.servo_stopped = False
        self.move: _Move | None = None
        self.signalled: str | None = None
        self.rows: list[tuple] = []
        self.last_tick = math.nan
        self.periods: deque[float] = deque(maxlen=PACE_WINDOW)

    def run(
        self, backend_factory: Callable[[], Backend], sensor_factory: Callable[[], SensorLike] | None
    ) -> None:
        signal.signal(signal.SIGINT, self._on_sigint)
        signal.signal(signal.SIGTERM, self._on_sigterm)
        try:
            self.backend = backend_factory()
            self.backend.setTcp(list(self.config.robot.tcp))
            self.backend.setPayload(self.config.robot.payload_kg, list(self.config.robot.payload_cog))
            if sensor_factory is not None:
                self.sensor = sensor_factory()
                self.sensor.start()
            self.commanded = self.measured = self._measure()
            self.up.put(Ready(self.commanded.copy()))
            self._tick_forever()
        except (Exception, _Terminated) as e:
            why = (
                one_line(e)
                if isinstance(e, NinjaError)
                else f"robot control failed: {type(e).__name__}: {one_line(e)}"
            )
            self.up.put(Event(time.time(), "error", why))
            self.up.put(Failed(why))
        finally:
            self._shutdown()

    def _on_sigint(self, signum: int, frame: Any) -> None:
        self.signalled = "interrupted (SIGINT)"

    def _on_sigterm(self, signum: int, frame: Any) -> None:
        raise _Terminated("terminated (SIGTERM)")

    def _measure(self) -> np.ndarray:
        assert self.backend is not None
        return np.asarray(self.backend.getActualTCPPose(), dtype=np.float64).reshape(6)

    def _servo_stop(self) -> None:
        assert self.backend is not None
        self.servoing = False
        self.backend.servoStop(SERVO_STOP_DECELERATION)

    def _why_stop(self) -> tuple[str, str] | None:
        """(kind, reason) of a stop that ends the process, or None."""
        if os.getppid() != self.parent:
            return "parent", "the main process died"
        if self.stop_event.is_set():
            return "stop", self.reason.value.decode("utf-8", "replace") or "stopped"
        if self.closing.is_set():
            return "close", "closed"
        if self.signalled:
            return "stop", self.signalled
        if self.sensor is not None and self.sensor.fault.is_set():
            return "fault", self.sensor.fault_reason or "the sensor reported a fault"
        if self.simulated and self.sensor is not None:
            silent = self._twin_silence()
            if silent > self.config.sensor["watchdog_s"]:
                return "fault", f"sensor silent for {silent * 1000:.0f} ms of the twin's clock"
        if len(self.periods) == PACE_WINDOW and np.mean(self.periods) < PACE_TOO_FAST * self.dt:
            return "fault", (
                f"the control loop ticks at {1 / np.mean(self.periods):.0f} Hz, faster than the "
                f"{self.rate:.0f} Hz of [robot] model = {self.config.robot.model}: fix the model"
            )
        return None

    def _twin_silence(self) -> float:
        """Seconds of the twin's clock since the sensor's last sample."""
        assert self.sensor is not None
        received = self.sensor.stats().received
        if received != self.heard[0]:
            self.heard = (received, self.tick)
        return (self.tick - self.heard[1]) * self.dt

    def _tick_forever(self) -> None:
        assert self.backend is not None
        while True:
            t_cycle = self.backend.initPeriod()
            self.tick += 1
            self.ticks.value = self.tick
            now = time.perf_counter()
            period = now - self.last_tick
            self.last_tick = now
            if math.isfinite(period):
                self.periods.append(period)
            stop = self._why_stop()
            if stop is not None:
                self._halt(*stop)
                return
            if (
                self.move is not None
                and self.move.detect
                and self.sensor is not None
                and self.sensor.collision.is_set()
            ):
                self._collide()
            if self.move is None:
                self._commands()
            if self.servoing:
                self._servo(period)
            self.backend.waitPeriod(t_cycle)

    def _servo(self, period: float) -> None:
        assert self.backend is not None
        move = self.move
        pose = self.commanded if move is None else move.targets[move.i]
        r = self.config.robot
        self.backend.servoL(pose.tolist(), SERVO_SPEED, SERVO_ACCELERATION, self.dt, r.lookahead_s, r.gain)
        self.commanded = pose
        self.measured = self._measure()
        self.rows.append((time.time(), pose, self.measured, period))
        if move is not None:
            move.i += 1
            if move.i == len(move.targets):
                self._finish("reached")
        if len(self.rows) >= LOG_BATCH_S * self.rate:
            self._flush(sensor=False)

    def _finish(self, status: Status, reason: str = "") -> None:
        assert self.move is not None
        result = MoveResult(status, self.measured.copy(), self.commanded.copy(), time.time(), reason)
        self.up.put(Reply(self.move.seq, result))
        self.move = None
        self._flush(sensor=True)

    def _collide(self) -> None:
        assert self.sensor is not None
        self._servo_stop()
        self.measured = self._measure()
        t = self.sensor.collision_time or time.time()
        delay = 1e3 * (time.time() - t)
        self.up.put(Event(t, "collision", f"force over the threshold; servoStop {delay:.1f} ms later"))
        self._finish("collision")
        self.commanded = self.measured  # the arm stopped there: the next move starts from it

    def _halt(self, kind: str, reason: str) -> None:
        """A stop that ends the process: stop the arm first, then tell the main process."""
        try:
            self._servo_stop()
            self.servo_stopped = True
            self.measured = self._measure()
        finally:
            if kind == "parent":
                self.up.cancel_join_thread()  # nobody will read: do not wait for the pipe at exit
            if self.move is not None:
                self._finish("stopped", reason)
            if kind in ("stop", "fault"):
                self.up.put(Event(time.time(), kind, reason))
                self.up.put(Halted(reason))

    def _commands(self) -> None:
        while self.move is None and self.commands.poll():
            command = self.commands.recv()
            if isinstance(command, MoveCommand):
                self._start_move(command.seq, command.target, command.duration, command.detect)
            elif isinstance(command, CallCommand):
                self._call(command.seq, command.name, command.args)
            elif isinstance(command, FlushCommand):
                self._flush(sensor=True)
                self.up.put(Reply(command.seq, None))

    def _start_move(self, seq: int, target: np.ndarray, duration: float, detect: bool) -> None:
        r = self.config.robot
        path = Interpolator(self.commanded, target, duration, r.max_linear_speed, r.max_angular_speed)
        targets = path.ticks(self.dt)
        try:
            self.workspace.check(targets, what="interpolated servo target")
        except WorkspaceError as e:
            x, y, z = self.commanded[:3]
            where = f"the path from the current pose ({x:.4f}, {y:.4f}, {z:.4f}) m leaves the box"
            self.up.put(Refused(seq, f"{where}: {e}"))
            return
        if self.sensor is not None:
            if detect:
                self.sensor.rearm()
            self.sensor.armed = detect
        self.move = _Move(seq, targets, detect)
        self.servoing = True

    def _call(self, seq: int, name: str, args: tuple) -> None:
        method = None if name.startswith("_") or name in _LOOP_METHODS else getattr(self.backend, name, None)
        if not callable(method):
            self.up.put(CallFailed(seq, f"the robot backend has no callable {name!r} (or the loop owns it)"))
            return
        try:
            value = method(*args)
        except Exception as e:
            self.up.put(CallFailed(seq, f"{name} failed: {type(e).__name__}: {one_line(e)}"))
            return
        self.up.put(Reply(seq, value))

    def _flush(self, sensor: bool) -> None:
        if self.rows:
            t, commanded, measured, period = zip(*self.rows, strict=True)
            self.rows = []
            self.up.put(
                Ticks(
                    {
                        "t": np.array(t),
                        "commanded": np.array(commanded),
                        "measured": np.array(measured),
                        "period": np.array(period),
                    }
                )
            )
        if sensor and self.sensor is not None:
            self.up.put(SensorLog(self.sensor.drain()))

    def _shutdown(self) -> None:
        """servoStop → stopScript → disconnect, each tried whatever the others did; then the sensor."""
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a hung shutdown may still be killed
        if self.backend is not None:
            steps = [("stopScript", ()), ("disconnect", ())]
            if not self.servo_stopped:
                steps.insert(0, ("servoStop", (SERVO_STOP_DECELERATION,)))
            for name, args in steps:
                try:
                    getattr(self.backend, name)(*args)
                except Exception as e:
                    self.up.put(Event(time.time(), "error", f"{name} failed: {one_line(e)}"))
        with contextlib.suppress(Exception):
            self._flush(sensor=True)
        if self.sensor is not None:
            with contextlib.suppress(Exception):
                self.sensor.close()


def control_process(
    config: DeployConfig,
    backend_factory: Callable[[], Backend],
    sensor_factory: Callable[[], SensorLike] | None,
    link: tuple,
    parent_pid: int,
    simulated: bool = False,
) -> None:
    """The control process's entry point (module level, so that spawn can find it). `link` holds the
    command pipe's reading end, the reply queue, the stop and closing events, the stop reason and
    the tick count (the twin's clock)."""
    _Loop(config, link, parent_pid, simulated).run(backend_factory, sensor_factory)
