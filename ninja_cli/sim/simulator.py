"""The cutting simulator a user drives: load cores, roll out knife paths, get energy gradients.

A `CuttingSim` holds a batch of independent scenes advanced by the same kernel launches: on a
GPU a small scene alone leaves the device idle; on a CPU, whose loops run serially, a batch
costs about the sum of its scenes and saves only the launches.
Gradients use checkpoint/recompute: the state at each chunk boundary is kept on the host,
and a chunk is re-simulated just before it is back-propagated, so memory is bounded by one
chunk whatever the horizon; a chunk as long as the horizon recomputes nothing. In 2D the
backward is the hand-written adjoint (`sim.adjoint`), which needs only the frames a plain
forward leaves; Taichi's generated one (3D) needs a recompute that also stores the SVD.
A closed loop drives the same kernels one action at a time (`reset_state`, `step`): no
horizon limit, and to the bit the energies and particles a `rollout` of those poses gives.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ninja_cli import kinematics
from ninja_cli.errors import NinjaError
from ninja_cli.sim import mpm, runtime
from ninja_cli.sim.config import SimConfig
from ninja_cli.sim.scene import core_field, lattice, sample_particles

# Energy unit: reported energy = ENERGY_UNIT · work / (stiffness_scale · depth), with work in
# scene units and depth = 1 (2D, plane strain per unit depth) or the block's z extent (3D).
# The value makes a straight cut through a core-free block average ≈ 0.55 per action step,
# the figure the original's logs imply (33.3 over 60 steps), so the paper's per-step failure
# threshold of 3.0 keeps its meaning. See docs/benchmarks.md for the calibration run.
ENERGY_UNIT = 9.85  # = 0.55 / 0.05586, the quick preset's straight cut (2026-12-12)


@dataclass
class Rollout:
    """What one batch rollout produced, per scene."""

    energy: np.ndarray  # (B, T) energy per action step, in energy units
    positions: np.ndarray  # (B,) of (n_b, dim) final particle positions
    initial_positions: np.ndarray  # (B,) of (n_b, dim)
    snapshots: dict[int, list[np.ndarray]]  # action step → per scene particle positions


class CuttingSim:
    """A batch of cutting scenes on one bounded grid; see the module docstring."""

    def __init__(self, config: SimConfig, *, requires_grad: bool = False) -> None:
        self.config = config
        self.per_scene_capacity = len(lattice(config))
        self.mpm = mpm.build(config, self.per_scene_capacity * config.batch, requires_grad)
        self.requires_grad = requires_grad
        self.n = 0
        self.offsets = np.zeros(1, dtype=np.int64)
        self.n_scenes = 0
        self.knife_poses = np.zeros((0, 3))  # the stepped knives' current poses (n_scenes, 3)
        self._frame: int | None = None  # the stepped state's frame; None: no stepped state
        self.last_timing: dict[str, float] = {}  # phases of the last energy_and_grad call
        self._active = np.ones(config.batch, np.int32)  # the kernel's `active` flags, mirrored

    @property
    def depth(self) -> float:
        z0, z1 = self.config.scene.meat_z
        return 1.0 if self.config.dim == 2 else z1 - z0

    @property
    def energy_scale(self) -> float:
        """Energy units per unit of simulated work."""
        return ENERGY_UNIT / (self.config.stiffness_scale * self.depth)

    @property
    def alive(self) -> bool:
        """False once Taichi was re-initialised for a simulator with other settings."""
        return self.mpm.generation == runtime.generation()

    def _check_alive(self) -> None:
        if not self.alive:
            raise NinjaError("this simulator was invalidated by building another one with different settings")

    def load(
        self,
        contours: list[np.ndarray | None],
        seeds: list[int] | None = None,
        initial_velocity: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        """Set up one scene per contour (None: a block without a core).

        `initial_velocity` maps particle positions (n, dim) to velocities, for physics checks.
        """
        self._check_alive()
        if not 1 <= len(contours) <= self.config.batch:
            raise NinjaError(f"a batch holds 1..{self.config.batch} scenes, got {len(contours)}")
        seeds = seeds if seeds is not None else [self.config.seed] * len(contours)
        parts = [sample_particles(self.config, c, seed) for c, seed in zip(contours, seeds, strict=True)]
        self.offsets = np.concatenate([[0], np.cumsum([len(p) for p in parts])])
        self.n, self.n_scenes = int(self.offsets[-1]), len(parts)
        self.initial = [p.copy() for p in parts]
        dim, n = self.config.dim, self.n
        dtype = np.float64 if self.config.precision == "f64" else np.float32
        x = np.concatenate(parts).astype(dtype)
        eye = np.broadcast_to(np.eye(dim, dtype=dtype), (n, dim, dim)).copy()
        v = np.zeros((n, dim), dtype) if initial_velocity is None else np.asarray(initial_velocity(x), dtype)
        self._initial_state = (x, v, np.zeros((n, dim, dim), dtype), eye)
        scene_of = np.zeros(self.mpm.n_cap, dtype=np.int32)
        scene_of[:n] = np.repeat(np.arange(len(parts)), np.diff(self.offsets))
        self.mpm.scene_of.from_numpy(scene_of)
        start = np.full(self.config.batch + 1, n, np.int32)
        start[: len(self.offsets)] = self.offsets
        self.mpm.scene_start.from_numpy(start)
        sdf = np.ones((self.config.batch, *self.config.grid_shape), dtype)
        normal = np.zeros((*sdf.shape, dim), dtype)
        for b, contour in enumerate(contours):
            sdf[b], normal[b] = core_field(self.config, contour)
        self.mpm.core_sdf.from_numpy(sdf)
        self.mpm.core_normal.from_numpy(normal)
        self.reset_state()

    def reset_state(self, poses: np.ndarray | None = None) -> None:
        """Put the loaded scenes' initial state in the working frame for `step`, the knives
        at `poses` (n_scenes, 3), by default the scene's start with the blade vertical."""
        self._check_alive()
        if self.n_scenes == 0:
            raise NinjaError("load scenes before resetting the simulator")
        start = kinematics.start_pose(self.config.scene)
        poses = np.tile(start, (self.n_scenes, 1)) if poses is None else np.array(poses, dtype=np.float64)
        self._check_step_poses(poses)
        self._write_frame0(self._initial_state)
        self.knife_poses, self._frame = poses, 0

    def _check_step_poses(self, poses: np.ndarray) -> None:
        if poses.shape != (self.n_scenes, 3) or not np.all(np.isfinite(poses)):
            raise NinjaError(f"poses must be finite, shaped ({self.n_scenes}, 3), got {poses.shape}")

    def step(self, poses: np.ndarray, active: np.ndarray | None = None) -> np.ndarray:
        """Move every knife linearly from its current pose to `poses` (n_scenes, 3) over one
        action step and return each scene's energy (n_scenes,), as `rollout` would.

        Only this move's substep poses are in the knife field and its work in slot 0, so the
        number of steps is not bounded by `max_actions`. Scenes where `active` (n_scenes,) is
        False are frozen: not simulated, their state kept and their energy 0, so a finished
        episode neither costs time nor goes on settling while the rest of its batch cuts (its
        final state is the same in any batch). The others' values are unchanged to the bit.
        """
        self._check_alive()
        if self._frame is None:
            raise NinjaError("call reset_state() before stepping: rollouts replace the stepped state")
        poses = np.array(poses, dtype=np.float64)
        self._check_step_poses(poses)
        live = np.ones(self.n_scenes, bool) if active is None else np.asarray(active, dtype=bool)
        if live.shape != (self.n_scenes,):
            raise NinjaError(f"active must be shaped ({self.n_scenes},), got {live.shape}")
        self._set_active(live)
        n_sub, f, frames = self.config.substeps_per_action, self._frame, self.mpm.frames
        pairs = np.stack([self.knife_poses, poses], axis=1)  # (n_scenes, 2, 3): this move's two poses
        move = np.stack([kinematics.substep_poses(pair, n_sub) for pair in pairs])
        self._set_knife(move)
        self.mpm.work.fill(0)
        self.mpm.substeps(f, 0, 0, n_sub, self.n)
        f = (f + n_sub) % frames
        if frames > 2:
            self.mpm.copy_frame(f, 0, self.n)
            f = 0
        self.knife_poses, self._frame = poses, f
        return self.mpm.work.to_numpy()[: self.n_scenes, 0] * self.energy_scale

    def positions(self) -> list[np.ndarray]:
        """Current particle positions per scene (n_b, dim) of the stepped state."""
        self._check_alive()
        if self._frame is None:
            raise NinjaError("no stepped state: call reset_state() first")
        x = self._read_frame(self._frame)[0]
        self._check_bounds(x)
        return self._split(x)

    def _set_active(self, live: np.ndarray | None) -> None:
        """Which batch slots the forward kernel simulates: `live` (n_scenes,) and no unused
        slot; None: every slot, as the rollouts and the gradient pass always do."""
        flags = np.ones(self.config.batch, np.int32)
        if live is not None:
            flags[:] = 0
            flags[: self.n_scenes] = live
        if not np.array_equal(flags, self._active):
            self.mpm.active.from_numpy(flags)
            self._active = flags

    def _set_knife(self, substep_poses: np.ndarray) -> None:
        """substep_poses: (B_active, S, 3); padded with the last pose to the field's capacity."""
        cap = self.mpm.n_substeps_cap
        full = np.zeros((self.config.batch, cap, 3))
        full[:, :, 1] = 10.0  # unused scenes: the knife far above everything
        b, s = substep_poses.shape[:2]
        full[:b, :s] = substep_poses
        full[:b, s:] = substep_poses[:, -1:]
        self.mpm.knife.from_numpy(full.astype(np.float64 if self.config.precision == "f64" else np.float32))

    def _substep_poses(self, poses: np.ndarray) -> np.ndarray:
        if poses.ndim != 3 or poses.shape[0] != self.n_scenes or poses.shape[2] != 3:
            raise NinjaError(f"poses must be ({self.n_scenes}, T + 1, 3), got {poses.shape}")
        if poses.shape[1] - 1 > self.config.max_actions:
            raise NinjaError(
                f"{poses.shape[1] - 1} actions exceed the simulator's capacity {self.config.max_actions}"
            )
        n_sub = self.config.substeps_per_action
        return np.stack([kinematics.substep_poses(p, n_sub) for p in poses])

    def _write_frame0(self, state: tuple[np.ndarray, ...]) -> None:
        self.mpm.write_state(0, self.n, *state)

    def _read_frame(self, f: int, grad: bool = False) -> tuple[np.ndarray, ...]:
        """Frame f's (x, v, C, F), or their gradients, as numpy arrays."""
        dim, dtype = self.config.dim, np.float64 if self.config.precision == "f64" else np.float32
        out = (
            np.zeros((self.n, dim), dtype),
            np.zeros((self.n, dim), dtype),
            np.zeros((self.n, dim, dim), dtype),
            np.zeros((self.n, dim, dim), dtype),
        )
        self.mpm.read_state(f, self.n, *out, grad=grad)
        return out

    def rollout(
        self,
        poses: np.ndarray,
        snapshot_steps: tuple[int, ...] = (),
        on_step: Callable[[int, int], None] | None = None,
    ) -> Rollout:
        """Run the knife through action-step poses (B, T + 1, 3); no gradients.

        `on_step(done, total)` is called after every action step.
        """
        self._check_alive()
        self._frame = None
        self._set_active(None)
        n_steps = poses.shape[1] - 1
        self._set_knife(self._substep_poses(poses))
        self.mpm.work.fill(0)
        self._write_frame0(self._initial_state)
        n_sub, f = self.config.substeps_per_action, 0
        frames = self.mpm.frames
        snapshots: dict[int, list[np.ndarray]] = {}
        if 0 in snapshot_steps:
            snapshots[0] = self._split(self._read_frame(0)[0])
        for s in range(n_steps):
            self.mpm.substeps(f, s * n_sub, s, n_sub, self.n)
            f = (f + n_sub) % frames  # two frames used alternately, or a chunk's worth
            if frames > 2:
                self.mpm.copy_frame(f, 0, self.n)
                f = 0
            if s + 1 in snapshot_steps:
                snapshots[s + 1] = self._split(self._read_frame(f)[0])
            if on_step:
                on_step(s + 1, n_steps)
        final_x = self._read_frame(f)[0]
        self._check_bounds(final_x)
        final = self._split(final_x)
        energy = self.mpm.work.to_numpy()[: self.n_scenes, :n_steps] * self.energy_scale
        return Rollout(energy, final, self.initial, snapshots)

    def advance(self, n_substeps: int, every: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
        """Free evolution from the loaded state with the knife parked far away.

        Returns (positions, velocities) of all particles every `every` substeps, starting
        with the initial state; for physics checks that need finer time than an action.
        """
        self._check_alive()
        self._frame = None
        self._set_active(None)
        self._set_knife(np.tile(np.array([[[0.0, 10.0, 0.0]]]), (self.n_scenes, 2, 1)))
        self.mpm.work.fill(0)
        self._write_frame0(self._initial_state)
        f, frames = 0, self.mpm.frames
        states = [self._read_frame(0)[:2]]
        for i in range(1, n_substeps + 1):
            self.mpm.substep(f, 0, 0, self.n)
            f = (f + 1) % frames
            if frames > 2:
                self.mpm.copy_frame(f, 0, self.n)
                f = 0
            if i % every == 0:
                states.append(self._read_frame(f)[:2])
        return states

    def _check_bounds(self, x: np.ndarray) -> None:
        """Particles that left the grid (or NaN) mean the run is garbage; say what to change."""
        lo = np.array(self.config.grid_lower)
        hi = lo + (np.array(self.config.grid_shape) - 1) * self.config.dx
        bad = ~np.all(np.isfinite(x) & (x > lo + self.config.dx) & (x < hi - self.config.dx), axis=1)
        if bad.any():
            scenes = sorted(set(np.searchsorted(self.offsets, np.nonzero(bad)[0], side="right") - 1))
            raise NinjaError(
                f"{int(bad.sum())} particles of scene(s) {scenes} left the grid or became NaN; "
                f"enlarge SimConfig.margin ({self.config.margin}) or lower cfl ({self.config.cfl})"
            )

    def _split(self, array: np.ndarray) -> list[np.ndarray]:
        return [array[self.offsets[b] : self.offsets[b + 1]] for b in range(self.n_scenes)]

    def energy_and_grad(self, poses: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Energy per step (B, T) and d(Σ weights·energy)/d(substep poses) (B, T·n + 1, 3)."""
        self._check_alive()
        if not self.requires_grad:
            raise NinjaError("build the simulator with requires_grad=True to get gradients")
        self._frame = None
        self._set_active(None)
        m, c = self.mpm, self.config
        n_steps, n_sub = poses.shape[1] - 1, c.substeps_per_action
        sub = self._substep_poses(poses)
        self._set_knife(sub)
        m.work.fill(0)
        m.knife.grad.fill(0)
        chunks = [(a, min(a + c.chunk_actions, n_steps)) for a in range(0, n_steps, c.chunk_actions)]
        t0 = time.perf_counter()
        checkpoints = []
        state = self._initial_state
        for a0, a1 in chunks:  # forward: keep only the chunk boundaries
            checkpoints.append(state)
            self._write_frame0(state)
            self._run_chunk(a0, a1, store=a1 == n_steps and m.recompute_stores)  # not recomputed
            state = self._read_frame((a1 - a0) * n_sub)
        self._check_bounds(state[0])
        energy = m.work.to_numpy()[: self.n_scenes, :n_steps].copy()
        t1 = time.perf_counter()
        real = np.float64 if c.precision == "f64" else np.float32
        work_grad = np.zeros((c.batch, c.max_actions))
        work_grad[: self.n_scenes, :n_steps] = weights * self.energy_scale
        carry = None
        for (a0, a1), start in zip(reversed(chunks), reversed(checkpoints), strict=True):
            if carry is not None:  # the last chunk's frames are still there from the forward pass
                self._write_frame0(start)
                self._run_chunk(a0, a1, store=m.recompute_stores)  # recompute its frames
            m.clear_grads((a1 - a0) * n_sub + 1, self.n)
            m.work.grad.from_numpy(work_grad.astype(real))
            last = (a1 - a0) * n_sub
            if carry is not None:
                m.write_state(last, self.n, *carry, grad=True)
            for s in reversed(range(a0, a1)):
                m.substeps_grad((s - a0) * n_sub, s * n_sub, s, n_sub, self.n)
            carry = self._read_frame(0, grad=True)
        grad = m.knife.grad.to_numpy()[: self.n_scenes, : sub.shape[1]].astype(np.float64)
        self.last_timing = {"forward_s": t1 - t0, "backward_s": time.perf_counter() - t1}
        return energy * self.energy_scale, grad

    def _run_chunk(self, a0: int, a1: int, store: bool) -> None:
        n_sub = self.config.substeps_per_action
        for s in range(a0, a1):
            if not store:
                self.mpm.substeps((s - a0) * n_sub, s * n_sub, s, n_sub, self.n)
                continue
            for j in range(n_sub):
                self.mpm.substep((s - a0) * n_sub + j, s * n_sub + j, s, self.n, store)

    def energy_and_action_grad(
        self, starts: np.ndarray, actions: np.ndarray, weights: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Energy (B, T) and the gradient of Σ weights·energy w.r.t. actions (B, T, 2) and starts (B, 3).

        The physics gives d/d(substep poses); the kinematics (torch) carries it back to the
        actions and the start pose, so the constant step length holds by construction.
        """
        import torch

        a = torch.tensor(actions, dtype=torch.float64, requires_grad=True)
        st = torch.tensor(starts, dtype=torch.float64, requires_grad=True)
        n_sub = self.config.substeps_per_action
        poses = torch.stack([kinematics.poses_from_actions(st[b], a[b]) for b in range(len(a))])
        sub = torch.stack([kinematics.substep_poses(p, n_sub) for p in poses])
        energy, grad = self.energy_and_grad(poses.detach().numpy(), weights)
        sub.backward(torch.as_tensor(grad))
        return energy, a.grad.numpy(), st.grad.numpy()
