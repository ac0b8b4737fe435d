"""Simulator configuration: material, contact, resolution and the presets that size them.

Quasi-static scaling. The knife moves at 2 units/s (0.004 per 2 ms action), 1/37 of the
material's P-wave speed. The number of substeps an action needs is step/(Mach·CFL·dx), so
what costs time is how far below the wave speed the knife moves, not the stiffness itself.
Presets may scale μ, λ and the yield stress by `stiffness_scale` (s < 1): wave speed drops
by √s, substeps by √s, the yield *strain* is unchanged, and in the quasi-static regime
forces, and with them the knife's work, scale by s, so energy is reported divided by s. The
convergence check in docs/benchmarks.md bounds what this costs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from ninja_cli.config import SceneConfig

Precision = Literal["f32", "f64"]
Arch = Literal["cpu", "cuda"]
Adjoint = Literal["auto", "hand", "generated"]


@dataclass(frozen=True)
class MaterialConfig:
    """Elastoplastic flesh: fixed-corotated elasticity, von Mises plasticity in Hencky strain."""

    mu: float = 2083.33  # shear modulus (E = 5000, ν = 0.2), scene units
    lam: float = 1388.89  # first Lamé parameter
    yield_stress: float = 200.0
    density: float = 1.0

    def __post_init__(self) -> None:
        if self.mu <= 0 or self.lam < 0 or self.yield_stress <= 0 or self.density <= 0:
            raise ValueError(f"material parameters must be positive, got {self}")

    def scaled(self, s: float) -> MaterialConfig:
        return MaterialConfig(self.mu * s, self.lam * s, self.yield_stress * s, self.density)

    @property
    def wave_speed(self) -> float:
        """P-wave speed √((λ + 2μ)/ρ)."""
        return math.sqrt((self.lam + 2 * self.mu) / self.density)


@dataclass(frozen=True)
class ContactConfig:
    """Coulomb friction per collider, and the optional clamp behind the block."""

    board_friction: float = 2.0  # the original's ground friction: the block does not slide
    core_friction: float = 0.5
    support_friction: float = 0.5
    knife_friction: float = 0.0  # the original's knife is frictionless
    board: bool = True  # the chopping board under the block (off: the block falls freely)
    support: bool = True  # a wall at x ∈ [0.6, 0.62] holding the block's back face
    support_x: tuple[float, float] = (0.6, 0.62)


@dataclass(frozen=True)
class KnifeGeometry:
    """The blade's cross-section in its own frame: a 60° wedge at the tip, then parallel sides."""

    half_width: float = 0.016  # half thickness of the blade body (0.032 ≈ 4 cells of the original)
    height: float = 0.042  # tip to spine
    wedge_half_angle: float = math.radians(30.0)


@dataclass(frozen=True)
class SimConfig:
    dim: Literal[2, 3] = 2
    precision: Precision = "f32"
    arch: Arch = "cpu"
    dx: float = 0.005  # grid spacing, scene units
    particles_per_axis: int = 2  # per cell and axis: 4 per cell in 2D, 8 in 3D
    cfl: float = 0.4
    stiffness_scale: float = 1.0 / 16.0
    knife_speed: float = 2.0  # scene units per second
    gravity: float = -10.0
    margin: float = 0.03  # grid extends this far beyond the block (left, right, top)
    batch: int = 1  # scenes per simulator (capacity)
    max_actions: int = 80  # horizon capacity
    chunk_actions: int = 1  # actions between gradient checkpoints
    # gradients: hand-written (2D only, `sim.adjoint`) or Taichi's generated; auto: hand in 2D
    adjoint: Adjoint = "auto"
    seed: int = 0
    material: MaterialConfig = field(default_factory=MaterialConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    knife: KnifeGeometry = field(default_factory=KnifeGeometry)
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self) -> None:
        if self.dim not in (2, 3):
            raise ValueError(f"dim must be 2 or 3, got {self.dim!r}")
        if self.precision not in ("f32", "f64"):
            raise ValueError(f"precision must be f32 or f64, got {self.precision!r}")
        if not 0.0005 <= self.dx <= 0.02:
            raise ValueError(f"dx must be in [0.0005, 0.02] scene units, got {self.dx!r}")
        if self.knife.half_width < 1.5 * self.dx:
            raise ValueError(
                f"the blade ({2 * self.knife.half_width:g} thick) must span at least 3 cells of dx={self.dx:g}"
            )
        if not 0 < self.cfl <= 0.6:
            raise ValueError(f"cfl must be in (0, 0.6], got {self.cfl!r}")
        if not 0 < self.stiffness_scale <= 1:
            raise ValueError(f"stiffness_scale must be in (0, 1], got {self.stiffness_scale!r}")
        if self.batch < 1 or self.max_actions < 1 or self.chunk_actions < 1:
            raise ValueError("batch, max_actions and chunk_actions must be at least 1")
        if self.adjoint not in ("auto", "hand", "generated"):
            raise ValueError(f"adjoint must be auto, hand or generated, got {self.adjoint!r}")
        if self.adjoint == "hand" and self.dim != 2:
            raise ValueError("the hand-written adjoint is 2D only; use adjoint='generated' or 'auto' in 3D")

    @property
    def hand_adjoint(self) -> bool:
        return self.adjoint == "hand" or (self.adjoint == "auto" and self.dim == 2)

    @property
    def effective_material(self) -> MaterialConfig:
        return self.material.scaled(self.stiffness_scale)

    @property
    def substeps_per_action(self) -> int:
        action_time = self.scene.step_length / self.knife_speed
        dt_max = self.cfl * self.dx / self.effective_material.wave_speed
        return max(1, math.ceil(action_time / dt_max))

    @property
    def dt(self) -> float:
        return self.scene.step_length / self.knife_speed / self.substeps_per_action

    @property
    def grid_lower(self) -> tuple[float, ...]:
        (x0, y0), z = self.scene.meat_lower, self.scene.meat_z[0]
        lower = (x0 - self.margin, y0 - 3 * self.dx, z - self.margin)
        return lower[: self.dim]

    @property
    def grid_shape(self) -> tuple[int, ...]:
        (x1, y1), z1 = self.scene.meat_upper, self.scene.meat_z[1]
        upper = (x1 + self.margin, y1 + self.margin, z1 + self.margin)
        return tuple(math.ceil((u - lo) / self.dx) + 1 for u, lo in zip(upper, self.grid_lower, strict=False))

    @property
    def frames_per_chunk(self) -> int:
        return self.chunk_actions * self.substeps_per_action + 1
