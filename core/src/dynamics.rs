//! Forward dynamics of the USM in O(n).
//!
//! The paper's equations of motion (18) and (22) are the Newton-Euler laws of the links,
//! (16) and (20), with the joint constraint forces h eliminated through the dense matrices
//! K and V. This module solves the same laws without forming them: each link keeps its own
//! force balance (16) and torque balance (20), the fluid forces (7)-(12) and the effector
//! forces (13) act on it, and the constraint forces h_j of the joints (3) are the unknowns
//! of a block-tridiagonal system (one 2x2 block per joint; a chain couples only neighbours).
//! Eliminating them link by link costs O(n), against O(n^3) for (18)+(22) solved densely.
//!
//! The added mass of (8) makes each link's translational inertia anisotropic,
//! `m_i I + mu_i n_i n_i^T`, and the added inertia of (12) adds lambda_1 to j_i; both are
//! moved to the left-hand side so that the accelerations are solved for exactly, as (18)
//! and (22) are solved together (correction 7 of `docs/model.md`).
//!
//! The same factorization also solves `(M + c D^T D) z = D^T tau`, the mass matrix
//! stiffened by an implicit joint spring c (a third unknown per joint): that is the linear
//! system of the integrator's implicit treatment of the servo (34).
//!
//! [`crate::paper`] has the paper's own K/V formulation; the tests check that both agree.

use crate::hydro::{added_mass_current_force, drag_force, fluid_torque_rate_terms};
use crate::kinematics::LinkFrames;
use crate::model::Model;

/// How the joint motors act over an integration interval.
#[derive(Debug, Clone, PartialEq)]
pub enum JointDrive {
    /// No joint torque: limp joints.
    Free,
    /// Joint torques u [N m], held constant.
    Torque(Vec<f64>),
    /// The servo (34), u = kp (q* - q) - kd q_dot, with held setpoints q* [rad].
    Servo { q_ref: Vec<f64>, kp: f64, kd: f64 },
    /// The servo (34) tracking the lateral-undulation gait, evaluated continuously.
    Gait { gait: Gait, kp: f64, kd: f64 },
}

/// q_i*(t) = amplitude sin(2 pi f t + (i - 1) delta) + offset  (scenario.md, joint i = 1..n-1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gait {
    pub amplitude_rad: f64,
    pub frequency_hz: f64,
    pub phase_offset_rad: f64,
    pub offset_rad: f64,
}

impl Gait {
    /// q*_j(t) for the 0-based joint j.
    #[inline]
    pub fn reference(&self, j: usize, t_s: f64) -> f64 {
        self.amplitude_rad
            * (2.0 * std::f64::consts::PI * self.frequency_hz * t_s + j as f64 * self.phase_offset_rad).sin()
            + self.offset_rad
    }
}

impl JointDrive {
    /// The servo gains (kp, kd) whose stiffness the integrator treats implicitly.
    pub fn servo_gains(&self) -> (f64, f64) {
        match self {
            Self::Servo { kp, kd, .. } | Self::Gait { kp, kd, .. } => (*kp, *kd),
            Self::Free | Self::Torque(_) => (0.0, 0.0),
        }
    }

    /// Joint torques u_j at time t for link angles psi and rates psi_dot, eq. (34).
    pub fn torques(&self, t_s: f64, psi: &[f64], psi_dot: &[f64], u: &mut [f64]) {
        match self {
            Self::Free => u.fill(0.0),
            Self::Torque(v) => u.copy_from_slice(v),
            Self::Servo { q_ref, kp, kd } => {
                for (j, u) in u.iter_mut().enumerate() {
                    let q = psi[j] - psi[j + 1];
                    let q_dot = psi_dot[j] - psi_dot[j + 1];
                    *u = kp * (q_ref[j] - q) - kd * q_dot;
                }
            }
            Self::Gait { gait, kp, kd } => {
                for (j, u) in u.iter_mut().enumerate() {
                    let q = psi[j] - psi[j + 1];
                    let q_dot = psi_dot[j] - psi_dot[j + 1];
                    *u = kp * (gait.reference(j, t_s) - q) - kd * q_dot;
                }
            }
        }
    }
}

/// A D x D block of the joint system: D = 2 (the constraint forces h_j) for the plain
/// dynamics, D = 3 (h_j and the joint spring torque) for the integrator's stiff solve.
type Block<const D: usize> = [[f64; D]; D];

/// A joint's constraint rows acting on one of its two links: the first D rows of
/// `[[s, 0, w_x], [0, s, w_y], [0, 0, s]]` (rows: constraint x, y, joint angle; columns:
/// the link's a_x, a_y, psi_ddot). s = +1 for the link at the joint's tail side (link j),
/// -1 for the head side (link j+1); w = l n of that link (the lever of eq. 20).
#[derive(Clone, Copy)]
struct Rows {
    s: f64,
    w: [f64; 2],
}

/// Per-link inverse inertia: (m I + mu n n^T)^-1 as [a, b, c] = [[a, b], [b, c]], and
/// 1 / (j + lambda_1).
#[derive(Clone, Copy, Default, Debug)]
struct InvInertia {
    a: f64,
    b: f64,
    c: f64,
    g: f64,
}

impl InvInertia {
    #[inline]
    fn apply(&self, f: [f64; 3]) -> [f64; 3] {
        [self.a * f[0] + self.b * f[1], self.b * f[0] + self.c * f[1], self.g * f[2]]
    }
}

/// R1 Minv R2^T for two constraint-row blocks acting on the same link.
#[inline]
fn couple<const D: usize>(r1: Rows, mi: &InvInertia, r2: Rows) -> Block<D> {
    let (s1, s2, g) = (r1.s, r2.s, mi.g);
    let (w1, w2) = (r1.w, r2.w);
    let full = [
        [s1 * s2 * mi.a + g * w1[0] * w2[0], s1 * s2 * mi.b + g * w1[0] * w2[1], g * w1[0] * s2],
        [s1 * s2 * mi.b + g * w1[1] * w2[0], s1 * s2 * mi.c + g * w1[1] * w2[1], g * w1[1] * s2],
        [g * s1 * w2[0], g * s1 * w2[1], g * s1 * s2],
    ];
    let mut out = [[0.0; D]; D];
    for i in 0..D {
        for j in 0..D {
            out[i][j] = full[i][j];
        }
    }
    out
}

#[inline]
fn rows_apply<const D: usize>(r: Rows, v: [f64; 3]) -> [f64; D] {
    let full = [r.s * v[0] + r.w[0] * v[2], r.s * v[1] + r.w[1] * v[2], r.s * v[2]];
    let mut out = [0.0; D];
    out.copy_from_slice(&full[..D]);
    out
}

#[inline]
fn rows_transpose_apply<const D: usize>(r: Rows, l: &[f64; D]) -> [f64; 3] {
    let spring = if D > 2 { r.s * l[2] } else { 0.0 };
    [r.s * l[0], r.s * l[1], r.w[0] * l[0] + r.w[1] * l[1] + spring]
}

#[inline]
fn mat_vec<const D: usize>(m: &Block<D>, v: &[f64; D]) -> [f64; D] {
    let mut out = [0.0; D];
    for i in 0..D {
        for k in 0..D {
            out[i] += m[i][k] * v[k];
        }
    }
    out
}

/// a^T b
#[inline]
fn mat_t_mul<const D: usize>(a: &Block<D>, b: &Block<D>) -> Block<D> {
    let mut r = [[0.0; D]; D];
    for i in 0..D {
        for j in 0..D {
            for k in 0..D {
                r[i][j] += a[k][i] * b[k][j];
            }
        }
    }
    r
}

#[inline]
fn mat_mul<const D: usize>(a: &Block<D>, b: &Block<D>) -> Block<D> {
    let mut r = [[0.0; D]; D];
    for i in 0..D {
        for j in 0..D {
            for k in 0..D {
                r[i][j] += a[i][k] * b[k][j];
            }
        }
    }
    r
}

/// Inverse of a 2x2 or 3x3 block (cofactors); None if singular or not finite.
#[inline]
fn inverse<const D: usize>(m: &Block<D>) -> Option<Block<D>> {
    let mut out = [[0.0; D]; D];
    let det = match D {
        2 => {
            let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
            out[0][0] = m[1][1];
            out[0][1] = -m[0][1];
            out[1][0] = -m[1][0];
            out[1][1] = m[0][0];
            det
        }
        3 => {
            let c = |i: usize, j: usize| {
                let (r0, r1) = ((i + 1) % 3, (i + 2) % 3);
                let (c0, c1) = ((j + 1) % 3, (j + 2) % 3);
                m[r0][c0] * m[r1][c1] - m[r0][c1] * m[r1][c0]
            };
            for i in 0..3 {
                for j in 0..3 {
                    // Cyclic minors carry their sign already; transpose for the adjugate.
                    out[j][i] = c(i, j);
                }
            }
            m[0][0] * out[0][0] + m[0][1] * out[1][0] + m[0][2] * out[2][0]
        }
        _ => return None,
    };
    if !det.is_finite() || det.abs() <= f64::MIN_POSITIVE {
        return None;
    }
    let inv = 1.0 / det;
    for row in out.iter_mut() {
        for x in row.iter_mut() {
            *x *= inv;
        }
    }
    Some(out)
}

/// The dynamics could not be solved (a non-finite or degenerate state).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the joint constraint system is singular or not finite at joint {joint}")]
pub struct SingularChain {
    pub joint: usize,
}

/// The block-tridiagonal factorization of the joint system for one configuration.
/// `D = 2`: the constraints (3) only. `D = 3`: plus an implicit joint spring.
#[derive(Debug, Clone)]
pub struct ChainFactor<const D: usize> {
    inv_inertia: Vec<InvInertia>,
    /// l_i n_i per link.
    lever: Vec<[f64; 2]>,
    /// Inverse of the eliminated diagonal block, per joint.
    dinv: Vec<Block<D>>,
    /// S_{j, j+1}, per joint (the last unused).
    upper: Vec<Block<D>>,
    /// S_{j-1, j}^T Dinv_{j-1}, per joint (the first unused).
    lower: Vec<Block<D>>,
    // Scratch for solves.
    rhs: Vec<[f64; D]>,
    lambda: Vec<[f64; D]>,
}

/// The plain dynamics' factorization.
pub type ConstraintFactor = ChainFactor<2>;
/// The integrator's factorization of M + c D^T D.
pub type SpringFactor = ChainFactor<3>;

impl<const D: usize> ChainFactor<D> {
    pub fn with_links(n: usize) -> Self {
        let nj = n.saturating_sub(1);
        Self {
            inv_inertia: vec![InvInertia::default(); n],
            lever: vec![[0.0; 2]; n],
            dinv: vec![[[0.0; D]; D]; nj],
            upper: vec![[[0.0; D]; D]; nj],
            lower: vec![[[0.0; D]; D]; nj],
            rhs: vec![[0.0; D]; nj],
            lambda: vec![[0.0; D]; nj],
        }
    }

    /// Factor for the link axes in `frames`; `compliance` = 1/c of the joint spring
    /// (used only when D = 3).
    fn factor_impl(&mut self, model: &Model, frames: &LinkFrames, compliance: f64) -> Result<(), SingularChain> {
        let n = model.link_count();
        for i in 0..n {
            let link = &model.links[i];
            let nrm = frames.normal[i];
            let (m, mu) = (link.mass_kg, link.hydro.mu);
            // (m I + mu n n^T)^-1 = (I - mu / (m + mu) n n^T) / m, since |n| = 1.
            let k = mu / (m + mu);
            self.inv_inertia[i] = InvInertia {
                a: (1.0 - k * nrm[0] * nrm[0]) / m,
                b: -k * nrm[0] * nrm[1] / m,
                c: (1.0 - k * nrm[1] * nrm[1]) / m,
                g: 1.0 / (link.inertia_kgm2 + link.hydro.lambda1),
            };
            let l = link.half_length_m;
            self.lever[i] = [l * nrm[0], l * nrm[1]];
        }
        let nj = n - 1;
        for j in 0..nj {
            let tail = Rows { s: 1.0, w: self.lever[j] };
            let head = Rows { s: -1.0, w: self.lever[j + 1] };
            let mut diag: Block<D> = couple(tail, &self.inv_inertia[j], tail);
            let from_head: Block<D> = couple(head, &self.inv_inertia[j + 1], head);
            for (d, h) in diag.iter_mut().zip(from_head.iter()) {
                for (x, y) in d.iter_mut().zip(h.iter()) {
                    *x += y;
                }
            }
            if D > 2 {
                diag[2][2] += compliance;
            }
            let upper: Block<D> = if j + 1 < nj {
                let next_tail = Rows { s: 1.0, w: self.lever[j + 1] };
                couple(head, &self.inv_inertia[j + 1], next_tail)
            } else {
                [[0.0; D]; D]
            };
            // Block LDL^T elimination (block Thomas algorithm).
            if j > 0 {
                let lower = mat_t_mul(&self.upper[j - 1], &self.dinv[j - 1]);
                let corr = mat_mul(&lower, &self.upper[j - 1]);
                for (d, c) in diag.iter_mut().zip(corr.iter()) {
                    for (x, y) in d.iter_mut().zip(c.iter()) {
                        *x -= y;
                    }
                }
                self.lower[j] = lower;
            }
            self.dinv[j] = inverse(&diag).ok_or(SingularChain { joint: j })?;
            self.upper[j] = upper;
        }
        Ok(())
    }

    /// Solve for the link accelerations given per-link generalized forces
    /// `force[i] = (F_x, F_y, torque)` and the per-joint constraint right-hand sides
    /// `beta[j]` (velocity-product terms of the second derivative of (3); for D = 3 the
    /// third entry is the joint-angle row's). Writes psi_ddot and returns p_CM_ddot.
    pub fn solve(&mut self, model: &Model, force: &[[f64; 3]], beta: &[[f64; D]], psi_ddot: &mut [f64]) -> [f64; 2] {
        let n = model.link_count();
        let nj = n - 1;
        for j in 0..nj {
            let tail = Rows { s: 1.0, w: self.lever[j] };
            let head = Rows { s: -1.0, w: self.lever[j + 1] };
            let a: [f64; D] = rows_apply(tail, self.inv_inertia[j].apply(force[j]));
            let b: [f64; D] = rows_apply(head, self.inv_inertia[j + 1].apply(force[j + 1]));
            let mut r = [0.0; D];
            for k in 0..D {
                r[k] = beta[j][k] - a[k] - b[k];
            }
            if j > 0 {
                let c = mat_vec(&self.lower[j], &self.rhs[j - 1]);
                for k in 0..D {
                    r[k] -= c[k];
                }
            }
            self.rhs[j] = r;
        }
        for j in (0..nj).rev() {
            let mut y = self.rhs[j];
            if j + 1 < nj {
                let c = mat_vec(&self.upper[j], &self.lambda[j + 1]);
                for k in 0..D {
                    y[k] -= c[k];
                }
            }
            self.lambda[j] = mat_vec(&self.dinv[j], &y);
        }
        let mut p_ddot = [0.0, 0.0];
        for i in 0..n {
            let mut f = force[i];
            if i < nj {
                let t = rows_transpose_apply(Rows { s: 1.0, w: self.lever[i] }, &self.lambda[i]);
                for k in 0..3 {
                    f[k] += t[k];
                }
            }
            if i > 0 {
                let t = rows_transpose_apply(Rows { s: -1.0, w: self.lever[i] }, &self.lambda[i - 1]);
                for k in 0..3 {
                    f[k] += t[k];
                }
            }
            let acc = self.inv_inertia[i].apply(f);
            psi_ddot[i] = acc[2];
            let w = model.mass_fraction[i];
            p_ddot[0] += w * acc[0];
            p_ddot[1] += w * acc[1];
        }
        p_ddot
    }

    /// The joint constraint forces h_j of the last solve (force on link j from link j+1).
    pub fn constraint_forces(&self) -> impl Iterator<Item = [f64; 2]> + '_ {
        self.lambda.iter().map(|l| [l[0], l[1]])
    }
}

impl ChainFactor<2> {
    /// Factor the constraint system (3) for the link axes in `frames`.
    pub fn factor(&mut self, model: &Model, frames: &LinkFrames) -> Result<(), SingularChain> {
        self.factor_impl(model, frames, 0.0)
    }
}

impl ChainFactor<3> {
    /// Factor `M + c D^T D`: the constraints plus an implicit joint spring c > 0.
    pub fn factor_with_spring(&mut self, model: &Model, frames: &LinkFrames, spring: f64) -> Result<(), SingularChain> {
        self.factor_impl(model, frames, 1.0 / spring)
    }
}

/// Scratch space of the dynamics; never serialized, reused across calls.
#[derive(Debug, Clone)]
pub struct DynamicsWorkspace {
    pub frames: LinkFrames,
    pub factor: ConstraintFactor,
    pub force: Vec<[f64; 3]>,
    pub beta: Vec<[f64; 2]>,
    pub joint_torque: Vec<f64>,
}

impl DynamicsWorkspace {
    pub fn new(model: &Model) -> Self {
        let n = model.link_count();
        Self {
            frames: LinkFrames::with_links(n),
            factor: ConstraintFactor::with_links(n),
            force: vec![[0.0; 3]; n],
            beta: vec![[0.0; 2]; n.saturating_sub(1)],
            joint_torque: vec![0.0; n.saturating_sub(1)],
        }
    }
}

/// Accelerations of the full model: eqs. (16)-(22) solved for (psi_ddot, p_CM_ddot).
///
/// `effector_forces_n` are the scalar forces f_p of (13), one per effector.
#[allow(clippy::too_many_arguments)]
pub fn accelerations(
    model: &Model,
    t_s: f64,
    psi: &[f64],
    p_cm: [f64; 2],
    psi_dot: &[f64],
    p_cm_dot: [f64; 2],
    effector_forces_n: &[f64],
    joints: &JointDrive,
    ws: &mut DynamicsWorkspace,
    psi_ddot: &mut [f64],
) -> Result<[f64; 2], SingularChain> {
    let n = model.link_count();
    ws.frames.update(model, psi, p_cm, psi_dot, p_cm_dot);
    joints.torques(t_s, psi, psi_dot, &mut ws.joint_torque);
    let current = model.current_mps;
    for i in 0..n {
        let link = &model.links[i];
        let (t, nrm) = (ws.frames.tangent[i], ws.frames.normal[i]);
        let v = ws.frames.velocity_mps[i];
        // (9)-(11): drag on the velocity relative to the current.
        let fd = drag_force(&link.hydro, t, nrm, [v[0] - current[0], v[1] - current[1]]);
        // (8): the current term of the added-mass force.
        let fa = added_mass_current_force(link.hydro.mu, psi_dot[i], t, nrm, current);
        // (12) without lambda_1, and D^T u of (20): +u_i on link i, -u_{i-1}.
        let mut torque = fluid_torque_rate_terms(&link.hydro, psi_dot[i]);
        if i < n - 1 {
            torque += ws.joint_torque[i];
        }
        if i > 0 {
            torque -= ws.joint_torque[i - 1];
        }
        ws.force[i] = [fd[0] + fa[0], fd[1] + fa[1], torque];
    }
    // (13): effector forces through the link centre (Assumption 2).
    for (e, &f) in model.effectors.iter().zip(effector_forces_n) {
        let (s, c) = (psi[e.link] + e.angle_rad).sin_cos();
        ws.force[e.link][0] += f * c;
        ws.force[e.link][1] += f * s;
    }
    // Second derivative of (3): the centripetal terms l t psi_dot^2 of both links.
    for j in 0..n - 1 {
        let (la, lb) = (model.links[j].half_length_m, model.links[j + 1].half_length_m);
        let (ta, tb) = (ws.frames.tangent[j], ws.frames.tangent[j + 1]);
        let (wa, wb) = (la * psi_dot[j] * psi_dot[j], lb * psi_dot[j + 1] * psi_dot[j + 1]);
        ws.beta[j] = [wa * ta[0] + wb * tb[0], wa * ta[1] + wb * tb[1]];
    }
    ws.factor.factor(model, &ws.frames)?;
    Ok(ws.factor.solve(model, &ws.force, &ws.beta, psi_ddot))
}
