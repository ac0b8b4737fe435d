"""The UR5 controller: a servo loop in its own process, with a stop path that never waits on the policy.

The main process holds torch and Taichi, so the loop runs in a *spawned* process at the RTDE
rate (125 Hz on a CB3, 500 Hz on an e-Series). Each tick it sends one `servoL` target,
interpolated (linear in position, slerp in rotation) from the last *commanded* pose — not the
measured one, which would feed the tracking error back as jitter — with every segment
stretched so that neither `max_linear_speed` nor `max_angular_speed` is exceeded. Every target
is checked against the workspace box before the first one of a move is sent.

Each tick, before it sends anything, the loop checks: a stop requested by the main process
(a shared event, not a queued message), the sensor's watchdog fault, the sensor's collision
(while the move detects), a SIGINT, and whether the main process is still alive. A collision
ends the move with `servoStop()` and the loop goes on (the policy reacts to it); every other
stop shuts the arm down. On every way out of the process — a normal close, an exception,
Ctrl-C or SIGTERM, an operator stop, a silent sensor, the main process dying — the order is
`servoStop()` → `stopScript()` → `disconnect()`, each attempted even when an earlier one raised.

The real arm's deadlines (a move's, the sensor's silence) are wall time; the digital twin's run
on its own clock, the loop's ticks, so a loaded machine that stalls the twin does not stop it
(see `controller`).

ur_rtde is imported only inside `RTDEBackend`, so the digital twin and the tests need none.

The pieces: `backend` (the robot and the sensor behind the loop), `interpolator`, `messages`
(what the two processes say to each other), `servo_loop` (the control process) and `controller`
(the main process's side).
"""

from ninja_cli.hardware.ur5.backend import Backend, RTDEBackend, RTDEFactory, SensorFactory, SensorLike
from ninja_cli.hardware.ur5.controller import Controller
from ninja_cli.hardware.ur5.interpolator import Interpolator
from ninja_cli.hardware.ur5.messages import MoveResult, Status

__all__ = [
    "Backend",
    "Controller",
    "Interpolator",
    "MoveResult",
    "RTDEBackend",
    "RTDEFactory",
    "SensorFactory",
    "SensorLike",
    "Status",
]
