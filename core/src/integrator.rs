//! Time integration over each control step, in substeps that [`crate::sim`] refines by an
//! embedded error estimate: the Rosenbrock-W method ROS34PW2 (Rang & Angermann 2005;
//! 4 stages, order 3, L-stable, stiffly accurate, satisfies the Prothero-Robinson
//! conditions).
//!
//! Why this method: the joint servo (34) makes the system stiff (eigenvalues near
//! -3.6e4 1/s against a 10 ms control step), so explicit methods need microsecond steps.
//! A W-method only needs an approximation J of the Jacobian and keeps its order for any J.
//! We take J = the servo's exact contribution,
//!
//! ```text
//!     J = [ 0           I         ]      G = M(psi)^-1 D^T D,
//!         [ -kp G       -kd G     ]
//! ```
//!
//! which captures the whole stiff part. Then each stage's linear system
//! (I - h gamma J) k = r reduces to `(M + c D^T D) delta = D^T tau` with
//! c = h gamma kd + (h gamma)^2 kp: the O(n) chain solve of [`crate::dynamics`] with an
//! implicit joint spring, factored once per step. L-stability damps the fast transient
//! that each step boundary restarts when the held servo reference changes.
//!
//! Each substep evaluates the right-hand side at every stage afresh (no reused FSAL
//! derivative), so a command change at a step boundary is never stale.

use crate::dynamics::{accelerations, DynamicsWorkspace, JointDrive, SingularChain, SpringFactor};
use crate::model::Model;

/// gamma of ROS34PW2.
const GAMMA: f64 = 0.435_866_521_508_459;
/// The tableau in the transformed variables of Hairer & Wanner (IV.7.25):
/// a = alpha Gamma^-1, c = diag(1/gamma) - Gamma^-1, m = b Gamma^-1, computed from
/// Rang & Angermann's alpha, Gamma and b (a test checks the order conditions).
const A: [[f64; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [2.0, 0.0, 0.0],
    [1.419_217_317_455_764_7, -0.259_232_211_672_969_7, 0.0],
    [4.184_760_482_319_16, -0.285_192_017_355_495_93, 2.294_280_360_279_042],
];
const C: [[f64; 3]; 4] = [
    [0.0, 0.0, 0.0],
    [-4.588_560_720_558_084, 0.0, 0.0],
    [-4.184_760_482_319_16, 0.285_192_017_355_495_93, 0.0],
    [-6.368_179_200_128_358, -6.795_620_944_466_837, 2.870_098_604_331_056],
];
const M: [f64; 4] = [4.184_760_482_319_159_5, -0.285_192_017_355_495_6, 2.294_280_360_279_041_4, 1.0];
/// The embedded second-order solution's weights, b_hat Gamma^-1 (Rang & Angermann's b_hat).
/// M - M_HAT gives the local error estimate of a substep.
const M_HAT: [f64; 4] = [3.907_010_534_671_192_3, 1.118_047_877_820_503_2, 0.521_650_232_611_490_7, 0.5];
/// Stage times alpha_i (row sums of Rang & Angermann's alpha).
const ALPHA: [f64; 4] = [0.0, 0.871_733_043_016_918, 0.731_579_957_788_852_4, 1.0];
/// gamma_i: row sums of Rang & Angermann's Gamma, the weights of the explicit time
/// derivative f_t in each stage (non-autonomous problems: the gait).
const GAMMA_SUM: [f64; 4] = [0.435_866_521_508_459, -0.435_866_521_508_459, -0.413_333_376_233_886_5, 0.0];

/// The integrator's state vector: [psi (n), p_CM (2), psi_dot (n), p_CM_dot (2)].
#[derive(Debug, Clone)]
pub struct Integrator {
    n: usize,
    y0: Vec<f64>,
    stage: Vec<f64>,
    f: Vec<f64>,
    u: [Vec<f64>; 4],
    dynamics: DynamicsWorkspace,
    stiff: SpringFactor,
    stiff_force: Vec<[f64; 3]>,
    zero_beta: Vec<[f64; 3]>,
    zero_beta2: Vec<[f64; 2]>,
    stiff_tau: Vec<f64>,
    delta: Vec<f64>,
    /// f_t: the explicit time derivative of the accelerations (velocity part only).
    f_t: Vec<f64>,
    has_f_t: bool,
    /// Right-hand-side evaluations since creation.
    pub rhs_evaluations: u64,
}

impl Integrator {
    pub fn new(model: &Model) -> Self {
        let n = model.link_count();
        let dim = 2 * (n + 2);
        Self {
            n,
            y0: vec![0.0; dim],
            stage: vec![0.0; dim],
            f: vec![0.0; dim],
            u: [vec![0.0; dim], vec![0.0; dim], vec![0.0; dim], vec![0.0; dim]],
            dynamics: DynamicsWorkspace::new(model),
            stiff: SpringFactor::with_links(n),
            stiff_force: vec![[0.0; 3]; n],
            zero_beta: vec![[0.0; 3]; n.saturating_sub(1)],
            zero_beta2: vec![[0.0; 2]; n.saturating_sub(1)],
            stiff_tau: vec![0.0; n.saturating_sub(1)],
            delta: vec![0.0; n],
            f_t: vec![0.0; n + 2],
            has_f_t: false,
            rhs_evaluations: 0,
        }
    }

    /// The dynamics workspace, whose link frames hold the last evaluated configuration.
    pub fn dynamics(&mut self) -> &mut DynamicsWorkspace {
        &mut self.dynamics
    }

    /// Advance `y` (layout above) from `t0_s` by `substeps` steps of `h_s` each, with the
    /// effector forces and joint drive held. Returns the largest local error estimate of
    /// its substeps (third- minus embedded second-order solution): max over the positions
    /// [rad, m] and the velocities times `h_s` [rad, m].
    #[allow(clippy::too_many_arguments)]
    pub fn advance(
        &mut self,
        model: &Model,
        y: &mut [f64],
        t0_s: f64,
        h_s: f64,
        substeps: u32,
        effector_forces_n: &[f64],
        joints: &JointDrive,
    ) -> Result<f64, SingularChain> {
        let (kp, kd) = joints.servo_gains();
        // W = I - h gamma J is factored once per call, at the configuration of its start: a
        // W-method keeps its order for any J, and the mass matrix changes little in 10 ms.
        let hg = h_s * GAMMA;
        let spring = hg * kd + hg * hg * kp;
        if spring > 0.0 {
            self.dynamics.frames.update_axes(&y[..self.n]);
            self.stiff.factor_with_spring(model, &self.dynamics.frames, spring)?;
        }
        let mut error = 0.0f64;
        for k in 0..substeps {
            let t = t0_s + f64::from(k) * h_s;
            error = error.max(self.substep(model, y, t, h_s, kp, kd, effector_forces_n, joints)?);
        }
        Ok(error)
    }

    #[allow(clippy::too_many_arguments)]
    fn substep(
        &mut self,
        model: &Model,
        y: &mut [f64],
        t: f64,
        h: f64,
        kp: f64,
        kd: f64,
        effector_forces_n: &[f64],
        joints: &JointDrive,
    ) -> Result<f64, SingularChain> {
        let n = self.n;
        let half = n + 2;
        let hg = h * GAMMA;
        let spring = hg * kd + hg * hg * kp;
        self.y0.copy_from_slice(y);
        for i in 0..4 {
            // Y_i = y0 + sum_j a_ij U_j
            self.stage.copy_from_slice(&self.y0);
            for j in 0..i {
                let a = A[i][j];
                if a != 0.0 {
                    for (s, u) in self.stage.iter_mut().zip(&self.u[j]) {
                        *s += a * u;
                    }
                }
            }
            self.eval_rhs(model, t + ALPHA[i] * h, effector_forces_n, joints)?;
            if i == 0 {
                // The first stage is at (t, y0), where the dynamics were just factored
                // without the spring: reuse that factorization for f_t.
                self.time_derivative(model, t, joints);
            }
            if self.has_f_t {
                let w = GAMMA_SUM[i] * h;
                for (f, d) in self.f[half..].iter_mut().zip(&self.f_t) {
                    *f += w * d;
                }
            }
            // rhs = f(Y_i) + sum_j (c_ij / h) U_j
            for j in 0..i {
                let c = C[i][j] / h;
                for (f, u) in self.f.iter_mut().zip(&self.u[j]) {
                    *f += c * u;
                }
            }
            // U_i = h gamma (I - h gamma J)^-1 rhs.
            if spring > 0.0 {
                // tau = -D (c r_v,psi + h gamma kp r_x,psi); delta = (M + c D^T D)^-1 D^T tau.
                for j in 0..n - 1 {
                    let dv = self.f[half + j] - self.f[half + j + 1];
                    let dx = self.f[j] - self.f[j + 1];
                    self.stiff_tau[j] = -(spring * dv + hg * kp * dx);
                }
                joint_torques_on_links(&self.stiff_tau, &mut self.stiff_force);
                let dp = self.stiff.solve(model, &self.stiff_force, &self.zero_beta, &mut self.delta);
                for (v, d) in self.f[half..half + n].iter_mut().zip(&self.delta) {
                    *v += d;
                }
                self.f[half + n] += dp[0];
                self.f[half + n + 1] += dp[1];
            }
            // k_x = r_x + h gamma k_v; then scale by h gamma.
            let (x, v) = self.f.split_at_mut(half);
            let u = &mut self.u[i];
            for d in 0..half {
                u[d] = hg * (x[d] + hg * v[d]);
                u[half + d] = hg * v[d];
            }
        }
        let mut error = 0.0f64;
        for (d, yv) in y.iter_mut().enumerate() {
            let u = [self.u[0][d], self.u[1][d], self.u[2][d], self.u[3][d]];
            *yv = self.y0[d] + M[0] * u[0] + M[1] * u[1] + M[2] * u[2] + M[3] * u[3];
            let e = (M[0] - M_HAT[0]) * u[0]
                + (M[1] - M_HAT[1]) * u[1]
                + (M[2] - M_HAT[2]) * u[2]
                + (M[3] - M_HAT[3]) * u[3];
            let scale = if d < half { 1.0 } else { h };
            error = error.max((e * scale).abs());
        }
        Ok(error)
    }

    /// f_t = d/dt of the accelerations at fixed state: only the gait's reference moves,
    /// so f_t = M^-1 D^T kp dq*/dt. Without it the W-method loses an order on the gait.
    fn time_derivative(&mut self, model: &Model, t: f64, joints: &JointDrive) {
        let JointDrive::Gait { gait, kp, .. } = joints else {
            self.has_f_t = false;
            return;
        };
        let n = self.n;
        let w = 2.0 * std::f64::consts::PI * gait.frequency_hz;
        for j in 0..n - 1 {
            let phase = w * t + j as f64 * gait.phase_offset_rad;
            self.stiff_tau[j] = kp * gait.amplitude_rad * w * phase.cos();
        }
        joint_torques_on_links(&self.stiff_tau, &mut self.stiff_force);
        let factor = &mut self.dynamics.factor;
        let p = factor.solve(model, &self.stiff_force, &self.zero_beta2, &mut self.f_t[..n]);
        self.f_t[n] = p[0];
        self.f_t[n + 1] = p[1];
        self.has_f_t = true;
    }

    /// f(t, stage) into self.f: [psi_dot, p_dot, psi_ddot, p_ddot].
    fn eval_rhs(
        &mut self,
        model: &Model,
        t: f64,
        effector_forces_n: &[f64],
        joints: &JointDrive,
    ) -> Result<(), SingularChain> {
        let n = self.n;
        let half = n + 2;
        let (x, v) = self.stage.split_at(half);
        let p = [x[n], x[n + 1]];
        let pd = [v[n], v[n + 1]];
        let (fx, fv) = self.f.split_at_mut(half);
        fx.copy_from_slice(v);
        let p_ddot = accelerations(
            model,
            t,
            &x[..n],
            p,
            &v[..n],
            pd,
            effector_forces_n,
            joints,
            &mut self.dynamics,
            &mut fv[..n],
        )?;
        fv[n] = p_ddot[0];
        fv[n + 1] = p_ddot[1];
        self.rhs_evaluations += 1;
        Ok(())
    }
}

/// D^T tau as per-link generalized forces: +tau_j on link j, -tau_j on link j+1 (eq. 20).
fn joint_torques_on_links(tau: &[f64], force: &mut [[f64; 3]]) {
    let n = force.len();
    for i in 0..n {
        let mut tq = 0.0;
        if i < n - 1 {
            tq += tau[i];
        }
        if i > 0 {
            tq -= tau[i - 1];
        }
        force[i] = [0.0, 0.0, tq];
    }
}
