//! Link positions and velocities from the minimal coordinates (psi, p_CM), eqs. (1)-(5).
//!
//! The paper writes them with the dense matrix K, X = -K^T cos psi + e p_x (4). Here they
//! come from walking the chain (3) from the tail and shifting the result so that the mass
//! weighted mean is p_CM (1): the same numbers in O(n). The K form is kept in
//! [`positions_via_k`] for the tests.

use crate::model::Model;

/// The global-frame pose and velocity of every link centre, plus its axes.
#[derive(Debug, Clone, Default)]
pub struct LinkFrames {
    /// (cos psi_i, sin psi_i): the link x axis.
    pub tangent: Vec<[f64; 2]>,
    /// (-sin psi_i, cos psi_i) = d tangent / d psi_i.
    pub normal: Vec<[f64; 2]>,
    /// (x_i, y_i) [m].
    pub position_m: Vec<[f64; 2]>,
    /// (x_dot_i, y_dot_i) [m/s].
    pub velocity_mps: Vec<[f64; 2]>,
}

impl LinkFrames {
    pub fn with_links(n: usize) -> Self {
        Self {
            tangent: vec![[0.0; 2]; n],
            normal: vec![[0.0; 2]; n],
            position_m: vec![[0.0; 2]; n],
            velocity_mps: vec![[0.0; 2]; n],
        }
    }

    /// Fill the axes only (what the dynamics' mass matrix needs).
    pub fn update_axes(&mut self, psi: &[f64]) {
        for (i, &a) in psi.iter().enumerate() {
            let (s, c) = a.sin_cos();
            self.tangent[i] = [c, s];
            self.normal[i] = [-s, c];
        }
    }

    /// Fill axes, positions and velocities from (psi, p_CM, psi_dot, p_CM_dot).
    pub fn update(&mut self, model: &Model, psi: &[f64], p_cm: [f64; 2], psi_dot: &[f64], p_cm_dot: [f64; 2]) {
        self.update_axes(psi);
        let n = psi.len();
        // Walk the constraint (3) from the tail: x_{i+1} = x_i + l_i t_i + l_{i+1} t_{i+1},
        // and its time derivative for the velocities (5).
        let mut pos = [0.0, 0.0];
        let mut vel = [0.0, 0.0];
        let mut mean_pos = [0.0, 0.0];
        let mut mean_vel = [0.0, 0.0];
        for i in 0..n {
            if i > 0 {
                let (la, lb) = (model.links[i - 1].half_length_m, model.links[i].half_length_m);
                let (ta, tb) = (self.tangent[i - 1], self.tangent[i]);
                let (na, nb) = (self.normal[i - 1], self.normal[i]);
                let (wa, wb) = (la * psi_dot[i - 1], lb * psi_dot[i]);
                for d in 0..2 {
                    pos[d] += la * ta[d] + lb * tb[d];
                    vel[d] += wa * na[d] + wb * nb[d];
                }
            }
            self.position_m[i] = pos;
            self.velocity_mps[i] = vel;
            let w = model.mass_fraction[i];
            for d in 0..2 {
                mean_pos[d] += w * pos[d];
                mean_vel[d] += w * vel[d];
            }
        }
        let shift_p = [p_cm[0] - mean_pos[0], p_cm[1] - mean_pos[1]];
        let shift_v = [p_cm_dot[0] - mean_vel[0], p_cm_dot[1] - mean_vel[1]];
        for i in 0..n {
            for d in 0..2 {
                self.position_m[i][d] += shift_p[d];
                self.velocity_mps[i][d] += shift_v[d];
            }
        }
    }
}

/// Link positions by eq. (4), X = -K^T cos psi + e p_x, Y = -K^T sin psi + e p_y (O(n^2)).
pub fn positions_via_k(model: &Model, psi: &[f64], p_cm: [f64; 2]) -> Vec<[f64; 2]> {
    let n = psi.len();
    (0..n)
        .map(|i| {
            let mut x = p_cm[0];
            let mut y = p_cm[1];
            for (j, a) in psi.iter().enumerate() {
                x -= model.k_at(j, i) * a.cos();
                y -= model.k_at(j, i) * a.sin();
            }
            [x, y]
        })
        .collect()
}

/// Link velocities by eq. (5), X_dot = K^T S psi_dot + e p_x_dot, Y_dot = -K^T C psi_dot + e p_y_dot.
pub fn velocities_via_k(model: &Model, psi: &[f64], psi_dot: &[f64], p_cm_dot: [f64; 2]) -> Vec<[f64; 2]> {
    let n = psi.len();
    (0..n)
        .map(|i| {
            let mut x = p_cm_dot[0];
            let mut y = p_cm_dot[1];
            for j in 0..n {
                x += model.k_at(j, i) * psi[j].sin() * psi_dot[j];
                y -= model.k_at(j, i) * psi[j].cos() * psi_dot[j];
            }
            [x, y]
        })
        .collect()
}
