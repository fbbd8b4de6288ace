//! The paper's own formulation of the equations of motion: (18) and (22) with the dense
//! matrices K and V, solved together as one (n+2)x(n+2) symmetric system in
//! [psi_ddot; p_ddot] (correction 7 of `docs/model.md`). O(n^3): this is the reference that the O(n) solver of
//! [`crate::dynamics`] is tested against, not the production path.

use crate::dynamics::JointDrive;
use crate::hydro::drag_force;
use crate::kinematics::velocities_via_k;
use crate::model::Model;

/// (psi_ddot, p_ddot) by eqs. (18) and (22) as corrected in `docs/model.md` (corrections 4, 5, 7).
/// Returns None if the system is singular.
#[allow(clippy::too_many_arguments)]
pub fn accelerations(
    model: &Model,
    t_s: f64,
    psi: &[f64],
    psi_dot: &[f64],
    p_cm_dot: [f64; 2],
    effector_forces_n: &[f64],
    joints: &JointDrive,
) -> Option<(Vec<f64>, [f64; 2])> {
    let n = model.link_count();
    let s: Vec<f64> = psi.iter().map(|a| a.sin()).collect();
    let c: Vec<f64> = psi.iter().map(|a| a.cos()).collect();
    let mu: Vec<f64> = model.links.iter().map(|l| l.hydro.mu).collect();
    let k = |i: usize, j: usize| model.k_at(i, j);
    let v = |i: usize, j: usize| model.v_at(i, j);
    let [vx, vy] = model.current_mps;

    // (5) and (11): link velocities, then the drag (9)+(10) in the global frame.
    let vel = velocities_via_k(model, psi, psi_dot, p_cm_dot);
    let mut fdx = vec![0.0; n];
    let mut fdy = vec![0.0; n];
    for i in 0..n {
        let f = drag_force(&model.links[i].hydro, [c[i], s[i]], [-s[i], c[i]], [vel[i][0] - vx, vel[i][1] - vy]);
        fdx[i] = f[0];
        fdy[i] = f[1];
    }
    // (13)-(15): f_px = B_X^T f_p, f_py = B_Y^T f_p.
    let mut fpx = vec![0.0; n];
    let mut fpy = vec![0.0; n];
    for (e, &f) in model.effectors.iter().zip(effector_forces_n) {
        fpx[e.link] += f * (psi[e.link] + e.angle_rad).cos();
        fpy[e.link] += f * (psi[e.link] + e.angle_rad).sin();
    }
    let mut u = vec![0.0; n - 1];
    joints.torques(t_s, psi, psi_dot, &mut u);

    // K1 = S K S + C K C, K2 = S K C - C K S, V1 = S V S + C V C, V2 = S V C - C V S (22).
    let k1 = |i: usize, j: usize| k(i, j) * (s[i] * s[j] + c[i] * c[j]);
    let k2 = |i: usize, j: usize| k(i, j) * (s[i] * c[j] - c[i] * s[j]);
    let v1 = |i: usize, j: usize| v(i, j) * (s[i] * s[j] + c[i] * c[j]);
    let v2 = |i: usize, j: usize| v(i, j) * (s[i] * c[j] - c[i] * s[j]);

    let dim = n + 2;
    let mut a = vec![0.0; dim * dim];
    let mut rhs = vec![0.0; dim];
    let psid2: Vec<f64> = psi_dot.iter().map(|w| w * w).collect();

    // (22): M_psi psi_ddot + W_psi psi_dot^2 + V_psi psi_dot + Lambda3 |psi_dot| psi_dot
    //   + K1 mu (S e p_x_ddot - C e p_y_ddot) - S K (f_Dx + f_px) + C K (f_Dy + f_py) = D^T u.
    for i in 0..n {
        let link = &model.links[i];
        for j in 0..n {
            // M_psi = J + V1 + K1 mu K1^T + Lambda1
            let mut m = v1(i, j);
            let mut w = v2(i, j);
            for l in 0..n {
                m += k1(i, l) * mu[l] * k1(j, l);
                // W_psi = V2 - K1 mu K2^T
                w -= k1(i, l) * mu[l] * k2(j, l);
            }
            if i == j {
                m += link.inertia_kgm2 + link.hydro.lambda1;
            }
            a[i * dim + j] = m;
            rhs[i] -= w * psid2[j];
        }
        // V_psi = Lambda2 - K1 mu (C V_x + S V_y)
        let mut vpsi_psid = link.hydro.lambda2 * psi_dot[i];
        for j in 0..n {
            vpsi_psid -= k1(i, j) * mu[j] * (c[j] * vx + s[j] * vy) * psi_dot[j];
        }
        rhs[i] -= vpsi_psid + link.hydro.lambda3 * psi_dot[i].abs() * psi_dot[i];
        // K1 mu S e and -K1 mu C e: the p_ddot columns.
        let (mut ax, mut ay) = (0.0, 0.0);
        for j in 0..n {
            ax += k1(i, j) * mu[j] * s[j];
            ay -= k1(i, j) * mu[j] * c[j];
        }
        a[i * dim + n] = ax;
        a[i * dim + n + 1] = ay;
        // + S K (f_Dx + f_px) - C K (f_Dy + f_py) + D^T u on the right.
        let (mut kfx, mut kfy) = (0.0, 0.0);
        for j in 0..n {
            kfx += k(i, j) * (fdx[j] + fpx[j]);
            kfy += k(i, j) * (fdy[j] + fpy[j]);
        }
        rhs[i] += s[i] * kfx - c[i] * kfy;
        if i < n - 1 {
            rhs[i] += u[i];
        }
        if i > 0 {
            rhs[i] -= u[i - 1];
        }
    }

    // (18), written as M_p^-1 p_ddot + (psi_ddot terms) = (the rest), with
    // X_ddot = K^T (C psi_dot^2 + S psi_ddot) + e p_x_ddot and
    // Y_ddot = K^T (S psi_dot^2 - C psi_ddot) + e p_y_ddot (correction 1 of `docs/model.md`).
    let mt = model.total_mass_kg;
    let (mut ss, mut sc, mut cc) = (0.0, 0.0, 0.0);
    for i in 0..n {
        ss += mu[i] * s[i] * s[i];
        sc += mu[i] * s[i] * c[i];
        cc += mu[i] * c[i] * c[i];
    }
    let (px, py) = (n, n + 1);
    a[px * dim + px] = mt + ss;
    a[px * dim + py] = -sc;
    a[py * dim + px] = -sc;
    a[py * dim + py] = mt + cc;
    // K^T (C psi_dot^2) and K^T (S psi_dot^2) per link.
    let mut ktc = vec![0.0; n];
    let mut kts = vec![0.0; n];
    for i in 0..n {
        for j in 0..n {
            ktc[i] += k(j, i) * c[j] * psid2[j];
            kts[i] += k(j, i) * s[j] * psid2[j];
        }
    }
    for j in 0..n {
        // psi_ddot coefficients: e^T mu S^2 K^T S + e^T mu S C K^T C, and
        // -e^T mu S C K^T S - e^T mu C^2 K^T C.
        let (mut cx, mut cy) = (0.0, 0.0);
        for i in 0..n {
            cx += mu[i] * s[i] * (s[i] * k(j, i) * s[j] + c[i] * k(j, i) * c[j]);
            cy -= mu[i] * c[i] * (s[i] * k(j, i) * s[j] + c[i] * k(j, i) * c[j]);
        }
        a[px * dim + j] = cx;
        a[py * dim + j] = cy;
    }
    let (mut rx, mut ry) = (0.0, 0.0);
    for i in 0..n {
        rx += fdx[i] + fpx[i];
        ry += fdy[i] + fpy[i];
        rx -= mu[i] * s[i] * s[i] * ktc[i] - mu[i] * s[i] * c[i] * kts[i];
        ry -= -mu[i] * s[i] * c[i] * ktc[i] + mu[i] * c[i] * c[i] * kts[i];
        // The current terms of (8) and (18).
        rx -= -mu[i] * s[i] * c[i] * vx * psi_dot[i] - mu[i] * s[i] * s[i] * vy * psi_dot[i];
        ry -= mu[i] * c[i] * c[i] * vx * psi_dot[i] + mu[i] * s[i] * c[i] * vy * psi_dot[i];
    }
    rhs[px] = rx;
    rhs[py] = ry;

    let x = solve_dense(dim, &mut a, &mut rhs)?;
    Some((x[..n].to_vec(), [x[n], x[n + 1]]))
}

/// Gaussian elimination with partial pivoting.
fn solve_dense(dim: usize, a: &mut [f64], b: &mut [f64]) -> Option<Vec<f64>> {
    for col in 0..dim {
        let piv = (col..dim).max_by(|&i, &j| a[i * dim + col].abs().total_cmp(&a[j * dim + col].abs()))?;
        if a[piv * dim + col].abs() < 1e-300 {
            return None;
        }
        if piv != col {
            for k in 0..dim {
                a.swap(piv * dim + k, col * dim + k);
            }
            b.swap(piv, col);
        }
        for row in col + 1..dim {
            let f = a[row * dim + col] / a[col * dim + col];
            if f != 0.0 {
                for k in col..dim {
                    a[row * dim + k] -= f * a[col * dim + k];
                }
                b[row] -= f * b[col];
            }
        }
    }
    let mut x = vec![0.0; dim];
    for row in (0..dim).rev() {
        let mut acc = b[row];
        for k in row + 1..dim {
            acc -= a[row * dim + k] * x[k];
        }
        x[row] = acc / a[row * dim + row];
    }
    Some(x)
}
