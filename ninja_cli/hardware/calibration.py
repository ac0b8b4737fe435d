"""The deploy config and the calibration between the 2D scene and the UR5's base frame.

Everything the authors' robot code hid as constants (the 0.55 m/unit scale, the blade-axis
coordinate, the 1.1 `glb_scale` about a centre, the alternating ±1 cm and ±5.5 mm offsets) is
a key of `ninja_cli/hardware/configs/ur5.toml` here, validated once at load time so that a typo fails before the
arm moves. With the defaults, a scene pose (x, y, θ) — the knife tip in scene units, y up, the
blade θ radians from vertical — maps to the robot as in the original:

    x = 0.35,  y = −0.55·x_scene − 0.02,  z = 0.55·y_scene + 0.013725,
    orientation = Rx(−θ)·Rz(−π/2)·Rx(π)  (sent as a rotation vector),

then optionally turned about the vertical axis by the cut angle around `rotation_centre`
(counter-clockwise seen from above), for cuts from several directions.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from scipy.spatial.transform import Rotation

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ninja_cli.errors import ConfigError, InputFileError, NinjaError

RATES_HZ = {"cb3": 125.0, "e-series": 500.0}  # the RTDE control rate of each controller generation
CONFIG_DIR = Path(__file__).resolve().parent / "configs"  # packaged, so a wheel install has them too
# The tool orientation of a vertical blade (θ = 0): tool z down, tool x along scene +x (robot −y).
BLADE_BASE = Rotation.from_rotvec([0.0, 0.0, -np.pi / 2]) * Rotation.from_rotvec([np.pi, 0.0, 0.0])


class WorkspaceError(NinjaError):
    """A robot pose lies outside the configured workspace box; nothing was sent."""


# --- field constraints, kept as dataclass metadata so that one validator serves every section


def _number(lo: float, hi: float, *, integer: bool = False) -> dict[str, Any]:
    return {"kind": "int" if integer else "float", "range": (lo, hi)}


def _vector(n: int, lo: float = -2.0, hi: float = 2.0) -> dict[str, Any]:
    return {"kind": "vector", "len": n, "range": (lo, hi)}


def _choice(*options: str) -> dict[str, Any]:
    return {"kind": "choice", "options": options}


def _text() -> dict[str, Any]:
    return {"kind": "text"}


def _angles() -> dict[str, Any]:
    return {"kind": "list", "range": (-90.0, 90.0)}


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _convert(key: str, value: Any, spec: dict[str, Any]) -> Any:
    """`value` in its canonical type (float, int, str or tuple), or ConfigError naming `key`."""
    kind = spec["kind"]
    lo, hi = spec.get("range", (-math.inf, math.inf))
    if kind == "text":
        if not isinstance(value, str) or not value.strip():
            raise ConfigError(f"{key} must be a non-empty string, got {value!r}")
        return value
    if kind == "choice":
        if value not in spec["options"]:
            raise ConfigError(f"{key} must be one of {', '.join(spec['options'])}, got {value!r}")
        return value
    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool) or not lo <= value <= hi:
            raise ConfigError(f"{key} must be an integer in [{lo}, {hi}], got {value!r}")
        return value
    if kind == "float":
        if not _is_number(value) or not lo <= value <= hi:
            raise ConfigError(f"{key} must be a number in [{lo}, {hi}], got {value!r}")
        return float(value)
    items = list(value) if isinstance(value, list | tuple) else None
    if kind == "vector" and (items is None or len(items) != spec["len"]):
        raise ConfigError(f"{key} must be a list of {spec['len']} numbers, got {value!r}")
    if kind == "list" and not items:
        raise ConfigError(f"{key} must be a non-empty list of numbers, got {value!r}")
    if not all(_is_number(v) and lo <= v <= hi for v in items):
        raise ConfigError(f"{key} must hold numbers in [{lo}, {hi}], got {value!r}")
    return tuple(float(v) for v in items)


class _Section:
    """Normalizes and validates every field from its metadata (on load and on `replace`)."""

    section: ClassVar[str]

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = _convert(f"{self.section}.{f.name}", getattr(self, f.name), f.metadata)
            object.__setattr__(self, f.name, value)


@dataclass(frozen=True)
class RobotConfig(_Section):
    """How to reach the arm and how its servo loop runs (`[robot]`)."""

    section: ClassVar[str] = "robot"
    ip: str = field(default="192.168.0.139", metadata=_text())
    model: str = field(default="cb3", metadata=_choice(*RATES_HZ))
    lookahead_s: float = field(default=0.1, metadata=_number(0.03, 0.2))  # ur_rtde's documented range
    gain: float = field(default=300.0, metadata=_number(100.0, 2000.0))
    max_linear_speed: float = field(default=0.25, metadata=_number(1e-3, 1.0))  # m/s
    max_angular_speed: float = field(default=0.16, metadata=_number(1e-3, 3.0))  # rad/s
    tcp: tuple[float, ...] = field(
        default=(0.0, 0.0, 0.087, 0.063, 0.0, 0.0), metadata=_vector(6, -np.pi, np.pi)
    )
    payload_kg: float = field(default=1.0, metadata=_number(0.0, 5.0))  # the UR5's rated payload is 5 kg
    payload_cog: tuple[float, ...] = field(default=(0.0, -0.05, 0.05), metadata=_vector(3, -0.5, 0.5))
    step_duration: float = field(default=0.5, metadata=_number(0.01, 10.0))  # s per policy step
    reset_duration: float = field(default=1.5, metadata=_number(0.01, 60.0))
    connect_timeout_s: float = field(default=5.0, metadata=_number(0.1, 120.0))

    @property
    def rate_hz(self) -> float:
        return RATES_HZ[self.model]


@dataclass(frozen=True)
class TransformConfig(_Section):
    """Scene units → robot base frame (`[transform]`); see the module docstring."""

    section: ClassVar[str] = "transform"
    meters_per_unit: float = field(default=0.55, metadata=_number(1e-3, 2.0))
    origin: tuple[float, ...] = field(default=(0.35, -0.02, 0.013725), metadata=_vector(3))  # scene (0, 0), m
    cut_angle_deg: float = field(default=0.0, metadata=_number(-90.0, 90.0))
    rotation_centre: tuple[float, ...] = field(default=(0.535, -0.3), metadata=_vector(2))  # x, y in m
    # Not a [transform] key: DeployConfig copies [slicing] amplitude here, so that a Transform built
    # from `config.transform` knows the stroke.
    slicing_amplitude: float = field(default=0.0, metadata={**_number(0.0, 0.02), "derived": True})


@dataclass(frozen=True)
class WorkspaceConfig(_Section):
    """The axis-aligned box (m, robot base frame) every servo target must lie in (`[workspace]`).

    The defaults hold the scene window x ∈ [0.3, 0.7], y ∈ [0, 0.3] at the default transform for
    every cut angle within ±90° and a slicing stroke of the original's 5.5 mm, with ~2 cm to
    spare; at the bottom they stop 1.2 mm below scene y = 0, above the board.
    """

    section: ClassVar[str] = "workspace"
    min: tuple[float, ...] = field(default=(0.29, -0.54, 0.0125), metadata=_vector(3))
    max: tuple[float, ...] = field(default=(0.67, -0.055, 0.2), metadata=_vector(3))

    def __post_init__(self) -> None:
        super().__post_init__()
        for axis, lo, hi in zip("xyz", self.min, self.max, strict=True):
            if not lo < hi:
                raise ConfigError(f"workspace.min {axis} = {lo} must be below workspace.max {axis} = {hi}")
        if self.min[2] < 0:
            raise ConfigError(f"workspace.min z = {self.min[2]} m is below the robot's base plane (z = 0)")


@dataclass(frozen=True)
class CutConfig(_Section):
    """When a cut ends and what follows it (`[cut]`)."""

    section: ClassVar[str] = "cut"
    terminate_height: float = field(default=0.0175, metadata=_number(0.0, 0.5))  # m: the printed base
    angles_deg: tuple[float, ...] = field(default=(0.0,), metadata=_angles())
    retreat: tuple[float, ...] = field(default=(0.0, 0.05, 0.0), metadata=_vector(3, -0.2, 0.2))  # m


@dataclass(frozen=True)
class SlicingConfig(_Section):
    """Back-and-forth strokes along the blade during forward moves (`[slicing]`)."""

    section: ClassVar[str] = "slicing"
    amplitude: float = field(default=0.0, metadata=_number(0.0, 0.02))  # m; 0 = off
    strokes_per_step: int = field(default=1, metadata=_number(1, 20, integer=True))


@dataclass(frozen=True)
class TwinConfig(_Section):
    """The digital twin's world: its contact force and the sensor's imperfections (`[twin]`)."""

    section: ClassVar[str] = "twin"
    force_host: str = field(default="127.0.0.1", metadata=_text())  # `sensor serve --source twin`
    force_port: int = field(default=23334, metadata=_number(1, 65535, integer=True))
    publish_hz: float = field(default=500.0, metadata=_number(1.0, 5000.0))  # how often the world reports
    flesh_force_n: float = field(default=2.0, metadata=_number(0.0, 1000.0))  # drag, whole blade in flesh
    core_stiffness_n_per_mm: float = field(default=20.0, metadata=_number(1e-3, 1e4))
    noise_n: float = field(default=0.15, metadata=_number(0.0, 100.0))  # white noise, standard deviation
    drift_n_per_s: float = field(default=0.02, metadata=_number(-100.0, 100.0))  # the zero's slow drift
    latency_s: float = field(default=0.01, metadata=_number(0.0, 1.0))  # pose → reading leaving the sensor
    lag_s: float = field(default=0.02, metadata=_number(0.0, 1.0))  # the tool's lag behind its target
    seed: int = field(default=0, metadata=_number(0, 2**63 - 1, integer=True))


SECTIONS: dict[str, type[_Section]] = {
    c.section: c
    for c in (RobotConfig, TransformConfig, WorkspaceConfig, CutConfig, SlicingConfig, TwinConfig)
}


@dataclass(frozen=True)
class DeployConfig:
    """Everything `deploy` needs besides the policy; `load_config` builds it from TOML."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    transform: TransformConfig = field(default_factory=TransformConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    cut: CutConfig = field(default_factory=CutConfig)
    slicing: SlicingConfig = field(default_factory=SlicingConfig)
    twin: TwinConfig = field(default_factory=TwinConfig)
    sensor: dict[str, Any] = field(default_factory=lambda: _sensor({}, "the defaults"))  # SensorConfig's

    def __post_init__(self) -> None:
        if self.transform.slicing_amplitude != self.slicing.amplitude:
            synced = dataclasses.replace(self.transform, slicing_amplitude=self.slicing.amplitude)
            object.__setattr__(self, "transform", synced)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values, keyed as in the TOML file (for run logs)."""
        out: dict[str, Any] = {}
        for name in SECTIONS:
            section = getattr(self, name)
            out[name] = {
                f.name: list(v) if isinstance(v := getattr(section, f.name), tuple) else v
                for f in dataclasses.fields(section)
                if not f.metadata.get("derived")
            }
        out["sensor"] = dict(self.sensor)
        return out


def default_config_path(robot: str) -> Path:
    """The documented config shipped in `ninja_cli/hardware/configs/` for `ur5` or `sim`."""
    if robot not in ("ur5", "sim"):
        raise ConfigError(f"no default config for robot {robot!r}; pass --config")
    return CONFIG_DIR / f"{robot}.toml"


def _sensor(table: Any, where: str) -> dict[str, Any]:
    """The [sensor] table, handed to the client's `SensorConfig`: checked by building one now, so that
    a typo fails before the arm moves."""
    from ninja_cli.hardware.sensor import SensorConfig as cls

    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [sensor] must be a table, got {table!r}")
    for key, value in table.items():
        if not isinstance(value, str | int | float | bool):
            raise ConfigError(f"{where}: sensor.{key} must be a number, string or boolean, got {value!r}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key sensor.{unknown[0]} (known: {', '.join(sorted(known))})")
    try:
        full = cls(**table)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    return dataclasses.asdict(full)  # every key, defaults included, so a run's log says what was used


def load_config(path: Path | None) -> DeployConfig:
    """Read and validate a deploy config; None gives the defaults."""
    if path is None:
        return DeployConfig()
    where = str(path)
    try:
        data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise InputFileError(f"cannot read the deploy config {where}: {e.strerror or e}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise InputFileError(f"{where} is not valid TOML: {e}") from None
    unknown = sorted(set(data) - {*SECTIONS, "sensor"})
    if unknown:
        raise ConfigError(
            f"{where}: unknown section [{unknown[0]}] (known: {', '.join([*SECTIONS, 'sensor'])})"
        )
    parts: dict[str, Any] = {}
    try:
        for name, cls in SECTIONS.items():
            table = data.get(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"[{name}] must be a table, got {table!r}")
            keys = {f.name for f in dataclasses.fields(cls) if not f.metadata.get("derived")}
            extra = sorted(set(table) - keys)
            if extra:
                raise ConfigError(f"unknown key {name}.{extra[0]} (known: {', '.join(sorted(keys))})")
            parts[name] = cls(**table)
        config = DeployConfig(**parts)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None
    sensor = _sensor(data.get("sensor", {}), where)
    if sensor["key_file"] is not None:  # relative to the config file, as its reader would expect
        sensor["key_file"] = str(Path(path).parent / Path(sensor["key_file"]).expanduser())
    return dataclasses.replace(config, sensor=sensor)


def _rz(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


class Transform:
    """Scene poses (x, y, θ) ↔ robot TCP poses [x, y, z, rx, ry, rz] for one cut angle."""

    def __init__(self, config: TransformConfig | None = None, angle_deg: float | None = None) -> None:
        self.config = config if config is not None else TransformConfig()
        self.angle_deg = float(self.config.cut_angle_deg if angle_deg is None else angle_deg)

    def _angle(self, angle_deg: float | None) -> float:
        return math.radians(self.angle_deg if angle_deg is None else angle_deg)

    def scene_to_robot(self, poses: np.ndarray, angle_deg: float | None = None) -> np.ndarray:
        """(N, 3) or (3,) scene poses → (N, 6) robot poses (m, rotation vector)."""
        p = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"scene poses must be (N, 3) or (3,), got shape {np.shape(poses)}")
        s, (ox, oy, oz) = self.config.meters_per_unit, self.config.origin
        position = np.stack([np.full(len(p), ox), oy - s * p[:, 0], oz + s * p[:, 1]], axis=1)
        zeros = np.zeros(len(p))
        rotation = Rotation.from_rotvec(np.stack([-p[:, 2], zeros, zeros], axis=1)) * BLADE_BASE
        a = self._angle(angle_deg)
        if a != 0.0:
            centre = np.asarray(self.config.rotation_centre)
            position[:, :2] = (position[:, :2] - centre) @ _rz(a).T + centre
            rotation = Rotation.from_rotvec([0.0, 0.0, a]) * rotation
        return np.concatenate([position, rotation.as_rotvec()], axis=1)

    def robot_to_scene(self, poses6: np.ndarray, angle_deg: float | None = None) -> np.ndarray:
        """(N, 6) or (6,) robot poses → (N, 3) scene poses: the exact inverse of `scene_to_robot` for
        poses in the cutting plane; an offset along the blade axis (slicing) is dropped."""
        q = np.atleast_2d(np.asarray(poses6, dtype=np.float64))
        if q.ndim != 2 or q.shape[1] != 6:
            raise ValueError(f"robot poses must be (N, 6) or (6,), got shape {np.shape(poses6)}")
        position, rotation = q[:, :3].copy(), Rotation.from_rotvec(q[:, 3:])
        a = self._angle(angle_deg)
        if a != 0.0:
            centre = np.asarray(self.config.rotation_centre)
            position[:, :2] = (position[:, :2] - centre) @ _rz(-a).T + centre
            rotation = Rotation.from_rotvec([0.0, 0.0, -a]) * rotation
        s, (_, oy, oz) = self.config.meters_per_unit, self.config.origin
        tilt = (rotation * BLADE_BASE.inv()).as_matrix()  # Rx(−θ) for a pose in the cutting plane
        theta = -np.arctan2(tilt[:, 2, 1], tilt[:, 1, 1])
        return np.stack([(oy - position[:, 1]) / s, (position[:, 2] - oz) / s, theta], axis=1)

    def blade_axis(self, angle_deg: float | None = None) -> np.ndarray:
        """The unit vector (robot frame) along the blade's long axis: robot x, turned with the cut."""
        a = self._angle(angle_deg)
        return np.array([math.cos(a), math.sin(a), 0.0])

    def slicing_offset(self, k: int) -> np.ndarray:
        """The robot-frame offset of slicing stroke `k`: +amplitude on even strokes, −amplitude on odd
        ones, along the blade axis (zeros when slicing is off)."""
        amplitude = self.config.slicing_amplitude
        if amplitude == 0.0:
            return np.zeros(3)
        return (amplitude if k % 2 == 0 else -amplitude) * self.blade_axis()


class Workspace:
    """The axis-aligned safety box every commanded position must lie in."""

    def __init__(self, config: WorkspaceConfig | None = None) -> None:
        self.config = config if config is not None else WorkspaceConfig()
        self.lo, self.hi = np.asarray(self.config.min), np.asarray(self.config.max)

    def contains(self, poses6: np.ndarray) -> np.ndarray:
        """(N,) bool for (N, 6) poses (or (6,)): is each position inside the box (NaN is not)?"""
        xyz = np.atleast_2d(np.asarray(poses6, dtype=np.float64))[:, :3]
        return np.all((xyz >= self.lo) & (xyz <= self.hi), axis=1)

    def check(self, poses6: np.ndarray, what: str = "pose") -> None:
        """Raise WorkspaceError naming the first pose outside the box."""
        inside = self.contains(poses6)
        if inside.all():
            return
        i = int(np.argmin(inside))
        xyz = np.atleast_2d(np.asarray(poses6, dtype=np.float64))[i, :3]
        label = what if np.ndim(poses6) == 1 else f"{what} {i}"
        raise WorkspaceError(
            f"{label} at ({xyz[0]:.4f}, {xyz[1]:.4f}, {xyz[2]:.4f}) m is outside the workspace box "
            f"min {list(self.config.min)} max {list(self.config.max)}; nothing was sent"
        )
