"""The digital twin: a simulated UR5 and a world that pushes back, for `deploy --robot sim`.

`SimRobot` offers the same calls as the ur_rtde backend, so the controller, its control loop,
its workspace checks and its stop path run unchanged. Its tool tracks the servo targets with
a first-order lag, as a servoL with lookahead does. A world thread turns the tool's pose into
the force a load cell on the knife would read — the flesh's drag on the immersed part of the
blade, and a stiff spring once the blade presses into the core — adds the sensor's noise, a
slow drift and the Wi-Fi latency, and publishes it as `FORCE` messages, signed with the
`[sensor]` key file (the one link key the twin server also signs its samples with), to a separate
`roboninja sensor serve --source twin` process. The collision comes back only through that
server, the UDP protocol, the client's tare, filter, threshold and watchdog — never directly —
so the twin exercises the whole deploy path, and killing the server stops the robot as on the
real hardware.
"""

from __future__ import annotations

import collections
import socket
import threading
import time
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import shapely
from scipy.spatial.transform import Rotation

from ninja_cli import kinematics
from ninja_cli.config import SceneConfig
from ninja_cli.hardware import protocol
from ninja_cli.hardware.calibration import DeployConfig, Transform, TwinConfig


class ContactModel:
    """The load-cell force (N) of a knife pose (scene units) against one core."""

    def __init__(self, scene: SceneConfig, config: TwinConfig, meters_per_unit: float) -> None:
        self.scene, self.config, self.mm_per_unit = scene, config, 1000.0 * meters_per_unit
        self.core: shapely.Polygon | None = None
        self.boundary = None
        (x0, y0), (x1, y1) = scene.meat_lower, scene.meat_upper
        self.flesh = shapely.box(x0, y0, x1, y1)

    def set_core(self, contour: np.ndarray | None) -> None:
        self.core = None if contour is None else shapely.Polygon(np.asarray(contour, np.float64))
        self.boundary = None if self.core is None else self.core.boundary
        if self.core is not None:
            shapely.prepare(self.core)

    def force(self, pose: np.ndarray) -> float:
        """Drag ∝ the immersed fraction of the blade, plus the spring of the deepest blade point in
        the core (its distance to the contour)."""
        blade = shapely.linestrings(
            kinematics.blade_points(np.asarray(pose, np.float64), 2, self.scene.blade_height)
        )
        immersed = shapely.length(shapely.intersection(blade, self.flesh)) / self.scene.blade_height
        f = self.config.flesh_force_n * float(immersed)
        if self.core is not None and shapely.intersects(blade, self.core):
            pts = kinematics.blade_points(np.asarray(pose, np.float64), 9, self.scene.blade_height)
            inside = shapely.contains_xy(self.core, pts[:, 0], pts[:, 1])
            if inside.any():
                depth = shapely.distance(self.boundary, shapely.points(pts[inside])).max()
                f += self.config.core_stiffness_n_per_mm * float(depth) * self.mm_per_unit
        return f


def _track(actual: np.ndarray, target: np.ndarray, alpha: float) -> np.ndarray:
    """Move a pose6 the fraction `alpha` of the way to `target`: linearly in position, along the
    shortest rotation in orientation. (The blade's orientation is a half turn, where rotation
    vectors flip sign: interpolating their components would swing the tool through 180°.)"""
    ra, rt = Rotation.from_rotvec(actual[3:]), Rotation.from_rotvec(target[3:])
    turned = ra * Rotation.from_rotvec(alpha * (ra.inv() * rt).as_rotvec())
    return np.concatenate([actual[:3] + alpha * (target[:3] - actual[:3]), turned.as_rotvec()])


class SimRobot:
    """A simulated arm with ur_rtde's calls (see the module docstring); built in the control process."""

    def __init__(self, config: DeployConfig, scene: SceneConfig, world: TwinConfig) -> None:
        self.rate = config.robot.rate_hz
        self.world = world
        self.scene = scene
        self.transform_config = config.transform
        self.transform = Transform(config.transform)
        self.contact = ContactModel(scene, world, config.transform.meters_per_unit)
        start = kinematics.start_pose(scene)
        self.target = self.transform.scene_to_robot(start)[0]
        self.actual = self.target.copy()
        self.calls: list[str] = []
        self.lock = threading.Lock()
        self.running = True
        self.rng = np.random.default_rng(world.seed)
        self.link = protocol.Link(protocol.read_key(config.sensor.get("key_file")))
        self.socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.thread = threading.Thread(target=self._world_loop, name="twin-world", daemon=True)
        self.thread.start()

    def set_core(self, contour: np.ndarray | None, angle_deg: float = 0.0) -> None:
        """Load the core the next cut meets, and the direction the cut comes from."""
        with self.lock:
            self.contact.set_core(contour)
            self.transform = Transform(self.transform_config, angle_deg)

    def _world_loop(self) -> None:
        period = 1.0 / self.world.publish_hz
        delayed: collections.deque[tuple[float, float]] = collections.deque()
        t0 = last = time.perf_counter()
        seq = 0
        while self.running:
            now = time.perf_counter()
            with self.lock:
                alpha = 1.0 if self.world.lag_s == 0 else min(1.0, (now - last) / self.world.lag_s)
                self.actual = _track(self.actual, self.target, alpha)
                pose = self.transform.robot_to_scene(self.actual)[0]
                f = self.contact.force(pose)
            last = now
            f += self.world.drift_n_per_s * (now - t0) + self.world.noise_n * self.rng.standard_normal()
            delayed.append((now + self.world.latency_s, f))
            while delayed and delayed[0][0] <= now:
                _, out = delayed.popleft()
                self.socket.sendto(
                    self.link.force(seq, time.time(), out),
                    (self.world.force_host, self.world.force_port),
                )
                seq += 1
            time.sleep(max(0.0, period - (time.perf_counter() - now)))

    # the ur_rtde calls the controller makes
    def servoL(self, pose, speed, acceleration, time_, lookahead_time, gain) -> bool:
        with self.lock:
            self.target = np.asarray(pose, np.float64).copy()
        return True

    def servoStop(self, a: float = 10.0) -> bool:
        with self.lock:
            self.target = self.actual.copy()
        self.calls.append("servoStop")
        return True

    def stopScript(self) -> None:
        self.calls.append("stopScript")

    def disconnect(self) -> None:
        self.running = False
        self.thread.join(timeout=1.0)
        self.socket.close()
        self.calls.append("disconnect")

    def getActualTCPPose(self) -> list[float]:
        with self.lock:
            return self.actual.tolist()

    def setTcp(self, pose) -> bool:
        self.calls.append("setTcp")
        return True

    def setPayload(self, mass, cog) -> bool:
        self.calls.append("setPayload")
        return True

    def initPeriod(self) -> float:
        return time.perf_counter()

    def waitPeriod(self, t_start: float) -> None:
        time.sleep(max(0.0, t_start + 1.0 / self.rate - time.perf_counter()))


@dataclass(frozen=True)
class TwinFactory:
    """Builds a `SimRobot` inside the control process (picklable, as the spawn start method needs).
    `simulated`: the controller times this robot's deadlines on the twin's clock, not wall time."""

    simulated: ClassVar[bool] = True
    config: DeployConfig
    scene: SceneConfig
    world: TwinConfig

    def __call__(self) -> SimRobot:
        return SimRobot(self.config, self.scene, self.world)
