"""Physics checks of the MPM simulator (2D unless noted; tiny resolution, seconds each)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely
from hypothesis import given
from hypothesis import strategies as st

from ninja_cli import kinematics, presets
from ninja_cli.config import CoresConfig, Preset, SceneConfig
from ninja_cli.errors import NinjaError
from ninja_cli.geometry.generate import generate_core
from ninja_cli.sim import trajectories
from ninja_cli.sim.config import ContactConfig, MaterialConfig, SimConfig
from ninja_cli.sim.mpm import elastic_bound
from ninja_cli.sim.simulator import CuttingSim

SCENE = SceneConfig()
TINY = dataclasses.replace(presets.simulator(Preset.tiny), max_actions=64)
CORE = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour


def straight_poses(n: int | None = None, blade: np.ndarray | None = None) -> np.ndarray:
    start, actions = trajectories.straight(SCENE)
    actions = actions if n is None else np.zeros((n, 2))
    if blade is not None:
        actions[:, 0] = blade
    return kinematics.poses_from_actions(start, actions)


@pytest.fixture()
def tiny_sim() -> CuttingSim:
    return CuttingSim(dataclasses.replace(TINY, batch=2))


def test_p2g_conserves_mass(tiny_sim: CuttingSim) -> None:
    """Grid mass after one P2G equals the particles' total mass, per scene."""
    tiny_sim.load([CORE, None])
    tiny_sim.advance(1)
    grid_mass = tiny_sim.mpm.grid_m.to_numpy()[0]
    particle_mass = float(tiny_sim.mpm.prm.to_numpy()[5])
    counts = np.diff(tiny_sim.offsets)
    for b in range(2):
        assert grid_mass[b].sum() == pytest.approx(counts[b] * particle_mass, rel=1e-5)


def test_free_fall_keeps_the_gravity_momentum_budget() -> None:
    """Without board or clamp the block falls: mean velocity g·t, no sideways drift."""
    cfg = dataclasses.replace(TINY, contact=ContactConfig(board=False, support=False))
    sim = CuttingSim(cfg)
    sim.load([None])
    n = 60
    x, v = sim.advance(n)[-1]
    assert v[:, 1].mean() == pytest.approx(cfg.gravity * cfg.dt * n, rel=1e-3)
    assert abs(v[:, 0].mean()) < 1e-6
    x0 = sim.advance(0)[0][0]
    assert (x[:, 1] - x0[:, 1]).mean() == pytest.approx(0.5 * cfg.gravity * (cfg.dt * n) ** 2, rel=0.05)


def test_elastic_pulse_travels_at_the_p_wave_speed() -> None:
    """A downward kick at the top arrives deeper at √((λ+2μ)/ρ), within 10%."""
    cfg = SimConfig(
        dx=0.005,
        stiffness_scale=1.0,
        gravity=0.0,
        max_actions=2,
        material=MaterialConfig(yield_stress=1e9),
        contact=ContactConfig(support=False),
    )
    sim = CuttingSim(cfg)
    top = SCENE.meat_upper[1]
    sim.load(
        [None],
        initial_velocity=lambda x: np.stack([0 * x[:, 0], np.where(x[:, 1] > top - 0.01, -0.05, 0.0)], 1),
    )
    states = sim.advance(70)
    x0 = states[0][0]
    centre = np.abs(x0[:, 0] - 0.5) < 0.03
    arrivals = []
    for depth in (0.04, 0.10):
        band = centre & (np.abs(x0[:, 1] - (top - depth)) < 0.005)
        speed = np.array([np.abs(v[band, 1]).mean() for _, v in states])
        arrivals.append(np.argmax(speed > 0.5 * speed.max()) * cfg.dt)
    measured = 0.06 / (arrivals[1] - arrivals[0])
    assert measured == pytest.approx(cfg.material.wave_speed, rel=0.1)


@pytest.mark.parametrize(("yield_stress", "springs_back"), [(1e9, True), (200.0, False)])
def test_shear_springs_back_below_yield_and_sets_beyond(yield_stress: float, springs_back: bool) -> None:
    """Shear to 0.2 in small steps, unload until the stress vanishes: where does it rest?"""
    cfg = SimConfig(
        dx=0.01,
        stiffness_scale=1.0,
        precision="f64",
        max_actions=2,
        material=MaterialConfig(yield_stress=yield_stress),
    )
    mpm = CuttingSim(cfg).mpm

    def update(F: np.ndarray, d_gamma: float) -> tuple[np.ndarray, float]:
        trial = ((np.eye(2) + np.array([[0.0, d_gamma], [0.0, 0.0]])) @ F)[None].copy()
        F_new, stress = np.zeros((1, 2, 2)), np.zeros((1, 2, 2))
        mpm.material_update(1, trial, F_new, stress)
        return F_new[0], float(stress[0, 0, 1])

    F, total = np.eye(2), 0.0
    for _ in range(100):
        F, tau = update(F, 0.002)
        total += 0.002
    if not springs_back:
        assert tau == pytest.approx(yield_stress / np.sqrt(2), rel=0.02)  # von Mises in shear
    while True:
        F_next, tau = update(F, -0.0005)
        if tau <= 0:
            break
        F, total = F_next, total - 0.0005
    if springs_back:
        assert abs(total) < 2e-3
    else:
        assert total > 0.1


def _return_mapping(F: np.ndarray, mat: MaterialConfig) -> tuple[np.ndarray, np.ndarray]:
    """The constitutive update by the book, on numpy's SVD: von Mises in Hencky strain (σ
    clamped at 0.05, the 1e-8 regularisation), then fixed-corotated Kirchhoff stress."""
    U, s, Vt = np.linalg.svd(F)
    eps = np.log(np.maximum(s, 0.05))
    dev = eps - eps.mean()
    norm = np.sqrt(dev @ dev + 1e-8)
    d_gamma = norm - mat.yield_stress / (2 * mat.mu)
    F_new = F if d_gamma <= 0 else U @ np.diag(np.exp(eps - d_gamma / norm * dev)) @ Vt
    J = np.linalg.det(F_new)
    return F_new, 2 * mat.mu * (F_new - U @ Vt) @ F_new.T + mat.lam * J * (J - 1) * np.eye(len(F))


@pytest.mark.parametrize("dim", [2, 3])
def test_the_svd_free_constitutive_update_is_the_return_mapping(dim: int) -> None:
    """The forward kernels skip the SVD (2D: closed-form polar factor and singular values; 3D,
    elastic particles: eigenvalues of F·Fᵀ and the left stretch): on stretches from elastic to
    far beyond yield, compressed to the 0.05 clamp, and inverted, they give the textbook return
    mapping and stress."""
    mat = MaterialConfig()
    config = SimConfig(dim=dim, dx=0.01, stiffness_scale=1.0, precision="f64", max_actions=2, material=mat)
    mpm = CuttingSim(config).mpm
    rng = np.random.default_rng(0)

    def rotation() -> np.ndarray:
        q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
        q = q * np.sign(np.diag(r))
        return q if np.linalg.det(q) > 0 else -q if dim == 3 else q[:, ::-1]

    sigmas = np.exp(rng.uniform(-3.5, 1.0, (400, dim)))
    sigmas[:120] = 1 + rng.uniform(-0.02, 0.02, (120, dim))  # elastic
    sigmas[100:120, 1] = sigmas[100:120, 0] * (1 + rng.uniform(-1e-9, 1e-9, 20))  # repeated σ
    sigmas[120:130] = rng.uniform(0.9, 1.1, (10, 1))  # an isotropic stretch: one eigenvalue
    direction = np.array([1.0, -1.0, 0.0][:dim]) / np.sqrt(2)
    sigmas[130:140] = np.exp(np.outer(rng.uniform(0.044, 0.0478, 10), direction))  # near yield
    sigmas[-50:, 1] *= -1  # inverted
    F = np.stack([rotation() @ np.diag(s) @ rotation() for s in sigmas])
    F_new, stress = np.zeros_like(F), np.zeros_like(F)
    mpm.material_update(len(F), F, F_new, stress)
    # Taichi's 3D SVD (the yielding particles') is good to ~2e-8 in f64; in 3D the inverted ones
    # keep its rotation-variant SVD, which numpy's (σ ≥ 0) does not reproduce
    tol, rows = (1e-9, 400) if dim == 2 else (1e-7, 350)
    expected = [_return_mapping(f, mat) for f in F[:rows]]
    yielded = sum(not np.array_equal(e[0], f) for e, f in zip(expected, F, strict=False))
    assert 200 < yielded <= 260  # the first 140 stay elastic
    for k, ((f_ref, s_ref), f, s) in enumerate(zip(expected, F_new, stress, strict=False)):
        scale = 1e-3 if k < 140 else 1.0  # elastic: F untouched, √b's stress to round-off
        np.testing.assert_allclose(f, f_ref, rtol=tol, atol=tol * np.abs(f_ref).max())
        np.testing.assert_allclose(s, s_ref, rtol=1e-8 * scale, atol=1e-8 * scale * mat.mu)


@given(
    st.lists(st.floats(-0.2, 0.2) | st.floats(-3.0, 3.0), min_size=3, max_size=3),
    st.floats(1e-4, 0.05),
    st.floats(-2.0, 2.0),
)
def test_the_3d_elastic_bound_admits_only_elastic_particles(
    log_stretch: list[float], threshold: float, volume: float
) -> None:
    """`elastic_bound`'s proof, checked: at or below the bound on Q = tr(b)/J^⅔ − 3 the
    deviatoric Hencky strain is within the yield threshold, whatever the stretch; and the
    bound is not idle: at thresholds like the flesh's it admits every particle with half the
    threshold or less."""
    eps = np.asarray(log_stretch) + volume
    dev = eps - eps.mean()
    q = np.exp(2 * eps).sum() / np.exp(2 * eps.sum() / 3) - 3
    if q <= elastic_bound(threshold):
        assert dev @ dev <= threshold
    if dev @ dev <= 0.5 * threshold and threshold <= 0.01:  # the flesh's: 0.0023
        assert q <= elastic_bound(threshold)


def test_straight_cut_reaches_the_board_and_stays_open() -> None:
    """Behind the blade the slit stays open (quick preset: a blade 6 cells thick).

    At the tiny preset's 3-cell blade some flesh is dragged back into the lower slit, which is
    why tiny is for tests only (docs/benchmarks.md).
    """
    sim = CuttingSim(dataclasses.replace(presets.simulator(Preset.quick), max_actions=48))
    sim.load([None])
    poses = straight_poses()
    result = sim.rollout(poses[None])
    assert poses[-1, 1] <= SCENE.meat_lower[1] + 1e-9
    x0, x1 = result.initial_positions[0], result.positions[0]

    def slit(x: np.ndarray) -> np.ndarray:
        return (np.abs(x[:, 0] - SCENE.knife_start[0]) < 0.006) & (x[:, 1] > 0.06) & (x[:, 1] < 0.16)

    assert slit(x1).sum() < 0.15 * slit(x0).sum()


def test_no_particle_ends_inside_the_board_or_the_core(tiny_sim: CuttingSim) -> None:
    tiny_sim.load([None, CORE])
    init_start, init_actions = trajectories.initial_design(SCENE, n_actions=48)
    poses = np.stack([straight_poses(), kinematics.poses_from_actions(init_start, init_actions)])
    result = tiny_sim.rollout(poses)
    tolerance = 0.5 * TINY.dx
    for final in result.positions:
        assert (final[:, 1] > SCENE.meat_lower[1] - tolerance).all()
    core_particles = result.positions[1]
    depth = shapely.distance(shapely.points(core_particles), shapely.Polygon(CORE).exterior)
    inside = shapely.contains_xy(shapely.Polygon(CORE), core_particles[:, 0], core_particles[:, 1])
    assert not np.any(inside & (depth > tolerance))


def test_abrupt_rotations_cost_more_energy(tiny_sim: CuttingSim) -> None:
    """Same path, blade twisted ±0.6 rad every 4 steps vs held still (the paper's Fig. 2)."""
    tiny_sim.load([None, None])
    n = 40
    twist = np.where((np.arange(n) // 4) % 2 == 0, 0.6, -0.6)
    twist[:8] = 0.0  # twist only once in the flesh
    result = tiny_sim.rollout(np.stack([straight_poses(n), straight_poses(n, twist)]))
    smooth, abrupt = result.energy.sum(axis=1)
    assert abrupt > 1.5 * smooth > 0


def test_energy_unit_gives_the_originals_scale_on_the_straight_cut() -> None:
    """A straight cut through a core-free block averages ≈ 0.55 per step (quick preset)."""
    sim = CuttingSim(dataclasses.replace(presets.simulator(Preset.quick), max_actions=48))
    sim.load([None])
    energy = sim.rollout(straight_poses()[None]).energy[0]
    assert energy.mean() == pytest.approx(0.55, rel=0.05)
    assert energy.max() < 3.0  # the paper's failure threshold is not hit by a plain cut


def test_batched_scenes_are_independent(tiny_sim: CuttingSim) -> None:
    """A scene's result does not depend on what else is in the batch, to the bit (serial CPU
    loops add a scene's particles in the same order whatever surrounds them)."""
    tiny_sim.load([None, CORE])
    both = tiny_sim.rollout(np.stack([straight_poses(20)] * 2))
    tiny_sim.load([CORE])
    alone = tiny_sim.rollout(straight_poses(20)[None])
    assert np.array_equal(both.energy[1], alone.energy[0])
    assert np.array_equal(both.positions[1], alone.positions[0])


def test_runs_are_bit_for_bit(tiny_sim: CuttingSim) -> None:
    tiny_sim.load([CORE, None])
    runs = [tiny_sim.rollout(np.stack([straight_poses(16)] * 2)) for _ in range(2)]
    assert np.array_equal(runs[0].energy, runs[1].energy)
    assert np.array_equal(runs[0].positions[0], runs[1].positions[0])


def test_a_gradient_pass_sees_the_energies_of_a_plain_rollout(tiny_sim: CuttingSim) -> None:
    """The gradient's forward pass runs the same arithmetic as a rollout (to the bit), so the
    energies an optimizer sees are the ones the demos report."""
    grad_sim = CuttingSim(dataclasses.replace(TINY, batch=2), requires_grad=True)
    poses = np.stack([straight_poses(12)] * 2)
    for sim in (grad_sim, tiny_sim):
        sim.load([CORE, None])
    energy, grad = grad_sim.energy_and_grad(poses, np.ones((2, 12)))
    assert np.array_equal(energy, tiny_sim.rollout(poses).energy)
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0


def test_a_second_simulator_in_the_same_process_works() -> None:
    """Building another simulator re-initialises Taichi; the old one says so instead of crashing."""
    first = CuttingSim(TINY)
    first.load([None])
    second = CuttingSim(dataclasses.replace(TINY, precision="f64"))
    second.load([CORE])
    assert second.rollout(straight_poses(6)[None]).energy.shape == (1, 6)
    with pytest.raises(NinjaError, match="invalidated"):
        first.rollout(straight_poses(6)[None])


def test_particles_leaving_the_grid_are_reported() -> None:
    sim = CuttingSim(
        dataclasses.replace(TINY, contact=ContactConfig(board=False, support=False), gravity=-3000.0)
    )
    sim.load([None])
    with pytest.raises(NinjaError, match="left the grid"):
        sim.rollout(straight_poses(6)[None])


def test_three_dimensional_cut_runs_and_costs_energy() -> None:
    """3D: the same kernels extruded; a short cut into the block does work on it."""
    cfg = dataclasses.replace(presets.simulator(Preset.tiny, dim=3), max_actions=8)
    sim = CuttingSim(cfg)
    sim.load([CORE])
    start = np.array([0.47, 0.205, 0.0])
    result = sim.rollout(kinematics.poses_from_actions(start, np.zeros((8, 2)))[None])
    assert result.energy[0, -1] > 0
    assert result.positions[0].shape[1] == 3
