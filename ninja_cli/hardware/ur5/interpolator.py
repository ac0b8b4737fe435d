"""One servo segment: linear in position, slerp in rotation, stretched to the speed caps."""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


class Interpolator:
    """One segment from `start` to `target` (poses6: m, rotation vector): linear in position, slerp in
    rotation, lasting `duration` s or longer, as long as the speed caps need."""

    def __init__(
        self,
        start: np.ndarray,
        target: np.ndarray,
        duration: float,
        max_linear_speed: float,
        max_angular_speed: float,
    ) -> None:
        self.start = np.asarray(start, dtype=np.float64).reshape(6).copy()
        self.target = np.asarray(target, dtype=np.float64).reshape(6).copy()
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"a move's duration must be > 0 s, got {duration!r}")
        rotations = Rotation.from_rotvec(np.stack([self.start[3:], self.target[3:]]))
        self.distance = float(np.linalg.norm(self.target[:3] - self.start[:3]))
        self.angle = float((rotations[0].inv() * rotations[1]).magnitude())
        self.requested_duration = float(duration)
        self.duration = max(duration, self.distance / max_linear_speed, self.angle / max_angular_speed)
        self._slerp = Slerp([0.0, 1.0], rotations)

    def pose_at(self, t: float | np.ndarray) -> np.ndarray:
        """The pose (6,) at time `t` s after the start, or (N, 6) for an array of times; exact
        endpoints, held before 0 and after `duration`."""
        s = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)) / self.duration, 0.0, 1.0)
        position = self.start[:3] + s[:, None] * (self.target[:3] - self.start[:3])
        out = np.concatenate([position, self._slerp(s).as_rotvec()], axis=1)
        out[s <= 0.0] = self.start
        out[s >= 1.0] = self.target
        return out[0] if np.ndim(t) == 0 else out

    def ticks(self, dt: float) -> np.ndarray:
        """The servo targets (n, 6) of a loop ticking every `dt` s: the poses at dt, 2·dt, …, the
        last one the target itself."""
        n = max(1, math.ceil(self.duration / dt - 1e-9))
        out = self.pose_at(np.arange(1, n + 1) * dt)
        out[-1] = self.target  # n·dt can fall a rounding error short of the duration
        return out
