"""The MLS-MPM solver: fields and kernels for a batch of cutting scenes, 2D or 3D.

One substep reads top to bottom as the physics does (Hu et al. 2018, MLS-MPM):
    trial F = (I + dt·C)·F  →  SVD  →  return mapping + stress, P2G  →  grid update
    (gravity, board, clamp, core, knife; work done by the knife)  →  G2P.
The forward kernels need no SVD but for inverted particles, and in 3D yielding ones
(`material`).
Everything has a frame axis over one checkpoint chunk (`x[f, p]`, `grid_m[f, b, i, j]`;
kernels read frame f and write f + 1, never in place), so the backward pass reads every
substep's state and grids from the frames. In 2D it is the hand-written adjoint
(`sim.adjoint`). In 3D, after a recompute that also stores the SVD, it runs per substep one
Taichi-generated adjoint (`substep_ad.grad`: G2P, grid, P2G in reverse) and the hand-written
SVD backward (`svd_grad`: differentiating Taichi's iterative SVD is not reliable); the 2D
tests take it as their reference. Without gradients there are two frames, used alternately.
On a CPU every loop is serial (see `Mpm.__init__`).

Differentiated kernels are branch-free single assignment (`ti.select`, fresh names): a local
reassigned under an `if` compiles into silently wrong gradients (machine-notes, trap 1).
"""

import math
from typing import Any

import numpy as np

from ninja_cli.sim import runtime
from ninja_cli.sim.config import SimConfig

# Parameter slots in the `prm` field: data, not constants, so a firmer fruit or a new dt
# needs no recompilation.
P_DT, P_MU, P_LAM, P_YIELD, P_VOL, P_MASS, P_GRAVITY = range(7)
P_FRICTION_BOARD, P_FRICTION_CORE, P_FRICTION_SUPPORT, P_FRICTION_KNIFE = range(7, 11)
P_BOARD_Y, P_SUPPORT_X, P_MASS_EPS = range(11, 14)
P_KNIFE_HALF_WIDTH, P_KNIFE_HEIGHT, P_KNIFE_COS, P_KNIFE_SIN = range(14, 18)
P_YIELD_RATIO = 18  # σ₁/σ₂ beyond which a 2D particle yields (`material`)
P_ELASTIC_3D = 19  # (3 + `elastic_bound`)³: tr(b)³/J² up to which a 3D particle is surely elastic
N_PARAMS = 20


def elastic_bound(threshold: float, a: float = 0.3) -> float:
    """A bound on Q = tr(b)/J^⅔ − 3 below which a 3D particle cannot yield, for the yield test
    |ε̂|² > `threshold` on the deviatoric Hencky strain ε̂ (ln σ less its mean). With xᵢ = 2ε̂ᵢ
    (Σxᵢ = 0), Q = Σ h(xᵢ), h(x) = eˣ − 1 − x ≥ 0. If Q ≤ h(−a), every xᵢ ≥ −a, where
    h(x) ≥ x²/2 + x³/6 ≥ (3 − a)/6·x²; so |ε̂|² = Σxᵢ²/4 ≤ Q·6/(4(3 − a)), within the threshold
    when Q ≤ 4(3 − a)/6·threshold. A 0.1% margin covers rounding; a particle above the bound
    takes the exact test."""
    if threshold <= 0.0:
        return -1.0
    return 0.999 * min(4.0 * (3.0 - a) / 6.0 * threshold, math.exp(-a) - 1.0 + a)


def build(config: SimConfig, n_particles_capacity: int, requires_grad: bool) -> Any:
    """Initialise Taichi for `config` and return an `Mpm` with fields allocated; in 2D its
    gradients come from the hand-written adjoint unless `config.adjoint` asks for Taichi's."""
    from ninja_cli.sim import adjoint

    ti = runtime.ensure(config.arch, config.precision)
    cls = _make_class(ti)
    if config.hand_adjoint:
        cls = adjoint.make_class(ti, cls)
    return cls(config, n_particles_capacity, requires_grad)


def _make_class(ti: Any) -> type:
    """Define the solver class against an initialised `ti` (Taichi must not load at import)."""

    @ti.data_oriented
    class Mpm:
        recompute_stores = True  # the backward reads the SVD a storing recompute keeps

        def __init__(self, config: SimConfig, n_cap: int, requires_grad: bool) -> None:
            dim, real = config.dim, ti.f64 if config.precision == "f64" else ti.f32
            self.config, self.dim, self.real = config, dim, real
            self.requires_grad = requires_grad
            # On a CPU every loop runs serially: Taichi's parallel loops pay ~0.1 ms of thread
            # dispatch per launch and turn `+=` into compare-and-swap atomics, 10× slower than
            # the plain adds a serial loop compiles to (docs/benchmarks.md). Cores are used by
            # running several simulators (optimize-demos workers) instead. GPUs stay parallel.
            self.serial = config.arch == "cpu"
            self.generation = runtime.generation()
            self.n_cap, self.batch = n_cap, config.batch
            self.frames = config.frames_per_chunk if requires_grad else 2
            self.grid_shape = config.grid_shape
            self.inv_dx = 1.0 / config.dx
            self.lower = ti.Vector(list(config.grid_lower))
            self.n_substeps_cap = config.max_actions * config.substeps_per_action + 1
            g = requires_grad
            fr, n = self.frames, n_cap
            # particle state per frame, scene units
            self.x = ti.Vector.field(dim, real, (fr, n), needs_grad=g)  # position
            self.v = ti.Vector.field(dim, real, (fr, n), needs_grad=g)  # velocity
            self.C = ti.Matrix.field(dim, dim, real, (fr, n), needs_grad=g)  # APIC affine velocity
            self.F = ti.Matrix.field(dim, dim, real, (fr, n), needs_grad=g)  # deformation gradient
            self.scene_of = ti.field(ti.i32, n)  # which batch scene a particle belongs to
            # per-substep intermediates, for Taichi's adjoint only (one unused frame otherwise)
            gi = g and self.recompute_stores
            fi = fr if gi else 1
            self.F_tmp = ti.Matrix.field(dim, dim, real, (fi, n), needs_grad=gi)  # trial deformation
            self.U = ti.Matrix.field(dim, dim, real, (fi, n), needs_grad=gi)  # SVD of F_tmp
            self.sig = ti.Vector.field(dim, real, (fi, n), needs_grad=gi)
            self.V = ti.Matrix.field(dim, dim, real, (fi, n), needs_grad=gi)
            # grid, one per scene and frame
            gs = (fr, self.batch, *self.grid_shape)
            self.grid_mv = ti.Vector.field(dim, real, gs, needs_grad=g)  # momentum after P2G
            self.grid_m = ti.field(real, gs, needs_grad=g)  # mass
            self.grid_v = ti.Vector.field(dim, real, gs, needs_grad=g)  # velocity after the update
            self.core_sdf = ti.field(real, gs[1:])  # static core collider sampled at nodes
            self.core_normal = ti.Vector.field(dim, real, gs[1:])
            # knife pose (x, y, θ) at every global substep, and work per action step
            self.knife = ti.Vector.field(3, real, (self.batch, self.n_substeps_cap), needs_grad=g)
            self.work = ti.field(real, (self.batch, config.max_actions), needs_grad=g)
            self.prm = ti.field(real, N_PARAMS)
            # 1: the scene is simulated; 0: frozen, its particles carried over unchanged and its
            # grid skipped (a finished closed-loop episode, an unused batch slot). Forward only.
            self.active = ti.field(ti.i32, self.batch)
            self.active.fill(1)
            # scene b's particles: [scene_start[b], scene_start[b + 1])
            self.scene_start = ti.field(ti.i32, self.batch + 1)
            self._set_params()

        def _set_params(self) -> None:
            c = self.config
            mat = c.effective_material
            vol = (c.dx / c.particles_per_axis) ** c.dim  # physical volume, not the original's (dx/2)²
            values = np.zeros(N_PARAMS)
            values[[P_DT, P_MU, P_LAM, P_YIELD, P_VOL, P_MASS, P_GRAVITY]] = [
                c.dt,
                mat.mu,
                mat.lam,
                mat.yield_stress,
                vol,
                vol * mat.density,
                c.gravity,
            ]
            values[[P_FRICTION_BOARD, P_FRICTION_CORE, P_FRICTION_SUPPORT, P_FRICTION_KNIFE]] = [
                c.contact.board_friction,
                c.contact.core_friction,
                c.contact.support_friction,
                c.contact.knife_friction,
            ]
            support_x = c.contact.support_x[0] if c.contact.support else 1e3
            values[[P_BOARD_Y, P_SUPPORT_X, P_MASS_EPS]] = [
                c.scene.meat_lower[1] if c.contact.board else -1e3,
                support_x,
                1e-3 * vol * mat.density,
            ]
            # |ln(σ₁/σ₂)|/√2 regularised by 1e-8 beyond τ_y/2μ (`elastoplastic`'s yield test)
            threshold = (mat.yield_stress / (2.0 * mat.mu)) ** 2 - 1e-8
            values[P_YIELD_RATIO] = np.exp(min(np.sqrt(2.0 * max(threshold, 0.0)), 80.0))  # 80: never
            values[P_ELASTIC_3D] = (3.0 + elastic_bound(threshold)) ** 3  # tr(b)³ ≤ this·J² (`material_3d`)
            k = c.knife
            values[[P_KNIFE_HALF_WIDTH, P_KNIFE_HEIGHT, P_KNIFE_COS, P_KNIFE_SIN]] = [
                k.half_width,
                k.height,
                np.cos(k.wedge_half_angle),
                np.sin(k.wedge_half_angle),
            ]
            self.prm.from_numpy(values.astype(np.float64 if c.precision == "f64" else np.float32))

        # ---- helpers -------------------------------------------------------------------
        @ti.func
        def stencil(self, xp):
            """Base node and quadratic B-spline weights of a particle at xp."""
            Xp = (xp - self.lower) * self.inv_dx
            base = ti.max(ti.min(ti.cast(Xp - 0.5, ti.i32), ti.Vector(self.grid_shape) - 3), 0)
            fx = Xp - ti.cast(base, self.real)
            w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2]
            return base, fx, w

        @ti.func
        def diag(self, values):
            return ti.Matrix(
                [
                    [values[i] if i == j else 0.0 for j in ti.static(range(self.dim))]
                    for i in ti.static(range(self.dim))
                ]
            )

        @ti.func
        def elastoplastic(self, F_tmp, U, sig, V, differentiable: ti.template()):
            """Von Mises return mapping in Hencky strain, then fixed-corotated Kirchhoff stress.

            When nothing yields F passes through untouched, so the SVD only enters through R.
            `differentiable` takes the branch-free form `substep_ad`'s adjoint needs; the
            fused kernel, never differentiated by Taichi, branches (`material`) and runs the same
            arithmetic whether it stores the SVD or not, so a gradient pass's forward values
            equal a plain rollout's to the bit (its adjoint sees them to round-off).
            """
            mu, tau_y = self.prm[P_MU], self.prm[P_YIELD]
            sig_c = ti.max(sig, 0.05)  # guards log and the SVD gradient against collapsed cells
            eps = ti.log(sig_c)
            eps_hat = eps - eps.sum() / self.dim
            eps_norm = ti.sqrt(eps_hat.dot(eps_hat) + 1e-8)
            d_gamma = eps_norm - tau_y / (2.0 * mu)
            F_new = F_tmp
            if ti.static(differentiable):
                eps_new = eps - ti.max(d_gamma, 0.0) / eps_norm * eps_hat
                F_yield = U @ self.diag(ti.exp(eps_new)) @ V.transpose()
                # A blend, not ti.select or an `if`: both compile into reverse kernels that load
                # before they store (silently wrong gradients).
                F_new = F_tmp + ti.cast(d_gamma > 0.0, self.real) * (F_yield - F_tmp)
            else:
                if d_gamma > 0.0:  # forward only: most particles do not yield, skip the projection
                    F_new = U @ self.diag(ti.exp(eps - d_gamma / eps_norm * eps_hat)) @ V.transpose()
            return F_new, self.kirchhoff(F_new, U @ V.transpose())

        @ti.func
        def kirchhoff(self, F, R):
            """Fixed-corotated Kirchhoff stress 2μ(F − R)Fᵀ + λJ(J − 1)I, R the rotation of F."""
            J = F.determinant()
            return 2.0 * self.prm[P_MU] * (F - R) @ F.transpose() + ti.Matrix.identity(
                self.real, self.dim
            ) * self.prm[P_LAM] * J * (J - 1.0)

        @ti.func
        def material(self, F_tmp):
            """The forward-only constitutive update, `elastoplastic`'s physics. In 2D a particle
            that keeps its orientation (det F > 0), nearly all of them, needs no SVD. With
            q₁ = (a + d)² + (c − b)², q₂ = (a − d)² + (b + c)²: the rotation is the closed-form
            polar factor R = [[a + d, b − c], [c − b, a + d]]/√q₁ (Taichi's own), the singular
            values are (√q₁ ± √q₂)/2, and since F = (σ₁ + σ₂)/2·R + (σ₁ − σ₂)/2·Q with
            Q = U·diag(1, −1)·Vᵀ, the return mapping only replaces σ by the projected
            exp(ε_new) in that sum. The SVD was about a third of a forward substep."""
            F_new, stress = F_tmp, ti.Matrix.zero(self.real, self.dim, self.dim)
            if ti.static(self.dim == 2):
                a, b, c, d = F_tmp[0, 0], F_tmp[0, 1], F_tmp[1, 0], F_tmp[1, 1]
                if a * d - b * c > 0.0:
                    r1 = ti.sqrt((a + d) ** 2 + (c - b) ** 2)  # σ₁ + σ₂
                    r2 = ti.sqrt((a - d) ** 2 + (b + c) ** 2)  # σ₁ − σ₂
                    R = ti.Matrix([[a + d, b - c], [c - b, a + d]]) / r1
                    s1, s2 = ti.max(0.5 * (r1 + r2), 0.05), ti.max(0.5 * (r1 - r2), 0.05)
                    # yield: the deviatoric Hencky strain's norm |ln(σ₁/σ₂)|/√2 (regularised as in
                    # `elastoplastic`) beyond τ_y/2μ, i.e. σ₁/σ₂ beyond the precomputed ratio
                    if s1 > self.prm[P_YIELD_RATIO] * s2:
                        e1, e2 = ti.log(s1), ti.log(s2)
                        half = 0.5 * (e1 - e2)  # ε̂ = (half, −half)
                        norm = ti.sqrt(2.0 * half * half + 1e-8)
                        shrink = ti.max(norm - self.prm[P_YIELD] / (2.0 * self.prm[P_MU]), 0.0) / norm
                        p1, p2 = ti.exp(e1 - shrink * half), ti.exp(e2 + shrink * half)
                        Q = (2.0 * F_tmp - r1 * R) / r2
                        F_new = 0.5 * (p1 + p2) * R + 0.5 * (p1 - p2) * Q
                    stress = self.kirchhoff(F_new, R)
                else:
                    F_new, stress = self.svd_material(F_tmp)
            else:
                F_new, stress = self.material_3d(F_tmp)
            return F_new, stress

        @ti.func
        def material_3d(self, F_tmp):
            """`material` in 3D, where the SVD was three quarters of a substep. A particle that
            keeps its orientation and stays elastic needs only the left stretch √b = R·Fᵀ
            (b = F·Fᵀ), and then 2μ(F − R)Fᵀ = 2μ(b − √b). Cayley–Hamilton gives √b from the
            invariants i₁, i₂ of the singular values (their sum and pairwise products):
            √b = ((i₁² − i₂)·b + i₁J·I − b²)/(i₁i₂ − J) (Hoger and Carlson). Most particles
            are plainly elastic: tr(b)/J^⅔ − 3 within `elastic_bound`, tested as
            tr(b)³ ≤ (3 + bound)³·J² (no root); there i₁, i₂ come from b's invariants by
            Newton's method (`stretch_invariants`); the rest take b's eigenvalues
            (`sym_eigenvalues`) for the exact yield test, and the SVD if they yield. Inverted
            particles take the SVD."""
            F_new, stress = F_tmp, ti.Matrix.zero(self.real, 3, 3)
            J = F_tmp.determinant()
            if J > 0.0:
                b = F_tmp @ F_tmp.transpose()
                big1 = b.trace()
                if big1 * big1 * big1 <= self.prm[P_ELASTIC_3D] * J * J:
                    i1, i2 = self.stretch_invariants(b, big1, J)
                    stress = self.elastic_3d(b, J, i1, i2)
                else:
                    s = ti.sqrt(ti.max(self.sym_eigenvalues(b), 0.0))
                    eps = ti.log(ti.max(s, 0.05))
                    eps_hat = eps - eps.sum() / 3.0
                    d_gamma = ti.sqrt(eps_hat.dot(eps_hat) + 1e-8) - self.prm[P_YIELD] / (
                        2.0 * self.prm[P_MU]
                    )
                    if d_gamma > 0.0:
                        F_new, stress = self.svd_material(F_tmp)
                    else:
                        stress = self.elastic_3d(b, J, s.sum(), s[0] * s[1] + s[1] * s[2] + s[2] * s[0])
            else:
                F_new, stress = self.svd_material(F_tmp)
            return F_new, stress

        @ti.func
        def elastic_3d(self, b, J, i1, i2):
            """Fixed-corotated Kirchhoff stress 2μ(b − √b) + λJ(J − 1)I of an elastic particle."""
            eye = ti.Matrix.identity(self.real, 3)
            root_b = ((i1 * i1 - i2) * b + (i1 * J) * eye - b @ b) / (i1 * i2 - J)
            return 2.0 * self.prm[P_MU] * (b - root_b) + eye * self.prm[P_LAM] * J * (J - 1.0)

        @ti.func
        def stretch_invariants(self, b, big1, J):
            """i₁ = Σσ and i₂ = Σσᵢσⱼ from b's invariants I₁ = Σσ², I₂ = Σσᵢ²σⱼ² and J = Πσ:
            i₁² − 2i₂ = I₁ and i₂² − 2J·i₁ = I₂, solved by Newton from (√(3I₁), I₁), the root
            for an isotropic stretch. `P_ELASTIC_3D` keeps the deviatoric strain small, so the
            start is within ~1e-3 of the root and each step squares the error."""
            big2 = 0.5 * (big1 * big1 - (b * b).sum())
            i1, i2 = ti.sqrt(3.0 * big1), big1
            for _ in ti.static(range(3 if ti.static(self.real == ti.f64) else 2)):
                g1 = i1 * i1 - 2.0 * i2 - big1
                g2 = i2 * i2 - 2.0 * J * i1 - big2
                det = 2.0 * (i1 * i2 - J)  # half the Jacobian's determinant
                d1, d2 = (i2 * g1 + g2) / det, (J * g1 + i1 * g2) / det
                i1 -= d1
                i2 -= d2
            return i1, i2

        @ti.func
        def sym_eigenvalues(self, b):
            """Eigenvalues of a symmetric 3×3 matrix by the trigonometric closed form (Smith
            1961). Near a repeated eigenvalue the split between the two is ill-conditioned, but
            `material_3d` uses only symmetric functions of them, which are not."""
            q = b.trace() / 3.0
            d = b - q * ti.Matrix.identity(self.real, 3)
            p2 = (
                d[0, 0] ** 2
                + d[1, 1] ** 2
                + d[2, 2] ** 2
                + 2.0 * (b[0, 1] ** 2 + b[0, 2] ** 2 + b[1, 2] ** 2)
            )
            lam = ti.Vector([q, q, q])
            if p2 > 0.0:
                p = ti.sqrt(p2 / 6.0)
                r = ti.min(ti.max(0.5 * (d / p).determinant(), -1.0), 1.0)
                phi = ti.acos(r) / 3.0
                l1 = q + 2.0 * p * ti.cos(phi)
                l3 = q + 2.0 * p * ti.cos(phi + 2.0 * np.pi / 3.0)
                lam = ti.Vector([l1, 3.0 * q - l1 - l3, l3])
            return lam

        @ti.func
        def svd_material(self, F_tmp):
            U, S, V = ti.svd(F_tmp, self.real)
            sig = ti.Vector([S[d, d] for d in ti.static(range(self.dim))])
            return self.elastoplastic(F_tmp, U, sig, V, False)

        @ti.func
        def lift(self, v2):
            """A planar (x, y) vector in the simulation's dimension (z = 0 in 3D)."""
            return ti.Vector([v2[0], v2[1]] + [0.0 for _ in ti.static(range(self.dim - 2))])

        @ti.func
        def knife_sdf(self, q):
            """Signed distance and outward normal of the blade in its own frame (tip at 0)."""
            ca, sa = self.prm[P_KNIFE_COS], self.prm[P_KNIFE_SIN]
            hw = self.prm[P_KNIFE_HALF_WIDTH]
            d0 = ca * q[0] - sa * q[1]  # right wedge face
            d1 = -ca * q[0] - sa * q[1]  # left wedge face
            d2 = q[0] - hw  # right side
            d3 = -q[0] - hw  # left side
            d4 = q[1] - self.prm[P_KNIFE_HEIGHT]  # spine
            n0 = ti.Vector([ca, -sa])
            n1 = ti.Vector([-ca, -sa])
            s01 = ti.max(d0, d1)
            m01 = ti.select(d1 > d0, n1, n0)
            s012 = ti.max(s01, d2)
            m012 = ti.select(d2 > s01, ti.Vector([1.0, 0.0]), m01)
            s0123 = ti.max(s012, d3)
            m0123 = ti.select(d3 > s012, ti.Vector([-1.0, 0.0]), m012)
            s_all = ti.max(s0123, d4)
            m_all = ti.select(d4 > s0123, ti.Vector([0.0, 1.0]), m0123)
            return s_all, m_all

        @ti.func
        def knife_motion(self, b, g, pos):
            """The blade over substep g of scene b, seen from grid node `pos`: the rigid motion
            from pose g to pose g + 1 gives the node's position q in the blade's frame and the
            blade's velocity vk2 there; also its signed distance and outward normal (world n2)."""
            k0, k1 = self.knife[b, g], self.knife[b, g + 1]
            return self.knife_motion_at(
                k0, k1, ti.Vector([ti.cos(k0[2]), ti.sin(k0[2]), ti.cos(k1[2]), ti.sin(k1[2])]), pos
            )

        @ti.func
        def knife_motion_at(self, k0, k1, trig, pos):
            """`knife_motion` from the two poses and their (cos θ0, sin θ0, cos θ1, sin θ1)."""
            c0, s0, c1, s1 = trig[0], trig[1], trig[2], trig[3]
            rel = ti.Vector([pos[0] - k0[0], pos[1] - k0[1]])
            q = ti.Vector([c0 * rel[0] + s0 * rel[1], -s0 * rel[0] + c0 * rel[1]])  # R(−θ0)·rel
            moved = ti.Vector([k1[0] + c1 * q[0] - s1 * q[1], k1[1] + s1 * q[0] + c1 * q[1]])
            vk2 = (moved - ti.Vector([pos[0], pos[1]])) / self.prm[P_DT]
            sdf_k, n_local = self.knife_sdf(q)
            n2 = ti.Vector([c0 * n_local[0] - s0 * n_local[1], s0 * n_local[0] + c0 * n_local[1]])
            return c0, s0, c1, s1, rel, q, vk2, sdf_k, n_local, n2

        # ---- kernels: one substep ----------------------------------------------------------
        # Taichi's backward pass (3D, and the 2D tests' reference): `substep_ad.grad`, then the
        # hand-written `svd_grad`.
        @ti.kernel
        def svd_grad(self, f: ti.i32, n: ti.i32):
            """dL/dF_tmp from dL/dU, dL/dσ, dL/dV (Townsend's formula, split for stability),
            then through the trial step F_tmp = (I + dt·C)·F to dL/dC and dL/dF.

            The off-diagonal term F_ij(J_ij σ_j + σ_i K_ij)/(σ_j² − σ_i²) is written as
            ½(J+K)_ij/(σ_j − σ_i) + ½(J−K)_ij/(σ_j + σ_i): for a loss that sees only R = UVᵀ,
            J + K = 0 and the singular part vanishes instead of blowing up at F = I.
            """
            ti.loop_config(serialize=self.serial)
            for p in range(n):
                U, V, s = self.U[f, p], self.V[f, p], self.sig[f, p]
                gU, gV, gs = self.U.grad[f, p], self.V.grad[f, p], self.sig.grad[f, p]
                Jm = U.transpose() @ gU - gU.transpose() @ U
                Km = V.transpose() @ gV - gV.transpose() @ V
                inner = ti.Matrix.zero(self.real, self.dim, self.dim)
                for i, j in ti.static(ti.ndrange(self.dim, self.dim)):
                    if ti.static(i == j):
                        inner[i, j] = gs[i]
                    else:
                        diff = s[j] - s[i]
                        safe = ti.select(diff >= 0.0, ti.max(diff, 1e-6), ti.min(diff, -1e-6))
                        inner[i, j] = 0.5 * (Jm[i, j] + Km[i, j]) / safe + 0.5 * (Jm[i, j] - Km[i, j]) / (
                            s[j] + s[i]
                        )
                g_tmp = self.F_tmp.grad[f, p] + U @ inner @ V.transpose()
                eye = ti.Matrix.identity(self.real, self.dim)
                dt = self.prm[P_DT]
                self.F.grad[f, p] += (eye + dt * self.C[f, p]).transpose() @ g_tmp
                self.C.grad[f, p] += dt * g_tmp @ self.F[f, p].transpose()

        # Loop bodies are funcs so the differentiable kernels (one phase each) and the fused
        # forward-only kernel run the same physics.
        @ti.func
        def p2g_particle(self, f, p, F_new, stress):
            b = self.scene_of[p]
            base, fx, w = self.stencil(self.x[f, p])
            self.F[(f + 1) % self.frames, p] = F_new
            mass = self.prm[P_MASS]
            affine = -self.prm[P_DT] * self.prm[P_VOL] * 4.0 * self.inv_dx**2 * stress + mass * self.C[f, p]
            momentum = mass * self.v[f, p]
            for offset in ti.static(ti.grouped(ti.ndrange(*([3] * self.dim)))):
                dpos = (ti.cast(offset, self.real) - fx) / self.inv_dx
                wt = 1.0
                for d in ti.static(range(self.dim)):
                    wt *= w[offset[d]][d]
                self.grid_mv[f, b, base + offset] += wt * (momentum + affine @ dpos)
                self.grid_m[f, b, base + offset] += wt * mass

        @ti.func
        def grid_node(self, f, g, s, J):
            """Grid velocity update of node J = (scene, i, j[, k]); empty nodes (about half the
            bounded grid) skip the collider work. The `if` holds no reassigned local, so its
            adjoint is exact (machine-notes, trap 1)."""
            m = self.grid_m[f, J]
            if m > self.prm[P_MASS_EPS]:
                b, node, pos = self.node_place(J)
                v0 = self.grid_mv[f, J] / m + self.gravity_kick()
                zero = ti.Vector.zero(self.real, self.dim)
                n_b, f_b, in_b, n_s, f_s, in_s, n_c, f_c, in_c = self.static_colliders(J, pos)
                v1 = self.collide(v0, n_b, f_b, zero, in_b)
                v2 = self.collide(v1, n_s, f_s, zero, in_s)
                v3 = self.collide(v2, n_c, f_c, zero, in_c)
                _c0, _s0, _c1, _s1, _rel, _q, vk2, sdf_k, _nl, n2 = self.knife_motion(b, g, pos)
                vk = self.lift(vk2)
                v4 = self.collide(v3, self.lift(n2), self.prm[P_FRICTION_KNIFE], vk, sdf_k < 0.0)
                self.work[b, s] += m * (v4 - v3).dot(vk)  # impulse · knife velocity
                v5 = ti.Vector(
                    [ti.select(self.wall_stops(node, v4, d), 0.0, v4[d]) for d in ti.static(range(self.dim))]
                )
                self.grid_v[f, J] = v5
            else:
                self.grid_v[f, J] = ti.Vector.zero(self.real, self.dim)

        @ti.func
        def collide(self, v, normal, friction, v_collider, inside):
            """Coulomb contact against a rigid collider moving at v_collider; no-op outside it."""
            rel = v - v_collider
            vn = rel.dot(normal)
            push = ti.min(vn, 0.0)  # only the approaching part is removed
            rel_t = rel - vn * normal
            t_norm = ti.sqrt(rel_t.dot(rel_t) + 1e-20)
            keep = ti.max(0.0, 1.0 + friction * push / t_norm)
            rel_new = rel_t * keep + (vn - push) * normal
            return ti.select(inside, v_collider + rel_new, v)

        @ti.func
        def node_place(self, J):
            """Scene, grid index and position of node J = (scene, i, j[, k])."""
            node = ti.Vector([J[d + 1] for d in ti.static(range(self.dim))])
            return J[0], node, self.lower + ti.cast(node, self.real) / self.inv_dx

        @ti.func
        def gravity_kick(self):
            return ti.Vector.unit(self.dim, 1, self.real) * (self.prm[P_GRAVITY] * self.prm[P_DT])

        @ti.func
        def static_colliders(self, J, pos):
            """(normal, friction, inside) of the board, the support and the core at node J, in the
            order the grid update applies them."""
            up = ti.Vector.unit(self.dim, 1, self.real)
            left = -ti.Vector.unit(self.dim, 0, self.real)
            board_sdf = pos[1] - self.prm[P_BOARD_Y]
            support_sdf = self.prm[P_SUPPORT_X] - pos[0]
            return (
                up,
                self.prm[P_FRICTION_BOARD],
                board_sdf <= 0.0,
                left,
                self.prm[P_FRICTION_SUPPORT],
                support_sdf <= 0.0,
                self.core_normal[J],
                self.prm[P_FRICTION_CORE],
                self.core_sdf[J] < 0.0,
            )

        @ti.func
        def wall_stops(self, node, v, d: ti.template()):
            """The grid's outer two layers stop motion outward along axis d."""
            return (node[d] < 2 and v[d] < 0.0) or (
                node[d] > ti.static(self.grid_shape[d]) - 3 and v[d] > 0.0
            )

        @ti.func
        def g2p_particle(self, f, p):
            b = self.scene_of[p]
            base, fx, w = self.stencil(self.x[f, p])
            new_v = ti.Vector.zero(self.real, self.dim)
            new_C = ti.Matrix.zero(self.real, self.dim, self.dim)
            for offset in ti.static(ti.grouped(ti.ndrange(*([3] * self.dim)))):
                dpos = ti.cast(offset, self.real) - fx
                wt = 1.0
                for d in ti.static(range(self.dim)):
                    wt *= w[offset[d]][d]
                gv = self.grid_v[f, b, base + offset]
                new_v += wt * gv
                new_C += 4.0 * self.inv_dx * wt * gv.outer_product(dpos)
            nf = (f + 1) % self.frames
            self.v[nf, p] = new_v
            self.C[nf, p] = new_C
            self.x[nf, p] = self.x[f, p] + self.prm[P_DT] * new_v

        @ti.kernel
        def substep_ad(self, f: ti.i32, g: ti.i32, s: ti.i32, n: ti.i32):
            """The substep from the stored SVD on, for Taichi to differentiate: never launched
            forward (the fused kernel stored its values), only its `.grad`, which runs the three
            loops' adjoints in reverse order in one launch. Its loops repeat the fused kernel's
            on purpose: Taichi's autodiff refuses loops that come from an inlined func."""
            ti.loop_config(serialize=self.serial)
            for p in range(n):
                F_new, stress = self.elastoplastic(
                    self.F_tmp[f, p], self.U[f, p], self.sig[f, p], self.V[f, p], True
                )
                self.p2g_particle(f, p, F_new, stress)
            ti.loop_config(serialize=self.serial)
            for J in ti.grouped(ti.ndrange(self.batch, *self.grid_shape)):
                self.grid_node(f, g, s, J)
            ti.loop_config(serialize=self.serial)
            for p in range(n):
                self.g2p_particle(f, p)

        @ti.kernel
        def substep_fused(self, f: ti.i32, g: ti.i32, s: ti.i32, n: ti.i32, store: ti.template()):
            """A whole substep in one launch. With `store` it also keeps the intermediates that
            the backward kernels read (the recompute pass); without, it only advances
            the state (rollouts, and the gradient's forward pass up to its last chunk)."""
            self.substep_body(f, g, s, store, True)

        @ti.kernel
        def substeps_serial(self, f0: ti.i32, g0: ti.i32, s: ti.i32, count: ti.i32):
            """`count` forward substeps from frame f0 (global substep g0) in one launch, for the
            CPU, where every loop is serial anyway: the same operations in the same order as
            `count` launches of `substep_fused`, without ~27 kernel calls from Python a move."""
            ti.loop_config(serialize=True)
            for j in range(count):
                self.substep_body((f0 + j) % self.frames, g0 + j, s, False, False)

        @ti.func
        def substep_body(self, f, g, s, store: ti.template(), top: ti.template()):
            """The four phases of a substep; `top`: they are the kernel's outermost loops.
            Frozen scenes (`active`) cost a copy per particle: each scene has its own grid, so
            the others' values do not change by a bit."""
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for b in range(self.batch):
                if self.active[b]:
                    for node in ti.grouped(ti.ndrange(*self.grid_shape)):
                        self.grid_m[f, b, node] = 0.0
                        self.grid_mv[f, b, node] = ti.Vector.zero(self.real, self.dim)
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for b in range(self.batch):
                nf = (f + 1) % self.frames
                for p in range(self.scene_start[b], self.scene_start[b + 1]):
                    if self.active[b]:
                        eye = ti.Matrix.identity(self.real, self.dim)
                        F_tmp = (eye + self.prm[P_DT] * self.C[f, p]) @ self.F[f, p]
                        if ti.static(store):
                            U, S, V = ti.svd(F_tmp, self.real)
                            self.F_tmp[f, p] = F_tmp
                            self.U[f, p] = U
                            self.sig[f, p] = ti.Vector([S[d, d] for d in ti.static(range(self.dim))])
                            self.V[f, p] = V
                        F_new, stress = self.material(F_tmp)
                        self.p2g_particle(f, p, F_new, stress)
                    else:
                        self.F[nf, p] = self.F[f, p]
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for b in range(self.batch):
                if self.active[b]:
                    for node in ti.grouped(ti.ndrange(*self.grid_shape)):
                        self.grid_node(
                            f, g, s, ti.Vector([b] + [node[d] for d in ti.static(range(self.dim))])
                        )
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for b in range(self.batch):
                nf = (f + 1) % self.frames
                for p in range(self.scene_start[b], self.scene_start[b + 1]):
                    if self.active[b]:
                        self.g2p_particle(f, p)
                    else:
                        self.x[nf, p] = self.x[f, p]
                        self.v[nf, p] = self.v[f, p]
                        self.C[nf, p] = self.C[f, p]

        # ---- state transfer ----------------------------------------------------------------
        @ti.kernel
        def copy_frame(self, src: ti.i32, dst: ti.i32, n: ti.i32):
            ti.loop_config(serialize=self.serial)
            for p in range(n):
                self.x[dst, p] = self.x[src, p]
                self.v[dst, p] = self.v[src, p]
                self.C[dst, p] = self.C[src, p]
                self.F[dst, p] = self.F[src, p]

        @ti.kernel
        def _transfer(
            self,
            f: ti.i32,
            n: ti.i32,
            X: ti.template(),
            V: ti.template(),
            Cf: ti.template(),
            Ff: ti.template(),
            x: ti.types.ndarray(),
            v: ti.types.ndarray(),
            C: ti.types.ndarray(),
            F: ti.types.ndarray(),
            to_fields: ti.template(),
        ):
            """Frame f of (X, V, Cf, Ff) ↔ numpy arrays (x, v, C, F), in one launch."""
            ti.loop_config(serialize=self.serial)
            for p in range(n):
                for i in ti.static(range(self.dim)):
                    if ti.static(to_fields):
                        X[f, p][i] = x[p, i]
                        V[f, p][i] = v[p, i]
                    else:
                        x[p, i] = X[f, p][i]
                        v[p, i] = V[f, p][i]
                    for j in ti.static(range(self.dim)):
                        if ti.static(to_fields):
                            Cf[f, p][i, j] = C[p, i, j]
                            Ff[f, p][i, j] = F[p, i, j]
                        else:
                            C[p, i, j] = Cf[f, p][i, j]
                            F[p, i, j] = Ff[f, p][i, j]

        def _state_fields(self, grad: bool) -> tuple:
            fields = (self.x, self.v, self.C, self.F)
            return tuple(fld.grad for fld in fields) if grad else fields

        def read_state(self, f: int, n: int, *out: np.ndarray, grad: bool = False) -> None:
            """Copy frame f's (x, v, C, F), or their gradients, into numpy arrays."""
            self._transfer(f, n, *self._state_fields(grad), *out, False)

        def write_state(self, f: int, n: int, *state: np.ndarray, grad: bool = False) -> None:
            self._transfer(f, n, *self._state_fields(grad), *state, True)

        @ti.kernel
        def material_update(
            self,
            k: ti.i32,
            F_in: ti.types.ndarray(),
            F_out: ti.types.ndarray(),
            stress_out: ti.types.ndarray(),
        ):
            """The constitutive update alone (SVD, return mapping, stress) on k given F_tmp."""
            ti.loop_config(serialize=self.serial)
            for p in range(k):
                F_tmp = ti.Matrix(
                    [[F_in[p, i, j] for j in ti.static(range(self.dim))] for i in ti.static(range(self.dim))]
                )
                F_new, stress = self.material(F_tmp)
                for i, j in ti.static(ti.ndrange(self.dim, self.dim)):
                    F_out[p, i, j] = F_new[i, j]
                    stress_out[p, i, j] = stress[i, j]

        @ti.kernel
        def clear_grads(self, frames: ti.i32, n: ti.i32):
            """Zero the gradients of the first `frames` frames in one launch (once per chunk:
            with a frame axis nothing needs clearing between substeps)."""
            ti.loop_config(serialize=self.serial)
            for f, p in ti.ndrange(frames, n):
                self.x.grad[f, p] = ti.Vector.zero(self.real, self.dim)
                self.v.grad[f, p] = ti.Vector.zero(self.real, self.dim)
                self.C.grad[f, p] = ti.Matrix.zero(self.real, self.dim, self.dim)
                self.F.grad[f, p] = ti.Matrix.zero(self.real, self.dim, self.dim)
                self.F_tmp.grad[f, p] = ti.Matrix.zero(self.real, self.dim, self.dim)
                self.U.grad[f, p] = ti.Matrix.zero(self.real, self.dim, self.dim)
                self.sig.grad[f, p] = ti.Vector.zero(self.real, self.dim)
                self.V.grad[f, p] = ti.Matrix.zero(self.real, self.dim, self.dim)
            ti.loop_config(serialize=self.serial)
            for J in ti.grouped(ti.ndrange(frames, self.batch, *self.grid_shape)):
                self.grid_mv.grad[J] = ti.Vector.zero(self.real, self.dim)
                self.grid_m.grad[J] = 0.0
                self.grid_v.grad[J] = ti.Vector.zero(self.real, self.dim)

        def substep(self, f: int, g: int, s: int, n: int, store: bool = False) -> None:
            """Advance frame f by one substep (global substep g, inside action step s);
            `store` keeps what back-propagating through it needs."""
            self.substep_fused(f, g, s, n, store and self.requires_grad)

        def substeps(self, f: int, g: int, s: int, count: int, n: int) -> None:
            """Advance `count` substeps without storing, from frame f (global substep g, inside
            action step s): one launch on the CPU, one a substep on CUDA (parallel loops)."""
            if self.serial:
                self.substeps_serial(f, g, s, count)
                return
            for j in range(count):
                self.substep_fused((f + j) % self.frames, g + j, s, n, False)

        def substeps_grad(self, f: int, g: int, s: int, count: int, n: int) -> None:
            """Back-propagate through `count` substeps from frame f (global substep g, action s),
            whose forward values a storing recompute kept: Taichi's adjoint, then `svd_grad`."""
            for j in reversed(range(count)):
                self.substep_ad.grad(f + j, g + j, s, n)
                self.svd_grad(f + j, n)

    return Mpm
