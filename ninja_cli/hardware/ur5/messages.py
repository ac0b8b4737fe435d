"""What the main process and the control process say to each other: typed messages, as the UDP
protocol beside them is, not tagged tuples.

Commands go down a pipe (main → loop), each with the sequence number its reply carries back;
reports come up a queue (loop → main): replies, log batches and stops. Every message pickles (the
control process is spawned). Poses are (6,) arrays: position in m, rotation vector in rad.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

Status = Literal["reached", "collision", "stopped"]


@dataclass(frozen=True)
class MoveResult:
    """How a move ended: `pose` is the measured TCP then, `commanded` the last servo target sent."""

    status: Status
    pose: np.ndarray
    commanded: np.ndarray
    t_end: float  # unix time, s
    reason: str = ""


# --- commands (main → loop)


@dataclass(frozen=True)
class MoveCommand:
    """Servo to `target` over at least `duration` s; with `detect`, a collision ends the move."""

    seq: int
    target: np.ndarray
    duration: float
    detect: bool


@dataclass(frozen=True)
class CallCommand:
    """Call the backend's `name(*args)` in the control process (the loop's own calls refused)."""

    seq: int
    name: str
    args: tuple


@dataclass(frozen=True)
class FlushCommand:
    """Send the tick rows and the sensor's samples logged so far."""

    seq: int


Command = MoveCommand | CallCommand | FlushCommand


# --- reports (loop → main)


@dataclass(frozen=True)
class Ready:
    """The loop is connected and servoing from `pose`, the measured TCP."""

    pose: np.ndarray


@dataclass(frozen=True)
class Reply:
    """The answer to command `seq`: a MoveResult, a backend call's value, or None for a flush."""

    seq: int
    value: Any


@dataclass(frozen=True)
class Refused:
    """Move `seq` was not started: its interpolated path leaves the workspace box."""

    seq: int
    reason: str


@dataclass(frozen=True)
class CallFailed:
    """Call `seq` raised, or named nothing the backend may be asked for."""

    seq: int
    reason: str


@dataclass(frozen=True)
class Event:
    """A line of the run's event log: a collision, stop, fault or error at unix time `t`."""

    t: float
    kind: str
    detail: str

    def as_row(self) -> tuple[float, str, str]:
        return (self.t, self.kind, self.detail)


@dataclass(frozen=True)
class Ticks:
    """Tick rows since the last batch: t, commanded (N, 6), measured (N, 6), period (s)."""

    rows: dict[str, np.ndarray]


@dataclass(frozen=True)
class SensorLog:
    """The sensor client's samples since the last batch (its `drain()`)."""

    data: dict[str, np.ndarray]


@dataclass(frozen=True)
class Halted:
    """A stop that ends the control process (operator, fault); the arm is already stopped."""

    reason: str


@dataclass(frozen=True)
class Failed:
    """The control process failed (it could not connect, a call raised) and is shutting down."""

    reason: str


Report = Ready | Reply | Refused | CallFailed | Event | Ticks | SensorLog | Halted | Failed


def one_line(e: BaseException) -> str:
    """An exception's message on one line, or its type's name when it has none."""
    text = " ".join(str(e).split())
    return text or type(e).__name__
