"""The hand-written 2D adjoint (`sim.adjoint`) against Taichi's generated one, in f64."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ninja_cli import kinematics, presets
from ninja_cli.config import CoresConfig, Preset, SceneConfig
from ninja_cli.geometry.generate import generate_core
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.simulator import CuttingSim

SCENE = SceneConfig()
TINY64 = dataclasses.replace(presets.simulator(Preset.tiny), precision="f64", max_actions=6, batch=2)
CORE = generate_core(CoresConfig(), SCENE, "train", "spline3", 0).contour


def _sim(adjoint: str) -> CuttingSim:
    sim = CuttingSim(dataclasses.replace(TINY64, adjoint=adjoint), requires_grad=True)
    sim.load([CORE, None])
    return sim


def _random_substep(sim: CuttingSim, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A deformed state (stretched, sheared, some yielding, some inverted), a knife in the
    flesh moving and turning, and random gradients arriving at the substep's end."""
    n = sim.n
    x = sim._initial_state[0]

    def rot(a: np.ndarray) -> np.ndarray:
        return np.stack([np.cos(a), -np.sin(a), np.sin(a), np.cos(a)], -1).reshape(-1, 2, 2)

    sig = np.exp(rng.normal(0.0, 0.15, (n, 2)))
    sig[rng.random(n) < 0.1, 1] *= -1.0  # inverted
    F = rot(rng.uniform(-np.pi, np.pi, n)) @ (sig[:, :, None] * rot(rng.uniform(-np.pi, np.pi, n)))
    state = (x, rng.normal(0.0, 0.2, (n, 2)), rng.normal(0.0, 5.0, (n, 2, 2)), F)
    top = SCENE.meat_upper[1]
    pose = np.array([SCENE.knife_start[0], top - 0.03, 0.1])
    knife = np.stack([pose, pose + np.array([0.004, -0.006, 0.05])])
    upstream = tuple(rng.normal(0.0, 1.0, a.shape) for a in state)
    return {"state": state, "knife": knife, "upstream": upstream, "F": F}


def _substep_vjp(sim: CuttingSim, case: dict) -> tuple[np.ndarray, ...]:
    """One substep forward, then its vector-Jacobian product with `case['upstream']` and a unit
    weight on the work: the gradients of frame 0's (x, v, C, F) and of the knife's two poses."""
    m, n = sim.mpm, sim.n
    m.write_state(0, n, *case["state"])
    sim._set_knife(np.stack([case["knife"], case["knife"]]))
    m.work.fill(0)
    m.knife.grad.fill(0)
    m.substep(0, 0, 0, n, store=m.recompute_stores)
    m.clear_grads(2, n)
    m.work.grad.fill(1.0)
    m.write_state(1, n, *case["upstream"], grad=True)
    m.substeps_grad(0, 0, 0, 1, n)
    return (*sim._read_frame(0, grad=True), m.knife.grad.to_numpy()[:, :2])


@pytest.fixture(scope="module")
def sims() -> dict[str, CuttingSim]:
    return {kind: _sim(kind) for kind in ("hand", "generated")}


def test_a_substeps_adjoint_is_taichis_to_rounding(sims: dict[str, CuttingSim]) -> None:
    """Every input's gradient: positions (through the B-spline weights), velocities, C, F
    (through the return mapping, the polar factor and the stress), and the knife poses
    (through the contact and the work). The state has yielding and inverted particles."""
    case = _random_substep(sims["hand"], np.random.default_rng(0))
    sv = np.linalg.svd(case["F"], compute_uv=False)
    mat = TINY64.effective_material
    yielding = np.abs(np.log(sv[:, 0] / sv[:, 1])) / np.sqrt(2) > mat.yield_stress / (2 * mat.mu)
    assert yielding.sum() > 100 and (~yielding).sum() > 100 and (np.linalg.det(case["F"]) < 0).sum() > 100
    hand, generated = (_substep_vjp(sims[k], case) for k in ("hand", "generated"))
    for name, h, g in zip(("x", "v", "C", "F", "knife"), hand, generated, strict=True):
        assert np.abs(g).max() > 0, name
        np.testing.assert_allclose(h, g, rtol=1e-7, atol=1e-9 * np.abs(g).max(), err_msg=name)


def test_a_substeps_adjoint_matches_finite_differences(sims: dict[str, CuttingSim]) -> None:
    """Central differences (f64, h = 1e-7) of the substep's loss by a yielding, an inverted and
    an elastic particle's position and deformation gradient."""
    sim = sims["hand"]
    case = _random_substep(sim, np.random.default_rng(1))
    grads = _substep_vjp(sim, case)
    m, n = sim.mpm, sim.n

    def loss(state: tuple[np.ndarray, ...]) -> float:
        m.write_state(0, n, *state)
        m.work.fill(0)
        m.substep(0, 0, 0, n)
        after = sim._read_frame(1)
        return sum(float((u * a).sum()) for u, a in zip(case["upstream"], after, strict=True)) + float(
            m.work.to_numpy().sum()
        )

    sv = np.linalg.svd(case["F"], compute_uv=False)
    ratio, det = sv[:, 0] / sv[:, 1], np.linalg.det(case["F"])
    picks = [int(np.argmax(ratio * (det > 0))), int(np.argmax(ratio * (det < 0))), int(np.argmin(ratio))]
    for p in picks:
        for field, index in ((0, (p, 1)), (3, (p, 0, 1)), (3, (p, 1, 1))):
            plus, minus = [list(case["state"]) for _ in range(2)]
            plus[field], minus[field] = plus[field].copy(), minus[field].copy()
            plus[field][index] += 1e-7
            minus[field][index] -= 1e-7
            numeric = (loss(tuple(plus)) - loss(tuple(minus))) / 2e-7
            assert grads[field][index] == pytest.approx(numeric, rel=1e-6), (p, field, index)


def test_the_energys_gradient_is_taichis_within_its_error(sims: dict[str, CuttingSim]) -> None:
    """A whole `energy_and_grad` over two scenes (with and without a core), the blade turning.
    Taichi's adjoint is off by up to ~1e-5 on some yielding particles where the hand-written
    one agrees with finite differences to 1e-9 (docs/benchmarks.md, session 21)."""
    start, actions = np.array([SCENE.knife_start[0], SCENE.meat_upper[1] + 0.002, 0.0]), np.zeros((6, 2))
    actions[:, 0] = [0.3, -0.2, 0.1, 0.0, -0.3, 0.2]
    poses = np.stack(
        [kinematics.poses_from_actions(start, actions), kinematics.poses_from_actions(start, -actions)]
    )
    weights = np.linspace(0.5, 1.5, 12).reshape(2, 6)
    (e_hand, g_hand), (e_gen, g_gen) = (
        sims[k].energy_and_grad(poses, weights) for k in ("hand", "generated")
    )
    np.testing.assert_array_equal(e_hand, e_gen)  # the same forward
    assert np.linalg.norm(g_hand - g_gen) < 1e-5 * np.linalg.norm(g_gen)


def test_the_hand_adjoint_is_2d_only() -> None:
    with pytest.raises(ValueError, match="2D only"):
        SimConfig(dim=3, adjoint="hand")
    assert SimConfig(dim=3).hand_adjoint is False and SimConfig().hand_adjoint is True
