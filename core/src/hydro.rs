//! Hydrodynamic coefficients of a link and the fluid forces of eqs. (7)-(12).
//!
//! Coefficient formulas: Kelasidi et al. 2014 (ICRA), as given in `docs/model.md`,
//! "Hydrodynamic coefficients".

use std::f64::consts::PI;

/// The hydrodynamic coefficients of one link, as in eqs. (8)-(12).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HydroCoeffs {
    /// Tangential drag c_t (nonlinear drag of eq. 10).
    pub ct: f64,
    /// Normal drag c_n (nonlinear drag of eq. 10).
    pub cn: f64,
    /// Tangential linear drag of eq. (9) [N/(m/s)].
    pub ct_lin: f64,
    /// Normal linear drag of eq. (9) [N/(m/s)].
    pub cn_lin: f64,
    /// Normal added mass mu [kg] of eq. (8).
    pub mu: f64,
    /// Added inertia lambda_1 [kg m^2] of eq. (12).
    pub lambda1: f64,
    /// Linear rotational drag lambda_2 of eq. (12).
    pub lambda2: f64,
    /// Nonlinear rotational drag lambda_3 of eq. (12).
    pub lambda3: f64,
}

/// The fluid constants of eqs. (8)-(12).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FluidConstants {
    pub density_kg_m3: f64,
    pub cf: f64,
    pub cd: f64,
    pub ca: f64,
    pub cm: f64,
}

impl HydroCoeffs {
    /// Coefficients of a link of half length `l` with elliptic section semi-axes `a`, `b`
    /// (`docs/model.md`, "Hydrodynamic coefficients"). The linear drag defaults to the
    /// nonlinear coefficients, as in the paper.
    pub fn for_link(half_length_m: f64, a: f64, b: f64, fluid: &FluidConstants) -> Self {
        let rho = fluid.density_kg_m3;
        let l = half_length_m;
        let ct = 0.5 * rho * PI * fluid.cf * ((a + b) / 2.0) * 2.0 * l;
        let cn = 0.5 * rho * fluid.cd * 2.0 * a * 2.0 * l;
        Self {
            ct,
            cn,
            ct_lin: ct,
            cn_lin: cn,
            mu: rho * PI * fluid.ca * a * a * 2.0 * l,
            lambda1: rho * PI * fluid.cm * (a * a - b * b).powi(2) * l.powi(3) / 12.0,
            lambda2: rho * PI * fluid.cf * (a + b) * l.powi(3) / 6.0,
            lambda3: rho * PI * fluid.cf * (a + b) * l.powi(4) / 8.0,
        }
    }
}

/// Drag on one link, eqs. (9)-(11) with correction 2 of `docs/model.md`: the drag is
/// `-[c_t v_rx; c_n v_ry]` (linear) plus `-[c_t sgn(v_rx) v_rx^2; c_n sgn(v_ry) v_ry^2]`
/// (nonlinear) in the link frame, rotated to the global frame by R(psi_i) of eq. (2).
///
/// `tangent` = (cos psi, sin psi), `normal` = (-sin psi, cos psi); `v_rel` is the link
/// velocity relative to the current, in the global frame.
#[inline]
pub fn drag_force(h: &HydroCoeffs, tangent: [f64; 2], normal: [f64; 2], v_rel: [f64; 2]) -> [f64; 2] {
    // (11): relative velocity in the link frame.
    let vx = tangent[0] * v_rel[0] + tangent[1] * v_rel[1];
    let vy = normal[0] * v_rel[0] + normal[1] * v_rel[1];
    let fx = -(h.ct_lin * vx + h.ct * vx * vx.abs());
    let fy = -(h.cn_lin * vy + h.cn * vy * vy.abs());
    [tangent[0] * fx + normal[0] * fy, tangent[1] * fx + normal[1] * fy]
}

/// The velocity-dependent part of the added-mass force (8), kept as printed (correction 8 of `docs/model.md`):
/// `-mu psi_dot n (t . V)`, the second matrix of (8) being `n t^T`.
#[inline]
pub fn added_mass_current_force(
    mu: f64,
    psi_dot: f64,
    tangent: [f64; 2],
    normal: [f64; 2],
    current: [f64; 2],
) -> [f64; 2] {
    let tv = tangent[0] * current[0] + tangent[1] * current[1];
    let k = -mu * psi_dot * tv;
    [k * normal[0], k * normal[1]]
}

/// The fluid torque (12) without its added-inertia term, which the dynamics move to the
/// left-hand side: `-lambda_2 psi_dot - lambda_3 psi_dot |psi_dot|`.
#[inline]
pub fn fluid_torque_rate_terms(h: &HydroCoeffs, psi_dot: f64) -> f64 {
    -h.lambda2 * psi_dot - h.lambda3 * psi_dot * psi_dot.abs()
}
