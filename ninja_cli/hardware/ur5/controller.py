"""The main process's side: spawns the control process, sends it commands, files what it
reports, and turns stops and failures into NinjaErrors.

The real arm's deadlines are wall time, and strict: a move that is late is a loop that is not
in control, so it is stopped. The digital twin's (a backend factory with `simulated = True`)
run on the twin's clock instead — the control loop's ticks × 1/rate, shared by the control
process — because the simulated arm only moves on a tick: a machine too loaded to run the
control process for a while (318 ms seen with a load average of 6 on 2 cores) stalls the arm
with it, and that is no reason to stop a simulation. Raising the twin's priority instead would
need root (or CAP_SYS_NICE). A freeze of more than `[sensor] stuck_samples` server periods still
stops the twin: the server repeats the frozen world's last force, a flat line."""

from __future__ import annotations

import atexit
import contextlib
import math
import multiprocessing as mp
import os
import queue
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ninja_cli.errors import NinjaError
from ninja_cli.hardware.calibration import DeployConfig, Workspace, WorkspaceError
from ninja_cli.hardware.ur5.backend import Backend, SensorFactory, SensorLike
from ninja_cli.hardware.ur5.interpolator import Interpolator
from ninja_cli.hardware.ur5.messages import (
    CallCommand,
    CallFailed,
    Command,
    Event,
    Failed,
    FlushCommand,
    Halted,
    MoveCommand,
    MoveResult,
    Ready,
    Refused,
    Report,
    SensorLog,
    Ticks,
)
from ninja_cli.hardware.ur5.servo_loop import control_process

START_TIMEOUT_MARGIN_S = 30.0  # spawning and importing the control process, on top of the connect
CLOSE_GRACE_S = 3.0  # how long close() waits for the shutdown before it terminates the process
_REASON_BYTES = 512
TWIN_STALL_S = 5.0  # wall time without a tick of the twin's loop: hung, not slow


class Controller:
    """Drives the arm through a control process; see the module docstring.

    Use as `with Controller(config, RTDEFactory(ip, timeout), SensorFactory(params)) as c:
    c.move(pose6)`. After a stop that is not a collision (an operator stop, a silent sensor, an
    error), every further move raises a NinjaError with the first reason until `close()`.

    Over the twin, the load-cell client's own wall-clock watchdog only catches a twin stalled for
    `TWIN_STALL_S`; the loop times `[sensor] watchdog_s` of silence on the twin's clock.
    """

    def __init__(
        self,
        config: DeployConfig,
        backend_factory: Callable[[], Backend],
        sensor_factory: Callable[[], SensorLike] | None = None,
    ) -> None:
        self.config = config
        self.workspace = Workspace(config.workspace)
        self.simulated = bool(getattr(backend_factory, "simulated", False))
        if self.simulated and isinstance(sensor_factory, SensorFactory):
            watchdog = max(float(sensor_factory.params.get("watchdog_s", 0.0)), TWIN_STALL_S)
            sensor_factory = SensorFactory({**sensor_factory.params, "watchdog_s": watchdog})
        self._backend_factory, self._sensor_factory = backend_factory, sensor_factory
        self._ctx = mp.get_context("spawn")  # the main process holds torch and Taichi: fork is unsafe
        self._proc: Any = None
        self._fault: str | None = None
        self._closed = False
        self._seq = 0
        self._commanded = np.zeros(6)
        self._ticks: list[dict[str, np.ndarray]] = []
        self._sensor_log: list[dict[str, np.ndarray]] = []
        self._events: list[tuple[float, str, str]] = []

    @property
    def pid(self) -> int | None:
        """The control process's id (None before start)."""
        return None if self._proc is None else self._proc.pid

    @property
    def fault(self) -> str | None:
        """The first reason the controller stopped for good, or None."""
        return self._fault

    def start(self, timeout: float | None = None) -> None:
        """Spawn the control process and wait until it has connected, set the TCP and payload, and
        started the sensor; its error comes back as a NinjaError."""
        if self._proc is not None or self._closed:
            raise NinjaError("this controller was started before; make a new one")
        ctx = self._ctx
        reader, self._commands = ctx.Pipe(duplex=False)
        self._up = ctx.Queue()
        self._stop, self._closing = ctx.Event(), ctx.Event()
        self._reason = ctx.Array("c", _REASON_BYTES)
        self._tick_count = ctx.Value("q", 0, lock=False)  # written by the control loop only
        self._proc = ctx.Process(
            target=control_process,
            args=(
                self.config,
                self._backend_factory,
                self._sensor_factory,
                (reader, self._up, self._stop, self._closing, self._reason, self._tick_count),
                os.getpid(),
                self.simulated,
            ),
            name="roboninja-control",
            daemon=True,
        )
        atexit.register(self.close)
        self._proc.start()
        reader.close()
        wait = (
            timeout if timeout is not None else self.config.robot.connect_timeout_s + START_TIMEOUT_MARGIN_S
        )
        try:
            self._commanded = self._wait(None, wait)
        except TimeoutError:
            self.close()
            raise NinjaError(f"the robot control process did not start within {wait:g} s") from None
        except NinjaError:
            self.close()
            raise

    def move(self, target6: np.ndarray, duration: float | None = None, detect: bool = True) -> MoveResult:
        """Servo to `target6` over `duration` s (default `step_duration`; longer if the speed caps need
        it); with `detect`, a collision stops the arm and ends the move early."""
        target = np.asarray(target6, dtype=np.float64).reshape(-1)
        if target.shape != (6,):
            raise ValueError(f"a robot pose has 6 numbers, got shape {np.shape(target6)}")
        duration = self.config.robot.step_duration if duration is None else float(duration)
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"a move's duration must be > 0 s, got {duration!r}")
        self._require_running()
        self.workspace.check(target, what="target")
        r = self.config.robot
        expected = Interpolator(
            self._commanded, target, duration, r.max_linear_speed, r.max_angular_speed
        ).duration
        seq = self._send(lambda seq: MoveCommand(seq, target, duration, bool(detect)))
        clock = _TwinClock(self._tick_count, 1.0 / r.rate_hz) if self.simulated else time.monotonic
        try:
            message = self._wait(seq, expected + 1.0 + 25.0 / r.rate_hz, clock)
        except TimeoutError:
            self.stop("the control loop did not finish a move in time")
            raise NinjaError(
                f"the robot did not finish a {expected:.2f} s move in time; stopped it"
            ) from None
        if isinstance(message, Refused):
            raise WorkspaceError(message.reason)
        result: MoveResult = message.value
        self._commanded = result.commanded if result.status == "reached" else result.pose
        if result.status == "stopped":
            self._latch(result.reason)
        return result

    def call(self, name: str, *args: Any) -> Any:
        """`getattr(backend, name)(*args)` in the control process (the twin's `set_core`, say);
        its result must pickle. The loop's own calls (servoL, servoStop, …) are refused."""
        self._require_running()
        seq = self._send(lambda seq: CallCommand(seq, name, args))
        try:
            message = self._wait(seq, 60.0)
        except TimeoutError:
            raise NinjaError(f"the robot backend's {name} did not return within 60 s") from None
        if isinstance(message, CallFailed):
            raise NinjaError(message.reason)
        return message.value

    def stop(self, reason: str = "stopped by the operator") -> None:
        """Stop the arm now (from any thread; the control process sees it within a tick) and refuse
        further moves."""
        if self._proc is not None:
            with self._reason.get_lock():
                if not self._reason.value:
                    self._reason.value = reason.encode("utf-8")[: _REASON_BYTES - 1]
            self._stop.set()
        self._latch(reason)

    def log(self) -> dict[str, Any]:
        """What the control process streamed since the last call: tick_t, tick_commanded (N, 6),
        tick_measured (N, 6), tick_period (s since the previous tick; NaN for the loop's first), sensor_<field> (the sensor's drain), and events
        [(t, kind, detail)] for collisions, stops, faults and errors."""
        if self._proc is not None and self._proc.is_alive():
            if self._fault is None and not self._closed:
                with contextlib.suppress(NinjaError, TimeoutError):
                    self._wait(self._send(FlushCommand), 5.0)
            if self._fault is not None:  # the process flushes before it exits after a stop
                self._join(5.0)
        self._drain()
        ticks, self._ticks = self._ticks, []
        sensor, self._sensor_log = self._sensor_log, []
        events, self._events = self._events, []
        out: dict[str, Any] = {
            "tick_t": _cat([b["t"] for b in ticks], (0,)),
            "tick_commanded": _cat([b["commanded"] for b in ticks], (0, 6)),
            "tick_measured": _cat([b["measured"] for b in ticks], (0, 6)),
            "tick_period": _cat([b["period"] for b in ticks], (0,)),
        }
        for key in dict.fromkeys(k for batch in sensor for k in batch):
            out[f"sensor_{key}"] = np.concatenate([b[key] for b in sensor if key in b])
        out["events"] = events
        return out

    def close(self) -> None:
        """Stop and shut the arm down, end the control process (terminating it if it hangs); idempotent."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        if self._proc is None:
            return
        self._closing.set()
        self._join(CLOSE_GRACE_S)
        if self._proc.is_alive():
            self._proc.terminate()  # SIGTERM unwinds a blocked call into the shutdown
            self._join(CLOSE_GRACE_S)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(1.0)
        self._drain()
        with contextlib.suppress(OSError):
            self._commands.close()

    def __enter__(self) -> Controller:
        if self._proc is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the main process's side of the link

    def _latch(self, reason: str) -> None:
        if self._fault is None:
            self._fault = reason

    def _require_running(self) -> None:
        if self._closed:
            raise NinjaError("the controller is closed")
        if self._proc is None:
            raise NinjaError("the controller is not started: call start() first")
        self._drain()
        if self._fault is not None:
            raise NinjaError(f"the robot was stopped earlier: {self._fault}")

    def _send(self, command: Callable[[int], Command]) -> int:
        """Send the command made for the next sequence number; that number, which its reply carries."""
        self._seq += 1
        try:
            self._commands.send(command(self._seq))
        except OSError:
            self._latch("the control process is gone")
            raise NinjaError("the robot control process is gone") from None
        return self._seq

    def _take(self, message: Report) -> bool:
        """File a log message or a stop; True when `message` is something else (a reply)."""
        if isinstance(message, Ticks):
            self._ticks.append(message.rows)
        elif isinstance(message, SensorLog):
            self._sensor_log.append(message.data)
        elif isinstance(message, Event):
            self._events.append(message.as_row())
        elif isinstance(message, Halted | Failed):
            self._latch(message.reason)
            return True
        else:
            return True
        return False

    def _drain(self) -> None:
        while True:
            try:
                message = self._up.get_nowait()
            except (queue.Empty, OSError, ValueError):
                return
            self._take(message)

    def _wait(self, seq: int | None, timeout: float, clock: Callable[[], float] = time.monotonic) -> Any:
        """The reply to command `seq` (None: the ready pose); TimeoutError after `timeout` s of `clock`."""
        deadline = clock() + timeout
        while True:
            try:
                message = self._up.get(timeout=0.05)
            except queue.Empty:
                if not self._proc.is_alive():
                    self._drain()
                    self._latch(f"the robot control process exited (code {self._proc.exitcode})")
                    raise NinjaError(self._fault) from None
                message = None
            if message is None or not self._take(message):
                if clock() > deadline:
                    raise TimeoutError
                continue
            if isinstance(message, Halted | Failed):
                raise NinjaError(message.reason)
            if seq is None and isinstance(message, Ready):
                return message.pose
            if seq is not None and getattr(message, "seq", None) == seq:
                return message

    def _join(self, timeout: float) -> None:
        """Wait for the control process to exit, reading what it sends (its queue must empty first)."""
        deadline = time.monotonic() + timeout
        while self._proc.is_alive() and time.monotonic() < deadline:
            self._drain()
            self._proc.join(0.02)
        self._drain()


class _TwinClock:
    """The twin's time as the main process reads it: the control loop's ticks × `dt`, and infinity
    once the loop has not ticked for `TWIN_STALL_S` of wall time (a hung loop still times out)."""

    def __init__(self, ticks: Any, dt: float) -> None:
        self.ticks, self.dt = ticks, dt
        self.last, self.seen = ticks.value, time.monotonic()

    def __call__(self) -> float:
        n, now = self.ticks.value, time.monotonic()
        if n != self.last:
            self.last, self.seen = n, now
        elif now - self.seen > TWIN_STALL_S:
            return math.inf
        return n * self.dt


def _cat(arrays: list[np.ndarray], empty: tuple[int, ...]) -> np.ndarray:
    return np.concatenate(arrays) if arrays else np.zeros(empty)
