//! Force allocation: the configuration-dependent matrix T(psi) of eq. (27) and the
//! weighted minimum-norm solution (32), with a damped fallback where T W^-1 T^T is
//! singular or badly conditioned.

use crate::kinematics::LinkFrames;
use crate::model::Model;

/// Condition number of T W^-1 T^T above which (32) is replaced by a damped solution.
pub const MAX_CONDITION: f64 = 1e8;

/// How the forces were obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AllocationMethod {
    /// Eq. (32) exactly.
    #[default]
    MinimumNorm,
    /// Damped least squares: T W^-1 T^T + lambda^2 I inverted instead (near singular).
    Damped,
}

/// The result of an allocation, with what it achieves.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Allocation {
    /// Scalar effector forces f_p [N], after saturation.
    pub forces_n: Vec<f64>,
    /// The requested wrench tau_CM,d = [F_x, F_y, M_z].
    pub requested: [f64; 3],
    /// T(psi) f_p for the forces actually applied.
    pub achieved: [f64; 3],
    /// 2-norm condition number of T W^-1 T^T (infinite if singular).
    pub condition: f64,
    pub method: AllocationMethod,
    /// How many forces the saturation clipped.
    pub saturated: usize,
}

/// T(psi) of eq. (27), one column [b_x; b_y; moment arm] per effector, written into `t`
/// (3 x r, row-major). The moment row is r_k x b_k with r_k = link centre - p_CM (24)-(25);
/// `frames` must hold positions for this configuration.
pub fn allocation_matrix(model: &Model, psi: &[f64], frames: &LinkFrames, p_cm: [f64; 2], t: &mut [f64]) {
    let r = model.effector_count();
    for (k, e) in model.effectors.iter().enumerate() {
        let (s, c) = (psi[e.link] + e.angle_rad).sin_cos();
        let pos = frames.position_m[e.link];
        let arm = [pos[0] - p_cm[0], pos[1] - p_cm[1]];
        t[k] = c; // (14a)
        t[r + k] = s; // (14b)
        t[2 * r + k] = arm[0] * s - arm[1] * c;
    }
}

/// The wrench T(psi) f of eq. (23) for a given allocation matrix.
pub fn wrench(t: &[f64], forces_n: &[f64]) -> [f64; 3] {
    let r = forces_n.len();
    let mut w = [0.0; 3];
    for (row, out) in w.iter_mut().enumerate() {
        *out = (0..r).map(|k| t[row * r + k] * forces_n[k]).sum();
    }
    w
}

/// Weighted minimum-norm allocation (32): f_p = W^-1 T^T (T W^-1 T^T)^-1 tau, W = diag(weights).
///
/// Never returns NaN or infinity for finite input: where T W^-1 T^T is singular or its
/// condition number exceeds [`MAX_CONDITION`], the inverse is replaced by
/// (T W^-1 T^T + lambda^2 I)^-1 with lambda^2 chosen so that the damped matrix has
/// condition [`MAX_CONDITION`]. Forces are then clipped to each effector's `max_force`.
pub fn allocate(model: &Model, t: &[f64], weights: &[f64], requested: [f64; 3]) -> Allocation {
    let r = model.effector_count();
    // A = T W^-1 T^T (3 x 3, symmetric positive semi-definite).
    let mut a = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in i..3 {
            let v: f64 = (0..r).map(|k| t[i * r + k] * t[j * r + k] / weights[k]).sum();
            a[i][j] = v;
            a[j][i] = v;
        }
    }
    let eig = symmetric_eigenvalues(a);
    let (lo, hi) = (eig[0].max(0.0), eig[2].max(0.0));
    let condition = if lo > 0.0 { hi / lo } else { f64::INFINITY };
    let mut method = AllocationMethod::MinimumNorm;
    let mut damping = 0.0;
    if condition.is_nan() || condition > MAX_CONDITION {
        method = AllocationMethod::Damped;
        // (lo + d) / (hi + d) = 1 / MAX_CONDITION  =>  d = (hi - MAX lo) / (MAX - 1)
        damping = ((hi - MAX_CONDITION * lo) / (MAX_CONDITION - 1.0)).max(f64::MIN_POSITIVE);
        if hi == 0.0 {
            damping = 1.0;
        }
    }
    for (i, row) in a.iter_mut().enumerate() {
        row[i] += damping;
    }
    let y = solve_spd3(a, requested).unwrap_or([0.0; 3]);
    let mut forces_n: Vec<f64> =
        (0..r).map(|k| (t[k] * y[0] + t[r + k] * y[1] + t[2 * r + k] * y[2]) / weights[k]).collect();
    let mut saturated = 0;
    for (f, e) in forces_n.iter_mut().zip(&model.effectors) {
        if !f.is_finite() {
            *f = 0.0;
        }
        if let Some(max) = e.max_force_n {
            if f.abs() > max {
                *f = f.signum() * max;
                saturated += 1;
            }
        }
    }
    let achieved = wrench(t, &forces_n);
    Allocation { forces_n, requested, achieved, condition, method, saturated }
}

/// Solve a 3x3 SPD system by Cholesky; None if not positive definite.
fn solve_spd3(a: [[f64; 3]; 3], b: [f64; 3]) -> Option<[f64; 3]> {
    let mut l = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..=i {
            let mut s = a[i][j];
            for k in 0..j {
                s -= l[i][k] * l[j][k];
            }
            if i == j {
                if s.is_nan() || s <= 0.0 {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][j] = s / l[j][j];
            }
        }
    }
    let mut y = [0.0; 3];
    for i in 0..3 {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; 3];
    for i in (0..3).rev() {
        let mut s = y[i];
        for k in i + 1..3 {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    Some(x)
}

/// Eigenvalues of a symmetric 3x3 matrix, ascending (cyclic Jacobi; deterministic).
pub fn symmetric_eigenvalues(mut a: [[f64; 3]; 3]) -> [f64; 3] {
    for _sweep in 0..50 {
        let off = a[0][1].powi(2) + a[0][2].powi(2) + a[1][2].powi(2);
        let scale = a[0][0].powi(2) + a[1][1].powi(2) + a[2][2].powi(2);
        if off <= 1e-30 * scale || off == 0.0 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            // A <- J^T A J for the rotation in the (p, q) plane.
            for k in 0..3 {
                let (akp, akq) = (a[k][p], a[k][q]);
                a[k][p] = c * akp - s * akq;
                a[k][q] = s * akp + c * akq;
            }
            for k in 0..3 {
                let (apk, aqk) = (a[p][k], a[q][k]);
                a[p][k] = c * apk - s * aqk;
                a[q][k] = s * apk + c * aqk;
            }
        }
    }
    let mut e = [a[0][0], a[1][1], a[2][2]];
    e.sort_by(f64::total_cmp);
    e
}
