"""The robot behind the loop: the `Backend` calls it makes (ur_rtde's, or a fake's), the
sensor it reads, and the picklable factories that build both inside the control process.

ur_rtde is imported only inside `RTDEBackend`, so the digital twin and the tests need none."""

from __future__ import annotations

import contextlib
import threading
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ninja_cli.errors import NinjaError
from ninja_cli.hardware.ur5.messages import one_line

SERVO_STOP_DECELERATION = 10.0  # m/s², ur_rtde's default for servoStop


class Backend(Protocol):
    """The subset of ur_rtde's control and receive interfaces the loop uses."""

    def servoL(
        self,
        pose: list[float],
        speed: float,
        acceleration: float,
        time: float,
        lookahead_time: float,
        gain: float,
    ) -> bool: ...

    def servoStop(self, a: float = 10.0) -> bool: ...

    def stopScript(self) -> None: ...

    def disconnect(self) -> None: ...

    def getActualTCPPose(self) -> list[float]: ...

    def setTcp(self, pose: list[float]) -> bool: ...

    def setPayload(self, mass: float, cog: list[float]) -> bool: ...

    def initPeriod(self) -> Any: ...

    def waitPeriod(self, t_start: Any) -> None: ...


class SensorLike(Protocol):
    """What the loop needs of the load-cell client (`ninja_cli.hardware.sensor.SensorClient`)."""

    armed: bool
    collision: threading.Event
    fault: threading.Event
    fault_reason: str | None
    collision_time: float | None

    def start(self) -> None: ...

    def close(self) -> None: ...

    def rearm(self) -> None: ...

    def drain(self) -> dict[str, np.ndarray]: ...

    def stats(self) -> Any: ...  # `.received`: samples so far (the twin's silence check)


class RTDEBackend:
    """ur_rtde's control and receive interfaces behind the `Backend` calls."""

    def __init__(self, ip: str, connect_timeout_s: float, frequency_hz: float = -1.0) -> None:
        try:
            import rtde_control
            import rtde_receive
        except ImportError:
            raise NinjaError("ur_rtde is not installed: pip install ur_rtde") from None
        done: dict[str, Any] = {}

        def connect() -> None:  # in a thread: the constructors block for as long as the robot is silent
            control = None
            try:
                control = rtde_control.RTDEControlInterface(ip, frequency_hz)
                done["ok"] = (control, rtde_receive.RTDEReceiveInterface(ip, frequency_hz))
            except Exception as e:
                if control is not None:
                    with contextlib.suppress(Exception):
                        control.disconnect()
                done["error"] = e

        thread = threading.Thread(target=connect, name="rtde-connect", daemon=True)
        thread.start()
        thread.join(connect_timeout_s)
        if "ok" not in done:
            why = one_line(done["error"]) if "error" in done else f"no answer within {connect_timeout_s:g} s"
            raise NinjaError(
                f"cannot connect to the UR robot at {ip}: {why} (is it on, in remote control, on this network?)"
            )
        self.control, self.receive = done["ok"]

    def servoL(
        self,
        pose: list[float],
        speed: float,
        acceleration: float,
        time: float,
        lookahead_time: float,
        gain: float,
    ) -> bool:
        return self.control.servoL(pose, speed, acceleration, time, lookahead_time, gain)

    def servoStop(self, a: float = SERVO_STOP_DECELERATION) -> bool:
        return self.control.servoStop(a)

    def stopScript(self) -> None:
        self.control.stopScript()

    def disconnect(self) -> None:
        try:
            self.control.disconnect()
        finally:
            self.receive.disconnect()

    def getActualTCPPose(self) -> list[float]:
        return self.receive.getActualTCPPose()

    def setTcp(self, pose: list[float]) -> bool:
        return self.control.setTcp(pose)

    def setPayload(self, mass: float, cog: list[float]) -> bool:
        return self.control.setPayload(mass, cog)

    def initPeriod(self) -> Any:
        return self.control.initPeriod()

    def waitPeriod(self, t_start: Any) -> None:
        self.control.waitPeriod(t_start)


@dataclass(frozen=True)
class RTDEFactory:
    """Builds an `RTDEBackend` inside the control process (picklable, as spawn needs).

    `frequency_hz` is ur_rtde's control rate; −1 lets ur_rtde pick the robot's own (125 Hz on a
    CB3, 500 Hz on an e-Series). Pass `config.robot.rate_hz` to pace the loop by the config."""

    ip: str
    connect_timeout_s: float
    frequency_hz: float = -1.0

    def __call__(self) -> RTDEBackend:
        return RTDEBackend(self.ip, self.connect_timeout_s, self.frequency_hz)


@dataclass(frozen=True)
class SensorFactory:
    """Builds the load-cell client from the `[sensor]` table inside the control process."""

    params: dict[str, Any]

    def __call__(self) -> SensorLike:
        from ninja_cli.hardware.sensor import SensorClient, SensorConfig

        try:
            config = SensorConfig(**self.params)
        except TypeError as e:
            raise NinjaError(f"[sensor]: {e}") from None
        return SensorClient(config)
