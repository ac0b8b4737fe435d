"""The hand-written adjoint of a 2D substep: G2P, grid update and P2G + return mapping in reverse.

Why by hand: Taichi's generated adjoint (`Mpm.substep_ad.grad`) needs the forward's SVD stored by
a recompute that launches once a substep, and then two more launches a substep backward
(`svd_grad`). This one reads only what a plain forward leaves in the chunk's frames (x, v, C, F
and the grids), rebuilds the rest per particle (the 2D polar factor and singular values in
closed form, as `Mpm.material` does), and runs all substeps of an action in one launch on the
CPU. The same derivative as the generated one, to rounding, and closer to finite differences
where Taichi's SVD-based replay is off (tests/test_sim_adjoint.py); the generated one stays
for 3D and as that test's reference.

Notation in the 2D material adjoint, F = [[a, b], [c, d]]: r₁ = √((a + d)² + (c − b)²),
r₂ = √((a − d)² + (b + c)²), R = rot(θ) with θ = atan2(c − b, a + d) (the polar factor when
det F > 0), Q = [[cos φ, sin φ], [sin φ, −cos φ]] with φ = atan2(b + c, a − d), so
F = r₁/2·R + r₂/2·Q, ∂r₁/∂F = R, ∂r₂/∂F = Q, ∂θ/∂F = (dR/dθ)/r₁, ∂φ/∂F = (dQ/dφ)/r₂.
"""

from typing import Any

from ninja_cli.sim.mpm import (
    P_DT,
    P_FRICTION_KNIFE,
    P_LAM,
    P_MASS,
    P_MASS_EPS,
    P_MU,
    P_VOL,
    P_YIELD,
    P_YIELD_RATIO,
)


def make_class(ti: Any, base: type) -> type:
    """`base` (the `Mpm` class) with the hand-written 2D adjoint."""

    @ti.func
    def collide_adjoint(v, normal, friction, v_collider, inside, g_out):
        """The adjoint of `Mpm.collide`: g_out = dL/d(its result) → dL/dv, dL/dnormal, dL/dv_collider."""
        g_v, g_n, g_vc = g_out, 0.0 * g_out, 0.0 * g_out
        if inside:
            rel = v - v_collider
            vn = rel.dot(normal)
            push = ti.min(vn, 0.0)
            rel_t = rel - vn * normal
            t_norm = ti.sqrt(rel_t.dot(rel_t) + 1e-20)
            arg = 1.0 + friction * push / t_norm
            keep = ti.max(0.0, arg)
            g_vc = g_out  # result = v_collider + rel_t·keep + (vn − push)·normal
            g_rel_t = g_out * keep
            g_arg = ti.select(arg > 0.0, g_out.dot(rel_t), 0.0)
            g_normal_part = g_out.dot(normal)  # d/d(vn − push)
            g_n = g_out * (vn - push)
            g_push = g_arg * friction / t_norm - g_normal_part
            g_rel_t += (-g_arg * friction * push / (t_norm * t_norm)) * rel_t / t_norm
            g_vn = g_normal_part + ti.select(vn < 0.0, g_push, 0.0) - g_rel_t.dot(normal)
            g_n += g_vn * rel - vn * g_rel_t
            g_v = g_rel_t + g_vn * normal
            g_vc -= g_v
        return g_v, g_n, g_vc

    @ti.data_oriented
    class HandAdjointMpm(base):
        recompute_stores = False

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.knife_trig = ti.Vector.field(4, self.real, self.batch)  # this substep's, per scene

        @ti.func
        def weight_grad(self, fx, gw):
            """d/dfx of the quadratic B-spline weights, given gw[k, d] = dL/dw[k][d]."""
            g = ti.Vector.zero(self.real, self.dim)
            for d in ti.static(range(self.dim)):
                g[d] = gw[0, d] * (fx[d] - 1.5) + gw[1, d] * 2.0 * (1.0 - fx[d]) + gw[2, d] * (fx[d] - 0.5)
            return g

        @ti.func
        def g2p_adjoint(self, f, p):
            nf = (f + 1) % self.frames
            b = self.scene_of[p]
            base, fx, w = self.stencil(self.x[f, p])
            gx_new = self.x.grad[nf, p]
            g_v = self.v.grad[nf, p] + self.prm[P_DT] * gx_new
            g_C = 4.0 * self.inv_dx * self.C.grad[nf, p]
            v_new = ti.Vector.zero(self.real, self.dim)  # Σ wt·gv, through which g_C reaches fx
            gw = ti.Matrix.zero(self.real, 3, self.dim)
            for offset in ti.static(ti.grouped(ti.ndrange(3, 3))):
                dpos = ti.cast(offset, self.real) - fx
                partial = ti.Vector([w[offset[1]][1], w[offset[0]][0]])  # wt / each axis' factor
                wt = partial[0] * partial[1]
                gv = self.grid_v[f, b, base + offset]
                g_node = g_v + g_C @ dpos
                self.grid_v.grad[f, b, base + offset] += wt * g_node
                g_wt = gv.dot(g_node)
                v_new += wt * gv
                for d in ti.static(range(2)):
                    gw[offset[d], d] += g_wt * partial[d]
            self.x.grad[f, p] = gx_new + (self.weight_grad(fx, gw) - g_C.transpose() @ v_new) * self.inv_dx

        @ti.func
        def grid_adjoint(self, f, g, s, J):
            """Replays `Mpm.grid_node` on node J and back-propagates its velocity's and the
            knife work's gradients to the node's momentum and mass and the two knife poses."""
            m = self.grid_m[f, J]
            g5 = self.grid_v.grad[f, J]
            self.grid_v.grad[f, J] = ti.Vector.zero(self.real, 2)  # zero again for the next pass
            if m > self.prm[P_MASS_EPS]:
                b, node, pos = self.node_place(J)
                v0 = self.grid_mv[f, J] / m + self.gravity_kick()
                zero = ti.Vector.zero(self.real, 2)
                n_b, f_b, in_b, n_s, f_s, in_s, n_c, f_c, in_c = self.static_colliders(J, pos)
                v1 = self.collide(v0, n_b, f_b, zero, in_b)
                v2 = self.collide(v1, n_s, f_s, zero, in_s)
                v3 = self.collide(v2, n_c, f_c, zero, in_c)
                k0, k1 = self.knife[b, g], self.knife[b, g + 1]
                c0, s0, c1, s1, rel, q, vk, sdf_k, n_local, n2 = self.knife_motion_at(
                    k0, k1, self.knife_trig[b], pos
                )
                fk, in_k = self.prm[P_FRICTION_KNIFE], sdf_k < 0.0
                v4 = self.collide(v3, n2, fk, vk, in_k)
                g4 = ti.Vector(
                    [ti.select(self.wall_stops(node, v4, d), 0.0, g5[d]) for d in ti.static(range(2))]
                )
                g_work = self.work.grad[b, s]
                g_m = g_work * (v4 - v3).dot(vk)
                g4 += g_work * m * vk
                g_vk = g_work * m * (v4 - v3)
                g3, g_n2, g_vc = collide_adjoint(v3, n2, fk, vk, in_k, g4)
                g3 -= g_work * m * vk
                g_vk += g_vc
                # the knife's motion (`Mpm.knife_motion`) back to poses g and g + 1
                gm = g_vk / self.prm[P_DT]
                gq0 = gm[0] * c1 + gm[1] * s1
                gq1 = -gm[0] * s1 + gm[1] * c1
                gth1 = gm[0] * (-s1 * q[0] - c1 * q[1]) + gm[1] * (c1 * q[0] - s1 * q[1])
                gth0 = g_n2[0] * (-s0 * n_local[0] - c0 * n_local[1]) + g_n2[1] * (
                    c0 * n_local[0] - s0 * n_local[1]
                )
                gth0 += gq0 * (-s0 * rel[0] + c0 * rel[1]) + gq1 * (-c0 * rel[0] - s0 * rel[1])
                g_rel0 = gq0 * c0 - gq1 * s0
                g_rel1 = gq0 * s0 + gq1 * c0
                self.knife.grad[b, g] += ti.Vector([-g_rel0, -g_rel1, gth0])
                self.knife.grad[b, g + 1] += ti.Vector([gm[0], gm[1], gth1])
                g2, _, _ = collide_adjoint(v2, n_c, f_c, zero, in_c, g3)
                g1, _, _ = collide_adjoint(v1, n_s, f_s, zero, in_s, g2)
                g0, _, _ = collide_adjoint(v0, n_b, f_b, zero, in_b, g1)
                self.grid_mv.grad[f, J] = g0 / m
                self.grid_m.grad[f, J] = g_m - g0.dot(self.grid_mv[f, J]) / (m * m)
            else:
                self.grid_mv.grad[f, J] = ti.Vector.zero(self.real, 2)
                self.grid_m.grad[f, J] = 0.0

        @ti.func
        def material_replay(self, F):
            """`Mpm.material`'s 2D update of the trial F (to rounding), keeping what its adjoint
            needs. With F = Σσᵢuᵢvᵢᵀ (σᵢ ≥ 0) the stress's rotation UVᵀ and the other factor
            U·diag(1, −1)·Vᵀ are R(θ) and Q(φ) if det F > 0, else Q(φ) and R(θ) (Taichi's SVD of an
            inverted F keeps σ positive, so UVᵀ is a reflection); σ₁,₂ = (r₁ + r₂)/2, |r₁ − r₂|/2."""
            a, b, c, d = F[0, 0], F[0, 1], F[1, 0], F[1, 1]
            r1 = ti.max(ti.sqrt((a + d) ** 2 + (c - b) ** 2), 1e-12)
            r2 = ti.max(ti.sqrt((a - d) ** 2 + (b + c) ** 2), 1e-12)
            R = ti.Matrix([[a + d, b - c], [c - b, a + d]]) / r1
            Q = ti.Matrix([[a - d, b + c], [b + c, d - a]]) / r2
            _upright, polar, other, s1, s2, _s1_raw, _s2_raw, plastic = self.singular_split(F, r1, r2, R, Q)
            k_yield = self.prm[P_YIELD] / (2.0 * self.prm[P_MU])
            F_new = F
            half, norm, shrink, p1, p2 = 0.0, 1.0, 0.0, 0.0, 0.0
            if plastic:
                e1, e2 = ti.log(s1), ti.log(s2)
                half = 0.5 * (e1 - e2)
                norm = ti.sqrt(2.0 * half * half + 1e-8)
                shrink = ti.max(norm - k_yield, 0.0) / norm
                p1, p2 = ti.exp(e1 - shrink * half), ti.exp(e2 + shrink * half)
                F_new = 0.5 * (p1 + p2) * polar + 0.5 * (p1 - p2) * other
            return r1, r2, R, Q, half, norm, shrink, p1, p2, F_new, self.kirchhoff(F_new, polar)

        @ti.func
        def singular_split(self, F, r1, r2, R, Q):
            """UVᵀ, U·diag(1, −1)·Vᵀ, the clamped and raw singular values, and the yield test."""
            upright = F.determinant() > 0.0
            polar, other = R, Q
            if not upright:
                polar, other = Q, R
            s1_raw = 0.5 * (r1 + r2)
            s2_raw = 0.5 * ti.select(upright, r1 - r2, r2 - r1)
            s1, s2 = ti.max(s1_raw, 0.05), ti.max(s2_raw, 0.05)
            return upright, polar, other, s1, s2, s1_raw, s2_raw, s1 > self.prm[P_YIELD_RATIO] * s2

        @ti.func
        def material_adjoint(self, F, replay, g_new, g_stress):
            """dL/dF_tmp given dL/dF_new and dL/dstress, from `material_replay(F)`."""
            r1, r2, R, Q, half, norm, shrink, p1, p2, F_new, _ = replay
            upright, polar, other, s1, s2, s1_raw, s2_raw, plastic = self.singular_split(F, r1, r2, R, Q)
            sign2 = ti.select(upright, 1.0, -1.0)  # dσ₂ = sign2·(dr₁ − dr₂)/2
            dR = ti.Matrix([[-R[1, 0], -R[0, 0]], [R[0, 0], -R[1, 0]]])  # dR/dθ
            dQ = ti.Matrix([[-Q[0, 1], Q[0, 0]], [Q[0, 0], Q[0, 1]]])  # dQ/dφ
            mu = self.prm[P_MU]
            # Kirchhoff stress 2μ(F_new − UVᵀ)F_newᵀ + λJ(J − 1)I
            J = F_new.determinant()
            cof = ti.Matrix([[F_new[1, 1], -F_new[1, 0]], [-F_new[0, 1], F_new[0, 0]]])
            g_F = (
                g_new
                + 2.0 * mu * (g_stress @ F_new + g_stress.transpose() @ (F_new - polar))
                + self.prm[P_LAM] * (2.0 * J - 1.0) * g_stress.trace() * cof
            )
            g_polar = -2.0 * mu * g_stress @ F_new
            g_other = ti.Matrix.zero(self.real, 2, 2)
            g_tmp = g_F
            if plastic:  # F_new = P·UVᵀ + M·U·diag(1, −1)·Vᵀ with P, M = (p₁ ± p₂)/2
                k_yield = self.prm[P_YIELD] / (2.0 * mu)
                g_polar += 0.5 * (p1 + p2) * g_F
                g_other = 0.5 * (p1 - p2) * g_F
                g_P, g_M = (g_F * polar).sum(), (g_F * other).sum()
                a1, a2 = 0.5 * (g_P + g_M) * p1, 0.5 * (g_P - g_M) * p2  # dL/d(exponents)
                g_half = (a2 - a1) * shrink
                g_norm = ti.select(norm > k_yield, (a2 - a1) * half * k_yield / (norm * norm), 0.0)
                g_half += g_norm * 2.0 * half / norm
                g_s1 = ti.select(s1_raw > 0.05, (a1 + 0.5 * g_half) / s1, 0.0)
                g_s2 = ti.select(s2_raw > 0.05, (a2 - 0.5 * g_half) / s2, 0.0)
                g_tmp = 0.5 * (g_s1 + sign2 * g_s2) * R + 0.5 * (g_s1 - sign2 * g_s2) * Q
            g_R, g_Q = g_polar, g_other
            if not upright:
                g_R, g_Q = g_other, g_polar
            return g_tmp + (g_R * dR).sum() / r1 * dR + (g_Q * dQ).sum() / r2 * dQ

        @ti.func
        def p2g_adjoint(self, f, p):
            nf = (f + 1) % self.frames
            b = self.scene_of[p]
            dt, mass = self.prm[P_DT], self.prm[P_MASS]
            C, F0 = self.C[f, p], self.F[f, p]
            trial = ti.Matrix.identity(self.real, 2) + dt * C
            F_tmp = trial @ F0
            replay = self.material_replay(F_tmp)
            k_stress = -dt * self.prm[P_VOL] * 4.0 * self.inv_dx**2
            affine = k_stress * replay[10] + mass * C
            momentum = mass * self.v[f, p]
            base, fx, w = self.stencil(self.x[f, p])
            g_mom = ti.Vector.zero(self.real, 2)
            g_aff = ti.Matrix.zero(self.real, 2, 2)
            gw = ti.Matrix.zero(self.real, 3, 2)
            for offset in ti.static(ti.grouped(ti.ndrange(3, 3))):
                dpos = (ti.cast(offset, self.real) - fx) / self.inv_dx
                partial = ti.Vector([w[offset[1]][1], w[offset[0]][0]])  # wt / each axis' factor
                wt = partial[0] * partial[1]
                g_mv = self.grid_mv.grad[f, b, base + offset]
                g_mom += wt * g_mv
                g_aff += wt * g_mv.outer_product(dpos)
                g_wt = g_mv.dot(momentum + affine @ dpos) + self.grid_m.grad[f, b, base + offset] * mass
                for d in ti.static(range(2)):
                    gw[offset[d], d] += g_wt * partial[d]
            # dpos = (offset − fx)·dx, so Σ wt·affineᵀ·g_mv (= affineᵀ·g_mom) flows to fx with −dx
            self.x.grad[f, p] += self.weight_grad(fx, gw) * self.inv_dx - affine.transpose() @ g_mom
            self.v.grad[f, p] = mass * g_mom
            g_tmp = self.material_adjoint(F_tmp, replay, self.F.grad[nf, p], k_stress * g_aff)
            self.F.grad[f, p] = trial.transpose() @ g_tmp
            self.C.grad[f, p] = mass * g_aff + dt * g_tmp @ F0.transpose()

        @ti.func
        def adjoint_body(self, f, g, s, n, top: ti.template()):
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for b in range(self.batch):  # the blade's trig once a scene, not once a node
                t0, t1 = self.knife[b, g][2], self.knife[b, g + 1][2]
                self.knife_trig[b] = ti.Vector([ti.cos(t0), ti.sin(t0), ti.cos(t1), ti.sin(t1)])
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for p in range(n):
                self.g2p_adjoint(f, p)
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for J in ti.grouped(ti.ndrange(self.batch, *self.grid_shape)):
                self.grid_adjoint(f, g, s, J)
            if ti.static(top):
                ti.loop_config(serialize=self.serial)
            for p in range(n):
                self.p2g_adjoint(f, p)

        @ti.kernel
        def clear_grads(self, frames: ti.i32, n: ti.i32):
            """Zero the particles' gradients in the chunk's last frame, before its carry (if any)
            is written: the adjoint assigns every other frame's at their first write, and zeroes
            `grid_v.grad`, the one gradient it accumulates, as it reads it."""
            ti.loop_config(serialize=self.serial)
            for p in range(n):
                self.x.grad[frames - 1, p] = ti.Vector.zero(self.real, 2)
                self.v.grad[frames - 1, p] = ti.Vector.zero(self.real, 2)
                self.C.grad[frames - 1, p] = ti.Matrix.zero(self.real, 2, 2)
                self.F.grad[frames - 1, p] = ti.Matrix.zero(self.real, 2, 2)

        @ti.kernel
        def substep_adjoint(self, f: ti.i32, g: ti.i32, s: ti.i32, n: ti.i32):
            self.adjoint_body(f, g, s, n, True)

        @ti.kernel
        def substeps_adjoint_serial(self, f0: ti.i32, g0: ti.i32, s: ti.i32, count: ti.i32, n: ti.i32):
            """`count` substeps' adjoints from the last back to frame f0, in one launch (CPU)."""
            ti.loop_config(serialize=True)
            for i in range(count):
                j = count - 1 - i
                self.adjoint_body(f0 + j, g0 + j, s, n, False)

        def substeps_grad(self, f: int, g: int, s: int, count: int, n: int) -> None:
            """Back-propagate through `count` substeps from frame f (global substep g, action s),
            whose forward values a plain forward left in the frames."""
            if self.serial:
                self.substeps_adjoint_serial(f, g, s, count, n)
                return
            for j in reversed(range(count)):
                self.substep_adjoint(f + j, g + j, s, n)

    return HandAdjointMpm
